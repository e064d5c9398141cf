"""The stage runner: frames -> stages -> shard files.

The unit of work is a shard: a fixed list of frames taken from the sorted frame ids of one split,
so shard names and contents never depend on timing or on the order files were listed in.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from tqdm import tqdm

from pipeline.config import PipelineConfig
from pipeline.frame import Frame
from pipeline.kitti import FrameRef, read_frame
from pipeline.rows import frame_row
from pipeline.shards import write_shard
from stages import lidar_disparity, object_points

log = logging.getLogger(__name__)

#: The stages, in the order they run; each sees what the earlier ones returned.
STAGES: tuple[ModuleType, ...] = (lidar_disparity, object_points)
SHARDS_FOLDER = "shards"


@dataclass(frozen=True)
class ShardTask:
    """One shard to build: its split, its index within the split and its frames, in order."""

    split: str
    index: int
    frames: tuple[FrameRef, ...]

    @property
    def name(self) -> str:
        """The shard's file name: "<split>-NNNNN.parquet"."""
        return f"{self.split}-{self.index:05d}.parquet"

    def path(self, out_dir: Path) -> Path:
        """Where the shard lives: OUT/shards/<split>/<name>."""
        return out_dir / SHARDS_FOLDER / self.split / self.name


@dataclass(frozen=True)
class ShardResult:
    """What building one shard produced."""

    task: ShardTask
    frames: int
    objects: int
    bytes: int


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


def process_frame(frame: Frame, config: PipelineConfig) -> dict[str, Any]:
    """Run every stage on one frame and return its shard row."""
    outputs: dict[str, Any] = {}
    for stage in STAGES:
        outputs.update(stage.run(frame, config, outputs))
    return frame_row(frame, outputs)


def build_shard(
    task: ShardTask,
    config: PipelineConfig,
    out_dir: Path,
    on_frame: Callable[[], None] | None = None,
) -> ShardResult:
    """Read, process and write one shard; InputError from a bad frame propagates."""
    rows = []
    for ref in task.frames:
        frame = read_frame(ref, allow_missing_right=config.allow_missing_right)
        rows.append(process_frame(frame, config))
        if on_frame is not None:
            on_frame()
    size = write_shard(task.path(out_dir), rows, config)
    objects = sum(len(row["objects"]) for row in rows)
    return ShardResult(task, len(rows), objects, size)


@dataclass(frozen=True)
class RunSummary:
    """Totals of one run."""

    frames: int
    objects: int
    shards: int
    bytes: int
    seconds: float

    def lines(self) -> list[str]:
        rate = self.frames / self.seconds if self.seconds > 0 else float("inf")
        return [
            f"frames       {self.frames}",
            f"objects      {self.objects}",
            f"shard files  {self.shards} ({self.bytes / 1e6:.1f} MB)",
            f"time         {self.seconds:.1f} s ({rate:.1f} frames/s)",
        ]


def run_stages(
    refs: Sequence[FrameRef], out_dir: Path, config: PipelineConfig, progress: bool | None = None
) -> RunSummary:
    """Build every shard of these frames under out_dir/shards, one after another."""
    start = time.perf_counter()
    tasks = plan_shards(refs, config.shards.frames_per_shard)
    show = sys.stderr.isatty() if progress is None else progress
    results: list[ShardResult] = []
    with tqdm(total=len(refs), unit="frame", disable=not show, desc="stages") as bar:
        for task in tasks:
            results.append(build_shard(task, config, out_dir, on_frame=lambda: bar.update(1)))
            log.info("wrote %s (%d frames)", task.path(out_dir), len(task.frames))
    return RunSummary(
        frames=sum(r.frames for r in results),
        objects=sum(r.objects for r in results),
        shards=len(results),
        bytes=sum(r.bytes for r in results),
        seconds=time.perf_counter() - start,
    )
