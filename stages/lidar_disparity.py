"""Stage: LiDAR points to a sparse disparity map of the left image, stored as KITTI stores it.

Each velodyne point goes to rect coordinates (R0_rect @ Tr_velo_to_cam), is projected with P2 and
P3, and its disparity is u_left - u_right of the two projections. A point is kept when it lies in
front of the camera and its rounded pixel (nearest integer; pixel centres at integer coordinates;
bounds checked after rounding) is inside the image. Where several points land on one pixel the
nearest (largest disparity) wins, deterministically.

Speed: about four fifths of a KITTI scan lie behind or beside the camera. A pre-filter keeps only
the points whose P2 projection falls within the image grown by PREFILTER_MARGIN_PX, as linear
inequalities in the homogeneous coordinates (no division), and only those are projected (by
Calibration.project_rect_to_uvd, as before); all of it is float64, so the map is the one of
projecting every point. The nearest point of
a pixel is a maximum of KITTI PNG values (round(256 d) is monotone in d), taken with
np.maximum.at rather than a sort.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from pipeline.config import LidarConfig, PipelineConfig
from pipeline.geometry.calibration import Calibration, apply_affine
from pipeline.io.frame import Frame
from pipeline.io.png import (
    disparity_to_png_values,
    encode_uint16_png,
    png_values_to_disparity,
    storable_disparity,
)


@dataclass(frozen=True, eq=False)
class SparseDisparity:
    """The sparse disparity of one frame and where its points came from."""

    stored: np.ndarray  # (H, W) uint16, round(256 d) as in the PNG, 0 = no measurement
    num_in_image: int  # points in front of the camera whose rounded pixel lies in the image
    num_unstorable: int  # of those, points whose disparity a uint16 PNG cannot hold
    num_bleeding_removed: int  # pixels dropped by the bleeding filter (0 when it is off)

    @property
    def disparity(self) -> np.ndarray:
        """(H, W) float32 px, 0 = no measurement, exactly the values the PNG holds."""
        return png_values_to_disparity(self.stored)


#: Pixels the pre-filter's image is grown by on every side. Its inequalities are exact up to
#: float64 rounding (about 1e-13 px); the margin only makes "never drops a point the projection
#: keeps" independent of that rounding.
PREFILTER_MARGIN_PX = 1.0
#: Half a pixel: the rounded pixel u is inside [0, W - 1] when u lies in [-0.5, W - 0.5].
_HALF_PIXEL = 0.5


def image_candidates(
    rect: np.ndarray, calib: Calibration, width: int, height: int, min_depth_m: float
) -> np.ndarray:
    """rect (M, 3) m -> (K,) int64 indices of the points in front (z > min_depth_m) whose P2
    projection lies within the image grown by PREFILTER_MARGIN_PX: a superset of the points
    project_points_to_pixels keeps, about a fifth of a KITTI scan.

    With (a, b, w) = P2 @ [X, 1], u = a / w >= low is tested as a >= low * w (w > 0): one dot
    product per row of P2 and no division. Points with w <= 0 (none in front of a KITTI camera)
    are kept for the exact projection to decide.
    """
    P2 = calib.P2
    low = -_HALF_PIXEL - PREFILTER_MARGIN_PX
    a, w = apply_affine(P2[[0, 2]], rect).T  # one pass over the scan for both rows
    inside_u = (a >= low * w) & (a <= (width - _HALF_PIXEL + PREFILTER_MARGIN_PX) * w)
    index = np.flatnonzero((rect[:, 2] > min_depth_m) & ((w <= 0) | inside_u))
    w = w[index]
    b = apply_affine(P2[1:2], rect[index])[:, 0]
    inside_v = (b >= low * w) & (b <= (height - _HALF_PIXEL + PREFILTER_MARGIN_PX) * w)
    return index[(w <= 0) | inside_v]


def project_points_to_pixels(
    rect: np.ndarray, calib: Calibration, width: int, height: int, min_depth_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """rect (M, 3) m -> flat pixel index (K,) int64 (v * W + u), disparity (K,) float64 px.

    Only points in front of the camera (z > min_depth_m) whose rounded pixel is inside the image,
    projected by Calibration.project_rect_to_uvd (only image_candidates' points are).
    """
    candidates = image_candidates(rect, calib, width, height, min_depth_m)
    uvd = calib.project_rect_to_uvd(rect[candidates])
    u = np.rint(uvd[:, 0]).astype(np.int64)
    v = np.rint(uvd[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return v[inside] * width + u[inside], uvd[inside, 2]


def nearest_per_pixel(flat_index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """flat_index (K,) into a (size,) image, values (K,) uint16 PNG values (0 = none) ->
    (size,) uint16, the largest value landing on each pixel (the nearest point), 0 where none.

    A maximum is independent of the order of the points, ties included.
    """
    stored = np.zeros(size, dtype=np.uint16)
    np.maximum.at(stored, flat_index, values)
    return stored


def bleeding_mask(disparity: np.ndarray, config: LidarConfig) -> np.ndarray:
    """disparity (H, W) float32 px, 0 = none -> (H, W) bool, points likely hidden from the camera.

    The LiDAR sits behind and above camera 0, so at object edges it sees background that the
    camera cannot; such a point shows as a small disparity beside much larger ones. A point is
    flagged when the largest disparity within the window exceeds its own by more than both the
    absolute and the relative gap. True background just beside an edge is flagged too: that is
    the filter's cost, reported by `make bench` and in the README.
    """
    size = 2 * config.bleeding_window_radius_px + 1
    local_max = cv2.dilate(disparity, np.ones((size, size), np.uint8))
    gap = local_max - disparity
    threshold = np.maximum(config.bleeding_min_gap_px, config.bleeding_min_gap_fraction * disparity)
    return (disparity > 0) & (gap > threshold)


def lidar_to_sparse_disparity(
    points_velo: np.ndarray,
    calib: Calibration,
    width: int,
    height: int,
    config: LidarConfig,
    rect: np.ndarray | None = None,
) -> SparseDisparity:
    """points (M, 3+) velodyne m -> the frame's SparseDisparity (see its fields).

    rect: the same points already in rect coordinates (M, 3) m, if the caller has them.
    """
    if rect is None:
        rect = calib.velo_points_to_rect(points_velo)
    flat_index, disparity = project_points_to_pixels(rect, calib, width, height, config.min_depth_m)
    # round(256 d) is monotone in d: the largest stored value is the nearest point's, and points
    # a PNG cannot hold (value 0) never win over one it can.
    values = disparity_to_png_values(disparity)
    stored = nearest_per_pixel(flat_index, values, width * height).reshape(height, width)
    removed = 0
    if config.filter_bleeding:
        bleeding = bleeding_mask(png_values_to_disparity(stored), config)
        removed = int(bleeding.sum())
        stored[bleeding] = 0
    return SparseDisparity(
        stored=stored,
        num_in_image=int(len(flat_index)),
        num_unstorable=int((~storable_disparity(disparity)).sum()),
        num_bleeding_removed=removed,
    )


def run(frame: Frame, config: PipelineConfig, upstream: Mapping[str, Any]) -> dict[str, Any]:
    """Columns disparity_png, num_lidar_in_image, num_lidar_pixels; in memory _disparity (the
    stored map, (H, W) float32 px) and _rect_points (the whole scan in rect, (M, 3) m)."""
    rect = frame.calib.velo_points_to_rect(frame.velodyne)
    sparse = lidar_to_sparse_disparity(
        frame.velodyne, frame.calib, frame.width, frame.height, config.lidar, rect
    )
    return {
        "disparity_png": encode_uint16_png(sparse.stored),
        "num_lidar_in_image": sparse.num_in_image,
        "num_lidar_pixels": int(np.count_nonzero(sparse.stored)),
        "_disparity": sparse.disparity,
        "_rect_points": rect,
    }
