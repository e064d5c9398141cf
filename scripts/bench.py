"""`make bench`: stage and end-to-end speed, scaling, peak memory and shard size; writes bench.json.

Measured on the shared real stereo frame repeated to a useful count and on the synthetic set
(its generation excluded). Numbers are medians of per-frame times within one run; ratios are
taken within the same run, since these machines are shared and noisy. It also measures the
per-frame cost and bytes of the kitti-raw and Scene Flow layouts (their synthetic layouts), and
projects from all of it the time to build whole datasets on 8, 64 and 512 cores (scale_projection).
The side-by-side comparison with other scripts is scripts/bench_peers.py (`make bench-peers`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from threadpoolctl import threadpool_limits

PROJECT_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT_ROOT))

from pipeline.config import PipelineConfig  # noqa: E402
from pipeline.engine import RunOptions, run_pipeline  # noqa: E402
from pipeline.io.kitti import discover_frames, read_frame  # noqa: E402
from pipeline.io.kitti_raw import discover_raw  # noqa: E402
from pipeline.io.refs import FrameRef  # noqa: E402
from pipeline.io.rows import frame_row  # noqa: E402
from pipeline.io.sceneflow import discover_sceneflow  # noqa: E402
from pipeline.io.shards import ShardWriter  # noqa: E402
from pipeline.testdata import SAMPLE_KITTI_OBJECT, make_stereo_dataset  # noqa: E402
from stages import STAGES  # noqa: E402

KITTI_OBJECT = SAMPLE_KITTI_OBJECT
#: Targets of issue 13 on one worker (frames/s) and for all cores against one.
TARGET_REAL_FPS = 70.0
TARGET_SYNTHETIC_FPS = 45.0
TARGET_SPEEDUP = 1.9
#: Frames of each extra layout (their synthetic generators take about 2 s a frame).
SOURCE_FRAMES = 4
#: Datasets the projection sizes, with the measured set standing for each: KITTI object
#: (training and testing), the Eigen split's raw training frames, Scene Flow (FlyingThings3D,
#: Driving and Monkaa, about 35,000 stereo pairs).
DATASETS = (("KITTI object", 7_481, "real"), ("Eigen raw train", 22_000, "kitti-raw"),
            ("Scene Flow", 35_000, "sceneflow"))  # fmt: skip
PROJECTION_CORES = (8, 64, 512)
#: The machine's own scaling (machine_scaling): rounds, and a spin of about half a second.
MACHINE_ROUNDS = 3
SPIN_ITERATIONS = 5_000_000
#: Storage the projection assumes, bytes/s: one shared file server on 10 GbE for all cores, or
#: local NVMe on every 8-core node (bandwidth grows with the nodes).
SHARED_STORE_BYTES_PER_S = 1.25e9
LOCAL_DISK_BYTES_PER_S = 2.0e9
CORES_PER_NODE = 8


def stage_times(data: Path, config: PipelineConfig) -> dict[str, float]:
    """Median ms per frame of reading, each stage, row assembly and shard writing, on one core
    (BLAS single-threaded, as in a shard worker)."""
    with threadpool_limits(limits=1), tempfile.TemporaryDirectory() as tmp:
        return _stage_times(data, config, Path(tmp))


def _stage_times(data: Path, config: PipelineConfig, out: Path) -> dict[str, float]:
    """Rows stream into shards of the configured size as a run writes them (a row group at a
    time, so memory is reused as in a run): writing is the time in the shard writer, per frame,
    the median over shards."""
    times: dict[str, list[float]] = {"read": [], "row": [], "write": []}
    for stage in STAGES:
        times[stage.__name__.split(".")[-1]] = []
    refs = discover_frames(data)
    per_shard = config.shards.frames_per_shard
    size = 0
    for first in range(0, len(refs), per_shard):
        shard = refs[first : first + per_shard]
        writing = 0.0
        writer = ShardWriter(out / f"bench-{first:06d}.parquet", config)
        with writer:
            for ref in shard:
                start = time.perf_counter()
                frame = read_frame(ref, config.allow_missing_right, config.decode_images)
                times["read"].append(time.perf_counter() - start)
                outputs: dict = {}
                for stage in STAGES:
                    start = time.perf_counter()
                    outputs.update(stage.run(frame, config, outputs))
                    times[stage.__name__.split(".")[-1]].append(time.perf_counter() - start)
                start = time.perf_counter()
                row = frame_row(frame, outputs)
                times["row"].append(time.perf_counter() - start)
                start = time.perf_counter()
                writer.add(row)
                writing += time.perf_counter() - start
            start = time.perf_counter()
        writing += time.perf_counter() - start  # the last row group, the footer, fsync, rename
        times["write"].append(writing / len(shard))
        size += writer.path.stat().st_size
    result = {name: 1000 * statistics.median(values) for name, values in times.items()}
    result["total"] = sum(result.values())
    result["shard_bytes_per_frame"] = size / len(refs)
    return result


def end_to_end(data: Path, workers: int) -> dict[str, float]:
    """Frames per second of a whole run (all stages, shard writing) with this many workers, warm:
    after a first run of the same frames in this process, whose own rate is `cold_frames_per_second`
    (it pays each process's one-time costs: pyarrow's first array imports pandas, the 3D-RPN's
    search tables of each calibration; a dataset's thousands of frames a worker amortise them).

    The default shard layout (ShardConfig: 32 frames a shard, 8 a row group), as users get it;
    each run writes into a folder of its own, as a first build does (rebuilding over existing
    shards adds the removal of the old files).
    """
    refs = discover_frames(data)
    options = RunOptions(workers=workers, force=True, progress=False)
    config = PipelineConfig()
    with tempfile.TemporaryDirectory() as tmp:
        cold = run_pipeline(refs, Path(tmp) / "cold", config, options)
        summary = run_pipeline(refs, Path(tmp) / "warm", config, options)
    return {
        "frames": summary.frames_done,
        "seconds": summary.seconds,
        "frames_per_second": summary.frames_done / summary.seconds,
        "cold_frames_per_second": cold.frames_done / cold.seconds,
        "shard_bytes_per_frame": summary.bytes / summary.frames_done,
        "input_bytes_per_frame": input_bytes(refs) / len(refs),
    }


def input_bytes(refs: list[FrameRef]) -> int:
    """Bytes of every input file of these frames (what a run reads)."""
    return sum(path.stat().st_size for ref in refs for _, path in ref.input_files()
               if path.is_file())  # fmt: skip


def source_costs(work: Path) -> dict[str, dict[str, float]]:
    """Per-frame cost (a warm one-worker run) and bytes of the kitti-raw and Scene Flow layouts,
    on their synthetic layouts of SOURCE_FRAMES frames (full size: 1242 x 375, 960 x 540)."""
    from pipeline.synthetic.layouts import write_synthetic_raw, write_synthetic_sceneflow

    layouts = (("kitti-raw", write_synthetic_raw, discover_raw),
               ("sceneflow", write_synthetic_sceneflow, discover_sceneflow))  # fmt: skip
    costs = {}
    for name, write, discover in layouts:
        root = work / name
        write(root, SOURCE_FRAMES)
        refs = discover(root)
        with tempfile.TemporaryDirectory() as tmp:
            options = RunOptions(workers=1, force=True, progress=False)
            run_pipeline(refs, Path(tmp), PipelineConfig(), options)  # warm-up (imports, caches)
            summary = run_pipeline(refs, Path(tmp), PipelineConfig(), options)
        costs[name] = {
            "frames": summary.frames_done,
            "ms_per_frame": 1000 * summary.seconds / summary.frames_done,
            "input_bytes_per_frame": input_bytes(refs) / len(refs),
            "shard_bytes_per_frame": summary.bytes / summary.frames_done,
        }
    return costs


def scale_projection(report: dict) -> list[dict]:
    """Hours to build each of DATASETS on PROJECTION_CORES cores, from the measured one-worker
    cost per frame, the measured all-cores efficiency (speedup / cores, at most 1) and the bytes
    each frame reads and writes; the time is the larger of compute and storage, for a shared
    store (SHARED_STORE_BYTES_PER_S) and for local disks (LOCAL_DISK_BYTES_PER_S a node)."""
    cores_here = os.cpu_count() or 1
    real = report["sets"]["real"]
    efficiency = min(1.0, real["all_cores_speedup"] / cores_here) if cores_here > 1 else 1.0
    per_frame = {
        "real": (1 / real["one_worker"]["frames_per_second"],
                 real["one_worker"]["input_bytes_per_frame"] +
                 real["one_worker"]["shard_bytes_per_frame"]),
        **{name: (c["ms_per_frame"] / 1000, c["input_bytes_per_frame"] +
                  c["shard_bytes_per_frame"]) for name, c in report["sources"].items()},
    }  # fmt: skip
    rows = []
    for dataset, frames, measured in DATASETS:
        seconds, bytes_per_frame = per_frame[measured]
        for cores in PROJECTION_CORES:
            compute = frames * seconds / (cores * efficiency)
            nodes = max(1, cores // CORES_PER_NODE)
            shared = frames * bytes_per_frame / SHARED_STORE_BYTES_PER_S
            local = frames * bytes_per_frame / (nodes * LOCAL_DISK_BYTES_PER_S)
            rows.append({
                "dataset": dataset, "frames": frames, "cores": cores,
                "compute_s": compute, "shared_store_io_s": shared, "local_disk_io_s": local,
                "shared_store_s": max(compute, shared), "local_disks_s": max(compute, local),
                "shared_store_bound": "storage" if shared > compute else "compute",
                "local_disks_bound": "storage" if local > compute else "compute",
                "bytes_per_frame": bytes_per_frame, "seconds_per_frame": seconds,
            })  # fmt: skip
    return rows


def _spin(iterations: int) -> int:
    """Pure-Python arithmetic: CPU work that shares nothing between processes."""
    total = 0
    for i in range(iterations):
        total += i * i
    return total


def machine_scaling(cores: int) -> float:
    """This machine's own all-cores speedup on a job with no I/O and nothing shared (one spin a
    core, serially and then in a pool of `cores` processes; median of MACHINE_ROUNDS): the ceiling
    the pipeline's speedup is read against. Virtual cores that share a physical one, or a busy
    host, give well under `cores`."""
    ratios = []
    with ProcessPoolExecutor(max_workers=cores) as pool:
        list(pool.map(_spin, [1] * cores))  # start the workers outside the timing
        for _ in range(MACHINE_ROUNDS):
            start = time.perf_counter()
            for _ in range(cores):
                _spin(SPIN_ITERATIONS)
            serial = time.perf_counter() - start
            start = time.perf_counter()
            list(pool.map(_spin, [SPIN_ITERATIONS] * cores))
            ratios.append(serial / (time.perf_counter() - start))
    return statistics.median(ratios)


def peak_memory_mb(data: Path) -> float:
    """Peak resident memory of a one-worker run in a fresh process, MB.

    Read from /proc/self/status VmHWM, the high-water mark of the process's own memory:
    getrusage's ru_maxrss survives exec on Linux, so a child started from this process reported
    the benchmark's own peak (704 MB last round, against 198-252 MB measured apart)."""
    code = (
        "import re, sys; from pathlib import Path; from pipeline.cli import main; "
        f"main(['run', '--data', {str(data)!r}, '--out', sys.argv[1], '--workers', '1']); "
        "print(re.search(r'VmHWM:\\s*(\\d+) kB', Path('/proc/self/status').read_text())[1])"
    )
    with tempfile.TemporaryDirectory() as tmp:
        result = subprocess.run(
            [sys.executable, "-c", code, tmp],
            cwd=PROJECT_ROOT,
            capture_output=True,
            text=True,
            check=True,
        )
    return int(result.stdout.strip().splitlines()[-1]) / 1024


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=256, help="repeated real frames")
    parser.add_argument("--synthetic-frames", type=int, default=128)
    parser.add_argument("--json", default="bench.json")
    args = parser.parse_args()
    from pipeline.synthetic import generate_synthetic_kitti

    work = Path(tempfile.mkdtemp(prefix="bench-"))
    try:
        real = make_stereo_dataset(KITTI_OBJECT, work / "real", args.frames)
        small = make_stereo_dataset(KITTI_OBJECT, work / "real_small", args.frames // 10)
        synthetic = work / "synthetic"
        generate_synthetic_kitti(synthetic, num_frames=args.synthetic_frames, progress=False)
        cores = os.cpu_count() or 1
        report: dict = {"machine": machine(), "sets": {}}
        report["machine_all_cores_speedup"] = machine_scaling(cores)
        for name, data in (("real", real), ("synthetic", synthetic)):
            one = end_to_end(data, 1)
            every = end_to_end(data, cores)
            report["sets"][name] = {
                "stages_ms_per_frame": stage_times(data, PipelineConfig()),
                "one_worker": one,
                "all_cores": every,
                "all_cores_speedup": every["frames_per_second"] / one["frames_per_second"],
            }
        report["peak_memory_mb"] = {
            f"{args.frames // 10}_frames": peak_memory_mb(small),
            f"{args.frames}_frames": peak_memory_mb(real),
        }
        report["sources"] = source_costs(work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report["targets"] = targets(report)
    report["scale_projection"] = scale_projection(report)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print_table(report)


def targets(report: dict) -> dict[str, dict]:
    """Each target of issue 13 with its measured value and whether it is met."""
    sets = report["sets"]
    measured = {
        "real_one_worker_fps": (sets["real"]["one_worker"]["frames_per_second"], TARGET_REAL_FPS),
        "synthetic_one_worker_fps": (sets["synthetic"]["one_worker"]["frames_per_second"],
                                     TARGET_SYNTHETIC_FPS),
        "real_all_cores_speedup": (sets["real"]["all_cores_speedup"], TARGET_SPEEDUP),
        "synthetic_all_cores_speedup": (sets["synthetic"]["all_cores_speedup"], TARGET_SPEEDUP),
    }  # fmt: skip
    return {name: {"measured": value, "target": target, "met": value >= target}
            for name, (value, target) in measured.items()}  # fmt: skip


def print_table(report: dict) -> None:
    print(f"machine: {report['machine']}")
    print(f"its own all-cores speedup on pure CPU work: {report['machine_all_cores_speedup']:.2f}x")
    for name, result in report["sets"].items():
        print(f"\n[{name}] median ms per frame, one core")
        for stage, value in result["stages_ms_per_frame"].items():
            unit = "B" if stage.endswith("bytes_per_frame") else "ms"
            print(f"  {stage:<24}{value:>12.1f} {unit}")
        one, every = result["one_worker"], result["all_cores"]
        print(
            f"  end to end, 1 worker    {one['frames_per_second']:>9.1f} frames/s "
            f"(first run in the process: {one['cold_frames_per_second']:.1f})"
        )
        print(f"  end to end, all cores   {every['frames_per_second']:>9.1f} frames/s "
              f"({result['all_cores_speedup']:.2f}x)")  # fmt: skip
    print("\npeak memory (one worker):")
    for name, value in report["peak_memory_mb"].items():
        print(f"  {name:<24}{value:>9.0f} MB")
    print("\nother layouts (synthetic, one worker, per frame):")
    for name, cost in report["sources"].items():
        print(f"  {name:<12}{cost['ms_per_frame']:>8.1f} ms  "
              f"{cost['input_bytes_per_frame'] / 1e6:.2f} MB in, "
              f"{cost['shard_bytes_per_frame'] / 1e6:.2f} MB out")  # fmt: skip
    print("\ntargets:")
    for name, target in report["targets"].items():
        verdict = "met" if target["met"] else "NOT met"
        print(f"  {name:<30}{target['measured']:>8.2f} (target {target['target']}: {verdict})")
    print("\nprojection, minutes (shared 10 GbE store / local NVMe per 8-core node), bound by:")
    for row in report["scale_projection"]:
        print(f"  {row['dataset']:<16}{row['frames']:>7} frames {row['cores']:>4} cores  "
              f"{row['shared_store_s'] / 60:>7.1f} min ({row['shared_store_bound']:<7}) / "
              f"{row['local_disks_s'] / 60:>7.1f} min ({row['local_disks_bound']})")  # fmt: skip


if __name__ == "__main__":
    main()
