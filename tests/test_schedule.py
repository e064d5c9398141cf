"""The paper's three-stage schedule (training.schedule "paper", `make train-paper`) end to end on
small synthetic shards of each layout, and the Virtual KITTI 2 depth table of `make eval`.

The shards are built as `make train-paper` builds them (`python -m pipeline run --source ...`),
1 to 4 frames each, the object set at half resolution; the stages run the tiny preset for one
epoch of 1-frame batches on 192 x 128 crops. The volume keeps its 192 px range and the crops are
192 px tall because a disparity-only batch needs a target pixel in (0, max_disparity) (with none
the loss has no gradient and the step fails): Scene Flow's 1 m baseline puts much of a synthetic
frame beyond 64 or 128 px, and KITTI's LiDAR covers only the rows below about 135 of 375, so a
shorter crop can miss it. Every 192 x 128 crop of these frames has a target (measured on them).
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from model import cli as model_cli
from model.config import LEARNING_RATE_STAGES, load_config
from model.evaluation.report import PAPER_VKITTI2_ROWS, evaluate_checkpoint, write_report
from model.training.checkpoint import CHECKPOINT_NAME
from model.training.schedule import (
    PAPER_TINY_EPOCHS,
    SCHEDULES,
    parse_shard_sets,
    run_schedule,
    stage_folder,
)
from model.training.train import SUMMARY_NAME
from pipeline import cli
from pipeline.io.png import decode_disparity_png
from pipeline.synthetic.layouts import DEPTH_CM_PER_M, DEPTH_SKY, VKITTI2_VARIATION
from tests.conftest import PROJECT_ROOT
from tests.test_train import FAST

MAX_DISPARITY = 192
#: test_train's fast settings with crops that always hold a target (module docstring).
SETTINGS = [*FAST, "crop_height=192", "crop_width=128", "epochs=1"]
#: (`pipeline run` source, shard set name, synthetic frames, extra options). Raw needs 4 frames:
#: its synthetic lists put frame 0 in test and the overlap filter drops two of the other three.
SOURCES = (
    ("sceneflow", "sceneflow", 2, ()),
    ("kitti-raw", "raw", 4, ()),
    ("kitti-object", "object", 3, ("--synthetic-scale", "0.5")),
    ("vkitti2", "vkitti2", 1, ()),
)
#: What the paper's stages train (paper, Implementation): shard set, lr, detection.
PAPER = (("sceneflow", 1e-3, "none"), ("raw", 5e-4, "none"), ("object", 1e-4, "rpn+header"))
PAPER_FULL_EPOCHS = (15, 30, 20)


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict[str, Path]:
    """Shard set name -> the folder `pipeline run --source` wrote (OUT; shards in OUT/shards)."""
    root = tmp_path_factory.mktemp("paper")
    outs = {}
    for source, name, frames, extra in SOURCES:
        out = root / source
        args = ["run", "--source", source, "--out", str(out), "--synthetic-frames", str(frames),
                "--max-disparity", str(MAX_DISPARITY), "--workers", "1", *extra]  # fmt: skip
        assert cli.main(args) == 0
        outs[name] = out
    return outs


@pytest.fixture(scope="module")
def paper_run(built, tmp_path_factory) -> tuple[Path, str]:
    """The paper schedule, tiny preset, one epoch a stage: (its run folder, what it printed)."""
    import contextlib
    import io

    torch.set_num_threads(1)  # on 2 busy cores, one thread a step is the faster (and less CPU)
    run = tmp_path_factory.mktemp("paper_run")
    argv = ["--schedule", "paper", "--preset", "tiny", "--out", str(run)]
    for name in ("sceneflow", "raw", "object"):
        argv += ["--shards", f"{name}={built[name] / 'shards'}"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert model_cli.main(["schedule", *argv, *SETTINGS]) == 0
    return run, printed.getvalue()


def _summaries(run: Path) -> list[dict]:
    stages = SCHEDULES["paper"]
    return [json.loads((stage_folder(run, i, s) / SUMMARY_NAME).read_text())
            for i, s in enumerate(stages)]  # fmt: skip


def test_each_stage_starts_from_the_previous_checkpoint(paper_run, built) -> None:
    run, printed = paper_run
    stages = SCHEDULES["paper"]
    assert [s.shards for s in stages] == [name for name, _, _ in PAPER]
    folders = [stage_folder(run, i, s) for i, s in enumerate(stages)]
    summaries = _summaries(run)
    assert summaries[0]["init_checkpoint"] is None
    for index in (1, 2):
        previous = str(folders[index - 1] / CHECKPOINT_NAME)
        assert summaries[index]["init_checkpoint"] == previous
        loaded = re.search(
            rf"initialised from {re.escape(previous)}: (\d+) tensors loaded", printed
        )
        assert loaded and int(loaded[1]) > 0
    # The detector is new in the last stage: its heads start as initialised, the rest loaded.
    last_missing = printed.rsplit("missing keys (kept as initialised): ", 1)[1].splitlines()[0]
    assert "rpn." in last_missing and "header." in last_missing
    for index, (name, lr, detection) in enumerate(PAPER):
        assert f"on {built[name] / 'shards'} -> {folders[index]}" in printed
        config = summaries[index]["config"]
        assert config["network"]["detection"] == detection and config["epochs"] == 1  # ARGS win
        assert LEARNING_RATE_STAGES[config["lr_stage"]] == lr and config["learning_rate"] is None
        assert config["network"]["max_disparity"] == MAX_DISPARITY
    # One epoch of 1-frame batches: 2 Scene Flow frames, 1 raw frame left by the overlap filter,
    # 2 object training frames.
    assert [s["steps"] for s in summaries] == [2, 1, 2]
    final = (run / CHECKPOINT_NAME).read_bytes()
    assert final == (folders[-1] / CHECKPOINT_NAME).read_bytes()
    # Each stage's held-out EPE and band EPE, side by side, as its summary.json has them.
    table = printed.split("whole image / boundary band):\n", 1)[1].splitlines()[: len(stages)]
    for index, (line, summary) in enumerate(zip(table, summaries, strict=True)):
        after = summary["held_out_after"]
        figures = ["n/a"] if after is None else [f"{after['epe_px']:.3f}", "/",
                                                 f"{after['boundary_epe_px']:.3f}"]  # fmt: skip
        assert line.split() == [str(index + 1), stages[index].name, *figures]
    assert any(s["held_out_after"] is not None for s in summaries)


def test_scene_flow_stage_fits_the_dense_truth(paper_run) -> None:
    """Scene Flow has no LiDAR: the pre-training stage's disparity loss is positive (an all-zero
    LiDAR target would give 0 at every step)."""
    run, _ = paper_run
    folder = stage_folder(run, 0, SCHEDULES["paper"][0])
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert len(records) == 2 and all(r["loss_disp"] > 0 for r in records)
    assert all(r["loss_rpn"] == 0 for r in records)  # detection off


def test_paper_budgets_for_both_presets() -> None:
    """The full preset gets the paper's epochs and rates, the tiny one PAPER_TINY_EPOCHS."""
    stages = SCHEDULES["paper"]
    for preset, epochs in (("full", PAPER_FULL_EPOCHS), ("tiny", (PAPER_TINY_EPOCHS,) * 3)):
        for stage, (_, lr, detection), want in zip(stages, PAPER, epochs, strict=True):
            config = load_config(None, preset, list(stage.overrides(preset)))
            assert (config.epochs, config.lr, config.network.detection) == (want, lr, detection)
            assert config.preset == preset
    assert all(stage.shards == "default" for stage in SCHEDULES["cpu"])


def test_shard_sets_are_named_and_checked(tmp_path: Path) -> None:
    assert parse_shard_sets(["out/shards"]) == {"default": Path("out/shards")}
    assert parse_shard_sets(["raw=/d/r=x", "object=o"]) == {"raw": Path("/d/r=x"),
                                                          "object": Path("o")}  # fmt: skip
    with pytest.raises(ValueError, match="'raw' is given twice"):
        parse_shard_sets(["raw=a", "raw=b"])
    with pytest.raises(ValueError, match=r"shard sets \['raw'\]"):
        run_schedule(SCHEDULES["paper"], {"sceneflow": tmp_path, "object": tmp_path},
                     tmp_path / "run", "tiny")  # fmt: skip
    assert not (tmp_path / "run").exists()  # refused before any stage ran


def _dry_run(*args: str) -> list[str]:
    """`make -n` of a target: the command lines it would run, continuation lines joined."""
    result = subprocess.run(["make", "-n", "-C", str(PROJECT_ROOT), *args], check=True,
                            capture_output=True, text=True)  # fmt: skip
    return [" ".join(line.split()) for line in result.stdout.replace("\\\n", " ").splitlines()]


def test_make_train_paper_builds_the_shards_then_runs_the_schedule(tmp_path: Path) -> None:
    out = str(tmp_path)
    synthetic = _dry_run("train-paper", f"OUT={out}")
    runs = [line for line in synthetic if "-m pipeline run" in line]
    assert [re.search(r"--source (\S+)", line)[1] for line in runs] == [
        "sceneflow", "kitti-raw", "kitti-object"]  # fmt: skip
    assert not any("--data" in line or "--split" in line for line in runs)
    (schedule,) = [line for line in synthetic if "-m model schedule" in line]
    assert "--schedule paper --preset tiny" in schedule
    for name, source in (
        ("sceneflow", "sceneflow"),
        ("raw", "kitti-raw"),
        ("object", "kitti-object"),
    ):
        assert f"--shards {name}={out}/paper/{source}/shards" in schedule
    real = _dry_run("train-paper", f"OUT={out}", "SCENEFLOW=/d/sf", "RAW=/d/raw", "OBJECT=/d/obj",
                    "SPLIT=/l/eigen_train.txt test=/l/test.txt", "PRESET=full",
                    "ARGS=epochs=1")  # fmt: skip
    runs = {re.search(r"--source (\S+)", line)[1]: line for line in real if "pipeline run" in line}
    assert "--data /d/sf" in runs["sceneflow"] and "--data /d/obj" in runs["kitti-object"]
    assert "--data /d/raw --split train=/l/eigen_train.txt --split test=/l/test.txt" in (
        runs["kitti-raw"])  # fmt: skip
    (schedule,) = [line for line in real if "-m model schedule" in line]
    assert "--preset full" in schedule and schedule.endswith("epochs=1")
    vkitti2 = _dry_run("eval-vkitti2", f"OUT={out}", "CKPT=/r/checkpoint.pt", "VKITTI2=/d/vk")
    assert any("--source vkitti2" in line and "--data /d/vk --split 15-deg-left" in line
               for line in vkitti2)  # fmt: skip
    assert any(f"-m model eval --ckpt /r/checkpoint.pt --shards {out}/paper/vkitti2/shards "
               "--split 15-deg-left" in line for line in vkitti2)  # fmt: skip


def _layout_depth(root: Path, frame_id: str) -> np.ndarray:
    """(H, W) float64 m of a synthetic Virtual KITTI 2 frame, read from its depth PNG (cm; the
    sky, 65535, as NaN), frame id <Scene>_<variation>_<NNNNN>."""
    scene, number = frame_id.split("_")[0], frame_id.rsplit("_", 1)[1]
    (path,) = root.glob(f"*_depth/{scene}/{VKITTI2_VARIATION}/frames/depth/Camera_0/"
                        f"depth_{number}.png")  # fmt: skip
    stored = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64)
    return np.where(stored == DEPTH_SKY, np.nan, stored / DEPTH_CM_PER_M)


def test_vkitti2_depth_table_scores_the_dense_truth(paper_run, built, tmp_path: Path) -> None:
    """`make eval` on Virtual KITTI 2 shards: the main table falls back to the dense truth (no
    LiDAR) and says so, and the paper-layout table's Abs Rel / RMSE match the same metrics
    computed here from the layout's own depth PNG."""
    run, _ = paper_run
    shards = built["vkitti2"] / "shards"
    scores = evaluate_checkpoint(run / CHECKPOINT_NAME, shards, tmp_path, VKITTI2_VARIATION)
    assert scores["truth"] == {"LiDAR": 0, "dense": 1} and scores["unscored"] == []
    table = scores["vkitti2"]
    assert table["frames"] == 1 and table["truth"] == "dense"
    assert table["depth"] == pytest.approx(scores["depth"])  # every frame's truth is dense
    (row,) = pq.read_table(next(shards.rglob("*.parquet"))).to_pylist()
    truth = _layout_depth(built["vkitti2"] / "synthetic_vkitti2", row["frame_id"])
    predicted = decode_disparity_png(
        (tmp_path / "disparity" / f"{row['frame_id']}.png").read_bytes()
    )
    with np.errstate(divide="ignore"):
        depth = np.clip(row["fu"] * row["baseline"] / predicted, 1e-3, 80.0)
    valid = np.isfinite(truth) & (truth > 1e-3) & (truth < 80.0)
    # Pixels nearer than f b / 255.996 px have no stored disparity (the PNG's range).
    valid &= decode_disparity_png(row["disparity_dense_png"]) > 0
    assert valid.mean() > 0.5
    g, p = truth[valid], depth[valid]
    assert table["depth"]["abs_rel"] == pytest.approx(np.mean(np.abs(g - p) / g), rel=1e-3)
    assert table["depth"]["rmse"] == pytest.approx(np.sqrt(np.mean((g - p) ** 2)), rel=1e-3)
    report = write_report(tmp_path, "vkitti2", {"this model": scores}).read_text()
    assert "## Virtual KITTI 2 depth (the paper's table)" in report
    assert "Ground truth, this model: dense (gt_dense_disparity/, frames without LiDAR) on 1 " in (
        report)  # fmt: skip
    method, modality, *reported = PAPER_VKITTI2_ROWS[-1]
    assert f"| {method} | {modality} | {' | '.join(f'{v:.3f}' for v in reported)} | - |" in report
    ours = f"| this model | S | {table['depth']['abs_rel']:.3f} | {table['depth']['sq_rel']:.3f} |"
    assert ours in report


def test_object_eval_keeps_lidar_truth_and_no_vkitti2_table(paper_run, built, tmp_path) -> None:
    run, _ = paper_run
    scores = evaluate_checkpoint(run / CHECKPOINT_NAME, built["object"] / "shards", tmp_path)
    assert scores["truth"] == {"LiDAR": 1, "dense": 0} and "vkitti2" not in scores
    report = write_report(tmp_path, "object", {"this model": scores}).read_text()
    assert "Virtual KITTI 2" not in report and "LiDAR (gt_disparity/) on 1 frames" in report
