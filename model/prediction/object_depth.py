"""Object depth from the estimated disparity: each detection moved along its ray to the depth
its own pixels show.

Why: the header places a car from its RoI, and a proposal one disparity level off in d (4 px, a
quarter of a far car's disparity) moves the car by metres, which the header does not correct
(measured, docs/results.md). The disparity network's estimate inside the
car's 2D box is a direct measure of its depth: the median over the inner part of the box
(NetworkConfig.surface_inner_fraction of its width and height, so that road and background at
the box's edges count little) is the depth z_s of the visible surface. The box's centre lies
behind that surface by a share (NetworkConfig.surface_to_centre) of the footprint's extent along
z, |l sin(rotation_y)| + |w cos(rotation_y)| m; the detection keeps its (u, v) and takes the
disparity of z_c = z_s + surface_to_centre * extent. Detections whose inner box holds no
disparity keep the header's.
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry.calibration import Calibration


def inner_boxes(boxes_2d: np.ndarray, fraction: float, width: int, height: int) -> np.ndarray:
    """boxes_2d (N, 4) px (x1, y1, x2, y2) -> (N, 4) int64 pixel index ranges [c1, r1, c2, r2)
    of their central `fraction` of width and height, clipped to the image, at least one pixel
    where the box meets the image (empty ranges otherwise)."""
    boxes = np.asarray(boxes_2d, dtype=np.float64).reshape(-1, 4)
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2
    half = (boxes[:, 2:] - boxes[:, :2]) * fraction / 2
    low = np.floor(centre - half + 0.5).astype(np.int64)
    high = np.maximum(np.floor(centre + half + 0.5).astype(np.int64), low + 1)
    limit = np.array([width, height])
    return np.concatenate([np.clip(low, 0, limit), np.clip(high, 0, limit)], axis=1)


def surface_disparity(disparity: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """disparity (H, W) px (0 = none), ranges (N, 4) of inner_boxes -> (N,) float64 px median of
    the positive disparities in each range, NaN where it holds none."""
    out = np.full(len(ranges), np.nan)
    for n, (c1, r1, c2, r2) in enumerate(ranges):  # one slice per detection, not per pixel
        values = disparity[r1:r2, c1:c2]
        values = values[values > 0]
        if values.size:
            out[n] = np.median(values)
    return out


def footprint_depth_extent(size: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """size (N, 3) m (h, w, l), rotation_y (N,) rad -> (N,) m extent of the box's footprint along
    rect z."""
    size = np.asarray(size, dtype=np.float64).reshape(-1, 3)
    yaw = np.asarray(rotation_y, dtype=np.float64)
    return np.abs(size[:, 2] * np.sin(yaw)) + np.abs(size[:, 1] * np.cos(yaw))


def centre_disparity(
    surface: np.ndarray,
    size: np.ndarray,
    rotation_y: np.ndarray,
    calib: Calibration,
    surface_to_centre: float,
) -> np.ndarray:
    """surface (N,) px visible-surface disparity (NaN: none), size (N, 3) m, rotation_y (N,) rad
    -> (N,) px disparity of the box centre (module docstring), NaN where surface is."""
    surface = np.asarray(surface, dtype=np.float64)
    valid = np.isfinite(surface) & (surface > 0)
    depth = np.full(len(surface), np.nan)
    depth[valid] = calib.depth_from_disparity(surface[valid])
    centre_depth = depth + surface_to_centre * footprint_depth_extent(size, rotation_y)
    return calib.fu * calib.baseline / centre_depth
