"""The GPU check (scripts/gpu_check.sh; docs/benchmarks.md, "The GPU check"): what the first
CUDA machine should run, in one go, into one JSON file that the docs' GPU table is made from.

1. tests: the test suite with CUDA present (every test that does not pin the CPU trains and
   predicts on the GPU, `device` "auto"), its exit status and summary line;
2. training: TRAIN_STEPS steps of the full preset on synthetic shards in bf16 autocast, the
   median loss of the first and last LOSS_WINDOW of them (the loss must fall), the median step
   time and the peak GPU memory;
3. bench_train: `make bench-train`'s rows (scripts/bench_train.py) on the GPU;
4. prediction: whole validation frames with the trained network, frames per second (after one
   warm-up frame) and peak GPU memory.

`--dry-run` runs the same code on the CPU at toy sizes (tiny preset, a few steps, a few frames,
one small test file), so that CI (tests/test_gpu_check.py) keeps the script from rotting; its
JSON says "dry_run": true and its figures mean nothing. `--table` prints the docs' table rows
of a JSON it wrote.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

PROJECT_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT_ROOT))

from model.config import PRESETS, with_overrides  # noqa: E402
from model.network.device import resolve_device  # noqa: E402
from model.prediction.predict import predict  # noqa: E402
from model.training.train import METRICS_NAME, Distributed, Trainer  # noqa: E402
from pipeline.io.shards import list_shards  # noqa: E402
from scripts.bench import machine  # noqa: E402
from scripts.bench_train import bench_preset  # noqa: E402

#: The real check: steps of the full preset, the loss windows compared, synthetic frames.
TRAIN_STEPS, LOSS_WINDOW, FRAMES = 300, 50, 16
#: The dry run: tiny preset, small crops, a few steps and frames, one quick test file.
DRY_STEPS, DRY_WINDOW, DRY_FRAMES, DRY_BENCH_STEPS = 3, 1, 4, 1
DRY_OVERRIDES = ["crop_height=32", "crop_width=64", "num_workers=0", "batch_size=1"]
DRY_TESTS = ["tests/test_layers.py"]
DRY_PREDICTION = ["network.test_pre_nms_proposals=1000", "network.test_proposals=64",
                  "network.footprint_from_disparity=false"]  # fmt: skip
GIB = 2**30


def _peak_gib(device: torch.device) -> float | None:
    """The peak GPU memory allocated since the last reset, GiB (None off CUDA)."""
    return torch.cuda.max_memory_allocated(device) / GIB if device.type == "cuda" else None


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def run_tests(dry_run: bool) -> dict[str, Any]:
    """The test suite (DRY_TESTS in a dry run) in a subprocess: exit status and summary line."""
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
               *(DRY_TESTS if dry_run else [])]  # fmt: skip
    start = time.perf_counter()
    result = subprocess.run(command, cwd=PROJECT_ROOT, capture_output=True, text=True)
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    seconds = time.perf_counter() - start
    return {"command": " ".join(command[1:]), "returncode": result.returncode,
            "summary": lines[-1] if lines else "", "seconds": seconds}  # fmt: skip


def build_shards(work: Path, frames: int) -> Path:
    """Synthetic shards of `frames` frames (`python -m pipeline run`), OUT/shards."""
    command = [sys.executable, "-m", "pipeline", "run", "--out", str(work / "pipeline"),
               "--synthetic-frames", str(frames)]  # fmt: skip
    subprocess.run(command, cwd=PROJECT_ROOT, check=True, capture_output=True)
    return work / "pipeline" / "shards"


def train(shards: Path, run: Path, preset: str, overrides: list[str], steps: int,
          window: int, device: torch.device) -> dict[str, Any]:  # fmt: skip
    """steps training steps; the loss's first and last window medians, step time, peak memory."""
    config = with_overrides(PRESETS[preset], [*overrides, "checkpoint_every=100000"])
    _reset_peak(device)
    trainer = Trainer(config, shards, run, Distributed(), device)
    start = time.perf_counter()
    trainer.fit(max_steps=steps, progress=False)
    seconds = time.perf_counter() - start
    records = [json.loads(line) for line in (run / METRICS_NAME).read_text().splitlines()]
    losses = [r["loss_total"] for r in records]
    first, last = statistics.median(losses[:window]), statistics.median(losses[-window:])
    return {"preset": preset, "steps": len(records), "precision": _precision(device),
            "loss_first_median": first, "loss_last_median": last, "loss_fell": last < first,
            "median_step_seconds": statistics.median(r["step_seconds"] for r in records),
            "seconds": seconds, "peak_memory_gib": _peak_gib(device)}  # fmt: skip


def _precision(device: torch.device) -> str:
    return "bf16 autocast" if device.type == "cuda" else "float32"


def prediction_speed(checkpoint: Path, shards: Path, out: Path, device: torch.device,
                     settings: list[str]) -> dict:  # fmt: skip
    """Whole validation frames: the first shard's as a warm-up (on a GPU: cuDNN's tuning),
    then frames per second of all."""
    files = list_shards(shards, ["val"])
    if device.type == "cuda":
        predict(checkpoint, files[:1], out / "warmup", settings, device)
    _reset_peak(device)
    start = time.perf_counter()
    frames = predict(checkpoint, files, out / "timed", settings, device)
    seconds = time.perf_counter() - start
    return {"frames": frames, "frames_per_second": frames / seconds, "seconds": seconds,
            "precision": _precision(device), "peak_memory_gib": _peak_gib(device)}  # fmt: skip


def gpu_check(out: Path, dry_run: bool, shards: Path | None, device_setting: str) -> dict:
    """Every step of the module docstring; returns the report also written to out."""
    device = resolve_device("cpu" if dry_run else device_setting)
    report: dict[str, Any] = {
        "dry_run": dry_run, "machine": machine(), "torch": torch.__version__,
        "device": str(device),
        "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
    }  # fmt: skip
    report["tests"] = run_tests(dry_run)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shards = shards or build_shards(work, DRY_FRAMES if dry_run else FRAMES)
        preset, overrides = ("tiny", DRY_OVERRIDES) if dry_run else ("full", [])
        overrides = [*overrides, f"device={device}"]
        steps, window = (DRY_STEPS, DRY_WINDOW) if dry_run else (TRAIN_STEPS, LOSS_WINDOW)
        run = work / "train"
        run.mkdir()
        report["training"] = train(shards, run, preset, overrides, steps, window, device)
        presets = ["tiny"] if dry_run else ["tiny", "full"]
        report["bench_train"] = {}
        for name in presets:
            if dry_run:
                bench = bench_preset(name, shards, work, overrides, DRY_BENCH_STEPS)
            else:
                bench = bench_preset(name, shards, work, [f"device={device}"])
            report["bench_train"][name] = bench
        settings = DRY_PREDICTION if dry_run else []
        report["prediction"] = prediction_speed(run / "checkpoint.pt", shards, work, device,
                                                settings)  # fmt: skip
    report["passed"] = report["tests"]["returncode"] == 0 and (
        dry_run or report["training"]["loss_fell"]
    )
    out.write_text(json.dumps(report, indent=2) + "\n")
    return report


def _cell(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table_rows(report: dict[str, Any]) -> list[str]:
    """The docs' GPU table (docs/benchmarks.md), its header and one row, from a report."""
    training, prediction = report["training"], report["prediction"]
    bench = report["bench_train"].get("full") or report["bench_train"]["tiny"]
    return [
        "| GPU | tests | steps, preset | loss first -> last | train samples/s | "
        "predict frames/s | peak GiB (train / predict) |",
        "|---|---|---|---|---|---|---|",
        f"| {report['gpu'] or report['device']}{' (dry run)' if report['dry_run'] else ''} | "
        f"{report['tests']['summary']} | {training['steps']}, {training['preset']} | "
        f"{_cell(training['loss_first_median'])} -> {_cell(training['loss_last_median'])} | "
        f"{_cell(bench['samples_per_second'])} | {_cell(prediction['frames_per_second'])} | "
        f"{_cell(training['peak_memory_gib'])} / {_cell(prediction['peak_memory_gib'])} |",
    ]


def main() -> int:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    parser.add_argument("--dry-run", action="store_true", help="CPU, toy sizes (CI)")
    parser.add_argument("--out", default="gpu_check.json", help="the report, JSON")
    parser.add_argument("--shards", help="shards to use (default: synthetic ones, built here)")
    parser.add_argument("--device", default="cuda", help="the GPU to check (default cuda)")
    parser.add_argument("--table", action="store_true", help="print the table rows of --out")
    args = parser.parse_args()
    out = Path(args.out)
    if args.table:
        print("\n".join(table_rows(json.loads(out.read_text()))))
        return 0
    report = gpu_check(out, args.dry_run, Path(args.shards) if args.shards else None, args.device)
    print("\n".join(table_rows(report)))
    print(f"wrote {out}; {'passed' if report['passed'] else 'FAILED'}")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
