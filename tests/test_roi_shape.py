"""The header's RoI shape features (network.header.roi_shape_features) on a real KITTI calibration:
metric sizes of (u, v, d) boxes of real labelled cars."""

from __future__ import annotations

import numpy as np
import torch

from model.network.header import roi_camera, roi_shape_features
from pipeline.geometry.boxes3d import box_corners
from pipeline.io.calib import read_calibration
from pipeline.io.labels import read_labels
from pipeline.testdata import SAMPLE_KITTI_OBJECT


def test_camera_columns_come_from_each_images_projections() -> None:
    calib = read_calibration(SAMPLE_KITTI_OBJECT / "training" / "calib" / "000000.txt")
    P2 = torch.from_numpy(np.stack([calib.P2, calib.P2]))
    P3 = torch.from_numpy(np.stack([calib.P3, calib.P3]))
    P3[1, 0, 3] *= 2  # P2[0, 3] is small: the baseline grows about 1.9 times
    camera = roi_camera(P2, P3, [2, 1]).double().numpy()
    assert camera.shape == (3, 4)
    np.testing.assert_allclose(camera[:2], [[calib.fu, calib.fv, calib.cu, calib.baseline]] * 2,
                               rtol=1e-6)  # fmt: skip
    assert camera[2, 3] > 1.8 * calib.baseline


def test_shape_features_of_a_labelled_car_are_its_metric_extents() -> None:
    root = SAMPLE_KITTI_OBJECT / "training"
    calib = read_calibration(root / "calib" / "000002.txt")
    labels = read_labels(root / "label_2" / "000002.txt")
    cars = [n for n, t in enumerate(labels.type) if t == "Car"]
    assert cars, "frame 000002 holds a car"
    n = cars[0]
    corners = box_corners(labels.dimensions[n : n + 1], labels.location[n : n + 1],
                          labels.rotation_y[n : n + 1])[0]  # fmt: skip
    uvd = calib.project_rect_to_uvd(corners)  # (8, 3)
    box = torch.from_numpy(np.concatenate([uvd.min(axis=0), uvd.max(axis=0)]))[None]
    camera = torch.tensor([[calib.fu, calib.fv, calib.cu, calib.baseline]])
    features = roi_shape_features(box, camera)[0].double().numpy()
    centre_depth = calib.fu * calib.baseline / ((uvd[:, 2].min() + uvd[:, 2].max()) / 2)
    # The box's width and height at its centre's depth: the corners' spread seen from the camera.
    width = (uvd[:, 0].max() - uvd[:, 0].min()) * centre_depth / calib.fu
    height = (uvd[:, 1].max() - uvd[:, 1].min()) * centre_depth / calib.fv
    np.testing.assert_allclose(np.exp(features[[0, 1, 4]]), [width, height, centre_depth],
                               rtol=1e-4)  # fmt: skip
    # A car's height is about its label's, its width at least its own width, at most its
    # footprint's diagonal (perspective adds a little).
    h, w, length = labels.dimensions[n]
    assert 0.8 * h < height < 1.6 * h
    assert w < width < 1.3 * np.hypot(w, length)
    depth_extent = corners[:, 2].max() - corners[:, 2].min()
    np.testing.assert_allclose(np.exp(features[2]), depth_extent / centre_depth, rtol=0.1)
    u_centre = (uvd[:, 0].min() + uvd[:, 0].max()) / 2
    np.testing.assert_allclose(features[3], (u_centre - calib.cu) / calib.fu, rtol=1e-5)
