"""`make bench`: stage and end-to-end speed, scaling, peak memory and shard size; writes bench.json.

Measured on the shared real stereo frame repeated to a useful count and on the synthetic set
(its generation excluded). Stage numbers are medians of per-frame times within one run; whole
runs alternate one worker, all cores and the machine's own pure-CPU speedup in rounds, and
ratios are taken within a round, since these machines are shared and noisy. It also measures the
per-frame cost and bytes of the kitti-raw and Scene Flow layouts (their synthetic layouts), and
projects from all of it the time to build whole datasets on 8, 64 and 512 cores (scale_projection).
The side-by-side comparison with other scripts is scripts/bench_peers.py (`make bench-peers`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from threadpoolctl import threadpool_limits

PROJECT_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT_ROOT))

from pipeline.config import PipelineConfig  # noqa: E402
from pipeline.engine import RunOptions, RunSummary, run_pipeline  # noqa: E402
from pipeline.io.kitti import discover_frames, read_frame  # noqa: E402
from pipeline.io.kitti_raw import discover_raw  # noqa: E402
from pipeline.io.refs import FrameRef  # noqa: E402
from pipeline.io.rows import frame_row  # noqa: E402
from pipeline.io.sceneflow import discover_sceneflow  # noqa: E402
from pipeline.io.shards import ShardWriter  # noqa: E402
from pipeline.testdata import SAMPLE_KITTI_OBJECT, make_stereo_dataset, repeat_frames  # noqa: E402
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
#: Frames of the end-to-end runs, the distinct sets (--frames, --synthetic-frames) repeated
#: (repeat_frames): 32 and 16 shards, 16 and 8 a worker on two cores, so that each pool
#: worker's own start-up (a forked process faulting in its working set: its first shard took
#: 0.40-0.48 s against 0.29 s a shard after) and the last shards' imbalance are spread over its
#: work as a dataset's thousands of frames spread them. On `make bench`'s earlier 256 and 128
#: frames (4 and 2 shards a worker) they were a twentieth to a tenth of a run.
SCALING_FRAMES = {"real": 1024, "synthetic": 512}
#: Alternating rounds of one worker, all cores and the machine's own speedup (end_to_end).
SCALING_ROUNDS = 3
#: Where end_to_end writes shards to RAM (tmpfs), and the free space it wants there, in runs.
RAM_FOLDER = Path("/dev/shm")
RAM_HEADROOM = 1.5
#: /proc/stat's steal column (time the hypervisor ran something else on a virtual CPU).
STEAL_FIELD = 7
#: A spin of about half a second (_machine_round).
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


def end_to_end(data: Path, cores: int, pool: ProcessPoolExecutor) -> dict:
    """Frames per second of whole runs (all stages, shard writing) on one worker and on `cores`,
    and the speedup, warm and in alternating rounds; the same with the shards written to RAM.

    First one run of each (the one-worker one, the first of these frames, gives
    `cold_frames_per_second`: it pays a process's one-time costs, pyarrow's first array
    importing pandas and the 3D-RPN's search tables of each calibration). Then SCALING_ROUNDS
    rounds, each timing one worker and `cores` workers writing to a temporary folder (the disk
    a user's run writes to), the same writing to RAM (RAM_FOLDER, `output_in_ram`: the
    pipeline's own scaling, without the storage's cost of taking the bytes) and the machine's
    own pure-CPU speedup (`_machine_round`, on `pool`), so that a slow stretch of this shared
    host weighs on the round it falls in, not on one side of a ratio: rates are medians over the
    rounds, speedups the medians of the rounds' own ratios.

    The default shard layout (ShardConfig: 32 frames a shard, 8 a row group), as users get it;
    each run writes into a folder of its own, as a first build does (rebuilding over existing
    shards adds the removal of the old files). The set is long enough (SCALING_FRAMES) for each
    pool worker's own start-up to be spread as a dataset spreads it.
    """
    refs = discover_frames(data)
    config = PipelineConfig()
    machine_ratios = []
    with ExitStack() as stack:
        folders = {"disk": Path(stack.enter_context(tempfile.TemporaryDirectory()))}
        first = _timed_run(refs, config, 1, folders["disk"])
        _timed_run(refs, config, cores, folders["disk"])
        summary = first.summary
        ram_problem = _ram_problem(summary.bytes)
        if ram_problem is None:
            ram = stack.enter_context(tempfile.TemporaryDirectory(dir=RAM_FOLDER))
            folders["ram"] = Path(ram)
        runs = {(where, workers): [] for where in folders for workers in (1, cores)}
        for _ in range(SCALING_ROUNDS):
            for (where, workers), timed in runs.items():
                timed.append(_timed_run(refs, config, workers, folders[where]))
            machine_ratios.append(_machine_round(cores, pool))
    result = {
        **_scaling(runs, "disk", cores),
        "disk_filesystem": _filesystem(Path(tempfile.gettempdir())),
        "machine_all_cores_speedup": statistics.median(machine_ratios),
        "machine_all_cores_speedup_rounds": machine_ratios,
        "output_in_ram": _scaling(runs, "ram", cores) if "ram" in folders else
                         {"skipped": ram_problem},
    }  # fmt: skip
    result["one_worker"].update(
        frames=summary.frames_done,
        cold_frames_per_second=first.frames_per_second,
        shard_bytes_per_frame=summary.bytes / summary.frames_done,
        input_bytes_per_frame=input_bytes(refs) / len(refs),
    )
    return result


@dataclass(frozen=True)
class TimedRun:
    """One whole run of end_to_end's."""

    frames_per_second: float
    stolen_cores: float | None  # cores' worth of time the hypervisor took (steal), None off Linux
    summary: RunSummary


def _timed_run(
    refs: list[FrameRef], config: PipelineConfig, workers: int, folder: Path
) -> TimedRun:
    """One whole run into a fresh folder under `folder` (removed after)."""
    options = RunOptions(workers=workers, force=True, progress=False)
    before = _cpu_times()
    summary = run_pipeline(refs, folder / "run", config, options)
    after = _cpu_times()
    shutil.rmtree(folder / "run")
    stolen = None
    if before and after:
        elapsed = [b - a for a, b in zip(before, after, strict=True)]
        stolen = (os.cpu_count() or 1) * elapsed[STEAL_FIELD] / max(1, sum(elapsed))
    return TimedRun(summary.frames_done / summary.seconds, stolen, summary)


def _cpu_times() -> list[int] | None:
    """The whole machine's CPU time by state since boot (/proc/stat's first line: user, nice,
    system, idle, iowait, irq, softirq, steal; clock ticks), or None where there is none."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except OSError:
        return None
    return [int(value) for value in fields[1 : STEAL_FIELD + 2]]


def _ram_problem(run_bytes: int) -> str | None:
    """Why a run's shards cannot be written to RAM_FOLDER here (missing, or with less than
    RAM_HEADROOM times a run's bytes free in it, as a container's 64 MB /dev/shm, or in memory),
    or None."""
    if not RAM_FOLDER.is_dir():
        return f"no {RAM_FOLDER}"
    needed = RAM_HEADROOM * run_bytes
    free = shutil.disk_usage(RAM_FOLDER).free
    if free < needed:
        return f"{RAM_FOLDER} has {free / 1e9:.2f} GB free, a run writes {run_bytes / 1e9:.2f} GB"
    memory = _available_memory()
    if memory is not None and memory < needed:
        return f"{memory / 1e9:.2f} GB of memory available, a run writes {run_bytes / 1e9:.2f} GB"
    return None


def _filesystem(path: Path) -> str | None:
    """The type of the filesystem holding `path` (/proc/mounts: "ext4", "tmpfs"), None where
    unknown. The "disk" runs write under the temporary folder (TMPDIR), which some systems keep
    in RAM: the report says which it was."""
    try:
        mounts = [line.split() for line in Path("/proc/mounts").read_text().splitlines()]
    except OSError:
        return None
    resolved = path.resolve()
    holding = [(Path(m[1]), m[2]) for m in mounts if resolved.is_relative_to(Path(m[1]))]
    return max(holding, key=lambda m: len(m[0].parts))[1] if holding else None


def _available_memory() -> int | None:
    """Bytes of memory available to new work (/proc/meminfo MemAvailable), None where unknown."""
    try:
        meminfo = Path("/proc/meminfo").read_text()
    except OSError:
        return None
    found = re.search(r"^MemAvailable:\s+(\d+) kB", meminfo, re.MULTILINE)
    return int(found[1]) * 1024 if found else None


def _scaling(runs: dict[tuple[str, int], list[TimedRun]], where: str, cores: int) -> dict:
    """The rounds' runs of one output folder -> medians and speedups (end_to_end)."""
    sides = {}
    for name, workers in (("one_worker", 1), ("all_cores", cores)):
        rates = [run.frames_per_second for run in runs[where, workers]]
        stolen = [run.stolen_cores for run in runs[where, workers] if run.stolen_cores is not None]
        sides[name] = {
            "frames_per_second": statistics.median(rates),
            "rounds": rates,
            "stolen_cores": statistics.median(stolen) if stolen else None,
        }
    ratios = [b / a for a, b in zip(sides["one_worker"]["rounds"], sides["all_cores"]["rounds"],
                                    strict=True)]  # fmt: skip
    return {**sides, "all_cores_speedup": statistics.median(ratios),
            "all_cores_speedup_rounds": ratios}  # fmt: skip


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


def _machine_round(cores: int, pool: ProcessPoolExecutor) -> float:
    """One round of this machine's own all-cores speedup on a job with no I/O and nothing
    shared: one spin a core, serially here and then at once on `pool` (`cores` processes,
    started already). The ceiling the pipeline's speedup is read against: virtual cores that
    share a physical one, or a busy host, give well under `cores`."""
    start = time.perf_counter()
    for _ in range(cores):
        _spin(SPIN_ITERATIONS)
    serial = time.perf_counter() - start
    start = time.perf_counter()
    list(pool.map(_spin, [SPIN_ITERATIONS] * cores))
    return serial / (time.perf_counter() - start)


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
    parser.add_argument("--scaling-frames", type=int, nargs=2, metavar=("REAL", "SYNTHETIC"),
                        default=(SCALING_FRAMES["real"], SCALING_FRAMES["synthetic"]),
                        help="frames of the end-to-end runs, the sets repeated")  # fmt: skip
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
        long_frames = dict(zip(SCALING_FRAMES, args.scaling_frames, strict=True))
        with ProcessPoolExecutor(max_workers=cores) as spinners:
            list(spinners.map(_spin, [1] * cores))  # start the workers outside the timing
            for name, data in (("real", real), ("synthetic", synthetic)):
                long = repeat_frames(data, work / f"{name}_long", long_frames[name])
                result = end_to_end(long, cores, spinners)
                report["sets"][name] = {
                    "stages_ms_per_frame": stage_times(data, PipelineConfig()),
                    **result,
                }
        every_round = [
            r for s in report["sets"].values() for r in s["machine_all_cores_speedup_rounds"]
        ]
        report["machine_all_cores_speedup"] = statistics.median(every_round)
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
    """Each target of issue 13 with its measured value and whether it is met; the speedups with
    the shards written to RAM beside them, where measured."""
    sets = report["sets"]
    measured = {
        "real_one_worker_fps": (sets["real"]["one_worker"]["frames_per_second"], TARGET_REAL_FPS),
        "synthetic_one_worker_fps": (sets["synthetic"]["one_worker"]["frames_per_second"],
                                     TARGET_SYNTHETIC_FPS),
    }  # fmt: skip
    for name, result in sets.items():
        measured[f"{name}_all_cores_speedup"] = (result["all_cores_speedup"], TARGET_SPEEDUP)
        if "all_cores_speedup" in result["output_in_ram"]:
            ram = result["output_in_ram"]["all_cores_speedup"]
            measured[f"{name}_all_cores_speedup_to_ram"] = (ram, TARGET_SPEEDUP)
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
        print(f"  end to end, {result['one_worker']['frames']} frames, medians of "
              f"{SCALING_ROUNDS} alternating rounds; shards to {tempfile.gettempdir()} "
              f"({result['disk_filesystem']}) and to RAM:")  # fmt: skip
        print(f"  1 worker, first run     {result['one_worker']['cold_frames_per_second']:>9.1f} "
              "frames/s")  # fmt: skip
        ram = result["output_in_ram"]
        for label, scaling in (("", result), (", to RAM", ram)):
            if "skipped" in scaling:
                print(f"  shards to RAM: skipped ({scaling['skipped']})")
                continue
            rounds = ", ".join(f"{r:.2f}x" for r in scaling["all_cores_speedup_rounds"])
            print(
                f"  {'1 worker' + label:<24}{scaling['one_worker']['frames_per_second']:>9.1f} "
                "frames/s"
            )
            print(
                f"  {'all cores' + label:<24}{scaling['all_cores']['frames_per_second']:>9.1f} "
                f"frames/s ({scaling['all_cores_speedup']:.2f}x; rounds {rounds})"
            )
            stolen = [scaling[side]["stolen_cores"] for side in ("one_worker", "all_cores")]
            if None not in stolen:
                print(f"  {'  taken by the host':<24}{stolen[0]:>9.2f} / {stolen[1]:.2f} cores "
                      "(steal, 1 worker / all cores)")  # fmt: skip
        machine_rounds = ", ".join(f"{r:.2f}x" for r in result["machine_all_cores_speedup_rounds"])
        print(f"  the machine, pure CPU   {result['machine_all_cores_speedup']:>9.2f}x "
              f"(rounds {machine_rounds})")  # fmt: skip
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
        print(f"  {name:<36}{target['measured']:>8.2f} (target {target['target']}: {verdict})")
    print("\nprojection, minutes (shared 10 GbE store / local NVMe per 8-core node), bound by:")
    for row in report["scale_projection"]:
        print(f"  {row['dataset']:<16}{row['frames']:>7} frames {row['cores']:>4} cores  "
              f"{row['shared_store_s'] / 60:>7.1f} min ({row['shared_store_bound']:<7}) / "
              f"{row['local_disks_s'] / 60:>7.1f} min ({row['local_disks_bound']})")  # fmt: skip


if __name__ == "__main__":
    main()
