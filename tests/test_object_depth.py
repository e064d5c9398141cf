"""Object depth from the disparity inside each detection's box (model.prediction.object_depth)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from model.config import TINY
from model.prediction.object_depth import (
    centre_disparity,
    footprint_depth_extent,
    inner_boxes,
    surface_disparity,
)
from model.prediction.predict import Detections, with_fitted_footprint, with_surface_depth
from pipeline.geometry.boxes3d import box_centers, wrap_angle
from pipeline.geometry.calibration import Calibration
from pipeline.io.labels import ObjectLabels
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


def _unoccluded_cars(
    paths: list[Path],
) -> Iterator[tuple[Calibration, ObjectLabels, np.ndarray, int, dict]]:
    """(calibration, labels, exact dense disparity, label row, object) of every unoccluded Car
    in the volume of the shard files' frames."""
    for path in paths:
        for row in pq.read_table(path).to_pylist():
            calib = calibration_from_row(row)
            objects = labels_from_objects(row["objects"])
            disparity = decode_disparity_png(row["disparity_dense_png"])
            for n, obj in enumerate(row["objects"]):
                if obj["type"] == "Car" and obj["in_volume"] and obj["occluded"] == 0:
                    yield calib, objects, disparity, n, obj


def test_surface_depth_recovers_a_car_placed_a_level_off(synthetic_shards: Path) -> None:
    """A labelled car of a real synthetic frame, its header centre moved one volume level (4 px)
    in d, is put back near its true depth by the frame's exact dense disparity."""
    first = [next((synthetic_shards / "val").glob("*.parquet"))]
    cases = []
    for calib, objects, disparity, n, obj in _unoccluded_cars(first):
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


def test_footprint_fit_recovers_yaw_and_centre(synthetic_shards: Path) -> None:
    """Unoccluded labelled cars of real synthetic frames, their header yaw turned by a quarter
    turn (a car from behind taken for one side on) and their centre moved 0.6 m, are put back by
    the footprint fitted to the frame's exact dense disparity (model.prediction.footprint_fit),
    to a few cm."""
    yaw_errors, centre_errors, moved_errors = [], [], []
    paths = sorted((synthetic_shards / "val").glob("*.parquet"))
    for calib, objects, disparity, n, _ in _unoccluded_cars(paths):
        box = slice(n, n + 1)
        true_centre = box_centers(objects.dimensions[box], objects.location[box])
        moved = calib.project_rect_to_uvd(true_centre + [0.6, 0.0, 0.0])
        turned = objects.rotation_y[box] + np.pi / 2
        detections = Detections(moved, objects.dimensions[box], turned, np.ones(1))
        fitted = with_fitted_footprint(detections, disparity, calib)
        yaw_error = wrap_angle(fitted.rotation_y - objects.rotation_y[box])
        yaw_errors.append(abs(wrap_angle(2 * yaw_error[0])) / 2)  # a pi turn is the same
        centre = calib.uvd_to_rect(fitted.center_uvd)
        centre_errors.append(np.hypot(*(centre - true_centre)[0, [0, 2]]))
        moved_errors.append(np.hypot(*(calib.uvd_to_rect(moved) - true_centre)[0, [0, 2]]))
    assert len(yaw_errors) >= 3, "the synthetic val frames hold unoccluded cars"
    assert np.median(yaw_errors) < 0.1, yaw_errors
    assert np.mean(np.array(yaw_errors) < 0.3) >= 0.75, yaw_errors
    assert np.median(centre_errors) < 0.5 * np.median(moved_errors), (centre_errors, moved_errors)
    # The refined search (REFINEMENTS) on exact disparity: 2 cm and 0.3 degrees in the median
    # here; the coarse grid alone gave 5 cm and 1.4 degrees, too loose for IoU 0.7.
    assert np.median(centre_errors) < 0.035, centre_errors
    assert np.median(yaw_errors) < 0.015, yaw_errors
