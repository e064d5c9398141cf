"""Stage: occupancy RoIs, each in-volume object's (u, v, d) box split into R x R x R cells.

The box is the object's unpadded uvd_min .. uvd_max (stages.uvd_boxes), closed on every side.
R = OccupancyConfig.resolution; cells are in axis order (d, v, u); along each axis a value x
falls in cell floor((x - min) / (max - min) * R), the max face in cell R - 1. LiDAR pixels are
upstream["_lidar_pixels"] (stages.lidar_disparity.lidar_pixels: (M, 3) (u, v, d) px of the
sparse map's valid pixels, sorted by v): the pixel in row v, column u is the point (u, v, d)
(pixel centres at integer u, v).

| key                      | type             | per object | meaning                              |
|--------------------------|------------------|------------|--------------------------------------|
| objects.occupancy        | list, bytes      | R^3/8 B    | np.packbits of the C-order (d, v, u) |
|                          |                  |            | (R, R, R) bool grid, a cell set when |
|                          |                  |            | a LiDAR pixel lies in it             |
| objects.occupancy_points | int32 (N,)       | scalar     | LiDAR pixels inside the box          |
| objects.disparity_roi    | list, float32    | (R*R,)     | C-order (v, u) R x R grid over the   |
|                          |                  |            | box's u/v extent: mean disparity px  |
|                          |                  |            | of the pixels in each cell, at any   |
|                          |                  |            | d; 0 where none                      |

Objects not in the volume get None (occupancy), 0 points and None (disparity_roi);
unpack_occupancy inverts the packing.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.config import PipelineConfig
from pipeline.io.frame import Frame
from schemas.occupancy import pack_occupancy
from stages.lidar_disparity import LIDAR_PIXELS_KEY
from stages.uvd_boxes import read_upstream


def run(frame: Frame, config: PipelineConfig, upstream: Mapping[str, Any]) -> dict[str, Any]:
    """The per-object occupancy RoIs of the module docstring."""
    count = len(frame.labels)
    uvd_min, uvd_max, in_volume = read_upstream(upstream, count)
    points = _read_pixels(upstream, frame)
    resolution = config.occupancy.resolution
    occupancy: list[bytes | None] = [None] * count
    rois: list[np.ndarray | None] = [None] * count
    inside_counts = np.zeros(count, dtype=np.int32)
    for n in np.flatnonzero(in_volume):
        near = points[_row_slice(points, uvd_min[n, 1], uvd_max[n, 1])]
        near = near[_in_uv_box(near, uvd_min[n], uvd_max[n])]
        cells, inside_counts[n], rois[n] = object_cells(near, uvd_min[n], uvd_max[n], resolution)
        occupancy[n] = pack_occupancy(cells)
    return {
        "objects.occupancy": occupancy,
        "objects.occupancy_points": inside_counts,
        "objects.disparity_roi": rois,
    }


def object_cells(
    points: np.ndarray, uvd_min: np.ndarray, uvd_max: np.ndarray, resolution: int
) -> tuple[np.ndarray, int, np.ndarray]:
    """points (M, 3) (u, v, d) px inside the box's closed u/v extent, box uvd_min (3,), uvd_max
    (3,) px -> the (R, R, R) bool (d, v, u) occupied cells and the number of points inside the
    box (its d extent too), and the (R*R,) float32 C-order (v, u) mean d px of all the points
    (whatever their d), 0 where none. A point's u and v cells serve both."""
    u_cell, v_cell = (_cell_index(points[:, axis], uvd_min[axis], uvd_max[axis], resolution)
                      for axis in (0, 1))  # fmt: skip
    d = points[:, 2]
    cell = v_cell * resolution + u_cell
    sums = np.bincount(cell, weights=d, minlength=resolution**2)
    counts = np.bincount(cell, minlength=resolution**2)
    roi = np.where(counts > 0, sums / np.maximum(counts, 1), 0.0).astype(np.float32)
    inside = (d >= uvd_min[2]) & (d <= uvd_max[2])
    grid = np.zeros((resolution,) * 3, dtype=bool)
    d_cell = _cell_index(d[inside], uvd_min[2], uvd_max[2], resolution)
    grid[d_cell, v_cell[inside], u_cell[inside]] = True
    return grid, int(inside.sum()), roi


def _cell_index(values: np.ndarray, low: float, high: float, resolution: int) -> np.ndarray:
    """values (M,) in [low, high] px -> (M,) int64 cell in 0 .. R-1 (the high face in the last)."""
    scale = resolution / max(high - low, np.finfo(np.float64).tiny)
    return np.clip(np.floor((values - low) * scale), 0, resolution - 1).astype(np.int64)


def _row_slice(points: np.ndarray, v_min: float, v_max: float) -> slice:
    """points (M, 3) px sorted by v -> the slice of them with v_min <= v <= v_max."""
    v = points[:, 1]
    return slice(int(np.searchsorted(v, v_min, "left")), int(np.searchsorted(v, v_max, "right")))


def _in_uv_box(points: np.ndarray, uvd_min: np.ndarray, uvd_max: np.ndarray) -> np.ndarray:
    """points (M, 3) px, box px -> (M,) bool, inside the box's closed u/v extent."""
    return (
        (points[:, 0] >= uvd_min[0])
        & (points[:, 0] <= uvd_max[0])
        & (points[:, 1] >= uvd_min[1])
        & (points[:, 1] <= uvd_max[1])
    )


def _read_pixels(upstream: Mapping[str, Any], frame: Frame) -> np.ndarray:
    """upstream -> the (M, 3) LiDAR pixels px; ValueError naming a missing or bad list."""
    if LIDAR_PIXELS_KEY not in upstream:
        raise ValueError(f"upstream lacks {LIDAR_PIXELS_KEY!r}: run the LiDAR stage first")
    points = np.asarray(upstream[LIDAR_PIXELS_KEY], dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{LIDAR_PIXELS_KEY} has shape {points.shape}, expected (M, 3)")
    u, v = points[:, 0], points[:, 1]
    if len(points) and not (
        (u.min() >= 0) & (u.max() < frame.width) & (v.min() >= 0) & (v.max() < frame.height)
    ):
        raise ValueError(
            f"{LIDAR_PIXELS_KEY} has pixels outside the {frame.width} x {frame.height} px image"
        )
    if np.any(np.diff(v) < 0):
        raise ValueError(f"{LIDAR_PIXELS_KEY} is not sorted by v (row-major order)")
    return points
