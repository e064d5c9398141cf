"""Stage: LiDAR points to a sparse disparity map of the left image, stored as KITTI stores it.

Each velodyne point goes to rect coordinates (R0_rect @ Tr_velo_to_cam), is projected with P2 and
P3, and its disparity is u_left - u_right of the two projections. A point is kept when it lies in
front of the camera and its rounded pixel (nearest integer; pixel centres at integer coordinates;
bounds checked after rounding) is inside the image. Where several points land on one pixel the
nearest (largest disparity) wins, deterministically.

Speed: one (8, 3) @ (3, N) product gives every point's rect coordinates and its homogeneous P2
and P3 coordinates (Calibration.velo_points_with_projections: P @ R0 @ Tr composed, the devkit's
form), so the scan is read once. About four fifths of a KITTI scan lie behind or beside the
camera: a pre-filter keeps only the points whose P2 projection falls within the image grown by
PREFILTER_MARGIN_PX, as linear inequalities in the homogeneous coordinates (no division), and
only those are divided out; all of it is float64, so the map is the one of projecting every
point. The nearest point of a pixel is a maximum of KITTI PNG values (round(256 d) is monotone
in d), taken with np.maximum.at rather than a sort.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from pipeline.config import LidarConfig, PipelineConfig
from pipeline.geometry.calibration import Calibration, uvd_of_stereo_columns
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
#: The key of the sparse map's pixels (lidar_pixels) that later stages read in upstream.
LIDAR_PIXELS_KEY = "_lidar_pixels"
#: Half a pixel: the rounded pixel u is inside [0, W - 1] when u lies in [-0.5, W - 0.5].
_HALF_PIXEL = 0.5


def image_candidates(
    depth: np.ndarray, image: np.ndarray, width: int, height: int, min_depth_m: float
) -> np.ndarray:
    """depth (M,) rect z m and image (M, 5) (Calibration.velo_points_with_projections) -> (K,)
    int64 indices of the points in front (z > min_depth_m) whose P2 projection lies within the
    image grown by PREFILTER_MARGIN_PX: a superset of the points project_points_to_pixels keeps,
    about a fifth of a KITTI scan.

    With (a, b, w) = P2 @ [X, 1], u = a / w >= low is tested as a >= low * w (w > 0): no
    division. Points with w <= 0 (none in front of a KITTI camera) are kept for the exact
    projection to decide.
    """
    low = -_HALF_PIXEL - PREFILTER_MARGIN_PX
    a, w = image[:, 0], image[:, 2]
    inside_u = (a >= low * w) & (a <= (width - _HALF_PIXEL + PREFILTER_MARGIN_PX) * w)
    index = np.flatnonzero((depth > min_depth_m) & ((w <= 0) | inside_u))
    b, w = image[index, 1], w[index]
    inside_v = (b >= low * w) & (b <= (height - _HALF_PIXEL + PREFILTER_MARGIN_PX) * w)
    return index[(w <= 0) | inside_v]


def project_points_to_pixels(
    depth: np.ndarray, image: np.ndarray, width: int, height: int, min_depth_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """depth (M,) rect z m, image (M, 5) (Calibration.velo_points_with_projections) -> flat
    pixel index (K,) int64 (v * W + u), disparity (K,) float64 px.

    Only points in front of the camera (z > min_depth_m) whose rounded pixel is inside the image;
    only image_candidates' points are divided out.
    """
    candidates = image_candidates(depth, image, width, height, min_depth_m)
    # Column by column: each is contiguous in the (8, N) product, where a gather of (N, 5) rows
    # strides across all five (0.23 against 0.09 ms for a KITTI scan's 18,000 candidates).
    u, v, d = uvd_of_stereo_columns(*(image[:, c][candidates] for c in range(image.shape[1])))
    u = np.rint(u).astype(np.int64)
    v = np.rint(v).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return v[inside] * width + u[inside], d[inside]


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
    the filter's cost, reported by `make bench` and in docs/benchmarks.md.
    """
    size = 2 * config.bleeding_window_radius_px + 1
    local_max = cv2.dilate(disparity, np.ones((size, size), np.uint8))
    gap = local_max - disparity
    threshold = np.maximum(config.bleeding_min_gap_px, config.bleeding_min_gap_fraction * disparity)
    return (disparity > 0) & (gap > threshold)


def lidar_to_sparse_disparity(
    points_velo: np.ndarray, calib: Calibration, width: int, height: int, config: LidarConfig
) -> SparseDisparity:
    """points (M, 3+) velodyne m -> the frame's SparseDisparity (see its fields)."""
    rect, image = calib.velo_points_with_projections(points_velo)
    return sparse_disparity_of_projections(rect[:, 2], image, width, height, config)


def sparse_disparity_of_projections(
    depth: np.ndarray, image: np.ndarray, width: int, height: int, config: LidarConfig
) -> SparseDisparity:
    """depth (M,) rect z m and image (M, 5) of a scan (Calibration.velo_points_with_projections)
    -> its SparseDisparity."""
    flat_index, disparity = project_points_to_pixels(
        depth, image, width, height, config.min_depth_m
    )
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
    """Columns disparity_png, num_lidar_in_image, num_lidar_pixels; in memory _lidar_pixels (the
    stored map's pixels, lidar_pixels) and _rect_points (the whole scan in rect, (M, 3) m)."""
    rect, image = frame.calib.velo_points_with_projections(frame.velodyne)
    sparse = sparse_disparity_of_projections(
        rect[:, 2], image, frame.width, frame.height, config.lidar
    )
    pixels = lidar_pixels(sparse.stored)
    return {
        "disparity_png": encode_uint16_png(sparse.stored),
        "num_lidar_in_image": sparse.num_in_image,
        "num_lidar_pixels": len(pixels),
        LIDAR_PIXELS_KEY: pixels,
        "_rect_points": rect,
    }


def lidar_pixels(disparity: np.ndarray) -> np.ndarray:
    """disparity (H, W) float px or uint16 KITTI PNG values, 0 = none -> (M, 3) float64 (u px,
    v px, d px) of its valid pixels in row-major order (sorted by v, then u), d as the PNG holds
    it (png_values_to_disparity) for PNG values. What the later stages read as _lidar_pixels: the
    map's few percent of valid pixels, found once here rather than by each reader."""
    values = np.asarray(disparity).reshape(-1)
    flat = np.flatnonzero(values > 0)  # a 1D search: several times faster than a 2D np.nonzero
    points = np.empty((len(flat), 3))
    points[:, 1], points[:, 0] = np.divmod(flat, disparity.shape[1])
    found = values[flat]
    points[:, 2] = png_values_to_disparity(found) if found.dtype == np.uint16 else found
    return points
