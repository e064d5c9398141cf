"""pipeline.geometry.uvd (boxes, padding, IoU, encoding) and stages.uvd_boxes, with shared test
helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.config import PipelineConfig
from pipeline.geometry.calibration import CALIBRATION_SHAPES, Calibration
from pipeline.geometry.uvd import (
    boxes_from_centers_extents,
    centers_extents,
    check_boxes,
    column_iou,
    corner_extents,
    decode,
    encode,
    pad_disparity,
    pairwise_iou,
)
from pipeline.io.calib import read_calibration
from pipeline.io.frame import Frame
from pipeline.io.labels import ObjectLabels, parse_labels, read_labels
from pipeline.testdata import SAMPLE_KITTI_OBJECT
from stages import uvd_boxes

KITTI_TRAINING = SAMPLE_KITTI_OBJECT / "training"
#: (width, height) px of the real sample frames (shared/kitti/README.md).
REAL_FRAMES = {"000000": (1224, 370), "000001": (1242, 375), "000002": (1242, 375)}

# A simple rectified pair, asymmetric on purpose: fu != fv, cu != cv, W != H.
FU, FV, CU, CV, BASELINE = 700.0, 650.0, 600.0, 180.0, 0.5
WIDTH, HEIGHT = 1240, 370


# ----------------------------------------------------------------------------- helpers
def simple_calibration(
    fu: float = FU, fv: float = FV, cu: float = CU, cv: float = CV, baseline: float = BASELINE
) -> Calibration:
    """A rectified pair with no camera offsets: P2 = K [I | 0], P3 = K [I | (-baseline, 0, 0)]."""
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]])
    matrices = {key: np.eye(*shape) for key, shape in CALIBRATION_SHAPES.items()}
    matrices["P2"] = np.hstack([K, np.zeros((3, 1))])
    matrices["P3"] = np.hstack([K, [[-fu * baseline], [0], [0]]])
    matrices["P0"], matrices["P1"] = matrices["P2"], matrices["P3"]
    return Calibration(**matrices)


def make_frame(
    calib: Calibration, labels: ObjectLabels, width: int = WIDTH, height: int = HEIGHT
) -> Frame:
    """A Frame with no images and no LiDAR points."""
    return Frame("synthetic", "training", "training/synthetic", b"", None, width, height, calib,
                 np.zeros((0, 4), np.float32), labels, True)  # fmt: skip


def real_frame(frame_id: str) -> Frame:
    """A real KITTI training frame (calibration, LiDAR, labels; no image bytes)."""
    width, height = REAL_FRAMES[frame_id]
    velodyne = np.fromfile(KITTI_TRAINING / f"velodyne/{frame_id}.bin", np.float32)
    return Frame(
        frame_id, "training", f"training/{frame_id}", b"", None, width, height,
        read_calibration(KITTI_TRAINING / f"calib/{frame_id}.txt"), velodyne.reshape(-1, 4),
        read_labels(KITTI_TRAINING / f"label_2/{frame_id}.txt"), True,
    )  # fmt: skip


def lidar_disparity(frame: Frame) -> np.ndarray:
    """(H, W) float32 disparity px from the frame's LiDAR: nearest pixel, largest d wins."""
    rect = frame.calib.velo_points_to_rect(frame.velodyne)
    uvd = frame.calib.project_rect_to_uvd(rect[rect[:, 2] > 0.1])
    u, v = np.rint(uvd[:, 0]).astype(np.int64), np.rint(uvd[:, 1]).astype(np.int64)
    keep = (u >= 0) & (u < frame.width) & (v >= 0) & (v < frame.height)
    u, v, d = u[keep], v[keep], uvd[keep, 2]
    order = np.argsort(d)  # the largest disparity is written last
    disparity = np.zeros((frame.height, frame.width), np.float32)
    disparity[v[order], u[order]] = d[order]
    return disparity


def label_line(kind: str, location: tuple[float, float, float], hwl=(2.0, 1.0, 4.0), ry=0.0,
               bbox=(100.0, 100.0, 200.0, 200.0), occluded: int = 0) -> str:  # fmt: skip
    """One label_2 line (truncation 0; alpha is not used here)."""
    numbers = [0.0, occluded, 0.0, *bbox, *hwl, *location, ry]
    return " ".join([kind, *(f"{x:g}" for x in numbers)])


# ----------------------------------------------------------------------------- boxes and IoU
def test_hand_computed_uvd_box() -> None:
    # Box h=2, w=1, l=4, yaw 0, bottom centre (1, 1.5, 10): x in [-1, 3], y in [-0.5, 1.5],
    # z in [9.5, 10.5]. u = 600 + 700 x / z, v = 180 + 650 y / z, d = 700 * 0.5 / z.
    labels = parse_labels(label_line("Car", (1.0, 1.5, 10.0)))
    out = uvd_boxes.run(make_frame(simple_calibration(), labels), PipelineConfig(), {})
    expected_min = [600 - 700 / 9.5, 180 - 650 * 0.5 / 9.5, 350 / 10.5]
    expected_max = [600 + 2100 / 9.5, 180 + 650 * 1.5 / 9.5, 350 / 9.5]
    np.testing.assert_allclose(out["objects.uvd_min"][0], expected_min, rtol=1e-12)
    np.testing.assert_allclose(out["objects.uvd_max"][0], expected_max, rtol=1e-12)
    # Centre (1, 0.5, 10): u = 670, v = 212.5, d = 35.
    np.testing.assert_allclose(out["objects.uvd_center"][0], [670.0, 212.5, 35.0], rtol=1e-12)
    assert out["objects.in_volume"].tolist() == [True]


def test_in_volume_rules_and_nan_fill() -> None:
    lines = [
        label_line("Car", (1.0, 1.5, 10.0)),  # in
        label_line("Car", (0.0, 1.5, 1.5)),  # a corner at z = 1.0 m: d > 192 px
        label_line("Car", (0.0, 1.5, 0.7)),  # corners at z = 0.2 m: NaN box
        label_line("Car", (-12.0, 1.5, 10.0)),  # centre left of the image
        label_line("Car", (0.0, 1.5, -10.0)),  # behind the camera
        "DontCare -1 -1 -10 50 60 70 80 -1 -1 -1 -1000 -1000 -1000 -10",
    ]
    out = uvd_boxes.run(
        make_frame(simple_calibration(), parse_labels("\n".join(lines))), PipelineConfig(), {}
    )
    assert out["objects.in_volume"].tolist() == [True, False, False, False, False, False]
    assert out["objects.uvd_max"][1, 2] == pytest.approx(350 / 1.0)
    assert out["objects.uvd_center"][3, 0] < -0.5
    for key in ("objects.uvd_min", "objects.uvd_max", "objects.uvd_center"):
        assert out[key].shape == (6, 3) and out[key].dtype == np.float64
        assert np.isnan(out[key][[2, 4, 5]]).all()
        assert np.isfinite(out[key][[0, 1, 3]]).all()


def test_empty_labels() -> None:
    out = uvd_boxes.run(
        make_frame(simple_calibration(), ObjectLabels.empty()), PipelineConfig(), {}
    )
    assert out["objects.uvd_min"].shape == (0, 3) and out["objects.in_volume"].shape == (0,)


def test_corner_extents_rejects_bad_shape() -> None:
    with pytest.raises(ValueError, match=r"\(N, 8, 3\)"):
        corner_extents(simple_calibration(), np.zeros((2, 4, 3)), 0.5)


def test_pad_disparity() -> None:
    boxes = np.array([[1, 2, 10.0, 5, 9, 11.0], [1, 2, 10.0, 5, 9, 20.0], [np.nan] * 6])
    padded = pad_disparity(boxes, 4.0)
    np.testing.assert_array_equal(padded[0], [1, 2, 8.5, 5, 9, 12.5])
    np.testing.assert_array_equal(padded[1], boxes[1])
    assert np.isnan(padded[2]).all()


def test_pairwise_iou_known_boxes() -> None:
    a = np.array([[0, 0, 0, 4, 2, 1.0], [0, 0, 0, 2, 2, 2.0]])
    b = np.array([[2, 1, 0, 6, 3, 1.0], [1, 2, 0, 3, 6, 1.0], [1, 1, 1, 3, 3, 3.0], a[0]])
    iou = pairwise_iou(a, b)
    assert iou.shape == (2, 4)
    # a0 vs b0: intersection 2 x 1 x 1 = 2, volumes 8 and 8 -> 2 / 14.
    assert iou[0, 0] == pytest.approx(2 / 14)
    # a0 vs b1 (b0 with u and v swapped): v ranges [0, 2] and [2, 6] only touch -> 0.
    assert iou[0, 1] == 0.0
    # a1 vs b2: unit cube of intersection, volumes 8 and 8 -> 1 / 15.
    assert iou[1, 2] == pytest.approx(1 / 15)
    assert iou[0, 3] == pytest.approx(1.0)
    assert np.isnan(pairwise_iou(np.full((1, 6), np.nan), a)).all()


def test_column_iou_is_pairwise_iou_to_the_bit() -> None:
    """column_iou (the anchor search's IoU on six columns) gives pairwise_iou's values exactly,
    for overlapping, touching, disjoint and degenerate boxes, since thresholds decide labels."""
    rng = np.random.default_rng(7)
    low = rng.uniform(0, 50, (4000, 3))
    boxes = np.concatenate([low, low + rng.uniform(0, 30, (4000, 3))], axis=1)
    boxes[:10, 3:] = boxes[:10, :3]  # empty boxes
    for box in (boxes[11], np.array([10, 10, 10, 40, 30, 20.0]), boxes[12] + 100, boxes[0]):
        expected = pairwise_iou(boxes, box[None])[:, 0]
        got = column_iou(tuple(boxes.T), box)
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, expected)
    assert (pairwise_iou(boxes, boxes[11][None]) > 0).sum() > 300


def test_check_boxes_names_the_shape() -> None:
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        check_boxes(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="must match"):
        encode(np.zeros((2, 6)), np.ones((3, 6)))


def test_encode_known_values() -> None:
    anchor = np.array([[0, 0, 0, 4, 2, 1.0]])  # centre (2, 1, 0.5), extent (4, 2, 1)
    target = np.array([[1, 0, 0, 5, 4, 2.0]])  # centre (3, 2, 1), extent (4, 4, 2)
    expected = [[0.25, 0.5, 0.5, 0.0, math.log(2), math.log(2)]]
    np.testing.assert_allclose(encode(target, anchor), expected, rtol=1e-12)


def test_decode_inverts_encode() -> None:
    rng = np.random.default_rng(0)
    centres = rng.uniform([0, 0, 1], [1240, 370, 190], (100, 3))
    extents = rng.uniform([2, 2, 4], [300, 200, 60], (100, 3))
    anchors = boxes_from_centers_extents(centres, extents)
    targets = boxes_from_centers_extents(centres + rng.normal(0, 5, (100, 3)),
                                         extents * rng.uniform(0.5, 2, (100, 3)))  # fmt: skip
    np.testing.assert_allclose(decode(encode(targets, anchors), anchors), targets, atol=1e-9)
    centres_back, extents_back = centers_extents(anchors)
    np.testing.assert_allclose(centres_back, centres)
    np.testing.assert_allclose(extents_back, extents)


def test_read_upstream_errors() -> None:
    with pytest.raises(ValueError, match="uvd_boxes first"):
        uvd_boxes.read_upstream({}, 2)
    bad = {"objects.uvd_min": np.zeros((2, 3)), "objects.uvd_max": np.zeros((3, 3)),
           "objects.in_volume": np.zeros(2, bool)}  # fmt: skip
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        uvd_boxes.read_upstream(bad, 2)


def test_real_frames_centres_inside_boxes() -> None:
    for frame_id in REAL_FRAMES:
        frame = real_frame(frame_id)
        out = uvd_boxes.run(frame, PipelineConfig(), {})
        keep = out["objects.in_volume"]
        centre, low, high = (out[k][keep] for k in ("objects.uvd_center", "objects.uvd_min",
                                                     "objects.uvd_max"))  # fmt: skip
        assert keep.any() and np.all((low <= centre) & (centre <= high))
        # Each label's 2D box centre lies in its projected box's u/v extent.
        bbox = frame.labels.bbox[keep]
        middle = (bbox[:, :2] + bbox[:, 2:]) / 2
        assert np.all((low[:, :2] <= middle) & (middle <= high[:, :2]))
