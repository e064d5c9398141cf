"""`python -m pipeline run --source ...`: choosing the frames of each dataset layout for a run.

- kitti-object: pipeline.io.kitti (the command line's original path, in pipeline.cli).
- kitti-raw: --split FILE (or NAME=FILE, repeatable) names split lists (pipeline.io.splits);
  without one every frame found is taken (split "raw"). The overlap filter drops object-val and
  stereo 2015 training frames: on by default for lists whose split is "train", for every list
  with --exclude-overlap, for none with --no-exclude-overlap; the devkit files default to the
  copies the repository carries.
- sceneflow, vkitti2: --split NAME keeps those splits (Scene Flow train / test; Virtual KITTI 2
  variations, e.g. 15-deg-left).
Without --data each source runs on its synthetic layout (pipeline.synthetic.layouts) in
OUT/synthetic_<source>, generated once per size, seed and generator source; the kitti-raw one
brings its own split lists and devkit files.

What a run chose is written to OUT/shards/_selection.json before the stages run (the manifest
embeds it): the lists, how many frames each names, those missing on disk and those excluded, by
name and reason. The summary prints the same, and the dense ground truth's counts.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.io.errors import InputError
from pipeline.io.kitti_raw import discover_raw
from pipeline.io.manifest import SELECTION_NAME, RunLock
from pipeline.io.refs import DATASETS, KITTI_OBJECT, KITTI_RAW, SCENEFLOW, VKITTI2, FrameRef
from pipeline.io.sceneflow import discover_sceneflow
from pipeline.io.shards import atomic_write_bytes, list_shards, read_shard_columns
from pipeline.io.splits import (
    DevkitFiles,
    RawSelection,
    default_devkit,
    overlap_reasons,
    select_raw_frames,
    split_name_for,
)
from pipeline.io.store import Location
from pipeline.io.vkitti2 import discover_vkitti2
from pipeline.runner import SHARDS_FOLDER
from pipeline.synthetic.layouts import (
    DEVKIT_FILES,
    RAW_LISTS,
    write_synthetic_raw,
    write_synthetic_sceneflow,
    write_synthetic_vkitti2,
)

SYNTHETIC_MARKER = ".generated"
#: Splits the overlap filter applies to by default (training lists).
FILTERED_BY_DEFAULT = ("train",)
_WRITERS = {
    KITTI_RAW: write_synthetic_raw,
    SCENEFLOW: write_synthetic_sceneflow,
    VKITTI2: write_synthetic_vkitti2,
}
_DEVKIT_OPTIONS = {
    "object_mapping": ("--object-mapping", "devkit_object mapping/train_mapping.txt"),
    "object_rand": ("--object-rand", "devkit_object mapping/train_rand.txt"),
    "object_val": ("--object-val", "object validation list (ImageSets/val.txt)"),
    "stereo_mapping": ("--stereo-mapping", "stereo 2015 devkit mapping/train_mapping.txt"),
}


def add_source_arguments(run: argparse.ArgumentParser) -> None:
    """The run command's --source, overlap filter and devkit file options."""
    run.add_argument(
        "--source",
        choices=DATASETS,
        default=KITTI_OBJECT,
        help="dataset layout of --data (default kitti-object); without --data, its synthetic one",
    )
    run.add_argument(
        "--exclude-overlap",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="kitti-raw: drop object-val and stereo 2015 training frames (default: on for "
        "train lists only)",
    )
    defaults = default_devkit()
    for key, (flag, what) in _DEVKIT_OPTIONS.items():
        run.add_argument(flag, type=Path, help=f"{what} (default: {getattr(defaults, key)})")


@dataclass(frozen=True)
class SourceFrames:
    """The frames a run takes, from where, and (kitti-raw with lists) what the lists chose."""

    data: Path
    refs: list[FrameRef]
    selection: RawSelection | None = None


def _fingerprint(source: str, frames: int, seed: int) -> str:
    digest = hashlib.sha256(f"{source}:{frames}:{seed}".encode())
    for path in sorted(Path(__file__).with_name("synthetic").glob("*.py")):
        digest.update(path.read_bytes())
    return digest.hexdigest()


def synthetic_layout(source: str, root: Path, frames: int, seed: int) -> Path:
    """Write the source's synthetic layout into root unless the same one is there; -> root."""
    marker = root / SYNTHETIC_MARKER
    fingerprint = _fingerprint(source, frames, seed)
    if marker.is_file() and marker.read_text() == fingerprint:
        print(f"synthetic {source} layout in {root} is current; not generating it again")
        return root
    marker.unlink(missing_ok=True)
    print(f"no DATA given: writing {frames} synthetic frames in the {source} layout to {root}")
    _WRITERS[source](root, frames, seed)
    marker.write_text(fingerprint)
    return root


def _split_lists(values: list[str]) -> list[tuple[str, Path]]:
    """--split values FILE or NAME=FILE -> (split, file) pairs."""
    lists = []
    for value in values:
        name, sep, path = value.partition("=")
        if not sep:
            name, path = split_name_for(value), value
        if not Path(path).is_file():
            raise InputError(path, "split list does not exist")
        lists.append((name, Path(path)))
    return lists


def _devkit(args: argparse.Namespace, synthetic_root: Path | None) -> DevkitFiles:
    """The devkit files: each given option, else the synthetic layout's, else the repository's."""
    chosen = {}
    defaults = default_devkit()
    for key in _DEVKIT_OPTIONS:
        given = getattr(args, key)
        if given is not None:
            chosen[key] = given
        elif synthetic_root is not None:
            chosen[key] = synthetic_root / DEVKIT_FILES[key]
        else:
            chosen[key] = getattr(defaults, key)
    return DevkitFiles(**chosen)


def _raw_frames(args: argparse.Namespace, data: Path, synthetic: bool) -> SourceFrames:
    values = list(args.split or [])
    if not values and synthetic:
        values = [f"{split}={data / path}" for split, path in RAW_LISTS.items()]
    if not values:
        if args.exclude_overlap:
            raise InputError(data, "--exclude-overlap needs split lists (--split FILE)")
        return SourceFrames(data, discover_raw(data))
    lists = _split_lists(values)
    if args.exclude_overlap is None:
        filtered = [name for name, _ in lists if name in FILTERED_BY_DEFAULT]
    else:
        filtered = [name for name, _ in lists] if args.exclude_overlap else []
    reasons = overlap_reasons(_devkit(args, data if synthetic else None)) if filtered else None
    selection = select_raw_frames(data, lists, reasons, filtered)
    if not selection.refs:
        raise InputError(lists[0][1], "the split lists leave no frame to process")
    return SourceFrames(data, selection.refs, selection)


def source_frames(args: argparse.Namespace, out: Path) -> SourceFrames:
    """The frames of args.source (not kitti-object) under args.data, or its synthetic layout."""
    synthetic = args.data is None
    if synthetic:
        data = synthetic_layout(
            args.source, out / f"synthetic_{args.source}", args.synthetic_frames, args.seed
        )
    else:
        data = Path(args.data)
    if args.source == KITTI_RAW:
        return _raw_frames(args, data, synthetic)
    splits = tuple(args.split) if args.split else None
    if args.source == SCENEFLOW:
        return SourceFrames(data, discover_sceneflow(data, splits))
    if args.source == VKITTI2:
        return SourceFrames(data, discover_vkitti2(data, splits))
    raise ValueError(f"unknown source {args.source!r}")


def record_selection(
    out: Location, source: str, data: Path, selection: RawSelection | None
) -> None:
    """Write OUT/shards/_selection.json (atomically) for the manifest to embed; a kitti-object
    run removes one an earlier run of another source left. Done holding OUT/.lock, so a run that
    another one holds the folder against fails here (RunLockError) and touches nothing; the lock
    is released before the stages take it again."""
    path = out / SHARDS_FOLDER / SELECTION_NAME
    with RunLock(out):
        if source == KITTI_OBJECT:
            path.unlink(missing_ok=True)
            return
        record: dict[str, Any] = {"source": source, "data": str(data)}
        if selection is not None:
            record.update(selection.to_json())
        text = json.dumps(record, indent=1, sort_keys=True) + "\n"
        atomic_write_bytes(path, text.encode())


def source_report(out: Location, selection: RawSelection | None) -> list[str]:
    """Summary lines: what the split lists chose, and the dense ground truth in the shards."""
    lines = list(selection.summary_lines()) if selection is not None else []
    files = list_shards(out / SHARDS_FOLDER)
    frames = pixels = dropped = 0
    for path in files:
        table = read_shard_columns(path, ["num_dense_pixels", "num_dense_dropped"])
        valid = [v for v in table.column("num_dense_pixels").to_pylist() if v is not None]
        frames += len(valid)
        pixels += sum(valid)
        dropped += sum(v or 0 for v in table.column("num_dense_dropped").to_pylist())
    if frames:
        lines.append(
            f"dense truth  {frames} frames, {pixels} pixels, {dropped} source values dropped "
            "(not finite, >= 256 px or < 1/512 px; stored as 0)"
        )
    return lines
