"""The command line: `python -m pipeline {run,synth,stats,inspect,report,anchors} ...` (--help of
each).

OUT and --shards may name an object store by URI (s3://bucket/prefix; pipeline.io.store); the
input frames, and the synthetic set generated without --data, stay on local disk.

`run` exits with one of the EXIT_* statuses below, listed for users in EXIT_STATUSES (shown by
`run --help`): a stage's bug (4) is never mistaken for bad data (3) or a full disk (5).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from pipeline.config import LidarConfig, PipelineConfig, ShardConfig, VolumeGridConfig
from pipeline.engine import (
    EXECUTORS,
    OutputFolderError,
    RunOptions,
    as_output_folder_error,
    run_pipeline,
)
from pipeline.io.errors import InputError
from pipeline.io.kitti import discover_frames
from pipeline.io.manifest import ERRORS_NAME, QUARANTINE_NAME, RunLockError
from pipeline.io.refs import KITTI_OBJECT
from pipeline.io.shard_set import ShardSetError
from pipeline.io.store import Location, StoreError, StorePath, local_work_dir, location
from pipeline.report.settings import ReportConfig
from pipeline.runner import SHARDS_FOLDER
from pipeline.sources import add_source_arguments, record_selection, source_frames, source_report

log = logging.getLogger("pipeline")
SYNTHETIC_FOLDER = "synthetic_kitti"
SYNTHETIC_MARKER = ".generated"
EXIT_BAD_INPUT = 2
EXIT_QUARANTINED = 3
EXIT_STAGE_ERROR = 4
EXIT_OUTPUT_UNWRITABLE = 5
EXIT_STATUSES = f"""exit status: 0 done; {EXIT_BAD_INPUT} bad input or usage (no dataset, OUT
locked by another run); {EXIT_QUARANTINED} frames quarantined for bad data (OUT/quarantine.jsonl;
0 with --keep-going); {EXIT_STAGE_ERROR} a stage failed with an exception other than InputError,
a bug (stages and tracebacks in OUT/errors.jsonl; --keep-going does not hide it);
{EXIT_OUTPUT_UNWRITABLE} OUT cannot take the output (full, read-only or not writable)"""


def _config_from_args(args: argparse.Namespace) -> PipelineConfig:
    defaults = PipelineConfig()
    return defaults.replace(
        lidar=LidarConfig(filter_bleeding=args.filter_bleeding),
        shards=ShardConfig(
            frames_per_shard=args.frames_per_shard, row_group_frames=args.row_group_frames
        ),
        grid=VolumeGridConfig(max_disparity=args.max_disparity),
        allow_missing_right=args.allow_missing_right,
        decode_images=args.decode_images,
    )


def _generator_fingerprint(frames: int, seed: int, scale: float) -> str:
    """What a generated set depends on: its size, seed, scale and the generator's source code."""
    digest = hashlib.sha256(f"{frames}:{seed}:{scale!r}".encode())
    for path in sorted(Path(__file__).with_name("synthetic").glob("*.py")):
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _generate(
    root: Path, frames: int, seed: int, scale: float = 1.0, workers: int | None = None
) -> None:
    """Generate the synthetic set into root (workers processes, default the core count), unless
    the same one is already there."""
    from pipeline.synthetic import generate_synthetic_kitti

    marker = root / SYNTHETIC_MARKER
    fingerprint = _generator_fingerprint(frames, seed, scale)
    if marker.is_file() and marker.read_text() == fingerprint:
        print(f"synthetic KITTI set in {root} is current; not generating it again")
        return
    marker.unlink(missing_ok=True)
    summary = generate_synthetic_kitti(
        root, num_frames=frames, seed=seed, scale=scale, workers=workers or os.cpu_count() or 1
    )
    marker.write_text(fingerprint)
    log.info("synthetic KITTI: %s", summary)


def local_folder(out: Location) -> Path:
    """Where a run keeps what must be on local disk (the synthetic set it generates without
    --data): OUT itself, or for an object store a folder of this machine (local_work_dir)."""
    return local_work_dir(out) if isinstance(out, StorePath) else out


def command_run(args: argparse.Namespace) -> int:
    out = location(args.out)
    selection = None
    if args.source != KITTI_OBJECT:
        chosen = source_frames(args, local_folder(out))
        data, refs, selection = chosen.data, chosen.refs, chosen.selection
    elif args.data is None:
        data = local_folder(out) / SYNTHETIC_FOLDER
        print(f"no DATA given: using {args.synthetic_frames} synthetic KITTI frames in {data}")
        _generate(data, args.synthetic_frames, args.seed, args.synthetic_scale, args.workers)
    else:
        data = Path(args.data)
    config = _config_from_args(args)
    if args.source == KITTI_OBJECT:
        refs = discover_frames(data, tuple(args.split) if args.split else None)
    try:
        record_selection(out, args.source, data, selection)
    except OSError as error:  # the first write under OUT: a read-only or full OUT shows here
        raise as_output_folder_error(out, error) from None
    options = RunOptions(
        executor=args.executor,
        workers=args.workers,
        ray_address=args.ray_address,
        force=args.force,
        verify=args.verify,
    )
    summary = run_pipeline(refs, out, config, options)
    print(f"stages done: {data} -> {out / 'shards'}")
    for line in [*summary.lines(), *source_report(out, selection)]:
        print("  " + line)
    if summary.frames_quarantined:
        print(f"  quarantined frames are listed with their reasons in {out / QUARANTINE_NAME}")
    if summary.frames_failed:
        print(
            f"error: {summary.frames_failed} frames failed in a stage with an unexpected "
            f"exception (a bug, not bad data); stages and tracebacks in {out / ERRORS_NAME}",
            file=sys.stderr,
        )
        return EXIT_STAGE_ERROR
    if summary.frames_quarantined and not args.keep_going:
        return EXIT_QUARANTINED
    return 0


def command_verify(args: argparse.Namespace) -> int:
    """Every shard's content digest against the manifest's: one line a bad shard, exit 2."""
    from pipeline.io.shard_set import verify_shards

    shards = location(args.out) / SHARDS_FOLDER
    start = time.perf_counter()
    with tqdm(unit="B", unit_scale=True, disable=not sys.stderr.isatty(), desc="verify") as bar:
        report = verify_shards(shards, on_shard=bar.update)
    seconds = time.perf_counter() - start
    for problem in report.problems:
        print(f"error: {problem}", file=sys.stderr)
    if report.problems:
        return EXIT_BAD_INPUT
    rate = report.bytes / seconds / 1e9 if seconds > 0 else float("inf")
    print(
        f"verified {report.shards} shards of {shards}: every content digest as listed "
        f"({report.bytes / 1e6:.1f} MB in {seconds:.2f} s, {rate:.2f} GB/s)"
    )
    return 0


def command_synth(args: argparse.Namespace) -> int:
    _generate(Path(args.out), args.frames, args.seed, args.scale)
    print(f"wrote {args.frames} synthetic KITTI frames to {args.out}")
    return 0


def command_stats(args: argparse.Namespace) -> int:
    from pipeline.stats import format_table, write_stats

    shards = location(args.shards)
    if args.out:
        out = Path(args.out)
    elif isinstance(shards, StorePath):
        raise ValueError(f"--shards {shards} is in an object store: give --out, a local folder")
    else:
        out = shards.parent / "stats"
    stats, written = write_stats(shards, out)
    print(format_table(stats))
    print("\nwrote " + ", ".join(str(p) for p in written))
    return 0


def command_inspect(args: argparse.Namespace) -> int:
    from pipeline.inspect import write_inspection

    written = write_inspection(
        location(args.shards),
        args.frame,
        Path(args.out),
        split=args.split,
        object_index=args.object,
    )
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def command_report(args: argparse.Namespace) -> int:
    from pipeline.report.settings import ReportConfig
    from pipeline.report.site import write_report

    settings = ReportConfig(frames_per_page=args.frames_per_page, detail_frames=args.detail_frames)
    if isinstance(location(args.out), StorePath):
        raise ValueError(
            f"{args.out}: the report reads and writes a local OUT, not an object store"
        )
    eval_dirs = [Path(p) for p in args.eval or ()]
    index = write_report(Path(args.out), settings, eval_dirs, args.workers)
    print(f"wrote {index}: open it in a browser (file://{index.resolve()})")
    return 0


def command_anchors(args: argparse.Namespace) -> int:
    from pipeline.anchor_sweep import (
        DEFAULT_NAME,
        format_sweep,
        frames_from_dataset,
        frames_from_shards,
        run_sweep,
        select_designs,
    )

    if args.shards:
        frames = frames_from_shards(location(args.shards))
    else:
        data = Path(args.data or args.synthetic_dir)
        if args.data is None:
            _generate(data, args.synthetic_frames, args.seed)
        frames = frames_from_dataset(data)
    frames = frames[: args.max_frames] if args.max_frames else frames
    results, written = run_sweep(frames, Path(args.out), select_designs(args.design))
    print(f"anchor designs on {len(frames)} frames:")
    print(format_sweep(results, DEFAULT_NAME))
    print("\nwrote " + ", ".join(str(p) for p in written))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log every shard")
    commands = parser.add_subparsers(dest="command", required=True)

    run = commands.add_parser("run", help="run every stage and write shards", epilog=EXIT_STATUSES)
    run.add_argument("--data", help="KITTI object dataset root (default: generate a synthetic one)")
    run.add_argument(
        "--out",
        required=True,
        help="output folder, or an object store's URI (s3://bucket/prefix); shards go to "
        "OUT/shards",
    )
    run.add_argument(
        "--split",
        action="append",
        help="repeatable: split list name (kitti-object ImageSets, sceneflow train/test, vkitti2 "
        "variation), or for kitti-raw a list FILE or NAME=FILE",
    )
    add_source_arguments(run)
    run.add_argument(
        "--allow-missing-right",
        action="store_true",
        help="accept frames without image_3 (right_png is then null)",
    )
    run.add_argument(
        "--filter-bleeding",
        action="store_true",
        help="drop LiDAR points hidden from the camera at object edges",
    )
    run.add_argument(
        "--decode-images",
        action="store_true",
        help="fully decode every PNG as well as checking its chunks and CRCs (slower)",
    )
    run.add_argument("--frames-per-shard", type=int, default=ShardConfig.frames_per_shard)
    run.add_argument("--row-group-frames", type=int, default=ShardConfig.row_group_frames)
    run.add_argument(
        "--synthetic-frames",
        type=int,
        default=32,
        help="frames to generate when no --data is given",
    )
    run.add_argument("--seed", type=int, default=0, help="seed of the synthetic set")
    run.add_argument(
        "--synthetic-scale",
        type=float,
        default=1.0,
        help="render the synthetic set at this times KITTI's resolution (calibration scaled)",
    )
    run.add_argument(
        "--max-disparity",
        type=int,
        default=VolumeGridConfig.max_disparity,
        help="px, the cost volume's disparity range (grid.max_disparity)",
    )
    run.add_argument("--workers", type=int, help="worker processes (default: the core count)")
    run.add_argument("--executor", choices=EXECUTORS, default="local")
    run.add_argument("--ray-address", help="address of an existing Ray cluster (with ray)")
    run.add_argument("--force", action="store_true", help="rebuild every shard")
    run.add_argument(
        "--verify",
        action="store_true",
        help="keep a shard from an earlier run only when its content digest is as listed (reads "
        "every shard; without it, a listed shard of the listed size is kept)",
    )
    run.add_argument(
        "--keep-going",
        action="store_true",
        help="exit 0 even when frames were quarantined",
    )
    run.set_defaults(handler=command_run)

    verify = commands.add_parser(
        "verify", help="check every shard's bytes against the manifest's digests"
    )
    verify.add_argument("out", help="output folder or URI of a run (its shards are OUT/shards)")
    verify.set_defaults(handler=command_verify)

    synth = commands.add_parser("synth", help="generate a synthetic KITTI dataset")
    synth.add_argument("--out", required=True)
    synth.add_argument("--frames", type=int, default=32)
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--scale", type=float, default=1.0, help="times KITTI's resolution")
    synth.set_defaults(handler=command_synth)

    stats = commands.add_parser("stats", help="anchor coverage statistics, from shards only")
    stats.add_argument(
        "--shards", required=True, help="folder (or URI) of shard files (OUT/shards)"
    )
    stats.add_argument("--out", help="where stats.json and plots go (default: OUT/stats)")
    stats.set_defaults(handler=command_stats)

    inspect = commands.add_parser("inspect", help="pictures of one frame from its shard row")
    inspect.add_argument("--shards", required=True)
    inspect.add_argument("--frame", required=True, help="frame id, e.g. 000123")
    inspect.add_argument("--split", help="split, when the id is in several")
    inspect.add_argument("--object", type=int, help="label row for the occupancy picture")
    inspect.add_argument("--out", default="inspect", help="folder for the PNGs")
    inspect.set_defaults(handler=command_inspect)

    report = commands.add_parser("report", help="the shard set as a static HTML site, OUT/report/")
    report.add_argument("out", help="output folder of a run (OUT, with OUT/shards)")
    report.add_argument(
        "--eval",
        action="append",
        help="repeatable: a `make eval` folder; its figures of these shards join the frame pages",
    )
    report.add_argument("--frames-per-page", type=int, default=ReportConfig.frames_per_page)
    report.add_argument(
        "--detail-frames",
        type=int,
        default=ReportConfig.detail_frames,
        help="frames, first in the gallery, whose pages get the bird's-eye and occupancy pictures",
    )
    report.add_argument(
        "--workers", type=int, help="processes drawing the frames' pictures (default: the cores)"
    )
    report.set_defaults(handler=command_report)

    anchors = commands.add_parser("anchors", help="anchor design tools")
    anchor_commands = anchors.add_subparsers(dest="anchors_command", required=True)
    sweep = anchor_commands.add_parser(
        "sweep", help="candidate anchor designs against best-anchor recall (label stages only)"
    )
    source = sweep.add_mutually_exclusive_group()
    source.add_argument("--data", help="KITTI object dataset root (default: the synthetic set)")
    source.add_argument("--shards", help="shard folder: calibration and labels of every row")
    sweep.add_argument(
        "--synthetic-dir",
        default="out/synthetic_kitti",
        help="where the synthetic set is (generated like `make stages` does)",
    )
    sweep.add_argument("--synthetic-frames", type=int, default=32)
    sweep.add_argument("--seed", type=int, default=0, help="seed of the synthetic set")
    sweep.add_argument("--max-frames", type=int, help="take only the first N frames")
    sweep.add_argument("--design", action="append", help="a design's name (repeatable; all)")
    sweep.add_argument("--out", default="out/anchor_sweep", help="folder for the table, JSON, PNG")
    sweep.set_defaults(handler=command_anchors)
    return parser  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return args.handler(args)
    except (InputError, RunLockError, ShardSetError, StoreError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OutputFolderError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_OUTPUT_UNWRITABLE
