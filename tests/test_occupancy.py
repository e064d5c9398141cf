"""stages.occupancy (occupancy RoIs from sparse disparity); points_in_boxes against matplotlib."""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib.path import Path

from pipeline.config import OccupancyConfig, PipelineConfig
from pipeline.geometry.boxes3d import box_centers, box_corners, points_in_boxes, points_per_box
from pipeline.io.labels import parse_labels
from pipeline.io.png import disparity_to_png_values
from schemas.occupancy import unpack_occupancy
from stages import occupancy, uvd_boxes
from stages.lidar_disparity import lidar_pixels
from tests.test_uvd import (
    REAL_FRAMES,
    label_line,
    lidar_disparity,
    make_frame,
    real_frame,
    simple_calibration,
)

#: A point this close to a box face may fall either way, m.
FACE_TOLERANCE_M = 1e-6


def hand_made_case() -> tuple:
    """A 40 x 30 px frame with three labelled objects whose (u, v, d) boxes are set by hand (the
    third out of the volume), and a disparity map with six known pixels -> (frame, upstream)."""
    lines = [label_line(kind, (1, 1.5, 10)) for kind in ("Car", "Van", "Car")]
    labels = parse_labels("\n".join(lines))
    frame = make_frame(simple_calibration(), labels, width=40, height=30)
    disparity = np.zeros((30, 40), np.float32)
    for u, v, d in ((12, 7, 6.25), (13, 7, 6.75), (26, 20, 13.0), (10, 4, 5.0), (15, 10, 20.0),
                    (30, 10, 6.0)):  # fmt: skip
        disparity[v, u] = d  # row v, column u
    upstream = {
        "_lidar_pixels": lidar_pixels(disparity),
        # Object 0: u 10..26, v 4..20, d 5..13: cells 1 px in u and v, 0.5 px in d.
        # Object 1: u 0..32, v 0..16, d 0.5..40.5: cells 2 px in u, 1 px in v, 2.5 px in d.
        "objects.uvd_min": np.array([[10, 4, 5.0], [0, 0, 0.5], [0, 0, 1.0]]),
        "objects.uvd_max": np.array([[26, 20, 13.0], [32, 16, 40.5], [39, 29, 2.0]]),
        "objects.in_volume": np.array([True, True, False]),
    }
    return frame, upstream


def test_hand_made_points_land_in_expected_cells() -> None:
    frame, upstream = hand_made_case()
    out = occupancy.run(frame, PipelineConfig(), upstream)
    resolution = OccupancyConfig().resolution
    grids = [unpack_occupancy(b, resolution) for b in out["objects.occupancy"][:2]]
    # Object 0, cell (d, v, u) = (floor(2 (d - 5)), v - 4, u - 10); (15, 10, 20) has d outside,
    # (30, 10, 6) has u outside; the max face (26, 20, 13) lands in the last cell.
    expected = {(2, 3, 2), (3, 3, 3), (15, 15, 15), (0, 0, 0)}
    assert set(zip(*np.nonzero(grids[0]), strict=True)) == expected
    # Object 1, cell (floor((d - 0.5) / 2.5), v, floor(u / 2)); (26, 20) is below its rows.
    expected = {(2, 7, 6), (1, 4, 5), (7, 10, 7), (2, 10, 15)}
    assert set(zip(*np.nonzero(grids[1]), strict=True)) == expected
    assert out["objects.occupancy_points"].tolist() == [4, 5, 0]
    assert out["objects.occupancy_points"].dtype == np.int32
    assert out["objects.occupancy"][2] is None and out["objects.disparity_roi"][2] is None
    roi = [r.reshape(resolution, resolution) for r in out["objects.disparity_roi"][:2]]
    assert roi[0].dtype == np.float32
    # Object 0's u/v extent holds (12, 7), (13, 7), (26, 20), (10, 4) and (15, 10) at any d.
    assert {(v, u): roi[0][v, u] for v, u in zip(*np.nonzero(roi[0]), strict=True)} == {
        (3, 2): 6.25, (3, 3): 6.75, (15, 15): 13.0, (0, 0): 5.0, (6, 5): 20.0}  # fmt: skip
    # Object 1: (12, 7) and (13, 7) share cell (7, 6): their mean.
    assert roi[1][7, 6] == pytest.approx(6.5)
    assert np.count_nonzero(roi[1]) == 4


def test_packbits_round_trip() -> None:
    resolution = OccupancyConfig().resolution
    grid = np.random.default_rng(3).random((resolution,) * 3) < 0.2
    packed = np.packbits(grid).tobytes()
    assert len(packed) == resolution**3 // 8
    np.testing.assert_array_equal(unpack_occupancy(packed, resolution), grid)


def test_lidar_pixels_of_a_map_and_of_its_png_values() -> None:
    frame, upstream = hand_made_case()
    pixels = upstream["_lidar_pixels"]
    assert pixels.tolist() == [[10, 4, 5.0], [12, 7, 6.25], [13, 7, 6.75], [15, 10, 20.0],
                               [30, 10, 6.0], [26, 20, 13.0]]  # fmt: skip
    disparity = np.zeros((30, 40), np.float32)
    disparity[pixels[:, 1].astype(int), pixels[:, 0].astype(int)] = pixels[:, 2]
    np.testing.assert_array_equal(lidar_pixels(disparity_to_png_values(disparity)), pixels)


def test_bad_lidar_pixels_input() -> None:
    frame, upstream = hand_made_case()
    pixels = upstream["_lidar_pixels"]
    with pytest.raises(ValueError, match="_lidar_pixels"):
        occupancy.run(frame, PipelineConfig(), {k: v for k, v in upstream.items() if k[0] != "_"})
    bad = {"shape": (pixels[:, :2], r"\(6, 2\)"), "outside": (pixels + [10, 0, 0], "40 x 30"),
           "order": (pixels[::-1], "sorted by v")}  # fmt: skip
    for given, message in bad.values():
        with pytest.raises(ValueError, match=message):
            occupancy.run(frame, PipelineConfig(), {**upstream, "_lidar_pixels": given})


@pytest.mark.parametrize("frame_id", list(REAL_FRAMES))
def test_real_frames_counts(frame_id: str) -> None:
    frame = real_frame(frame_id)
    config = PipelineConfig()
    upstream = uvd_boxes.run(frame, config, {})
    disparity = lidar_disparity(frame)
    out = occupancy.run(frame, config, {**upstream, "_lidar_pixels": lidar_pixels(disparity)})
    v, u = np.nonzero(disparity)
    pixels = np.stack([u, v, disparity[v, u]], axis=1)
    for n in range(len(frame.labels)):
        packed = out["objects.occupancy"][n]
        if not upstream["objects.in_volume"][n]:
            assert packed is None and out["objects.occupancy_points"][n] == 0
            continue
        low, high = upstream["objects.uvd_min"][n], upstream["objects.uvd_max"][n]
        inside = np.all((pixels >= low) & (pixels <= high), axis=1).sum()
        assert out["objects.occupancy_points"][n] == inside
        cells = unpack_occupancy(packed, config.occupancy.resolution)
        assert 0 < cells.sum() <= inside  # every real object here is hit by the LiDAR
        assert out["objects.disparity_roi"][n].shape == (config.occupancy.resolution**2,)


def test_points_in_boxes_agrees_with_a_footprint_polygon_test() -> None:
    """A KITTI box turns about the vertical axis only, so a point is inside it when its
    bird's-eye (x, z) lies in the box's footprint polygon and its y within [y - h, y]: the
    polygon test is matplotlib's (an implementation of its own), not our box-frame bounds."""
    for frame_id in REAL_FRAMES:
        frame = real_frame(frame_id)
        labels = frame.labels
        rect = frame.calib.velo_points_to_rect(frame.velodyne)
        inside = points_in_boxes(rect, labels.dimensions, labels.location, labels.rotation_y)
        counts = points_per_box(rect, labels.dimensions, labels.location, labels.rotation_y)
        assert counts.tolist() == inside.sum(axis=1).tolist()  # the stage's count, the same test
        centres = box_centers(labels.dimensions, labels.location)
        corners = box_corners(labels.dimensions, labels.location, labels.rotation_y)
        for n, kind in enumerate(labels.type):
            if kind == "DontCare":
                continue
            h, w, length = labels.dimensions[n]
            bottom_y = labels.location[n, 1]
            footprint = Path(corners[n, :4][:, [0, 2]])  # the bottom face's corners, (x, z)
            theirs = footprint.contains_points(rect[:, [0, 2]]) & (
                (rect[:, 1] <= bottom_y) & (rect[:, 1] >= bottom_y - h)
            )
            c, s = math.cos(labels.rotation_y[n]), math.sin(labels.rotation_y[n])
            rotation = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # object frame -> rect
            extent = np.array([length, h, w])  # along the object's x, y, z
            differ = np.flatnonzero(theirs != inside[n])
            local = (rect[differ] - centres[n]) @ rotation  # R^T (p - centre)
            to_face = np.abs(np.abs(local) - extent / 2).min(axis=1)
            assert np.all(to_face <= FACE_TOLERANCE_M), (frame_id, n, to_face)
            assert inside[n].sum() > 0
