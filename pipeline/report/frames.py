"""The report's frames, read once from the shards: each frame's label summary (what the gallery
orders by and the frame page's table shows) and its pictures, drawn by pipeline.inspect.

Pictures of every frame (JPEG, for the web): a thumbnail (the left image with the LiDAR disparity,
2D boxes and projected 3D boxes over it, ReportConfig.thumbnail_width_px wide), and full size the
boxes and disparity pictures of `make inspect`. The bird's-eye view and occupancy pictures, drawn
by matplotlib at about a quarter of a second each, are drawn for the detail frames only
(draw_details): the first of the gallery's order. Worker processes draw them (an executor passed
in): the per-frame pictures a shard a task, in the shards' order whatever the worker count, and
the detail pictures a frame a task.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.dataset as ds

from pipeline.inspect import (
    birds_eye,
    densest_object,
    disparity_overlay,
    draw_boxes,
    occupancy_picture,
)
from pipeline.io.labels import DONT_CARE
from pipeline.io.png import decode_disparity_png, decode_png
from pipeline.report.settings import ReportConfig

#: What the frame pictures need of a shard row (the calibration's matrices included).
PICTURE_COLUMNS = (
    "frame_id",
    "split",
    "source",
    "dataset",
    "width",
    "height",
    "left_png",
    "disparity_png",
    "P0",
    "P1",
    "P2",
    "P3",
    "R0_rect",
    "Tr_velo_to_cam",
    "Tr_imu_to_velo",
    "objects",
    "anchor_pos_object",
)
BOX_2D_BGR = (230, 230, 60)
PICTURES_FOLDER = "img"


@dataclass(frozen=True)
class ObjectSummary:
    """One labelled object as the frame page's table shows it; depth is rect z, m."""

    type: str
    difficulty: int
    truncated: float
    occluded: int
    depth_m: float
    in_volume: bool
    best_anchor_iou: float | None  # None unless matched (in volume, difficulty 0..2, anchored)
    positive_anchors: int
    lidar_points: int


@dataclass(frozen=True)
class Picture:
    """A picture file of the site and its size in px."""

    path: Path
    width: int
    height: int


@dataclass
class FrameSummary:
    """A frame of the set: its identity, objects and pictures."""

    split: str
    frame_id: str
    source: str
    dataset: str
    width: int
    height: int
    objects: list[ObjectSummary]
    pictures: dict[str, Picture] = field(default_factory=dict)
    #: The shard file holding the frame's row (None for a summary not read from a shard).
    shard: Path | None = None

    @property
    def key(self) -> str:
        """The frame's name in the site's file names: split and id."""
        return f"{self.split}_{self.frame_id}"

    @property
    def matched(self) -> list[ObjectSummary]:
        return [o for o in self.objects if o.best_anchor_iou is not None]

    @property
    def worst_anchor_iou(self) -> float | None:
        """The lowest best-anchor IoU of the frame's matched objects; None without any."""
        values = [o.best_anchor_iou for o in self.matched]
        return min(values) if values else None

    @property
    def without_positive(self) -> int:
        """Matched objects that no anchor labels positive: the detector cannot learn them."""
        return sum(o.positive_anchors == 0 for o in self.matched)


def _iou(value: float | None) -> float | None:
    return None if value is None or math.isnan(value) else float(value)


def summarise(row: dict[str, Any]) -> FrameSummary:
    """A shard row (PICTURE_COLUMNS) -> its FrameSummary, DontCare rows left out."""
    positives = np.bincount(row["anchor_pos_object"], minlength=len(row["objects"]))
    objects = [
        ObjectSummary(
            type=obj["type"],
            difficulty=int(obj["difficulty"]),
            truncated=float(obj["truncated"]),
            occluded=int(obj["occluded"]),
            depth_m=float(obj["location"][2]),
            in_volume=bool(obj["in_volume"]),
            best_anchor_iou=_iou(obj["best_anchor_iou"]),
            positive_anchors=int(positives[n]),
            lidar_points=int(obj["num_lidar_points"]),
        )
        for n, obj in enumerate(row["objects"])
        if obj["type"] != DONT_CARE
    ]
    return FrameSummary(
        row["split"],
        row["frame_id"],
        row["source"],
        row["dataset"],
        int(row["width"]),
        int(row["height"]),
        objects,
    )


def _write_jpeg(image: np.ndarray, path: Path, quality: int) -> Picture:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the picture as JPEG")
    path.write_bytes(data.tobytes())
    return Picture(path, image.shape[1], image.shape[0])


def _draw_2d_boxes(image: np.ndarray, row: dict[str, Any]) -> None:
    """Every labelled object's 2D box (px, left image) onto a BGR image in place."""
    for obj in row["objects"]:
        if obj["type"] != DONT_CARE:
            x1, y1, x2, y2 = (int(round(v)) for v in obj["bbox"])
            cv2.rectangle(image, (x1, y1), (x2, y2), BOX_2D_BGR, 1)


def draw_pictures(row: dict[str, Any], folder: Path, settings: ReportConfig) -> dict[str, Picture]:
    """The thumbnail and the full-size boxes and disparity pictures of a row, into folder."""
    name = f"{row['split']}_{row['frame_id']}"
    left = decode_png(row["left_png"], f"{row['source']} left_png", cv2.IMREAD_COLOR)
    disparity = decode_disparity_png(row["disparity_png"], f"{row['source']} disparity_png")
    overlay = disparity_overlay(left, disparity)
    full = {"boxes": draw_boxes(left, row), "disparity": overlay}
    thumbnail = draw_boxes(overlay, row)
    _draw_2d_boxes(thumbnail, row)
    scale = min(1.0, settings.thumbnail_width_px / thumbnail.shape[1])
    size = (round(thumbnail.shape[1] * scale), round(thumbnail.shape[0] * scale))
    thumbnail = cv2.resize(thumbnail, size, interpolation=cv2.INTER_AREA)
    pictures = {
        "thumbnail": _write_jpeg(
            thumbnail, folder / f"{name}_thumb.jpg", settings.thumbnail_quality
        )
    }
    for kind, image in full.items():
        pictures[kind] = _write_jpeg(image, folder / f"{name}_{kind}.jpg", settings.picture_quality)
    return pictures


def frames_of_shard(path: Path, folder: Path, settings: ReportConfig) -> list[FrameSummary]:
    """Every row of one shard file, in row order: summarised, its pictures drawn into folder."""
    frames = []
    for batch in ds.dataset(path, format="parquet").to_batches(
        columns=list(PICTURE_COLUMNS), batch_size=settings.batch_rows
    ):
        for row in batch.to_pylist():
            summary = summarise(row)
            summary.pictures, summary.shard = draw_pictures(row, folder, settings), path
            frames.append(summary)
    return frames


def read_frames(
    files: Sequence[Path], folder: Path, settings: ReportConfig, pool: Executor
) -> list[FrameSummary]:
    """Every row of the shard files once, in file order: summarised, its pictures drawn; a shard
    a task for the pool's processes (a worker holds one shard's rows, so the memory stays a
    shard's whatever the set's size)."""
    folder.mkdir(parents=True, exist_ok=True)
    of_shard = partial(frames_of_shard, folder=folder, settings=settings)
    return [frame for frames in pool.map(of_shard, files) for frame in frames]


def _picture_size(path: Path) -> Picture:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: matplotlib wrote no readable PNG")
    return Picture(path, image.shape[1], image.shape[0])


def detail_pictures(frame: FrameSummary, folder: Path) -> dict[str, Picture]:
    """The bird's-eye and occupancy pictures (pipeline.inspect) of one frame, its row read again
    from its shard; the occupancy picture only where an object has RoI voxels."""
    if frame.shard is None:
        raise ValueError(f"{frame.key}: the summary names no shard to read its row from")
    wanted = (ds.field("split") == frame.split) & (ds.field("frame_id") == frame.frame_id)
    dataset = ds.dataset(frame.shard, format="parquet")
    rows = dataset.to_table(columns=list(PICTURE_COLUMNS), filter=wanted).to_pylist()
    if len(rows) != 1:
        raise ValueError(f"{frame.shard}: {len(rows)} rows hold frame {frame.key}, not one")
    row = rows[0]
    disparity = decode_disparity_png(row["disparity_png"], f"{row['source']} disparity_png")
    bev = folder / f"{frame.key}_bev.png"
    birds_eye(row, disparity, bev)
    pictures = {"bev": _picture_size(bev)}
    index = densest_object(row)
    if index is not None:
        resolution = round(len(row["objects"][index]["disparity_roi"]) ** 0.5)
        occupancy = folder / f"{frame.key}_occupancy.png"
        occupancy_picture(row, resolution, index, occupancy)
        pictures["occupancy"] = _picture_size(occupancy)
    return pictures


def draw_details(frames: Sequence[FrameSummary], folder: Path, pool: Executor) -> None:
    """detail_pictures of these frames, a frame a task for the pool, added to their pictures."""
    draw = partial(detail_pictures, folder=folder)
    for frame, pictures in zip(frames, pool.map(draw, frames), strict=True):
        frame.pictures.update(pictures)
