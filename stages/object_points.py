"""Stage: per-object facts that need the LiDAR scan or the devkit's rules.

- difficulty: 0 easy, 1 moderate, 2 hard, -1 in no level (pipeline.io.labels).
- num_lidar_points: velodyne points inside the object's 3D box (pipeline.geometry.boxes3d), the
  whole scan, not only points seen by the camera. DontCare rows have no 3D box and get -1.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.config import PipelineConfig
from pipeline.geometry.boxes3d import points_per_box
from pipeline.io.frame import Frame

NO_BOX = -1


def count_points_in_boxes(frame: Frame, rect: np.ndarray | None = None) -> np.ndarray:
    """(N,) int32 velodyne points inside each label object's 3D box; NO_BOX for DontCare.

    rect: the scan already in rect coordinates (M, 3) m, if the caller has it.
    """
    labels = frame.labels
    counts = np.full(len(labels), NO_BOX, dtype=np.int32)
    real = labels.is_object()
    if real.any():
        if rect is None:
            rect = frame.calib.velo_points_to_rect(frame.velodyne)
        counts[real] = points_per_box(
            rect, labels.dimensions[real], labels.location[real], labels.rotation_y[real]
        )
    return counts


def run(frame: Frame, config: PipelineConfig, upstream: Mapping[str, Any]) -> dict[str, Any]:
    """Per-object columns objects.difficulty and objects.num_lidar_points."""
    return {
        "objects.difficulty": frame.labels.difficulty(),
        "objects.num_lidar_points": count_points_in_boxes(frame, upstream.get("_rect_points")),
    }
