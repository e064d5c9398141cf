"""`make bench-train`: training samples per second of each stage of `make train`, both presets,
and float32 against bfloat16 autocast, measured in one run.

For each row, a few warm-up steps, then timed steps on synthetic shards; the time of a step is
split into waiting for the batch (data loading: PNG decoding, crops, labels in the DataLoader
workers) and the step itself (forward, losses, backward, optimizer). The rows are the tiny
preset's three stages (disparity only; the detector warm-up on the fixed stereo network; the
joint stage), the joint stage under bf16 autocast (TrainConfig.precision), and the full preset.
Runs on CUDA when present. Writes bench_train.json and prints a table with each row's step time
as a ratio of the tiny joint stage's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import torch

PROJECT_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT_ROOT))

from model.config import PRESETS, with_overrides  # noqa: E402
from model.training.train import METRICS_NAME, Distributed, Trainer  # noqa: E402
from pipeline.config import PipelineConfig  # noqa: E402
from pipeline.engine import RunOptions, run_pipeline  # noqa: E402
from pipeline.io.kitti import discover_frames  # noqa: E402
from scripts.bench import machine  # noqa: E402

WARMUP_STEPS = 2
TIMED_STEPS = {"tiny": 10, "full": 3}
#: The joint stage's settings (model.training.schedule.JOINT_STAGE_SETTINGS less its epochs).
JOINT = ["freeze_stereo=false", "batch_norm=running"]
#: (row, preset, settings): make train's stages, the joint stage under bf16, the full preset.
ROWS = (
    ("tiny disparity", "tiny", ["network.detection=none"]),
    ("tiny warm-up", "tiny", ["freeze_stereo=true"]),
    ("tiny joint", "tiny", JOINT),
    ("tiny joint bf16", "tiny", [*JOINT, "precision=bfloat16"]),
    ("full joint", "full", JOINT),
)
#: The row every step time is compared with.
REFERENCE_ROW = "tiny joint"


def synthetic_shards(work: Path, frames: int) -> Path:
    from pipeline.synthetic import generate_synthetic_kitti

    generate_synthetic_kitti(work / "data", num_frames=frames, progress=False)
    run_pipeline(discover_frames(work / "data"), work / "out", PipelineConfig(), RunOptions())
    return work / "out" / "shards"


def bench_preset(
    name: str, shards: Path, work: Path, overrides: list[str], timed_steps: int | None = None
) -> dict:
    """One preset's row: WARMUP_STEPS, then timed_steps (default TIMED_STEPS[name]) timed."""
    config = with_overrides(PRESETS[name], overrides)
    run = Path(tempfile.mkdtemp(prefix=f"run_{name}_", dir=work))
    trainer = Trainer(config, shards, run, Distributed())
    trainer.fit(max_steps=WARMUP_STEPS + (timed_steps or TIMED_STEPS[name]), progress=False)
    records = [json.loads(x) for x in (run / METRICS_NAME).read_text().splitlines()]
    timed = records[WARMUP_STEPS:]
    data = statistics.median(r["data_seconds"] for r in timed)
    step = statistics.median(r["step_seconds"] for r in timed)
    return {
        "preset": name,
        "precision": trainer.precision,
        "device": str(trainer.device),
        "batch_size": config.batch_size,
        "crop": [config.crop_height, config.crop_width],
        "parameters": sum(p.numel() for p in trainer.network.parameters()),
        "median_data_seconds": data,
        "median_step_seconds": step,
        "samples_per_second": config.batch_size / (data + step),
        "data_fraction": data / (data + step),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--rows", nargs="+", default=[row for row, _, _ in ROWS],
                        choices=[row for row, _, _ in ROWS])  # fmt: skip
    parser.add_argument("--json", default="bench_train.json")
    args = parser.parse_args()
    report = {"machine": machine(), "cuda": torch.cuda.is_available(), "rows": {}}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shards = synthetic_shards(work, args.frames)
        for row, preset, settings in ROWS:
            if row in args.rows:
                overrides = ["checkpoint_every=100000", *settings]
                report["rows"][row] = bench_preset(preset, shards, work, overrides)
    reference = report["rows"].get(REFERENCE_ROW, {}).get("median_step_seconds")
    for r in report["rows"].values():
        r["step_ratio"] = r["median_step_seconds"] / reference if reference else None
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print(f"machine: {report['machine']}; CUDA: {report['cuda']}")
    print(f"{'row':<17}{'precision':<10}{'device':<8}{'batch':>6}{'crop':>10}{'params':>10}"
          f"{'data s':>8}{'step s':>8}{'samples/s':>11}{'data %':>8}{'vs joint':>10}")  # fmt: skip
    for row, r in report["rows"].items():
        crop = f"{r['crop'][0]}x{r['crop'][1]}"
        ratio = "-" if r["step_ratio"] is None else f"{r['step_ratio']:.2f}x"
        print(f"{row:<17}{r['precision']:<10}{r['device']:<8}{r['batch_size']:>6}{crop:>10}"
              f"{r['parameters']:>10}{r['median_data_seconds']:>8.3f}"
              f"{r['median_step_seconds']:>8.2f}{r['samples_per_second']:>11.2f}"
              f"{r['data_fraction']:>8.0%}{ratio:>10}")  # fmt: skip


if __name__ == "__main__":
    main()
