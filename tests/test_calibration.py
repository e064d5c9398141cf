"""Calibration parsing, validation, derived intrinsics and the (u, v, d) camera on real files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry.calibration import CALIBRATION_SHAPES, uvd_of_stereo_rows
from pipeline.io.calib import format_calibration, parse_calibration, read_calibration
from pipeline.io.errors import InputError

# Baselines of the two real calibrations, computed by hand from their P2/P3 rows:
# 2011_09_26: (44.85728 - -339.5242) / 721.5377; training/000000: (45.75831 - -334.1081) / 707.0493
BASELINE_2011_09_26 = (44.85728 + 339.5242) / 721.5377
BASELINE_TRAINING_000000 = (45.75831 + 334.1081) / 707.0493


def test_real_baselines_and_intrinsics(kitti_object: Path) -> None:
    calib = read_calibration(kitti_object / "testing/calib/000000.txt")
    assert calib.baseline == pytest.approx(BASELINE_2011_09_26, abs=1e-9)
    assert calib.baseline == pytest.approx(0.5327, abs=1e-4)  # not the 0.54 m of many scripts
    assert (calib.fu, calib.fv, calib.cu, calib.cv) == (721.5377, 721.5377, 609.5593, 172.854)
    other = read_calibration(kitti_object / "training/calib/000000.txt")
    assert other.baseline == pytest.approx(BASELINE_TRAINING_000000, abs=1e-9)
    for key, shape in CALIBRATION_SHAPES.items():
        assert getattr(other, key).shape == shape


def test_text_round_trip(kitti_object: Path) -> None:
    calib = read_calibration(kitti_object / "training/calib/000001.txt")
    again = parse_calibration(format_calibration(calib))
    for key in CALIBRATION_SHAPES:
        np.testing.assert_allclose(getattr(again, key), getattr(calib, key), rtol=1e-11)


def test_uvd_projection_and_exact_inverse(kitti_object: Path) -> None:
    calib = read_calibration(kitti_object / "training/calib/000000.txt")
    rect = np.array([[1.5, 1.2, 12.0], [-7.0, 0.3, 40.0], [3.0, -1.0, 4.0]])
    uvd = calib.project_rect_to_uvd(rect)
    # Independent computation with homogeneous coordinates.
    hom = np.c_[rect, np.ones(3)]
    left, right = hom @ calib.P2.T, hom @ calib.P3.T
    u_left, v_left = left[:, 0] / left[:, 2], left[:, 1] / left[:, 2]
    np.testing.assert_allclose(uvd[:, 0], u_left)
    np.testing.assert_allclose(uvd[:, 1], v_left)
    np.testing.assert_allclose(uvd[:, 2], u_left - right[:, 0] / right[:, 2])
    np.testing.assert_allclose(calib.uvd_to_rect(uvd), rect, atol=1e-9)
    # f * B / d is only close: P2 and P3 also translate along z by a few millimetres.
    np.testing.assert_allclose(calib.depth_from_disparity(uvd[:, 2]), rect[:, 2], rtol=1e-2)


def test_velodyne_transform_matches_homogeneous(kitti_object: Path) -> None:
    calib = read_calibration(kitti_object / "training/calib/000002.txt")
    points = np.array([[10.0, 2.0, -1.0], [-5.0, 1.0, 0.5], [30.0, -4.0, 1.0]])
    r0 = np.eye(4)
    r0[:3, :3] = calib.R0_rect
    tr = np.eye(4)
    tr[:3, :] = calib.Tr_velo_to_cam
    expected = (np.c_[points, np.ones(3)] @ (r0 @ tr).T)[:, :3]
    np.testing.assert_allclose(calib.velo_points_to_rect(points), expected)
    rect, image = calib.velo_points_with_projections(points)  # one product of the composition
    np.testing.assert_allclose(rect, expected)
    np.testing.assert_allclose(image, np.c_[expected, np.ones(3)] @ calib.stereo_rows.T)
    np.testing.assert_allclose(uvd_of_stereo_rows(image), calib.project_rect_to_uvd(expected))
    np.testing.assert_allclose(calib.rect_points_to_velo(expected), points, atol=1e-9)


def _calibration_text(kitti_object: Path) -> str:
    return (kitti_object / "training/calib/000001.txt").read_text()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: "\n".join(x for x in t.splitlines() if not x.startswith("R0_rect")), "R0_rect"),
        (lambda t: t.replace("P2: 7.215377000000e+02", "P2: nan"), "non-finite"),
        (lambda t: t.replace("P3: 7.215377000000e+02", "P3: 7.2x"), "not a number"),
        (lambda t: t.replace("Tr_velo_to_cam: ", "Tr_velo_to_cam: 1.0 "), "expected 12"),
    ],
)
def test_bad_calibration_names_file_and_key(kitti_object, tmp_path, edit, message) -> None:
    path = tmp_path / "000001.txt"
    path.write_text(edit(_calibration_text(kitti_object)))
    with pytest.raises(InputError, match=message) as error:
        read_calibration(path)
    assert str(path) in str(error.value)


def test_missing_calibration_file(tmp_path) -> None:
    with pytest.raises(InputError, match="missing"):
        read_calibration(tmp_path / "nope.txt")


def test_unknown_lines_such_as_calib_time_are_ignored(kitti_object: Path) -> None:
    text = "calib_time: 09-Jan-2012 13:57:47\n" + _calibration_text(kitti_object)
    assert parse_calibration(text).baseline == pytest.approx(BASELINE_2011_09_26)


def test_unrectified_pair_is_refused(kitti_object: Path) -> None:
    text = _calibration_text(kitti_object).replace(
        "P3: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02",
        "P3: 7.215377000000e+02 0.000000000000e+00 6.195593000000e+02",
    )
    with pytest.raises(InputError, match="not a rectified pair"):
        parse_calibration(text)
