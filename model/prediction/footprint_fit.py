"""A detection's yaw and ground position fitted to the 3D points its estimated disparity shows.

Why: the header's yaw comes from the RoI's shape (network.header), which cannot tell a car seen
from behind at an angle from one seen side on when their boxes have the same width; their
visible surfaces can. Every pixel of the detection's 2D box with a disparity is a rect point
(Calibration.uvd_to_rect); those within the car's height are its visible surface or what lies
beyond it. For each candidate yaw the footprint of the header's size (w, l) is placed with its
camera-facing faces on the points near the car (robust quantiles along its two axes), and each
pixel's ray is cast against it in the bird's-eye view: the yaw is chosen whose footprint
predicts the disparities best, a render-and-compare fit. Compared in disparity, where the
estimate's error does not grow with depth: a pixel the footprint covers costs its disparity
error (truncated), a car pixel the footprint misses costs the truncation, a background pixel
it misses costs nothing. So a footprint that leaves visible car surface unexplained, or stands
where the disparity shows free space, loses. The box keeps its size and height; its centre
moves to where the faces put it.

Frames: points and centres in rect metres, x right, z forward (y, down, is kept); yaw is KITTI's
rotation_y (a box's length along its own x, model docstring of pipeline.geometry.boxes3d).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.prediction.object_depth import inner_boxes
from pipeline.geometry.boxes3d import box_corners, clip_boxes_2d, projected_boxes_2d
from pipeline.geometry.calibration import Calibration
from pipeline.io.png import MIN_STORABLE_DISPARITY

#: Candidate yaws over [0, pi): a footprint turned by pi is the same rectangle.
YAW_STEPS = 36
#: Centre candidates around each yaw's face-placed centre, along both of its axes (m): stray
#: points move the faces, and the fit tells which placement explains the pixels.
CENTRE_OFFSETS_M = (-1.0, -0.5, 0.0, 0.5, 1.0)
#: Refinements around the coarse grid's best, each around the last one's best: (yaw half-range
#: rad, yaws, centre offset half-range m, offsets along each axis). One, spanning a coarse step
#: each way at 0.6 degrees and 2.5 cm: the truncated cost is not smooth, and on the recipe's
#: val frames this one grid placed more cars within IoU 0.7 than two nested ones of a third of
#: its cost (docs/results.md).
REFINEMENTS = ((np.pi / 72, 9, 0.25, 21),)
#: Share of the car's points below / above which a face is placed (robust to stray pixels).
FACE_QUANTILE = 0.02
#: A pixel's disparity error counts at most this much (px): outliers cost a constant. Tuned on the
#: recipe's training frames (docs/results.md): 1 px saturates on the estimate's errors, 3-6 px
#: alike.
DISPARITY_TRUNCATION_PX = 4.0
#: A covered pixel whose disparity is nearer than the footprint's (an occluder in front)
#: costs this share of the truncation: it neither confirms nor refutes the footprint.
OCCLUSION_COST = 0.5
#: Points this close to the box's bottom face are taken for road (m).
GROUND_MARGIN_M = 0.25
#: Points within the footprint's half diagonal plus this of its centre are taken for the car (m).
RADIUS_MARGIN_M = 1.0
#: Fewer car points than this and the header's yaw and centre are kept.
MIN_POINTS = 30
#: At most this many pixels a detection are fitted (an even subsample beyond).
MAX_POINTS = 1000


@dataclass(frozen=True)
class FootprintFit:
    """The best footprint for one detection's points."""

    rotation_y: float  # rad, in [0, pi)
    centre_xz: np.ndarray  # (2,) rect m, the footprint's centre (x, z)


def turned_box_range(
    calib: Calibration,
    location: np.ndarray,
    size: np.ndarray,
    rotation_y: float,
    width: int,
    height: int,
) -> np.ndarray:
    """location (3,) rect m bottom-face centre, size (3,) m (h, w, l), rotation_y rad (the box
    wholly in front) -> (4,) int64 pixel range [c1, r1, c2, r2) of the union of the box's 2D box
    at rotation_y and at a quarter turn from it: the car's pixels whichever of the two yaws that
    look alike in a box is the right one."""
    yaws = np.array([rotation_y, rotation_y + np.pi / 2])
    corners = box_corners(np.repeat(size[None], 2, 0), np.repeat(location[None], 2, 0), yaws)
    corners = corners.reshape(1, 16, 3)
    if corners[..., 2].min() <= 0:
        corners = corners[:, :8]
    box = clip_boxes_2d(projected_boxes_2d(calib, corners), width, height)
    return inner_boxes(box, 1.0, width, height)[0]


def upright_square_box(
    calib: Calibration,
    location: np.ndarray,
    size: np.ndarray,
    margin: float,
    width: int,
    height: int,
) -> np.ndarray | None:
    """location (3,) rect m bottom-face centre, size (3,) m (h, w, l), margin m, image width and
    height px -> (4,) int64 pixel range [c1, r1, c2, r2) of the upright square of side the
    footprint's diagonal plus 2 margin about the box's centre (it holds the footprint at any
    yaw), or None where that square is not wholly in front of the camera."""
    side = np.hypot(size[1], size[2]) + 2 * margin
    square = np.array([[size[0] + GROUND_MARGIN_M, side, side]])
    corners = box_corners(square, location[None], np.zeros(1))
    if corners[..., 2].min() <= 0:
        return None
    box = clip_boxes_2d(projected_boxes_2d(calib, corners), width, height)
    return inner_boxes(box, 1.0, width, height)[0]


def pixel_points(
    disparity: np.ndarray, pixel_range: np.ndarray, calib: Calibration
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """disparity (H, W) px (0 = none), pixel_range (4,) int [c1, r1, c2, r2) -> the range's
    pixels with a disparity a KITTI PNG can store (an even subsample of MAX_POINTS beyond):
    (P, 3) float64 rect m, (P, 3) float64 (u, v, d) px (pixel centres at integer u, v). Smaller
    positive estimates (an untrained network's) would put P2's and P3's rays parallel."""
    c1, r1, c2, r2 = (int(v) for v in pixel_range)
    values = disparity[r1:r2, c1:c2]
    rows, cols = np.nonzero(values >= MIN_STORABLE_DISPARITY)
    if rows.size > MAX_POINTS:
        keep = np.linspace(0, rows.size - 1, MAX_POINTS).astype(np.int64)
        rows, cols = rows[keep], cols[keep]
    if not rows.size:
        return np.zeros((0, 3)), np.zeros((0, 3))
    uvd = np.stack([cols + c1, rows + r1, values[rows, cols]], axis=1).astype(np.float64)
    return calib.uvd_to_rect(uvd), uvd


def car_points(
    points: np.ndarray,
    uvd: np.ndarray,
    car_range: np.ndarray,
    location: np.ndarray,
    size: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """points (P, 3) rect m and (u, v, d) px of pixels, car_range (4,) int [c1, r1, c2, r2) the
    image range a footprint at any yaw covers, location (3,) rect m bottom-face centre, size
    (3,) m (h, w, l) -> (P,) bool within the box's height above the road margin, and (P,) bool
    of those also in car_range and near the centre in the bird's-eye view: taken for the car
    (the others are what lies around or beyond it)."""
    height, width, length = size
    y = points[:, 1]
    in_height = (y < location[1] - GROUND_MARGIN_M) & (y > location[1] - height - GROUND_MARGIN_M)
    radius = np.hypot(width, length) / 2 + RADIUS_MARGIN_M
    near = np.hypot(points[:, 0] - location[0], points[:, 2] - location[2]) < radius
    u, v = uvd[:, 0], uvd[:, 1]
    inside = (u >= car_range[0]) & (u < car_range[2]) & (v >= car_range[1]) & (v < car_range[3])
    return in_height, in_height & near & inside


def _near_face(values: np.ndarray, half: float) -> np.ndarray:
    """values (K, Q) the car points' coordinates along one footprint axis (the camera at 0),
    half m of that side -> (K,) the footprint centre along the axis, its camera-facing face on
    the points."""
    low, middle, high = np.quantile(values, [FACE_QUANTILE, 0.5, 1 - FACE_QUANTILE], axis=1)
    return np.where(middle > 0, low + half, high - half)


def _ray_entry(
    origin: np.ndarray, direction: np.ndarray, half: float
) -> tuple[np.ndarray, np.ndarray]:
    """Along one footprint axis: ray origins (K, 1) and unit directions (K, P), half m -> the
    ray parameters (K, P) m where each ray enters and leaves the slab |coordinate| <= half."""
    with np.errstate(divide="ignore", invalid="ignore"):
        first = (-half - origin) / direction
        second = (half - origin) / direction
    return np.minimum(first, second), np.maximum(first, second)


def _placement_costs(
    points_xz: np.ndarray,
    disparity: np.ndarray,
    is_car: np.ndarray,
    size_wl: tuple[float, float],
    yaws: np.ndarray,
    offsets: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points_xz (P, 2) rect m and disparities (P,) px, is_car (P,) bool, footprint (width,
    length) m, yaws (K,) rad, offsets (O, 2) m along / across each yaw's face-placed centre ->
    cost (K, O) mean truncated disparity error px, and the placements' centres along (K, O) and
    across (K, O) m in each yaw's box frame."""
    width, length = size_wl
    cos, sin = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x, z = points_xz[None, :, 0], points_xz[None, :, 1]
    along = cos * x - sin * z  # (K, P) the box frame's x (length), rotate_y's inverse
    across = sin * x + cos * z  # (K, P) its z (width)
    centre_along = _near_face(along[:, is_car], length / 2)[:, None] + offsets[:, 0]  # (K, O)
    centre_across = _near_face(across[:, is_car], width / 2)[:, None] + offsets[:, 1]
    # Each pixel's ray from the camera (rect origin) through its point, in the box's frame.
    distance = np.hypot(points_xz[:, 0], points_xz[:, 1])
    direction_a, direction_b = (along / distance)[:, None], (across / distance)[:, None]
    enter_a, leave_a = _ray_entry(-centre_along[..., None], direction_a, length / 2)
    enter_b, leave_b = _ray_entry(-centre_across[..., None], direction_b, width / 2)
    enter, leave = np.maximum(enter_a, enter_b), np.minimum(leave_a, leave_b)  # (K, O, P)
    hit = (enter <= leave) & (enter > 0)  # NaN (a ray along a face) compares False: a miss
    with np.errstate(divide="ignore", invalid="ignore"):
        predicted = disparity * distance / enter  # disparity scales as 1 / range along a ray
    covered = np.minimum(np.abs(disparity - predicted), DISPARITY_TRUNCATION_PX)
    occluded = disparity > predicted + DISPARITY_TRUNCATION_PX  # something nearer hides it
    covered = np.where(occluded, OCCLUSION_COST * DISPARITY_TRUNCATION_PX, covered)
    error = np.where(hit, covered, np.where(is_car, DISPARITY_TRUNCATION_PX, 0.0))
    return error.mean(axis=2), centre_along, centre_across


def _offset_grid(values: np.ndarray) -> np.ndarray:
    """values (n,) m -> (n * n, 2) every (along, across) pair of them."""
    along, across = np.meshgrid(values, values, indexing="ij")
    return np.stack([along.ravel(), across.ravel()], axis=1)


def fit_footprint(
    points_xz: np.ndarray,
    disparity: np.ndarray,
    is_car: np.ndarray,
    width: float,
    length: float,
) -> FootprintFit:
    """points_xz (P, 2) rect m and disparities (P,) px of one detection's pixels, is_car (P,)
    bool (at least one), footprint width and length m -> the FootprintFit: the best of YAW_STEPS
    yaws in [0, pi) and CENTRE_OFFSETS_M around each yaw's face-placed centre, then refined
    around it by REFINEMENTS (the coarse grid alone leaves the centre up to a quarter of its
    0.5 m steps off, which costs IoU 0.7)."""
    coarse_yaws = np.arange(YAW_STEPS) * (np.pi / YAW_STEPS)
    coarse_offsets = _offset_grid(np.asarray(CENTRE_OFFSETS_M))
    args = (points_xz, disparity, is_car, (width, length))
    yaws, offsets = coarse_yaws, coarse_offsets
    cost, centre_along, centre_across = _placement_costs(*args, yaws, offsets)
    k, o = np.unravel_index(int(np.argmin(cost)), cost.shape)
    for yaw_range, yaw_count, offset_range, offset_count in REFINEMENTS:
        yaws = yaws[k] + np.linspace(-yaw_range, yaw_range, yaw_count)
        offsets = offsets[o] + _offset_grid(np.linspace(-offset_range, offset_range, offset_count))
        cost, centre_along, centre_across = _placement_costs(*args, yaws, offsets)
        k, o = np.unravel_index(int(np.argmin(cost)), cost.shape)
    c, s = np.cos(yaws[k]), np.sin(yaws[k])
    a, b = centre_along[k, o], centre_across[k, o]
    centre = np.array([c * a + s * b, c * b - s * a])  # rotate_y back to rect
    return FootprintFit(float(np.mod(yaws[k], np.pi)), centre)


def fit_box(
    disparity: np.ndarray,
    calib: Calibration,
    location: np.ndarray,
    size: np.ndarray,
    rotation_y: float,
) -> FootprintFit | None:
    """Estimated disparity (H, W) px, a box wholly in front of the camera (location (3,) rect m
    bottom-face centre, size (3,) m (h, w, l), rotation_y rad) -> its FootprintFit, or None
    where its pixels hold fewer than MIN_POINTS car points."""
    height, width = disparity.shape
    search = upright_square_box(calib, location, size, RADIUS_MARGIN_M, width, height)
    if search is None:
        return None
    car_range = turned_box_range(calib, location, size, rotation_y, width, height)
    points, uvd = pixel_points(disparity, search, calib)
    in_height, is_car = car_points(points, uvd, car_range, location, size)
    if is_car.sum() < MIN_POINTS:
        return None
    xz = points[in_height][:, [0, 2]]
    return fit_footprint(xz, uvd[in_height, 2], is_car[in_height], size[1], size[2])
