"""Tests of pipeline.synthetic: real files written to a temporary folder, checked independently.

Expected values are computed here from the written files with plain numpy (the ground-plane
disparity from P2, P3 and y = 1.65; LiDAR disparity from the velodyne points), never by calling
the generator's own rendering code.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.geometry.boxes3d import alpha_from_rotation_y, box_corners, points_in_boxes
from pipeline.io.calib import format_calibration, parse_calibration, read_calibration
from pipeline.io.labels import read_labels
from pipeline.io.png import DISPARITY_SCALE, disparity_to_png_values
from pipeline.synthetic import SyntheticFrame, generate_synthetic_kitti, render_frame
from pipeline.synthetic.annotate import object_labels, occlusion_levels
from pipeline.synthetic.calibrations import KITTI_IMAGE_SIZES, calibration_for_size
from pipeline.synthetic.lidar import lidar_scan
from pipeline.synthetic.raycast import SKY_ID
from pipeline.synthetic.render import ViewRender, render_view
from pipeline.synthetic.texture import value_noise
from pipeline.synthetic.writer import split_frames

NUM_FRAMES = 4
SEED = 0
FRAME_FILES = (
    ("image_2", ".png"),
    ("image_3", ".png"),
    ("velodyne", ".bin"),
    ("calib", ".txt"),
    ("label_2", ".txt"),
    ("disp_occ_0", ".png"),
)
GROUND_Y_M = 1.65  # KITTI camera height, rect y of the ground (y down)
LIDAR_MAX_RANGE_M = 120.0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4-frame synthetic dataset, generated once for the module."""
    root = tmp_path_factory.mktemp("synthetic") / "kitti"
    summary = generate_synthetic_kitti(root, num_frames=NUM_FRAMES, seed=SEED, progress=False)
    assert summary.frames == NUM_FRAMES
    assert summary.train_frames + summary.val_frames == NUM_FRAMES
    assert sum(summary.objects_per_class.values()) > 0
    return root


def frame_ids() -> list[str]:
    return [f"{i:06d}" for i in range(NUM_FRAMES)]


def read_frame(root: Path, stem: str) -> dict:
    """The six files of one frame, decoded."""
    base = root / "training"
    return {
        "left": cv2.imread(str(base / "image_2" / f"{stem}.png"), cv2.IMREAD_UNCHANGED),
        "right": cv2.imread(str(base / "image_3" / f"{stem}.png"), cv2.IMREAD_UNCHANGED),
        "disp_png": cv2.imread(str(base / "disp_occ_0" / f"{stem}.png"), cv2.IMREAD_UNCHANGED),
        "velodyne": np.fromfile(base / "velodyne" / f"{stem}.bin", dtype="<f4").reshape(-1, 4),
        "calib": read_calibration(base / "calib" / f"{stem}.txt"),
        "labels": read_labels(base / "label_2" / f"{stem}.txt"),
    }


def frame_bytes(root: Path, stem: str) -> dict[str, bytes]:
    return {
        folder: (root / "training" / folder / f"{stem}{ext}").read_bytes()
        for folder, ext in FRAME_FILES
    }


# ----------------------------------------------------------------------------- layout, formats
def test_layout_and_file_formats(dataset: Path) -> None:
    for folder, ext in FRAME_FILES:
        names = sorted(p.name for p in (dataset / "training" / folder).iterdir())
        assert names == [f"{stem}{ext}" for stem in frame_ids()], folder
    for stem in frame_ids():
        frame = read_frame(dataset, stem)
        left, right, disp = frame["left"], frame["right"], frame["disp_png"]
        assert left.dtype == np.uint8 and left.ndim == 3 and left.shape[2] == 3
        assert right.shape == left.shape and right.dtype == np.uint8
        assert disp.dtype == np.uint16 and disp.shape == left.shape[:2]
        height, width = disp.shape
        assert (width, height) in KITTI_IMAGE_SIZES
        # The calibration written is the one made for this image size (principal point moves).
        expected = calibration_for_size(width, height)
        for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
            np.testing.assert_allclose(getattr(frame["calib"], key), getattr(expected, key))
        size = (dataset / "training" / "velodyne" / f"{stem}.bin").stat().st_size
        assert size % 16 == 0 and size > 0


def test_image_sets(dataset: Path) -> None:
    train = (dataset / "ImageSets" / "train.txt").read_text().splitlines()
    val = (dataset / "ImageSets" / "val.txt").read_text().splitlines()
    assert train == sorted(train) and val == sorted(val)
    assert not set(train) & set(val)
    assert sorted(train + val) == frame_ids()
    assert len(val) == round(0.25 * NUM_FRAMES)


def test_split_is_deterministic_and_exact() -> None:
    first = split_frames(20, 0.3, np.random.default_rng(5))
    assert first == split_frames(20, 0.3, np.random.default_rng(5))
    assert len(first[1]) == 6 and len(first[0]) == 14


# ----------------------------------------------------------------------------- determinism
def test_same_seed_same_bytes_and_frames_independent_of_count(
    dataset: Path, tmp_path: Path
) -> None:
    again = tmp_path / "again"
    generate_synthetic_kitti(again, num_frames=2, seed=SEED, progress=False)
    for stem in frame_ids()[:2]:
        assert frame_bytes(again, stem) == frame_bytes(dataset, stem)
    other = tmp_path / "other"
    generate_synthetic_kitti(other, num_frames=1, seed=SEED + 1, progress=False)
    mine, theirs = frame_bytes(dataset, "000000"), frame_bytes(other, "000000")
    for folder in ("image_2", "image_3", "velodyne", "label_2", "disp_occ_0"):
        assert mine[folder] != theirs[folder], folder


def test_worker_processes_write_the_same_bytes_and_counts(dataset: Path, tmp_path: Path) -> None:
    """Frames rendered by two worker processes, handed back in chunks, are written in index order
    with the bytes and label counts of the one-process run (the dataset fixture)."""
    pooled = tmp_path / "pooled"
    summary = generate_synthetic_kitti(
        pooled, num_frames=NUM_FRAMES, seed=SEED, progress=False, workers=2
    )
    for stem in frame_ids():
        assert frame_bytes(pooled, stem) == frame_bytes(dataset, stem), stem
    labelled = sum(
        len((dataset / "training" / "label_2" / f"{stem}.txt").read_text().splitlines())
        for stem in frame_ids()
    )
    assert sum(summary.objects_per_class.values()) == labelled
    assert (pooled / "ImageSets" / "val.txt").read_bytes() == (
        dataset / "ImageSets" / "val.txt"
    ).read_bytes()


def test_bad_arguments_raise(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        generate_synthetic_kitti(tmp_path, num_frames=0, progress=False)
    with pytest.raises(ValueError):
        generate_synthetic_kitti(tmp_path, num_frames=1, val_fraction=1.5, progress=False)
    with pytest.raises(ValueError):
        generate_synthetic_kitti(tmp_path, num_frames=1, seed=-1, progress=False)
    assert not any(tmp_path.iterdir())


def test_a_root_with_more_frames_is_refused(dataset: Path) -> None:
    with pytest.raises(ValueError, match="beyond"):
        generate_synthetic_kitti(dataset, num_frames=2, seed=SEED, progress=False)


# ----------------------------------------------------------------------------- calibrations
@pytest.mark.parametrize("size", KITTI_IMAGE_SIZES)
def test_calibration_for_each_kitti_size(size: tuple[int, int]) -> None:
    width, height = size
    calib = calibration_for_size(width, height)
    again = parse_calibration(format_calibration(calib))  # valid and round-trips through the text
    np.testing.assert_allclose(again.P2, calib.P2, rtol=1e-11)
    # Camera 2's and 3's offsets are in the translation column, as in the real files.
    assert np.all(np.abs(calib.P2[:, 3]) > 1e-4) and np.all(np.abs(calib.P3[:, 3]) > 1e-4)
    assert not np.allclose(calib.R0_rect, np.eye(3))
    # The principal point is off the image centre, by different amounts in u and v.
    off_u, off_v = calib.cu - (width - 1) / 2, calib.cv - (height - 1) / 2
    assert abs(off_u) > 1 and abs(off_v) > 1 and abs(off_u - off_v) > 0.5
    assert 0.5 < calib.baseline < 0.56
    # The LiDAR sits about 0.27 m behind and 0.08 m above camera 0 (2011_09_26: rect z, -y).
    lidar = calib.velo_to_rect[:3, 3]
    assert -0.35 < lidar[2] < -0.25 and -0.09 < lidar[1] < -0.05


def test_derived_calibration_keeps_the_camera_offsets() -> None:
    real = calibration_for_size(1242, 375)
    derived = calibration_for_size(1238, 374)
    assert derived.cu == pytest.approx(real.cu - 2.0) and derived.cv == pytest.approx(real.cv - 0.5)
    for key in ("P2", "P3"):
        offset_real = np.linalg.solve(getattr(real, key)[:, :3], getattr(real, key)[:, 3])
        offset_derived = np.linalg.solve(getattr(derived, key)[:, :3], getattr(derived, key)[:, 3])
        np.testing.assert_allclose(offset_derived, offset_real, atol=1e-12)
    with pytest.raises(ValueError):
        calibration_for_size(1280, 720)


# ----------------------------------------------------------------------------- labels
def test_labels_match_the_geometry(dataset: Path) -> None:
    labelled = 0
    for stem in frame_ids():
        frame = read_frame(dataset, stem)
        labels, calib = frame["labels"], frame["calib"]
        height, width = frame["disp_png"].shape
        for n, kind in enumerate(labels.type):
            x1, y1, x2, y2 = labels.bbox[n]
            assert 0 <= x1 <= x2 <= width - 1 and 0 <= y1 <= y2 <= height - 1
            if kind == "DontCare":
                assert labels.truncated[n] == -1 and labels.occluded[n] == -1
                assert labels.alpha[n] == -10 and labels.rotation_y[n] == -10
                np.testing.assert_array_equal(labels.dimensions[n], [-1, -1, -1])
                np.testing.assert_array_equal(labels.location[n], [-1000, -1000, -1000])
                assert y2 - y1 < 20
                continue
            labelled += 1
            assert kind in ("Car", "Van", "Pedestrian", "Cyclist")
            assert labels.occluded[n] in (0, 1, 2)
            assert labels.location[n, 1] == pytest.approx(GROUND_Y_M)
            assert -math.pi <= labels.rotation_y[n] < math.pi
            expected_alpha = alpha_from_rotation_y(labels.rotation_y[n], labels.location[n])
            assert abs(labels.alpha[n] - expected_alpha) < 0.011
            corners = box_corners(labels.dimensions[n], labels.location[n], labels.rotation_y[n])
            assert corners[0, :, 2].min() >= 2.0  # all corners well in front of the camera
            image = corners[0] @ calib.P2[:, :3].T + calib.P2[:, 3]
            u, v = image[:, 0] / image[:, 2], image[:, 1] / image[:, 2]
            full = np.array([u.min(), v.min(), u.max(), v.max()])
            clipped = np.clip(full, 0, [width - 1, height - 1, width - 1, height - 1])
            np.testing.assert_allclose(labels.bbox[n], clipped, atol=0.011)
            area = (full[2] - full[0]) * (full[3] - full[1])
            inside = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1])
            assert labels.truncated[n] == pytest.approx(1 - inside / area, abs=0.011)
            assert y2 - y1 >= 20
    assert labelled > 0


def test_label_dimensions_are_kitti_like(dataset: Path) -> None:
    means = {"Car": (1.53, 1.63, 3.88), "Van": (2.2, 1.9, 5.1), "Pedestrian": (1.76, 0.66, 0.84),
             "Cyclist": (1.74, 0.6, 1.76)}  # fmt: skip
    for stem in frame_ids():
        labels = read_frame(dataset, stem)["labels"]
        for n, kind in enumerate(labels.type):
            if kind in means:
                ratio = labels.dimensions[n] / np.array(means[kind])
                assert np.all((ratio > 0.75) & (ratio < 1.25)), (kind, labels.dimensions[n])
                assert 2.0 < labels.location[n, 2] <= 70.0


@pytest.fixture(scope="module")
def rendered() -> tuple[SyntheticFrame, ViewRender]:
    """Frame 1 in memory, and its left view's buffers."""
    frame = render_frame(SEED, 1)
    height, width = frame.disparity.shape
    return frame, render_view(frame.scene, frame.calib.P2, width, height)


def test_rendered_hits_lie_on_their_boxes(rendered: tuple[SyntheticFrame, ViewRender]) -> None:
    frame, view = rendered
    scene = frame.scene
    for k in range(scene.num_objects):
        points = view.points[view.surface == k]
        if len(points) == 0:
            continue
        dims, loc, yaw = (
            scene.dimensions[k : k + 1],
            scene.location[k : k + 1],
            scene.rotation_y[k : k + 1],
        )
        grown = points_in_boxes(points, dims + 1e-6, loc + [0, 5e-7, 0], yaw)
        shrunk = points_in_boxes(points, dims - 2e-3, loc - [0, 1e-3, 0], yaw)
        assert grown.all() and not shrunk.any()
    assert np.all(view.surface >= SKY_ID)


def test_occlusion_levels_and_hidden_objects(rendered: tuple[SyntheticFrame, ViewRender]) -> None:
    levels = occlusion_levels(np.array([80, 79, 40, 39, 1]), np.full(5, 100))
    assert levels.tolist() == [0, 1, 1, 2, 2]
    frame, view = rendered
    labels = object_labels(frame.scene, frame.calib, view.surface, view.alone)
    assert labels.to_text() == frame.labels.to_text()
    shown = np.unique(view.surface[(view.surface >= 0) & (view.surface < frame.scene.num_objects)])
    assert len(labels) == len(shown)
    # An object none of whose pixels is visible is left out of the labels.
    hidden = np.where(view.surface == shown[0], frame.scene.ground_id, view.surface)
    assert len(object_labels(frame.scene, frame.calib, hidden, view.alone)) == len(labels) - 1


# ----------------------------------------------------------------------------- disparity
def test_ground_disparity_matches_the_plane(dataset: Path) -> None:
    matched = []
    for stem in frame_ids():
        frame = read_frame(dataset, stem)
        calib, disp = frame["calib"], frame["disp_png"].astype(np.float64) / DISPARITY_SCALE
        height, width = disp.shape
        # Pixels from 40 rows below the horizon (about rect y / z = 0.4) to the bottom row.
        rows = np.arange(height - 1, round(calib.cv) + 40, -5)
        cols = np.arange(3, width, 23)
        v, u = (grid.ravel() for grid in np.meshgrid(rows, cols, indexing="ij"))
        # The ray of pixel (u, v) from camera 2's centre meets the plane y = 1.65.
        inverse = np.linalg.inv(calib.P2[:, :3])
        centre = -inverse @ calib.P2[:, 3]
        rays = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64) @ inverse.T
        points = centre + ((GROUND_Y_M - centre[1]) / rays[:, 1])[:, None] * rays
        right = points @ calib.P3[:, :3].T + calib.P3[:, 3]
        analytic = u - right[:, 0] / right[:, 2]
        stored = disp[v, u]
        on_ground = np.abs(stored - analytic) <= 0.5 / DISPARITY_SCALE + 1e-4
        assert on_ground.sum() >= 20, stem
        # Where the ground is hidden, something nearer (larger disparity) is in front of it.
        assert np.all(stored[~on_ground] > analytic[~on_ground]), stem
        matched.append(on_ground)
    assert np.concatenate(matched).mean() > 0.4


def test_disparity_png_values() -> None:
    # The generator stores its float32 dense disparity with KITTI's codec (pipeline.io.png):
    # round(256 d) up to 65535 / 256 = 255.996 px, 0 = sky or not storable.
    disparity = np.array([[0.0, 1.0, 10.123, 255.5, 255.99, 255.997, 300.0, -2.0]], np.float32)
    values = disparity_to_png_values(disparity)
    assert values.dtype == np.uint16
    np.testing.assert_array_equal(values, [[0, 256, round(10.123 * 256), 65408, 65533, 0, 0, 0]])


def test_left_and_right_form_a_stereo_pair(dataset: Path) -> None:
    for stem in frame_ids():
        frame = read_frame(dataset, stem)
        left = cv2.cvtColor(frame["left"], cv2.COLOR_BGR2GRAY).astype(np.float64)
        right = cv2.cvtColor(frame["right"], cv2.COLOR_BGR2GRAY).astype(np.float64)
        disp = frame["disp_png"].astype(np.float64) / DISPARITY_SCALE
        height, width = disp.shape
        v, u = np.mgrid[0:height, 0:width]
        u_right = u - disp
        valid = (disp > 0) & (u_right >= 0) & (u_right <= width - 1)
        # Occluded in the right view: another left pixel lands there with a larger disparity.
        column = np.clip(np.round(u_right).astype(int), 0, width - 1)
        right_disp = np.zeros((height, width))
        np.maximum.at(right_disp, (v[valid], column[valid]), disp[valid])
        visible = valid & (right_disp[v, column] - disp < 0.5)
        # Away from depth edges: the disparity varies by less than 0.5 px in a 3 x 3 window.
        kernel = np.ones((3, 3), np.uint8)
        high = cv2.dilate(disp.astype(np.float32), kernel)
        low = cv2.erode(np.where(disp > 0, disp, 1e4).astype(np.float32), kernel)
        mask = visible & (high - low < 0.5)
        assert mask.mean() > 0.4, stem
        x0 = np.clip(np.floor(u_right).astype(int), 0, width - 2)
        fraction = u_right - x0
        warped = right[v, x0] * (1 - fraction) + right[v, x0 + 1] * fraction
        warped_error = np.median(np.abs(left - warped)[mask])
        unwarped_error = np.median(np.abs(left - right)[mask])
        assert warped_error < 2.0 and warped_error < 0.2 * unwarped_error, stem


# ----------------------------------------------------------------------------- LiDAR
def test_lidar_points_are_sane(dataset: Path) -> None:
    for stem in frame_ids():
        frame = read_frame(dataset, stem)
        points, calib, labels = frame["velodyne"], frame["calib"], frame["labels"]
        assert 100_000 < len(points) < 140_000
        assert np.all((points[:, 3] >= 0) & (points[:, 3] <= 1))
        assert np.linalg.norm(points[:, :3], axis=1).max() <= LIDAR_MAX_RANGE_M + 0.5
        rect = calib.velo_points_to_rect(points)
        on_ground = np.abs(rect[:, 1] - GROUND_Y_M) < 1e-3
        assert 0.3 < on_ground.mean() < 0.95
        real = np.array([kind != "DontCare" for kind in labels.type], dtype=bool)
        inside = points_in_boxes(
            rect, labels.dimensions[real] + 0.02, labels.location[real], labels.rotation_y[real]
        )
        fraction = inside.any(axis=0).mean()
        assert 0.001 < fraction < 0.3, (stem, fraction)


def test_lidar_agrees_with_dense_disparity(dataset: Path) -> None:
    differences = []
    for stem in frame_ids():
        frame = read_frame(dataset, stem)
        calib, disp = frame["calib"], frame["disp_png"].astype(np.float64) / DISPARITY_SCALE
        height, width = disp.shape
        rect = calib.velo_points_to_rect(frame["velodyne"])
        rect = rect[rect[:, 2] > 0.5]
        left = rect @ calib.P2[:, :3].T + calib.P2[:, 3]
        right = rect @ calib.P3[:, :3].T + calib.P3[:, 3]
        u_float = left[:, 0] / left[:, 2]
        lidar_disp = u_float - right[:, 0] / right[:, 2]
        u = np.round(u_float).astype(int)
        v = np.round(left[:, 1] / left[:, 2]).astype(int)
        ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        key, d = v[ok] * width + u[ok], lidar_disp[ok]
        # Several points on one pixel: keep the nearest (largest disparity).
        order = np.lexsort((-d, key))
        key, d = key[order], d[order]
        first = np.r_[True, key[1:] != key[:-1]]
        key, d = key[first], d[first]
        stored = disp.ravel()[key]
        valid = stored > 0
        assert valid.sum() > 10_000
        differences.append(np.abs(d[valid] - stored[valid]))
    differences = np.concatenate(differences)
    assert np.median(differences) <= 0.15
    assert np.percentile(differences, 95) <= 0.5
    assert (differences > 3).mean() < 0.05


def test_lidar_range_noise(rendered: tuple[SyntheticFrame, ViewRender]) -> None:
    frame, _ = rendered
    clean = lidar_scan(frame.scene, frame.calib)
    np.testing.assert_array_equal(clean, frame.velodyne)  # no noise by default
    noisy = lidar_scan(frame.scene, frame.calib, 0.02, np.random.default_rng(0))
    assert noisy.shape == clean.shape
    np.testing.assert_array_equal(noisy[:, 3], clean[:, 3])
    change = np.linalg.norm(noisy[:, :3], axis=1) - np.linalg.norm(clean[:, :3], axis=1)
    assert 0.015 < change.std() < 0.025
    with pytest.raises(ValueError):
        lidar_scan(frame.scene, frame.calib, 0.02)


# ----------------------------------------------------------------------------- texture
def test_value_noise_is_deterministic_bounded_and_smooth() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-500, 500, 10_000), rng.uniform(-500, 500, 10_000)
    first = value_noise(a, b)
    np.testing.assert_array_equal(first, value_noise(a, b))
    assert first.dtype == np.float32 and first.min() >= 0 and first.max() <= 1
    assert first.std() > 0.1
    step = np.abs(value_noise(a + 1e-4, b) - first)
    assert step.max() < 1e-3
