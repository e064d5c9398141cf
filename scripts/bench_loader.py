"""`make bench-loader`: what the training loader alone delivers, and the step's own data work.

1. The loader (model.data: dataset with rows, samples and collate: row groups read, PNGs
   decoded, crops, anchor labels and header targets, collate) in one process on one core, as one
   DataLoader worker runs it, at the full preset's crops (256 x 512 px) of synthetic shards:
   samples per second per worker, with the median time of each part of a sample.
2. The data work inside the training step (model.network.rpn): a crop's anchor grid
   (crop_anchor_grids; its box tables are built on first use, per crop calibration) and the
   proposals (top-k, anchor boxes, decoding, 3D NMS) against pre_nms_proposals, on random
   logits over the full preset's volume.

Medians within one run (the machine may be shared); writes bench_loader.json.
"""

from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")  # one core, as a DataLoader worker

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

PROJECT_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT_ROOT))

from model.config import PRESETS  # noqa: E402
from model.data import dataset as loader  # noqa: E402
from model.data.collate import collate  # noqa: E402
from model.network import rpn  # noqa: E402
from model.network.rpn import crop_anchor_grids, propose  # noqa: E402
from pipeline.config import PipelineConfig, ShardConfig  # noqa: E402
from pipeline.engine import RunOptions, run_pipeline  # noqa: E402
from pipeline.geometry.anchors import AnchorGrid  # noqa: E402
from pipeline.geometry.calibration import Calibration  # noqa: E402
from pipeline.io.kitti import discover_frames  # noqa: E402
from scripts.bench import machine  # noqa: E402

PRESET = "full"
#: Samples timed per worker (the first epoch's row-group reads included), and warm-up samples.
LOADER_SAMPLES = 48
WARMUP_SAMPLES = 2
#: pre_nms_proposals values the step's proposal work is timed at (the full preset uses 4000).
PRE_NMS_COUNTS = (500, 1000, 2000, 4000, 8000)
STEP_REPEATS = 5
#: Crops whose anchor grids are timed (each its own random offset).
CROPS = 12
#: Target of issue 13: samples per second one loader worker delivers.
TARGET_SAMPLES_PER_SECOND = 30.0


def synthetic_shards(work: Path, frames: int) -> Path:
    """Shards of a fresh full-resolution synthetic set (row groups of 4 frames)."""
    from pipeline.synthetic import generate_synthetic_kitti

    generate_synthetic_kitti(work / "data", num_frames=frames, progress=False)
    config = PipelineConfig(shards=ShardConfig(row_group_frames=4))
    run_pipeline(discover_frames(work / "data"), work / "out", config, RunOptions(progress=False))
    return work / "out" / "shards"


def _median_ms(values: list[float]) -> float:
    return 1000 * statistics.median(values)


def loader_alone(shard_files: list[Path], samples: int) -> dict:
    """Samples per second of one loader worker, and the median ms of each part of a sample."""
    config = dataclasses.replace(PRESETS[PRESET], batch_size=1)
    dataset = loader.ShardDataset(shard_files, config, train=True)
    parts: dict[str, list[float]] = {"read_row_group": [], "sample": [], "collate": []}
    reads = []
    timed_read = loader.read_row_group

    def read(*args: object, **kwargs: object) -> list:
        start = time.perf_counter()
        rows = timed_read(*args, **kwargs)
        reads.append(time.perf_counter() - start)
        return rows

    loader.read_row_group = read  # the dataset looks it up at call time
    try:
        totals, epoch, done = [], 0, 0
        while done < samples + WARMUP_SAMPLES:
            dataset.set_epoch(epoch)
            iterator = iter(dataset)
            while done < samples + WARMUP_SAMPLES:
                start = time.perf_counter()
                reads_before = sum(reads)
                try:
                    sample = next(iterator)
                except StopIteration:
                    break
                made = time.perf_counter()
                collate([sample])
                end = time.perf_counter()
                if done >= WARMUP_SAMPLES:
                    read_s = sum(reads) - reads_before
                    if read_s:
                        parts["read_row_group"].append(read_s)
                    parts["sample"].append(made - start - read_s)
                    parts["collate"].append(end - made)
                    totals.append(end - start)
                done += 1
            epoch += 1
    finally:
        loader.read_row_group = timed_read
    seconds = sum(totals)
    return {
        "crop": [config.crop_height, config.crop_width],
        "samples": len(totals),
        "samples_per_second_per_worker": len(totals) / seconds,
        "median_ms": {name: _median_ms(v) for name, v in parts.items() if v},
        "row_group_reads": len(parts["read_row_group"]),
    }


def step_data_work(shard_files: list[Path]) -> dict:
    """ms of a crop's anchor grid (built, first boxes, again) and of propose per pre_nms count."""
    config = dataclasses.replace(PRESETS[PRESET], batch_size=1)
    dataset = loader.ShardDataset(shard_files, config, train=True)
    pipeline_config = dataset.pipeline_config
    height, width = config.crop_height, config.crop_width
    batches = []
    for sample in dataset:
        batches.append(collate([sample]))
        if len(batches) == CROPS:
            break
    cached_ms, built_ms, own_ms = [], [], []
    probe = np.arange(0, 10_000, 7)
    rpn._SHARED_GRIDS.clear()
    for batch in batches:  # every crop has its own P2
        known = len(rpn._SHARED_GRIDS)
        start = time.perf_counter()
        (grid,) = crop_anchor_grids(batch["P2"], batch["P3"], height, width, pipeline_config)
        grid.boxes(probe)
        (cached_ms if len(rpn._SHARED_GRIDS) == known else built_ms).append(
            time.perf_counter() - start
        )
        start = time.perf_counter()
        calib = Calibration.from_projections(batch["P2"][0].numpy(), batch["P3"][0].numpy())
        AnchorGrid.for_image(calib, height, width, pipeline_config).boxes(probe)
        own_ms.append(time.perf_counter() - start)
    shape = grid.shape
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn((1, *shape), generator=generator) - 3.0
    deltas = 0.1 * torch.randn((1, *shape, 6), generator=generator)
    proposals = {}
    for count in PRE_NMS_COUNTS:
        network = dataclasses.replace(config.network, pre_nms_proposals=count)
        times, kept = [], 0
        for _ in range(STEP_REPEATS):
            start = time.perf_counter()
            boxes, _ = propose(logits, deltas, [grid], network, training=True)
            times.append(time.perf_counter() - start)
            kept = len(boxes[0])
        proposals[str(count)] = {"ms": _median_ms(times), "kept": kept}
    return {
        "grid": list(shape),
        "anchors": int(np.prod(shape)),
        "crops": len(batches),
        "shared_grids_built": len(built_ms),
        "crop_grid_and_boxes_building_median_ms": _median_ms(built_ms),
        "crop_grid_and_boxes_cached_median_ms": _median_ms(cached_ms) if cached_ms else None,
        "crop_own_grid_and_boxes_median_ms": _median_ms(own_ms),
        "propose_ms_by_pre_nms": proposals,
        "proposals_kept": config.network.proposals,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--shards", help="shard folder to read (default: build a synthetic one)")
    parser.add_argument("--frames", type=int, default=12, help="synthetic frames to build")
    parser.add_argument("--samples", type=int, default=LOADER_SAMPLES)
    parser.add_argument("--json", default="bench_loader.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="bench-loader-"))
    try:
        shards = Path(args.shards) if args.shards else synthetic_shards(work, args.frames)
        files = sorted(shards.rglob("*.parquet"))
        report = {
            "machine": machine(),
            "preset": PRESET,
            "loader": loader_alone(files, args.samples),
            "step": step_data_work(files),
        }
    finally:
        shutil.rmtree(work, ignore_errors=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print_report(report)


def print_report(report: dict) -> None:
    print(f"machine: {report['machine']}")
    load = report["loader"]
    rate = load["samples_per_second_per_worker"]
    verdict = "met" if rate >= TARGET_SAMPLES_PER_SECOND else "NOT met"
    print(f"\nloader alone, {PRESET} preset crops {load['crop'][0]}x{load['crop'][1]}, one core:")
    print(f"  {rate:.1f} samples/s per worker (target {TARGET_SAMPLES_PER_SECOND:.0f}: {verdict})")
    for name, value in load["median_ms"].items():
        print(f"  {name:<28}{value:>8.1f} ms (median)")
    step = report["step"]
    print(f"\nstep data work, grid {tuple(step['grid'])} ({step['anchors']:,} anchors):")
    print(f"  a crop's anchor grid and its first boxes, {step['crops']} crops "
          f"({step['shared_grids_built']} built a shared grid):")  # fmt: skip
    own = step["crop_own_grid_and_boxes_median_ms"]
    built = step["crop_grid_and_boxes_building_median_ms"]
    cached = step["crop_grid_and_boxes_cached_median_ms"]
    print(f"    own grid per crop (no cache)       {own:>8.1f} ms")
    print(f"    a crop that builds a shared grid   {built:>8.1f} ms")
    if cached is not None:
        print(f"    a crop served by a cached one      {cached:>8.2f} ms")
    print("  propose (top-k, boxes, decode, NMS) by pre_nms_proposals:")
    for count, result in step["propose_ms_by_pre_nms"].items():
        print(f"    {count:>6}  {result['ms']:>8.1f} ms  ({result['kept']} kept)")


if __name__ == "__main__":
    main()
