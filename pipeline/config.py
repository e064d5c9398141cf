"""The pipeline's configuration: one frozen, typed object, hashed into every shard it shapes.

Every number a stage uses lives here, named once. `config_hash` covers the whole object and the
schema version, so shards made under another configuration are never taken for current ones.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class LidarConfig:
    """LiDAR to sparse disparity."""

    #: Points must lie further than this in front of the camera (rect z, m).
    min_depth_m: float = 0.0
    #: Drop points the LiDAR sees but the left camera cannot (background bleeding at edges).
    filter_bleeding: bool = False
    #: Half-size of the square window searched for a nearer surface, px.
    bleeding_window_radius_px: int = 3
    #: A point is bleeding when a point in the window has a disparity larger by more than both
    #: this many pixels and this fraction of its own disparity.
    bleeding_min_gap_px: float = 2.0
    bleeding_min_gap_fraction: float = 0.15


@dataclass(frozen=True)
class ShardConfig:
    """Shard files: a fixed list of frames each, in fixed-size row groups."""

    frames_per_shard: int = 32
    row_group_frames: int = 8
    zstd_level: int = 1


@dataclass(frozen=True)
class VolumeGridConfig:
    """The cost-volume grid on the full-resolution left image.

    Voxel (k, j, i) stands for u = stride*i + (stride-1)/2, v = stride*j + (stride-1)/2 and
    d = disparity_stride*k, the centre convention of a quarter-resolution PSMNet volume.
    """

    stride: int = 4
    disparity_stride: int = 4
    max_disparity: int = 192

    @property
    def num_disparities(self) -> int:
        """D, the number of disparity levels (48 for 192 / 4)."""
        return self.max_disparity // self.disparity_stride

    def axis_centres(
        self, voxel_shape: tuple[int, int, int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """voxel_shape (D, Hs, Ws) -> u (Ws,), v (Hs,), d (D,) float64 px: what columns i, rows j
        and levels k stand for (the class docstring's convention)."""
        depth, rows, cols = voxel_shape
        offset = (self.stride - 1) / 2
        return (
            self.stride * np.arange(cols) + offset,
            self.stride * np.arange(rows) + offset,
            self.disparity_stride * np.arange(depth, dtype=np.float64),
        )

    def grid_shape(self, height: int, width: int) -> tuple[int, int, int]:
        """(D, ceil(H/stride), ceil(W/stride)) for a full-resolution image of H x W px."""
        return (
            self.num_disparities,
            math.ceil(height / self.stride),
            math.ceil(width / self.stride),
        )


@dataclass(frozen=True)
class AnchorTemplate:
    """A metric anchor: a 3D box of one class, size (m) and yaw (rad) placed at every voxel.

    Its centre sits at the voxel's (u, v) and at d = disparity_stride*k + disparity_offset_px
    (0 <= offset < disparity_stride), so templates differing only in the offset place anchors
    between the disparity levels (pipeline.geometry.anchors).
    """

    object_type: str
    h: float
    w: float
    l: float  # noqa: E741 - KITTI's name for the length
    rotation_y: float
    disparity_offset_px: float = 0.0


#: The KITTI training set's mean Car size, h w l in metres.
KITTI_MEAN_CAR_HWL = (1.526, 1.629, 3.883)


def car_templates(
    yaws: tuple[float, ...],
    offsets: tuple[float, ...] = (0.0,),
    sizes: tuple[tuple[float, float, float], ...] = (KITTI_MEAN_CAR_HWL,),
) -> tuple[AnchorTemplate, ...]:
    """Car templates, one per (size (h, w, l) m, rotation_y rad, disparity offset px), in that
    order (the offset varying fastest)."""
    return tuple(
        AnchorTemplate("Car", h, w, length, yaw, offset)
        for h, w, length in sizes
        for yaw in yaws
        for offset in offsets
    )


#: Yaws (rotation_y, rad) of the default Car templates: across the view, along it (most cars on
#: a road drive along it) and diagonal.
YAW_ACROSS, YAW_ALONG, YAW_DIAGONAL = 0.0, math.pi / 2, math.pi / 4
#: Disparity offsets (px) of the default templates, within a level of disparity_stride = 4 px:
#: thirds for the along-road Cars, halves for the crossing ones.
THIRDS_OFFSETS_PX, HALVES_OFFSETS_PX = (0.0, 4 / 3, 8 / 3), (0.0, 2.0)


def _default_templates() -> tuple[AnchorTemplate, ...]:
    """T = 6 KITTI-mean Car templates, chosen by `python -m pipeline anchors sweep`
    (docs/labels.md, "Anchor coverage"): yaw 0 and pi/2 at offset 0 (the two of earlier versions,
    first), pi/2 at 4/3 and 8/3 px, 0 at 2 px, and pi/4 at 0. Offsets fix far Cars (under one level
    deep in d), the diagonal yaw near ones (whose d-extent the yaw shapes)."""
    along_offsets, across_offsets = THIRDS_OFFSETS_PX[1:], HALVES_OFFSETS_PX[1:]
    return (
        *car_templates((YAW_ACROSS, YAW_ALONG)),
        *car_templates((YAW_ALONG,), along_offsets),
        *car_templates((YAW_ACROSS,), across_offsets),
        *car_templates((YAW_DIAGONAL,)),
    )


@dataclass(frozen=True)
class AnchorConfig:
    """Metric-driven anchors and 3D-RPN target assignment."""

    templates: tuple[AnchorTemplate, ...] = field(default_factory=_default_templates)
    positive_iou: float = 0.5
    negative_iou: float = 0.35
    #: Corners nearer than this in front of the camera put an object outside the volume, m.
    min_corner_depth_m: float = 0.5
    #: Classes whose anchors overlapping them are ignored rather than negative.
    neutral_types: tuple[tuple[str, str], ...] = (("Car", "Van"), ("Pedestrian", "Person_sitting"))


@dataclass(frozen=True)
class OccupancyConfig:
    """Occupancy RoIs: each object's (u, v, d) box split into R x R x R cells."""

    resolution: int = 16


_SECTIONS = ("lidar", "shards", "grid", "anchors", "occupancy")


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that shapes a shard's content."""

    lidar: LidarConfig = field(default_factory=LidarConfig)
    shards: ShardConfig = field(default_factory=ShardConfig)
    grid: VolumeGridConfig = field(default_factory=VolumeGridConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    occupancy: OccupancyConfig = field(default_factory=OccupancyConfig)
    #: Accept frames with no right image (right_png is then null) instead of refusing them.
    allow_missing_right: bool = False
    #: Fully decode every input PNG (about 10 ms each) on top of the chunk and CRC check.
    decode_images: bool = False

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of every setting."""
        return dataclasses.asdict(self)

    def config_hash(self, schema_version: int) -> str:
        """sha256 hex of the canonical JSON of this configuration and the schema version."""
        payload = json.dumps(
            {"config": self.to_dict(), "schema_version": schema_version},
            sort_keys=True,
            separators=(",", ":"),
        )
        return hashlib.sha256(payload.encode()).hexdigest()

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PipelineConfig:
        """The inverse of to_dict (as recorded in the shard metadata)."""
        anchors = dict(data["anchors"])
        anchors["templates"] = tuple(AnchorTemplate(**t) for t in anchors["templates"])
        anchors["neutral_types"] = tuple(tuple(pair) for pair in anchors["neutral_types"])
        return cls(
            lidar=LidarConfig(**data["lidar"]),
            shards=ShardConfig(**data["shards"]),
            grid=VolumeGridConfig(**data["grid"]),
            anchors=AnchorConfig(**anchors),
            occupancy=OccupancyConfig(**data["occupancy"]),
            **{k: v for k, v in data.items() if k not in _SECTIONS},
        )

    def replace(self, **changes: Any) -> PipelineConfig:
        """A copy with top-level fields replaced."""
        return dataclasses.replace(self, **changes)
