"""KITTI 3D boxes in rect coordinates: corners, centres, yaw and alpha, points inside, 2D boxes.

KITTI's conventions, written once here:
- location (x, y, z) is the centre of the box's bottom face in rect coordinates (y points down);
  the box spans [y - h, y] vertically, so its 3D centre is (x, y - h/2, z) (box_centers, and its
  inverse bottom_centers).
- dimensions are (h, w, l); at rotation_y = 0 the length l lies along +x and the width w along z.
- rotation_y is the heading about the rect y axis, wrapped to [-pi, pi); a box's own frame turns
  into rect by R(rotation_y) = [[c, 0, s], [0, 1, 0], [-s, 0, c]] (rotate_y).
- alpha = rotation_y - atan2(x, z) is the observation angle, wrapped to [-pi, pi).
- a label's 2D box (x1, y1, x2, y2) px is the bounding box of the 8 corners projected with P2
  (projected_boxes_2d), clipped to the image's pixel centres [0, W - 1] x [0, H - 1]
  (clip_boxes_2d).

Corner order (8 corners, index: object-frame sign of (x, y, z) with y in {0 = bottom, -h = top}):
0 (+l/2, 0, +w/2), 1 (+l/2, 0, -w/2), 2 (-l/2, 0, -w/2), 3 (-l/2, 0, +w/2), then 4..7 the same
on the top face (y = -h), as in the KITTI devkit.
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry.calibration import Calibration, project

_CORNER_X = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64) / 2  # times l
_CORNER_Y = np.array([0, 0, 0, 0, -1, -1, -1, -1], dtype=np.float64)  # times h
_CORNER_Z = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64) / 2  # times w
#: The 12 edges of a box as pairs of corner indices, in the corner order above.
BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
             (0, 4), (1, 5), (2, 6), (3, 7))  # fmt: skip
#: The bottom face's corners, closed: a box's footprint as a polyline.
FOOTPRINT_CORNERS = (0, 1, 2, 3, 0)
#: Slack of the coarse float32 pre-test, m: far above float32 rounding at KITTI ranges.
_COARSE_MARGIN_M = 0.01


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """angle (...) rad -> (...) float64 rad in [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def alpha_from_rotation_y(rotation_y: np.ndarray, location: np.ndarray) -> np.ndarray:
    """rotation_y (N,) rad, location (N, 3) rect m -> alpha (N,) rad, the observation angle."""
    location = np.asarray(location, dtype=np.float64)
    return wrap_angle(rotation_y - np.arctan2(location[..., 0], location[..., 2]))


def _shift_y_by_half_height(points: np.ndarray, dimensions: np.ndarray, sign: float) -> np.ndarray:
    """points (..., 3) rect m, dimensions (..., 3) (h, w, l) m -> (..., 3) float64 points moved
    by sign * h/2 along rect y (a copy)."""
    moved = np.array(points, dtype=np.float64, copy=True)
    moved[..., 1] += sign * (np.asarray(dimensions, dtype=np.float64)[..., 0] / 2)
    return moved


def box_centers(dimensions: np.ndarray, location: np.ndarray) -> np.ndarray:
    """dimensions (N, 3) (h, w, l) m, location (N, 3) bottom-face centres rect m -> (N, 3)
    float64 3D centres rect m, (x, y - h/2, z). The inverse of bottom_centers."""
    return _shift_y_by_half_height(location, dimensions, -1.0)


def bottom_centers(dimensions: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """dimensions (N, 3) (h, w, l) m, centers (N, 3) 3D centres rect m -> (N, 3) float64
    bottom-face centres rect m (KITTI's location), (x, y + h/2, z). The inverse of box_centers."""
    return _shift_y_by_half_height(centers, dimensions, 1.0)


def rotate_y(
    vectors: np.ndarray, rotation_y: np.ndarray | float, inverse: bool = False
) -> np.ndarray:
    """vectors (..., 3) m, rotation_y (...) rad (broadcast against vectors[..., 0]) -> (..., 3)
    float64: R(rotation_y) v, a box's frame to rect; with inverse, R(rotation_y)^T v, rect to the
    box's frame. R(a) = [[cos a, 0, sin a], [0, 1, 0], [-sin a, 0, cos a]] (module docstring)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    c, s = np.cos(rotation_y), np.sin(rotation_y)
    if inverse:
        s = -s
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return np.stack([c * x + s * z, y, c * z - s * x], axis=-1)


def box_corners(dimensions: np.ndarray, location: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """dimensions (N, 3) (h, w, l) m, location (N, 3) rect m, rotation_y (N,) rad
    -> (N, 8, 3) float64 corners in rect m, in the order given in the module docstring."""
    dimensions = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3)
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    rotation_y = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    h, w, length = dimensions[:, 0:1], dimensions[:, 1:2], dimensions[:, 2:3]
    local = np.stack([length * _CORNER_X, h * _CORNER_Y, w * _CORNER_Z], axis=-1)  # (N, 8, 3)
    return rotate_y(local, rotation_y[:, None]) + location[:, None, :]


def to_box_frame(points: np.ndarray, origin: np.ndarray, rotation_y: float) -> np.ndarray:
    """points (M, 3) rect m -> (M, 3) float64 m in a box's own frame, R(rotation_y)^T (p - origin):
    x along the length, y down, z along the width (the inverse of box_corners' rotation)."""
    return rotate_y(np.asarray(points, dtype=np.float64) - origin, rotation_y, inverse=True)


def points_in_boxes(
    points: np.ndarray, dimensions: np.ndarray, location: np.ndarray, rotation_y: np.ndarray
) -> np.ndarray:
    """points (M, 3) rect m; boxes as in box_corners -> (N, M) bool, point inside box (closed).

    Points are turned into each box's own frame (x along l, y down from the bottom face, z along
    w), where the box is the axis-aligned [-l/2, l/2] x [-h, 0] x [-w/2, w/2]. A loop over boxes
    (a frame has tens) with a cheap bird's-eye radius test first keeps this linear in M.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    hits = _points_in_each_box(points, dimensions, location, rotation_y)
    inside = np.zeros((len(hits), len(points)), dtype=bool)
    for n, indices in enumerate(hits):
        inside[n, indices] = True
    return inside


def points_per_box(
    points: np.ndarray, dimensions: np.ndarray, location: np.ndarray, rotation_y: np.ndarray
) -> np.ndarray:
    """points (M, 3) rect m; boxes as in box_corners -> (N,) int64 points inside each box
    (closed), as points_in_boxes finds them, without its (N, M) mask (summing it cost 0.3 ms of
    a 127,000-point scan)."""
    hits = _points_in_each_box(points, dimensions, location, rotation_y)
    return np.array([len(indices) for indices in hits], dtype=np.int64)


def _points_in_each_box(
    points: np.ndarray, dimensions: np.ndarray, location: np.ndarray, rotation_y: np.ndarray
) -> list[np.ndarray]:
    """points (M, 3) rect m; boxes as in box_corners -> for each box, (k,) int64 indices of the
    points inside it (closed)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    dimensions = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3)
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    rotation_y = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    # A float32 copy of x and z makes the coarse bird's-eye test cheap; the exact test is float64.
    # The z band is tested on the whole scan and x only on the band's points: a box's band holds a
    # small part of the scan, so this costs half of testing both on every point.
    coarse_x, coarse_z = points[:, 0].astype(np.float32), points[:, 2].astype(np.float32)
    hits = []
    for (h, w, length), origin, yaw in zip(dimensions, location, rotation_y, strict=True):
        radius = np.float32(np.hypot(length, w) / 2 + _COARSE_MARGIN_M)
        band = np.flatnonzero(np.abs(coarse_z - np.float32(origin[2])) <= radius)
        near = band[np.abs(coarse_x[band] - np.float32(origin[0])) <= radius]
        local = to_box_frame(points[near], origin, yaw)
        hit = (
            (np.abs(local[:, 0]) <= length / 2)
            & (local[:, 1] <= 0)
            & (local[:, 1] >= -h)
            & (np.abs(local[:, 2]) <= w / 2)
        )
        hits.append(near[hit])
    return hits


def projected_boxes_2d(calib: Calibration, corners: np.ndarray) -> np.ndarray:
    """corners (..., 8, 3) rect m, all in front of the camera (z > 0) -> (..., 4) float64
    (x1, y1, x2, y2) px in image 2: the bounds of the corners projected with P2, unclipped."""
    u, v, _ = project(calib.P2, np.asarray(corners, dtype=np.float64))
    return np.stack([u.min(axis=-1), v.min(axis=-1), u.max(axis=-1), v.max(axis=-1)], axis=-1)


def clip_boxes_2d(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """boxes (..., 4) (x1, y1, x2, y2) px -> (..., 4) float64 clipped to a width x height image,
    [0, W - 1] x [0, H - 1] px (pixel centres at integer coordinates), as in KITTI's labels."""
    limits = np.array([width - 1, height - 1, width - 1, height - 1], dtype=np.float64)
    return np.clip(np.asarray(boxes, dtype=np.float64), 0.0, limits)
