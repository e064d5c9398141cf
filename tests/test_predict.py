"""Prediction and the report: KITTI result files decoded with the frame's own geometry."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
import torch

from model.config import TINY, with_overrides
from model.evaluation.report import evaluate_checkpoint, write_report
from model.metrics.detections import parse_results
from model.prediction.predict import Detections, result_labels
from model.training.train import Distributed, Trainer
from pipeline.io.rows import calibration_from_row, labels_from_objects
from tests.test_train import FAST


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


def test_eval_writes_kitti_files_and_a_report(synthetic_shards: Path, tmp_path: Path) -> None:
    torch.set_num_threads(2)
    run = tmp_path / "run"
    run.mkdir()
    Trainer(with_overrides(TINY, FAST), synthetic_shards, run, Distributed()).fit(1, False)
    scores = evaluate_checkpoint(run / "checkpoint.pt", synthetic_shards, tmp_path / "eval")
    frames = sorted(p.stem for p in (tmp_path / "eval" / "gt_label_2").glob("*.txt"))
    assert scores["frames"] == len(frames) > 0
    for folder, suffix in (("data", ".txt"), ("disparity", ".png"), ("gt_disparity", ".png")):
        assert sorted(p.stem for p in (tmp_path / "eval" / folder).glob(f"*{suffix}")) == frames
    assert np.isfinite(scores["depth"]["rmse"]) and scores["disparity"]["epe"] > 0
    assert set(scores["detection"]) >= {"Car"}
    report = write_report(tmp_path, "test", {"one step": scores}).read_text()
    assert "| one step | Car |" in report and "Abs Rel" in report
    with pytest.raises(FileNotFoundError):
        evaluate_checkpoint(run / "checkpoint.pt", synthetic_shards, tmp_path / "x", "nosplit")


def test_an_evaluation_reads_each_footer_and_row_group_once(
    synthetic_shards: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Counted on pyarrow's own readers, which keep running: footers, row groups, and the
    whole-file readers that an evaluation must not use again (tables, schemas, datasets)."""
    torch.set_num_threads(2)
    run = tmp_path / "run"
    run.mkdir()
    Trainer(with_overrides(TINY, FAST), synthetic_shards, run, Distributed()).fit(1, False)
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
    evaluate_checkpoint(run / "checkpoint.pt", synthetic_shards, tmp_path / "eval")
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
