"""One stereo frame as read from disk (any dataset layout), and the contract stages follow.

A stage is a module in `stages/` with a function

    run(frame: Frame, config: PipelineConfig, upstream: Mapping[str, Any]) -> dict[str, Any]

that returns new columns and touches no files. Keys name shard columns ("disparity_png"),
per-object fields merged into the `objects` list ("objects.num_lidar_points", an (N, ...) array
with one row per label object, DontCare included), or in-memory values for later stages that are
not stored (a leading underscore: "_lidar_pixels"). `upstream` holds what earlier stages returned.

Layouts without LiDAR (Scene Flow, Virtual KITTI 2) give an empty (0, 4) scan and layouts without
labels (Scene Flow, KITTI raw) empty labels: every stage then computes its columns from nothing
(an all-zero sparse map, no objects, every anchor negative). Calibration matrices a layout does
not have are named in `missing_calibration`: they hold placeholders in memory (identity
transforms, or P2 / P3 for the grey cameras) and are stored as null.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from pipeline.geometry.calibration import Calibration
from pipeline.io.labels import ObjectLabels
from pipeline.io.refs import KITTI_OBJECT


@dataclass(frozen=True, eq=False)
class Frame:
    """A frame's inputs, validated; images stay encoded (the shards keep their bytes)."""

    frame_id: str  # unique, file-safe: "000123", "2011_09_26_drive_0002_sync_0000000069", ...
    split: str  # "train", "val", "test", ...; or the subset without split lists
    source: str  # where it came from, relative to the dataset root: "training/000123"
    left_png: bytes  # left image file bytes (PNG; JPEG for Virtual KITTI 2)
    right_png: bytes | None  # right image file bytes; None only when allowed missing
    width: int  # px, from the image header
    height: int  # px, from the image header
    calib: Calibration
    velodyne: np.ndarray  # (M, 4) float32 (x, y, z m, reflectance) in velodyne coordinates
    labels: ObjectLabels  # label_2 objects (empty for frames without a label file)
    has_labels: bool  # whether a label file exists for this frame
    dataset: str = KITTI_OBJECT  # the layout it was read from (pipeline.io.refs.DATASETS)
    has_lidar: bool = True  # False for layouts without LiDAR (velodyne is then (0, 4))
    missing_calibration: tuple[str, ...] = ()  # calibration keys the layout does not have
    disparity_dense_png: bytes | None = None  # dense ground truth, uint16 PNG of 256 d, 0 = invalid
    num_dense_pixels: int | None = None  # pixels of disparity_dense_png holding a value
    num_dense_dropped: int | None = None  # source values it could not hold (>= 256 px, not finite)


class FrameIdentity(Protocol):
    """What every layout's frame reference gives a Frame: its id, split and source."""

    frame_id: str
    split: str
    source: str


def frame_from_pair(
    ref: FrameIdentity, pair: tuple[bytes, bytes | None, int, int], **fields: Any
) -> Frame:
    """A Frame of ref's identity and a stereo pair as pipeline.io.images.read_stereo_pair gives it
    (left bytes, right bytes or None, width px, height px), with the layout's other fields."""
    left, right, width, height = pair
    return Frame(frame_id=ref.frame_id, split=ref.split, source=ref.source, left_png=left,
                 right_png=right, width=width, height=height, **fields)  # fmt: skip
