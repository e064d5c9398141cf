"""`make bench` (and `make bench-shard-check`): what the read-side shard checks cost.

On synthetic shards (two frames a shard, so the check has many shards to look at), the median
time of the check a trainer does when it opens its shards (pipeline.io.shard_set.open_shard_set
of the training and validation splits: _SUCCESS, the manifest, every size and footer) against
the median time of one training step of the tiny preset (its data wait plus its step), both in
this process; every repeat of the check reads the footers afresh (the trainer's first open
does, and then its readers reuse them); and `python -m pipeline verify`'s full digest check, in
MB/s (the page cache warm, so this is the digest's speed, not the disk's). Writes
bench_shard_check.json and prints the ratio against its target.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT_ROOT))

from model.training.train import TRAIN_SPLITS, VAL_SPLITS  # noqa: E402
from pipeline.config import PipelineConfig, ShardConfig  # noqa: E402
from pipeline.engine import RunOptions, run_pipeline  # noqa: E402
from pipeline.io.kitti import discover_frames  # noqa: E402
from pipeline.io.shard_set import open_shard_set, verify_shards  # noqa: E402
from pipeline.io.shards import forget_footers  # noqa: E402
from scripts.bench import machine  # noqa: E402
from scripts.bench_train import bench_preset  # noqa: E402

#: The issue's target: the checks on read cost under 1 % of a training step.
TARGET_FRACTION = 0.01
CHECK_REPEATS = 21
VERIFY_REPEATS = 5
FRAMES_PER_SHARD = 2


def build_shards(work: Path, frames: int) -> Path:
    """Synthetic shards of `frames` frames, FRAMES_PER_SHARD a shard."""
    from pipeline.synthetic import generate_synthetic_kitti

    generate_synthetic_kitti(work / "data", num_frames=frames, progress=False)
    config = PipelineConfig(shards=ShardConfig(frames_per_shard=FRAMES_PER_SHARD))
    run_pipeline(discover_frames(work / "data"), work / "out", config, RunOptions(progress=False))
    return work / "out" / "shards"


def median_seconds(call, repeats: int) -> float:
    """The median wall time of `repeats` calls."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--json", default="bench_shard_check.json")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shards = build_shards(work, args.frames)
        count = len(open_shard_set(shards).files)

        def trainer_check() -> None:
            forget_footers()  # each repeat reads every footer, as a trainer's first open does
            open_shard_set(shards, TRAIN_SPLITS)
            open_shard_set(shards, VAL_SPLITS)

        check = median_seconds(trainer_check, CHECK_REPEATS)
        holder: dict = {}
        verify = median_seconds(lambda: holder.update(r=verify_shards(shards)), VERIFY_REPEATS)
        train = bench_preset("tiny", shards, work, ["checkpoint_every=100000"])
    step = train["median_data_seconds"] + train["median_step_seconds"]
    report = {
        "machine": machine(),
        "shards": count,
        "median_check_seconds": check,
        "median_training_step_seconds": step,
        "check_fraction_of_step": check / step,
        "verify_megabytes_per_second": holder["r"].bytes / verify / 1e6,
        "target_fraction": TARGET_FRACTION,
    }
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    met = "met" if check / step < TARGET_FRACTION else "NOT met"
    print(f"machine: {report['machine']}")
    print(
        f"shard checks on read ({count} shards): {check * 1e3:.2f} ms, a tiny training step "
        f"{step * 1e3:.0f} ms: {100 * check / step:.3f} % of a step "
        f"(target < {100 * TARGET_FRACTION:.0f} %: {met})"
    )
    print(
        f"verify (every digest, page cache warm): {report['verify_megabytes_per_second']:.0f} MB/s"
    )


if __name__ == "__main__":
    main()
