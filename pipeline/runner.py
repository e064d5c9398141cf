"""The stage runner: the work of one shard, from frame files to a shard file.

The unit of work is a shard: a fixed list of frames taken from the sorted frame ids of one split,
so shard names and contents never depend on timing or on the order files were listed in.
`build_shard_task` is a plain function of picklable arguments, so a process pool or a Ray task
can run it; everything it writes goes through the atomic shard writer. With durable=False the
shard is left for pipeline.io.shards.finish_file (ShardOutcome.pending), which the engine runs
while the next shard is built.

A frame whose files are bad (InputError) is quarantined: bad data. Any other exception while a
frame is read, staged or turned into a row is a bug: the frame is left out of its shard and an
ErrorRecord keeps the stage and the full traceback, so a broken stage never passes for bad data.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_limits

from pipeline.config import PipelineConfig
from pipeline.io.digests import recording_input_digests
from pipeline.io.errors import InputError
from pipeline.io.frame import Frame
from pipeline.io.kitti import FrameRef, read_frame
from pipeline.io.manifest import (
    ErrorRecord,
    QuarantineRecord,
    ShardEntry,
    entry_is_current,
)
from pipeline.io.manifest import inputs_hash as compute_inputs_hash
from pipeline.io.rows import frame_row
from pipeline.io.shards import PendingFile, ShardWriter
from pipeline.io.store import Location
from pipeline.memory import keep_freed_memory
from schemas.frames import SCHEMA_VERSION
from stages import STAGES

SHARDS_FOLDER = "shards"
#: The step names of an ErrorRecord that are not stages: reading the frame, building its row.
READ_STEP = "read_frame"
ROW_STEP = "frame_row"


@dataclass(frozen=True)
class ShardTask:
    """One shard to build: its split, its index within the split and its frames, in order."""

    split: str
    index: int
    frames: tuple[FrameRef, ...]

    @property
    def relative_path(self) -> str:
        """The shard's path under OUT/shards: "<split>/<split>-NNNNN.parquet"."""
        return f"{self.split}/{self.split}-{self.index:05d}.parquet"

    def path(self, out_dir: Location) -> Location:
        """Where the shard lives: OUT/shards/<split>/<split>-NNNNN.parquet (OUT a folder or an
        object store's prefix)."""
        return out_dir / SHARDS_FOLDER / self.relative_path


@dataclass(frozen=True)
class ShardOutcome:
    """What one shard task did: its manifest entry, and whether it was kept from an earlier run."""

    entry: ShardEntry
    skipped: bool
    seconds: float
    pending: PendingFile | None = None  # built with durable=False: not yet fsynced nor renamed


def plan_shards(refs: Iterable[FrameRef], frames_per_shard: int) -> list[ShardTask]:
    """Group frames into shards: per split (sorted), consecutive runs of sorted frame ids."""
    by_split: dict[str, list[FrameRef]] = {}
    for ref in refs:
        by_split.setdefault(ref.split, []).append(ref)
    tasks = []
    for split in sorted(by_split):
        ordered = sorted(by_split[split], key=lambda r: (r.subset, r.frame_id))
        for index, start in enumerate(range(0, len(ordered), frames_per_shard)):
            tasks.append(ShardTask(split, index, tuple(ordered[start : start + frames_per_shard])))
    return tasks


class StageError(Exception):
    """A step of process_frame raised something other than InputError (its __cause__)."""

    def __init__(self, step: str) -> None:
        super().__init__(step)
        self.step = step


def process_frame(frame: Frame, config: PipelineConfig) -> dict[str, Any]:
    """Run every stage on one frame and return its shard row. InputError propagates as it is;
    any other exception becomes a StageError naming the stage (or ROW_STEP), from it."""
    outputs: dict[str, Any] = {}
    step = ROW_STEP
    try:
        for stage in STAGES:
            step = stage.__name__
            outputs.update(stage.run(frame, config, outputs))
        step = ROW_STEP
        return frame_row(frame, outputs)
    except InputError:
        raise
    except Exception as error:
        raise StageError(step) from error


def _relative(path: str, root: Path) -> str:
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return path


def _quarantine(ref: FrameRef, error: InputError) -> QuarantineRecord:
    return QuarantineRecord(
        ref.frame_id, ref.split, ref.source, _relative(error.path, ref.root), error.reason
    )


def _error_record(ref: FrameRef, step: str, error: BaseException) -> ErrorRecord:
    """A bug's record: the step, the exception in one line and its full traceback."""
    return ErrorRecord(
        frame_id=ref.frame_id,
        split=ref.split,
        source=ref.source,
        stage=step,
        error=f"{type(error).__name__}: {error}",
        traceback="".join(traceback.format_exception(error)),
    )


def _frame_result(
    ref: FrameRef, config: PipelineConfig
) -> dict[str, Any] | QuarantineRecord | ErrorRecord:
    """One frame -> its row, its quarantine record (bad data) or its error record (a bug)."""
    try:
        frame = read_frame(ref, config.allow_missing_right, config.decode_images)
    except InputError as error:
        return _quarantine(ref, error)
    except Exception as error:  # noqa: BLE001 - a reader bug: recorded, never lost
        return _error_record(ref, READ_STEP, error)
    try:
        return process_frame(frame, config)
    except InputError as error:
        return _quarantine(ref, error)
    except StageError as failure:
        return _error_record(ref, failure.step, failure.__cause__ or failure)


def build_shard_task(
    task: ShardTask,
    config: PipelineConfig,
    out_dir: Location,
    previous: ShardEntry | None = None,
    force: bool = False,
    on_frame: Callable[[], None] | None = None,
    durable: bool = True,
    verify: bool = False,
) -> ShardOutcome:
    """Build one shard, or keep it when `previous` says it is current (entry_is_current: its
    size, and with verify its digest, as listed); bad frames quarantined; durable=False leaves
    a built shard pending (the module docstring).

    Numeric libraries run single-threaded here: parallelism comes from running shards side by
    side, and a multi-threaded BLAS in every worker oversubscribes the cores (two workers ran
    slower than one on a 2-core machine). glibc keeps freed memory for the next frame's arrays
    (pipeline.memory).
    """
    keep_freed_memory()  # per process: a pool's or Ray's worker as well as this one
    with threadpool_limits(limits=1):
        return _build_shard(task, config, out_dir, previous, force, on_frame, durable, verify)


def _build_shard(
    task: ShardTask,
    config: PipelineConfig,
    out_dir: Location,
    previous: ShardEntry | None,
    force: bool,
    on_frame: Callable[[], None] | None,
    durable: bool,
    verify: bool,
) -> ShardOutcome:
    start = time.perf_counter()
    config_hash = config.config_hash(SCHEMA_VERSION)
    shards_dir = out_dir / SHARDS_FOLDER
    if not force and previous is not None:
        inputs = compute_inputs_hash(task.frames)
        if entry_is_current(shards_dir, previous, config_hash, inputs, verify):
            return ShardOutcome(previous, True, time.perf_counter() - start)
    quarantined: list[QuarantineRecord] = []
    errors: list[ErrorRecord] = []
    objects = 0
    path = task.path(out_dir)
    # The inputs hash is of the bytes the readers read (pipeline.io.digests), not a second read.
    writer = ShardWriter(path, config, durable)
    with writer, recording_input_digests() as digests:
        for ref in task.frames:
            result = _frame_result(ref, config)
            if isinstance(result, QuarantineRecord):
                quarantined.append(result)
            elif isinstance(result, ErrorRecord):
                errors.append(result)
            else:
                writer.add(result)
                objects += len(result["objects"])
            if on_frame is not None:
                on_frame()
    inputs = compute_inputs_hash(task.frames, digests)
    entry = ShardEntry(
        path=task.relative_path,
        split=task.split,
        index=task.index,
        frames=tuple(ref.source for ref in task.frames),
        rows=writer.rows_written,
        objects=objects,
        bytes=writer.size,
        xxh3_128=writer.digest,
        config_hash=config_hash,
        inputs_hash=inputs,
        quarantined=tuple(quarantined),
        errors=tuple(errors),
    )
    return ShardOutcome(entry, False, time.perf_counter() - start, writer.pending)
