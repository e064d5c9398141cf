"""Prediction and the report: KITTI result files decoded with the frame's own geometry."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
import torch

from model.config import TINY, with_overrides
from model.evaluation.report import FITS_ROW, NETWORK_ROW, evaluate_checkpoint, write_report
from model.metrics.detections import parse_results
from model.prediction.predict import Detections, result_labels
from pipeline.io.rows import calibration_from_row, labels_from_objects
from tests.test_train import FAST

#: Prediction with the header's boxes as they come (no depth or footprint fit).
NO_FITS = ["network.depth_from_disparity=false", "network.footprint_from_disparity=false"]


def test_result_lines_recover_a_labelled_object(synthetic_shards: Path) -> None:
    row = pq.read_table(next((synthetic_shards / "val").glob("*.parquet"))).to_pylist()[0]
    calib = calibration_from_row(row)
    objects = labels_from_objects(row["objects"])
    cars = [n for n, o in enumerate(row["objects"]) if o["type"] == "Car" and o["in_volume"]]
    n = cars[0]
    detections = Detections(
        center_uvd=np.array([row["objects"][n]["uvd_center"]]),
        size=objects.dimensions[n : n + 1],
        rotation_y=objects.rotation_y[n : n + 1],
        score=np.array([0.9]),
    )
    labels, scores = result_labels(detections, calib, row["width"], row["height"], "Car")
    np.testing.assert_allclose(labels.location[0], objects.location[n], atol=1e-6)
    np.testing.assert_allclose(labels.alpha[0], objects.alpha[n], atol=0.01)  # labels: 2 decimals
    assert labels.bbox[0, 0] >= 0 and labels.bbox[0, 2] <= row["width"] - 1
    again = parse_results(labels.to_text(scores))
    np.testing.assert_allclose(again.labels.location, np.round(labels.location, 2))
    np.testing.assert_allclose(again.score, [0.9])


def test_boxes_an_untrained_header_can_give_are_no_results(synthetic_shards: Path) -> None:
    """Overflowed or absurdly far boxes (d of 1e-43 px makes P2's and P3's rays parallel in
    float64) are dropped, the sane one of the same frame kept."""
    row = pq.read_table(next((synthetic_shards / "val").glob("*.parquet"))).to_pylist()[0]
    calib = calibration_from_row(row)
    sane = [300.0, 100.0, 20.0]
    detections = Detections(
        center_uvd=np.array([sane, [300.0, 100.0, 1e-43], [np.inf, 100.0, 20.0], sane]),
        size=np.array([[1.5, 1.6, 3.9]] * 3 + [[1.5, np.nan, 3.9]]),
        rotation_y=np.zeros(4),
        score=np.full(4, 0.9),
    )
    labels, scores = result_labels(detections, calib, row["width"], row["height"], "Car")
    assert len(labels) == 1 and np.all(np.isfinite(labels.location))


def test_eval_writes_kitti_files_and_a_report(
    evaluated_model: dict, synthetic_shards: Path, tmp_path: Path
) -> None:
    run, eval_dir, scores = (
        evaluated_model["run"],
        evaluated_model["eval"],
        evaluated_model["scores"],
    )
    frames = sorted(p.stem for p in (eval_dir / "gt_label_2").glob("*.txt"))
    assert scores["frames"] == len(frames) > 0
    for folder, suffix in (("data", ".txt"), ("data_network", ".txt"), ("disparity", ".png"),
                           ("gt_disparity", ".png")):  # fmt: skip
        assert sorted(p.stem for p in (eval_dir / folder).glob(f"*{suffix}")) == frames
    assert np.isfinite(scores["depth"]["rmse"]) and scores["disparity"]["epe"] > 0
    assert set(scores["detection"]) >= {"Car"}
    report = write_report(tmp_path, "test", {"one step": scores}).read_text()
    assert "| one step | network | Car |" in report and "Abs Rel" in report
    assert scores["fits"] and "| one step | network + fits | Car |" in report
    assert set(scores["detection_network"]) == set(scores["detection"])
    assert set(scores["box_errors"]) == {NETWORK_ROW, FITS_ROW}
    with pytest.raises(FileNotFoundError):
        evaluate_checkpoint(run / "checkpoint.pt", synthetic_shards, tmp_path / "x", "nosplit")


def test_an_evaluation_reads_each_footer_and_row_group_once(
    synthetic_shards: Path, evaluated_model: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Counted on pyarrow's own readers, which keep running: footers, row groups, and the
    whole-file readers that an evaluation must not use again (tables, schemas, datasets)."""
    torch.set_num_threads(2)
    run = evaluated_model["run"]
    calls: Counter = Counter()
    opened = pq.ParquetFile.__init__, pq.ParquetFile.read_row_group

    def open_file(self, source, *args, **kwargs):
        self.counted_source = str(source)
        opened[0](self, source, *args, **kwargs)

    def read_row_group(self, group, *args, **kwargs):
        calls["row group", self.counted_source, group] += 1
        return opened[1](self, group, *args, **kwargs)

    def counted(name: str, function):
        def call(source, *args, **kwargs):
            calls[name, str(source)] += 1
            return function(source, *args, **kwargs)

        return call

    monkeypatch.setattr(pq.ParquetFile, "__init__", open_file)
    monkeypatch.setattr(pq.ParquetFile, "read_row_group", read_row_group)
    for name in ("read_metadata", "read_table", "read_schema", "ParquetDataset"):
        monkeypatch.setattr(pq, name, counted(name, getattr(pq, name)))
    monkeypatch.setattr(ds, "dataset", counted("dataset", ds.dataset))
    # Without the fits (cheaper, and the case where data/ holds the network's own boxes).
    scores = evaluate_checkpoint(run / "checkpoint.pt", synthetic_shards, tmp_path / "eval",
                                 overrides=NO_FITS)  # fmt: skip
    files = sorted((synthetic_shards / "val").glob("*.parquet"))
    monkeypatch.undo()
    footers = {key: n for key, n in calls.items() if key[0] == "read_metadata"}
    # Once at most: the shard-set check's read serves the readers after it, and this process
    # may hold it already from the trainer's (pipeline.io.shards.read_shard_footer).
    assert set(footers) <= {("read_metadata", str(path)) for path in files}
    assert all(n == 1 for n in footers.values()), footers
    groups = {key: n for key, n in calls.items() if key[0] == "row group"}
    expected = {
        ("row group", str(p), g) for p in files for g in range(pq.ParquetFile(p).num_row_groups)
    }
    assert set(groups) == expected and set(groups.values()) == {1}
    assert not [key for key in calls if key[0] not in ("read_metadata", "row group")]
    assert not scores["fits"] and set(scores["box_errors"]) == {NETWORK_ROW}
    report = write_report(tmp_path, "test", {"no fits": scores}).read_text()
    assert "| no fits | network | Car |" in report and FITS_ROW not in report


def test_ablation_rows_are_distinct_but_method_9_is_method_5() -> None:
    from model.evaluation.ablation import (
        DETECTION_DEFAULTS,
        DETECTION_ROWS,
        FUSION_DEFAULTS,
        FUSION_ROWS,
        row_settings,
    )

    rows = {name: row_settings(DETECTION_DEFAULTS, s) for name, s in DETECTION_ROWS}
    rows |= {name: row_settings(FUSION_DEFAULTS, s) for name, s in FUSION_ROWS}
    names = {n.split(":")[0]: n for n in rows}
    assert rows[names["5"]] == rows[names["9"]]
    assert len(set(rows.values())) == len(rows) - 1
    for settings in rows.values():
        with_overrides(TINY, list(settings))  # every row is a valid configuration


#: Prediction's proposal counts for a smoke run: its scores are not read, its cost is.
FEW_PROPOSALS = ["network.test_pre_nms_proposals=500", "network.test_proposals=32"]


def test_a_tiny_ablation_writes_its_tables_json_and_figure(
    synthetic_shards: Path, tmp_path: Path
) -> None:
    """The whole ablation at one step a part: one shared disparity run, methods 1 and 5 from it
    (method 5 warmed up on the fixed stereo network, then joint), scored like make eval."""
    from model.evaluation.ablation import AblationBudget, run_ablation

    torch.set_num_threads(2)
    budget = AblationBudget(1, 1, 1)
    settings = [*FAST, *FEW_PROPOSALS]
    report = run_ablation(synthetic_shards, tmp_path, "tiny", budget, settings, ["1", "5"], 1)
    result = json.loads((tmp_path / "ablation.json").read_text())
    assert list(result["methods"])[::2] == ["1: PSMNet (no detection)", "5: + select (RoISelect)"]
    shared = json.loads((tmp_path / "shared" / "summary.json").read_text())
    assert shared["config"]["network"]["detection"] == "none" and shared["steps"] == 1
    continued = json.loads((tmp_path / "method_1/seed_0/continued/summary.json").read_text())
    assert continued["steps"] == budget.joint_steps and continued["batch_norm"] == "running"
    assert continued["init_checkpoint"] == str(tmp_path / "shared" / "checkpoint.pt")
    more = json.loads((tmp_path / "method_1/seed_0/continued_more/summary.json").read_text())
    assert more["steps"] == budget.warmup_steps and more["init_checkpoint"].endswith(
        "continued/checkpoint.pt"
    )
    assert list(result["methods"])[1].startswith("1*") and (
        result["methods"]["1*: PSMNet, joint_steps only"]["seeds"] == 1
    )
    warm = json.loads((tmp_path / "method_5/seed_0/warmup/summary.json").read_text())
    assert warm["freeze_stereo"] and warm["init_checkpoint"] == continued["init_checkpoint"]
    assert warm["gradients_at_start"] is None  # the stereo network is fixed there
    # A run's depth before training is its init run's after, read from that run's summary.
    assert warm["held_out_before_inherited"] and not shared["held_out_before_inherited"]
    assert warm["held_out_before"] == shared["held_out_after"]
    joint = json.loads((tmp_path / "method_5/seed_0/joint/summary.json").read_text())
    assert not joint["freeze_stereo"] and joint["batch_norm"] == "running"
    assert joint["init_checkpoint"].endswith("warmup/checkpoint.pt")
    assert joint["held_out_before_inherited"] and joint["held_out_before"] == warm["held_out_after"]
    norms = joint["gradients_at_start"]["gradient_norm"]
    assert norms["disp"]["features"] > 0 and norms["disp"]["volume"] > 0
    assert 0 <= joint["gradients_at_start"]["roi_kept_share"] <= 1
    cosines = joint["gradients_at_start"]["cosine_disp_detection"]
    assert all(-1 <= cosines[part] <= 1 for part in ("volume", "features")), cosines
    figures = result["methods"]["5: + select (RoISelect)"]["figures"]
    assert figures["rmse_m"]["values"] == [figures["rmse_m"]["mean"]]
    text = report.read_text()
    assert "| 5: + select (RoISelect) | 1 |" in text and "network + fits" in text
    assert "| 1: PSMNet (no detection) | network" not in text  # no detector, no AP rows
    assert (tmp_path / "ablation.png").stat().st_size > 5_000
    trained = tmp_path / "method_1/seed_0/continued_more/checkpoint.pt"
    stamp = trained.stat().st_mtime_ns
    again = run_ablation(synthetic_shards, tmp_path, "tiny", budget, settings, ["1"], 1)
    assert "| 1: PSMNet (no detection) | 1 |" in again.read_text()
    assert trained.stat().st_mtime_ns == stamp  # a finished run is read, not trained again


def test_the_ablation_adopts_only_a_disparity_run_of_its_own_shards(tmp_path: Path) -> None:
    from model.evaluation.ablation import adopt_shared

    shards, run = tmp_path / "shards", tmp_path / "train" / "1-disparity"
    run.mkdir(parents=True)
    (run / "checkpoint.pt").write_bytes(b"weights")

    def summary(detection: str, trained_on: Path) -> None:
        config = {"network": {"detection": detection}}
        (run / "summary.json").write_text(json.dumps({"shards": str(trained_on), "steps": 7,
                                                      "config": config}))  # fmt: skip

    summary("rpn+header", shards)
    with pytest.raises(SystemExit, match="not a disparity-only run"):
        adopt_shared(run / "checkpoint.pt", tmp_path / "a", shards)
    summary("none", tmp_path / "other")
    with pytest.raises(SystemExit, match="trained on .*other"):
        adopt_shared(run / "checkpoint.pt", tmp_path / "a", shards)
    summary("none", shards)
    adopted = adopt_shared(run / "checkpoint.pt", tmp_path / "a", shards)
    assert adopted.read_bytes() == b"weights"
    record = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert record["adopted_from"] == str(run / "checkpoint.pt") and record["steps"] == 7


def test_native_bfloat16_reads_the_cpu_flags(tmp_path: Path) -> None:
    from model.training.precision import native_bfloat16

    cpu, info = torch.device("cpu"), tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512f avx512_bf16\n")
    assert native_bfloat16(cpu, info) and native_bfloat16(torch.device("cuda"), info)
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f\n")
    assert not native_bfloat16(cpu, info) and not native_bfloat16(cpu, tmp_path / "absent")


def test_ablation_spreads_are_over_the_seeds_that_have_a_figure() -> None:
    from model.evaluation.ablation import aggregate

    spread = aggregate([{"rmse_m": 2.0, "ap": None}, {"rmse_m": 4.0, "ap": 10.0},
                        {"rmse_m": 3.0, "ap": None}])  # fmt: skip
    assert spread["rmse_m"] == {"mean": 3.0, "min": 2.0, "max": 4.0, "values": [2.0, 4.0, 3.0]}
    assert spread["ap"]["mean"] == 10.0 and spread["ap"]["values"] == [10.0]
