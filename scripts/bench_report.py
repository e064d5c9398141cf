"""`make bench`'s report benchmark: `make report`'s time against reading the shards, and what a
browser loads on opening the report, at growing set sizes (synthetic frames at low resolution).

For each size N: the synthetic set is generated and built once (`python -m pipeline run
--synthetic-frames N --synthetic-scale S`, kept between runs in --work), then, --repeats times,
alternating: reading the report's columns of every shard row (pyarrow, to Python rows, as the
report does) and writing the whole report, its pictures drawn by one process and by --workers
(default: the core count). Printed: medians, the report's extra seconds over the read and per
frame (flat per-frame cost: the extra time grows linearly, so it extrapolates to KITTI's 7,481
frames), and the bytes of index.html with its first page of thumbnails.

    .venv/bin/python scripts/bench_report.py [--frames 256 1024] [--scale 0.25] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.dataset as ds

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.io.shards import list_shards  # noqa: E402
from pipeline.report.frames import PICTURE_COLUMNS  # noqa: E402
from pipeline.report.site import write_report  # noqa: E402

KITTI_TRAINING_FRAMES = 7481
#: Every src="..." of a page: what a browser fetches with it.
SOURCE = re.compile(r'src="([^"]+)"')


def read_shards(shards: Path) -> int:
    """Every shard row's report columns, decoded to Python as the report does; the row count."""
    rows = 0
    dataset = ds.dataset(list_shards(shards), format="parquet")
    for batch in dataset.to_batches(columns=list(PICTURE_COLUMNS), batch_size=64):
        rows += len(batch.to_pylist())
    return rows


def first_page_bytes(index: Path) -> int:
    """index.html, its style sheet and every picture it shows, in bytes."""
    text = index.read_text()
    total = len(text.encode()) + (index.parent / "style.css").stat().st_size
    return total + sum((index.parent / src).stat().st_size for src in SOURCE.findall(text))


def build(out: Path, frames: int, scale: float) -> None:
    if (out / "shards" / "_SUCCESS").is_file():
        return
    command = [sys.executable, "-m", "pipeline", "run", "--out", str(out), "--synthetic-frames",
               str(frames), "--synthetic-scale", str(scale), "--keep-going"]  # fmt: skip
    subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--scale", type=float, default=0.25, help="times KITTI's resolution")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--work", default="out/bench_report", help="where the sets are built")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", help="also write the results here")
    args = parser.parse_args()
    results = []
    for frames in args.frames:
        out = Path(args.work) / f"frames_{frames}_scale_{args.scale:g}"
        build(out, frames, args.scale)
        reads: list[float] = []
        reports: dict[int, list[float]] = {1: [], args.workers: []}
        for _ in range(args.repeats):
            start = time.perf_counter()
            rows = read_shards(out / "shards")
            reads.append(time.perf_counter() - start)
            for workers, seconds in reports.items():
                start = time.perf_counter()
                index = write_report(out, workers=workers)
                seconds.append(time.perf_counter() - start)
        read_s = statistics.median(reads)
        report_s = {workers: statistics.median(seconds) for workers, seconds in reports.items()}
        extra = report_s[args.workers] - read_s
        result = {"frames": rows, "scale": args.scale, "read_s": read_s, "workers": args.workers,
                  "report_s": report_s[args.workers], "report_one_worker_s": report_s[1],
                  "extra_s": extra, "extra_ms_per_frame": 1000 * extra / rows,
                  "first_page_bytes": first_page_bytes(index)}  # fmt: skip
        results.append(result)
        print(f"{rows} frames at scale {args.scale:g}: read {read_s:.1f} s, report "
              f"{report_s[args.workers]:.1f} s with {args.workers} workers, {report_s[1]:.1f} s "
              f"with one (medians of {args.repeats}); extra {extra:.1f} s = "
              f"{result['extra_ms_per_frame']:.1f} ms a frame; index.html with its first page "
              f"{result['first_page_bytes'] / 1e6:.2f} MB")  # fmt: skip
    per_frame = results[-1]["extra_ms_per_frame"]
    print(
        f"projected extra at {KITTI_TRAINING_FRAMES} frames (last size's per-frame cost): "
        f"{per_frame * KITTI_TRAINING_FRAMES / 1000:.0f} s"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
