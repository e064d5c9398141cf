"""Object depth from the disparity inside each detection's box (model.object_depth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from model.config import TINY
from model.object_depth import (
    centre_disparity,
    footprint_depth_extent,
    inner_boxes,
    surface_disparity,
)
from model.predict import Detections, with_surface_depth
from pipeline.io.png import decode_disparity_png
from pipeline.io.rows import calibration_from_row, labels_from_objects


def test_inner_boxes_are_central_and_clipped() -> None:
    boxes = np.array([[10.0, 20.0, 30.0, 60.0], [-30.0, 0.0, 20.0, 9.0], [200.0, 0, 300.0, 5.0]])
    ranges = inner_boxes(boxes, 0.5, width=100, height=50)
    np.testing.assert_array_equal(ranges[0], [15, 30, 25, 50])
    assert ranges[1, 0] == 0 and ranges[1, 2] == 8  # clipped at the left edge
    assert ranges[2, 0] == ranges[2, 2] == 100  # outside the image: empty


def test_surface_disparity_is_the_median_of_measured_pixels() -> None:
    disparity = np.zeros((40, 60), np.float32)
    disparity[10:30, 10:50] = 12.0
    disparity[10:30, 10:20] = 3.0  # a quarter of the box: background, outvoted
    ranges = np.array([[10, 10, 50, 30], [0, 0, 5, 5]])
    surface = surface_disparity(disparity, ranges)
    assert surface[0] == 12.0
    assert np.isnan(surface[1])  # no measurement in the range


def test_centre_disparity_moves_the_surface_back_by_the_footprint_share(
    synthetic_shards: Path,
) -> None:
    row = pq.read_table(next((synthetic_shards / "val").glob("*.parquet"))).to_pylist()[0]
    calib = calibration_from_row(row)
    fb = calib.fu * calib.baseline
    size = np.array([[1.5, 1.6, 3.9], [1.5, 1.6, 3.9]])
    yaw = np.array([np.pi / 2, 0.0])  # seen from behind (l along z), side on (w along z)
    np.testing.assert_allclose(footprint_depth_extent(size, yaw), [3.9, 1.6])
    surface_depth = np.array([10.0, 20.0])
    centre = centre_disparity(fb / surface_depth, size, yaw, calib, 0.5)
    np.testing.assert_allclose(fb / centre, [10.0 + 1.95, 20.0 + 0.8])
    assert np.isnan(centre_disparity(np.array([np.nan]), size[:1], yaw[:1], calib, 0.5)[0])


def test_surface_depth_recovers_a_car_placed_a_level_off(synthetic_shards: Path) -> None:
    """A labelled car of a real synthetic frame, its header centre moved one volume level (4 px)
    in d, is put back near its true depth by the frame's exact dense disparity."""
    table = pq.read_table(next((synthetic_shards / "val").glob("*.parquet"))).to_pylist()
    cases = []
    for row in table:
        calib = calibration_from_row(row)
        objects = labels_from_objects(row["objects"])
        disparity = decode_disparity_png(row["disparity_dense_png"])
        for n, obj in enumerate(row["objects"]):
            if obj["type"] != "Car" or not obj["in_volume"] or obj["occluded"] > 0:
                continue
            centre = np.array([obj["uvd_center"]])
            true_depth = calib.uvd_to_rect(centre)[0, 2]
            moved = centre + [0.0, 0.0, 4.0]
            detections = Detections(moved, objects.dimensions[n : n + 1],
                                    objects.rotation_y[n : n + 1], np.array([0.9]))  # fmt: skip
            refined = with_surface_depth(detections, disparity, calib, TINY.network)
            depth = calib.uvd_to_rect(refined.center_uvd)[0, 2]
            moved_depth = calib.uvd_to_rect(moved)[0, 2]
            np.testing.assert_allclose(refined.center_uvd[0, :2], centre[0, :2])  # same ray
            cases.append((abs(moved_depth - true_depth), abs(depth - true_depth)))
            empty = with_surface_depth(detections, np.zeros_like(disparity), calib, TINY.network)
            np.testing.assert_array_equal(empty.center_uvd, moved)  # nothing measured: kept
    assert cases, "the synthetic val frames hold unoccluded cars"
    before, after = np.array(cases).T
    assert np.median(after) < 0.5 * np.median(before), (before, after)
    assert np.median(after) < 1.0, after
