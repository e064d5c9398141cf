"""Shared fixtures: the real KITTI sample frames in tests/data and a small synthetic set."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.testdata import SAMPLE_KITTI_OBJECT

PROJECT_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def kitti_object() -> Path:
    """The real KITTI object sample (training 000000-000002 without image_3, testing 000000)."""
    return SAMPLE_KITTI_OBJECT


def cropped_png(path: Path, rows: int) -> bytes:
    """The PNG at `path` with its last `rows` rows cut off, re-encoded."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    ok, data = cv2.imencode(".png", image[:-rows])
    assert ok
    return data.tobytes()


#: Frames of the synthetic set shared by the tests (generation costs about 0.8 s a frame).
SYNTHETIC_FRAMES = 6


@pytest.fixture(scope="session")
def synthetic_kitti(tmp_path_factory) -> Path:
    """A small synthetic KITTI dataset (seed 0), generated once per test session."""
    from pipeline.synthetic import generate_synthetic_kitti

    root = tmp_path_factory.mktemp("synthetic_kitti")
    generate_synthetic_kitti(root, num_frames=SYNTHETIC_FRAMES, seed=0, progress=False)
    return root


@pytest.fixture(scope="session")
def synthetic_shards(synthetic_kitti: Path, tmp_path_factory) -> Path:
    """Shards (OUT/shards) of the synthetic set, two frames a shard, one a row group."""
    from pipeline.config import PipelineConfig, ShardConfig
    from pipeline.engine import RunOptions, run_pipeline
    from pipeline.io.kitti import discover_frames

    out = tmp_path_factory.mktemp("synthetic_shards")
    config = PipelineConfig(shards=ShardConfig(frames_per_shard=2, row_group_frames=1))
    run_pipeline(discover_frames(synthetic_kitti), out, config, RunOptions(workers=1))
    return out / "shards"


@pytest.fixture(scope="session")
def evaluated_model(synthetic_shards: Path, tmp_path_factory) -> dict:
    """A one-step tiny model of the synthetic shards, evaluated on their val split (`make eval`'s
    evaluate_checkpoint): {"run": training folder, "eval": evaluation folder, "scores": ...}."""
    import torch

    from model.config import TINY, with_overrides
    from model.evaluation.report import evaluate_checkpoint
    from model.training.train import Distributed, Trainer
    from tests.test_train import FAST

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("evaluated_model")
    run = root / "run"
    run.mkdir()
    Trainer(with_overrides(TINY, FAST), synthetic_shards, run, Distributed()).fit(1, False)
    scores = evaluate_checkpoint(run / "checkpoint.pt", synthetic_shards, root / "eval")
    return {"run": run, "eval": root / "eval", "scores": scores}


#: A half-scale synthetic set (621 x 188 px frames, a 96 px disparity range, as the CPU recipe's):
#: whole-frame prediction on it costs about an eighth of a full frame's, for the tests that run
#: it twice; its near cars are still header targets (2D boxes of 25 px and more).
SMALL_SCALE, SMALL_MAX_DISPARITY, SMALL_FRAMES = 0.5, 96, 4


def synthetic_shards_of(
    tmp_path_factory, name: str, frames: int, seed: int, scale: float, max_disparity: int,
    frames_per_shard: int, **synthetic,
) -> Path:  # fmt: skip
    """Shards (OUT/shards) of a generated synthetic set: frames at scale, seed, the grid's
    max_disparity px, frames_per_shard frames a shard and a row group; synthetic: more
    generate_synthetic_kitti arguments."""
    from pipeline.config import PipelineConfig, ShardConfig, VolumeGridConfig
    from pipeline.engine import RunOptions, run_pipeline
    from pipeline.io.kitti import discover_frames
    from pipeline.synthetic import generate_synthetic_kitti

    root = tmp_path_factory.mktemp(f"{name}_kitti")
    generate_synthetic_kitti(root, num_frames=frames, seed=seed, progress=False, scale=scale,
                             **synthetic)  # fmt: skip
    out = tmp_path_factory.mktemp(f"{name}_shards")
    shards = ShardConfig(frames_per_shard=frames_per_shard, row_group_frames=frames_per_shard)
    config = PipelineConfig(grid=VolumeGridConfig(max_disparity=max_disparity), shards=shards)
    run_pipeline(discover_frames(root), out, config, RunOptions(workers=1))
    return out / "shards"


@pytest.fixture(scope="session")
def small_synthetic_shards(tmp_path_factory) -> Path:
    """Shards (OUT/shards) of a small half-scale synthetic set (seed 0), one frame a shard."""
    return synthetic_shards_of(tmp_path_factory, "small_synthetic", SMALL_FRAMES, 0, SMALL_SCALE,
                               SMALL_MAX_DISPARITY, 1)  # fmt: skip


@pytest.fixture(scope="session")
def s3_server():
    """A real S3-compatible server (moto's server mode) on 127.0.0.1 for the session, with the
    AWS variables that reach it set in this process (tests/s3_server.py); stopped at the end."""
    from tests.s3_server import start_s3_server, stop_s3_server

    server = start_s3_server()
    with pytest.MonkeyPatch.context() as env:
        for name, value in server.env.items():
            env.setenv(name, value)
        try:
            yield server
        finally:
            stop_s3_server(server)
