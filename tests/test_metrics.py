"""Metrics against hand-computed values: box overlaps, KITTI AP rules, depth, disparity, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.cli import main as model_main
from model.metrics.box_errors import box_error_table, box_errors
from model.metrics.depth import (
    depth_metrics,
    depth_metrics_from_disparity,
    garg_crop_mask,
    mean_metrics,
)
from model.metrics.detections import ScoredLabels, parse_results
from model.metrics.disparity import DisparityErrorSums, disparity_metrics
from model.metrics.kitti_ap import evaluate_kitti, recall_thresholds
from model.metrics.rotated_iou import bev_iou, image_iou, iou_3d
from pipeline.geometry.calibration import Calibration
from pipeline.io.calib import format_calibration
from pipeline.io.errors import InputError
from pipeline.io.labels import ObjectLabels
from pipeline.io.png import encode_disparity_png

LEVELS = 3


# ----------------------------------------------------------------------------- box overlaps
def box(x=0.0, y=0.0, z=0.0, h=1.0, w=2.0, length=4.0, yaw=0.0) -> np.ndarray:
    """One (1, 7) box row (x, y, z, h, w, l, rotation_y)."""
    return np.array([[x, y, z, h, w, length, yaw]])


def test_axis_aligned_overlaps() -> None:
    # l = 4 along x, w = 2 along z: shifted 2 m along x -> 2 x 2 = 4 m^2 of 8 + 8 - 4.
    assert bev_iou(box(), box(x=2.0))[0, 0] == pytest.approx(4 / 12)
    # shifted 1 m along z (the width) -> 4 x 1 = 4 m^2 of 12: a swapped axis would give 2/14.
    assert bev_iou(box(), box(z=1.0))[0, 0] == pytest.approx(4 / 12)
    assert bev_iou(box(), box(x=10.0))[0, 0] == 0.0
    # Image boxes use (x2 - x1) * (y2 - y1), as the devkit: 50 x 20 of 100 x 20 + 50 x 40 - 1000.
    assert image_iou([[0, 0, 100, 20]], [[50, 0, 100, 40]])[0, 0] == pytest.approx(1000 / 3000)


def test_rotated_45_degrees_gives_a_regular_octagon() -> None:
    # A 2 x 2 square and itself turned by 45 deg meet in a regular octagon of apothem 1:
    # area 8 tan(pi / 8) = 8 (sqrt 2 - 1).
    octagon = 8 * (np.sqrt(2) - 1)
    square = box(w=2.0, length=2.0)
    turned = box(w=2.0, length=2.0, yaw=np.pi / 4)
    assert bev_iou(square, turned)[0, 0] == pytest.approx(octagon / (8 - octagon), rel=1e-12)


def test_coincident_and_collinear_rotated_boxes() -> None:
    rng = np.random.default_rng(0)
    for yaw in np.linspace(-np.pi, np.pi, 73):
        x, z = rng.uniform(-40, 40), rng.uniform(1, 80)
        a = box(x, 1.6, z, 1.5, 1.7, 4.2, yaw)
        same_footprint = [a, box(x, 1.6, z, 1.5, 1.7, 4.2, yaw + np.pi),
                          box(x, 1.6, z, 1.5, 4.2, 1.7, yaw + np.pi / 2)]  # fmt: skip
        for b in same_footprint:
            assert bev_iou(a, b)[0, 0] == pytest.approx(1.0, abs=1e-9)
            assert iou_3d(a, b)[0, 0] == pytest.approx(1.0, abs=1e-9)
        # Slid by s along its own length (+x turned by yaw: (cos, -sin) in x-z), the long edges
        # stay collinear: IoU (l - s) / (l + s); along its width, (w - s) / (w + s).
        for s in (1e-6, 0.5, 1.5):
            slid = box(x + s * np.cos(yaw), 1.6, z - s * np.sin(yaw), 1.5, 1.7, 4.2, yaw)
            assert bev_iou(a, slid)[0, 0] == pytest.approx((4.2 - s) / (4.2 + s), abs=1e-9)
            slid = box(x + s * np.sin(yaw), 1.6, z + s * np.cos(yaw), 1.5, 1.7, 4.2, yaw)
            assert bev_iou(a, slid)[0, 0] == pytest.approx((1.7 - s) / (1.7 + s), abs=1e-9)


def test_disjoint_and_nested_boxes() -> None:
    big = box(w=4.0, length=8.0, yaw=0.3)
    small = box(x=0.5, w=1.0, length=2.0, yaw=1.0)  # inside big: its circle of radius 1.1 fits
    assert bev_iou(big, small)[0, 0] == pytest.approx(2.0 / 32.0)
    assert bev_iou(small, big)[0, 0] == pytest.approx(2.0 / 32.0)
    assert bev_iou(big, box(x=7.0, z=7.0, w=4.0, length=8.0, yaw=0.3))[0, 0] == 0.0
    pairs = bev_iou(np.concatenate([big, small]), np.concatenate([big, small, big]))
    assert pairs.shape == (2, 3)


def test_3d_iou_with_half_the_height_overlapping() -> None:
    # Same footprint; b spans [0.5 - 2, 0.5], a spans [-2, 0]: 1 m of 2 overlaps -> 1 / (2+2-1).
    a, b = box(h=2.0, yaw=0.7), box(y=1.0, h=2.0, yaw=0.7)
    assert iou_3d(a, b)[0, 0] == pytest.approx(1 / 3)
    assert bev_iou(a, b)[0, 0] == pytest.approx(1.0)
    assert iou_3d(a, box(y=5.0, h=2.0, yaw=0.7))[0, 0] == 0.0


def test_bad_box_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        bev_iou(np.zeros((2, 6)), np.zeros((1, 7)))


# ----------------------------------------------------------------------------- KITTI AP fixtures
PER_FRAME = 10
BOX_HEIGHT_PX = 60.0


def objects(kinds, bbox, location, alpha=0.2, occluded=0, truncated=0.0) -> ObjectLabels:
    """ObjectLabels with boxes 1.5 x 1.6 x 3.9 m at rotation_y 0."""
    n = len(kinds)
    return ObjectLabels(
        type=tuple(kinds),
        truncated=np.broadcast_to(np.asarray(truncated, dtype=float), (n,)).copy(),
        occluded=np.broadcast_to(np.asarray(occluded, dtype=np.int8), (n,)).copy(),
        alpha=np.broadcast_to(np.asarray(alpha, dtype=float), (n,)).copy(),
        bbox=np.asarray(bbox, dtype=float).reshape(n, 4),
        dimensions=np.tile([1.5, 1.6, 3.9], (n, 1)),
        location=np.asarray(location, dtype=float).reshape(n, 3),
        rotation_y=np.zeros(n),
    )


def scene(count: int, kind: str = "Car", **fields):
    """count objects of one kind, 10 a frame, apart in the image and in 3D, and their perfect
    detections with distinct scores (highest first in file order) -> (gt_frames, det_frames)."""
    gt, det = {}, {}
    for frame in range((count + PER_FRAME - 1) // PER_FRAME):
        n = min(PER_FRAME, count - frame * PER_FRAME)
        k = np.arange(n)
        bbox = np.c_[
            10 + 110 * k, np.full(n, 100.0), 110 + 110 * k, np.full(n, 100 + BOX_HEIGHT_PX)
        ]
        location = np.c_[-20 + 4.5 * k, np.full(n, 1.6), np.full(n, 30.0)]
        labels = objects([kind] * n, bbox, location, **fields)
        gt[f"{frame:06d}"] = labels
        det[f"{frame:06d}"] = ScoredLabels(
            objects([kind] * n, bbox, location), 100.0 - k - PER_FRAME * frame
        )
    return gt, det


def add(frames, frame: str, extra: ObjectLabels, score: np.ndarray | None = None):
    """frames with `extra` appended to one frame (detections when score is given)."""
    out = dict(frames)
    old = frames[frame]
    labels = old.labels if score is not None else old
    merged = ObjectLabels(
        labels.type + extra.type,
        *(np.concatenate([getattr(labels, f), getattr(extra, f)])
          for f in ("truncated", "occluded", "alpha", "bbox", "dimensions", "location",
                    "rotation_y")),
    )  # fmt: skip
    out[frame] = merged if score is None else ScoredLabels(merged, np.r_[old.score, score])
    return out


#: Somewhere empty: an image box right of every fixture box and a 3D box 20 m farther.
ELSEWHERE_BBOX = [[1200, 100, 1300, 100 + BOX_HEIGHT_PX]]
ELSEWHERE_LOCATION = [[0.0, 1.6, 50.0]]


def ap(results, name="Car", metric="3d", kind="AP40") -> list:
    return results[name][metric][kind]


def assert_all(results, value, name="Car", metrics=("2d", "bev", "3d", "aos")) -> None:
    for metric in metrics:
        for kind in ("AP40", "AP11"):
            assert ap(results, name, metric, kind) == pytest.approx([value] * LEVELS), (
                metric,
                kind,
            )


# ----------------------------------------------------------------------------- KITTI AP rules
@pytest.mark.parametrize("count", [41, 57])
def test_perfect_detections_of_41_or_more_give_100(count: int) -> None:
    results = evaluate_kitti(*scene(count))
    assert_all(results, 100.0, "Car")
    assert_all(results, 100.0, "Car@0.5")
    assert ap(results, "Pedestrian") == [None] * LEVELS  # no ground truth of the class


def test_ten_perfect_objects_follow_the_41_threshold_rule() -> None:
    # 10 ground truths: each true positive adds recall 0.1 > 1/40, so getThresholds keeps all 10
    # scores -> precision entries 0..9 are 1, entries 10..40 are 0.
    # AP40 = entries 1..9 of 40 = 9/40; AP11 = entries 0, 4, 8 of 11 = 3/11.
    results = evaluate_kitti(*scene(10))
    assert ap(results, "Car", "3d", "AP40") == pytest.approx([100 * 9 / 40] * LEVELS)
    assert ap(results, "Car", "3d", "AP11") == pytest.approx([100 * 3 / 11] * LEVELS)
    assert len(recall_thresholds(np.arange(10.0), 10)) == 10


def test_false_positive_above_every_true_positive() -> None:
    gt, det = scene(41)
    stray = objects(["Car"], ELSEWHERE_BBOX, ELSEWHERE_LOCATION)
    # Above all: at the i-th threshold, i + 1 TP and the FP -> precision (i + 1) / (i + 2); its
    # maximum to the right is 41 / 42 everywhere.
    assert_all(evaluate_kitti(gt, add(det, "000000", stray, [1000.0])), 100 * 41 / 42)
    # Below all: under the lowest threshold, so never counted.
    assert_all(evaluate_kitti(gt, add(det, "000000", stray, [-1.0])), 100.0)


def test_score_pass_and_precision_pass_match_differently() -> None:
    # A duplicate of the top detection, with a higher score, after it in the file. Score pass:
    # the duplicate (score 1000) is the TP. Precision pass, equal overlaps: the first in file
    # order wins, so from the second threshold on the duplicate is an FP: entry 0 is 1, then
    # (i + 1) / (i + 2), whose maximum to the right is 41 / 42.
    gt, det = scene(41)
    duplicate = objects(["Car"], det["000000"].labels.bbox[:1], det["000000"].labels.location[:1])
    results = evaluate_kitti(gt, add(det, "000000", duplicate, [1000.0]))
    assert ap(results, "Car", "3d", "AP40") == pytest.approx([100 * 41 / 42] * LEVELS)
    assert ap(results, "Car", "3d", "AP11") == pytest.approx([100 * (1 + 10 * 41 / 42) / 11] * 3)


def test_precision_pass_prefers_the_largest_overlap() -> None:
    # Image boxes 100 x 60 px at x1 = 0 (gt A), 20 (gt B), 10 (d1, score 1000) and -5 (d2, 500):
    # IoU(d1, A) = IoU(d1, B) = 90/110, IoU(d2, A) = 95/105, IoU(d2, B) = 75/125 < 0.7.
    # Score pass: A takes d1 (higher score), B is left: TP scores d1 and the 8 other cars' ->
    # 9 thresholds for 10 ground truths. Precision pass, from the second threshold: A takes d2
    # (larger overlap) and B takes d1, so precision is 1 throughout: AP40 8/40, AP11 3/11
    # (taking d1 by score would give 0.9 from entry 1 on: AP40 7.2/40).
    x1 = np.array([0.0, 20.0, 10.0, -5.0])
    bbox = np.c_[x1, np.full(4, 100.0), x1 + 100, np.full(4, 100 + BOX_HEIGHT_PX)]
    location = [[-10.0, 1.6, 30.0], [10.0, 1.6, 30.0], [0.0, 1.6, 60.0], [0.0, 1.6, 60.0]]
    pair = objects(["Car"] * 4, bbox, location)
    others_gt, others_det = scene(8)
    gt = {"000000": objects(["Car"] * 2, bbox[:2], location[:2]), "000001": others_gt["000000"]}
    det = {"000000": ScoredLabels(objects(["Car"] * 2, pair.bbox[2:], pair.location[2:]),
                                  np.array([1000.0, 500.0])),
           "000001": others_det["000000"]}  # fmt: skip
    results = evaluate_kitti(gt, det)
    assert ap(results, "Car", "2d", "AP40") == pytest.approx([100 * 8 / 40] * LEVELS)
    assert ap(results, "Car", "2d", "AP11") == pytest.approx([100 * 3 / 11] * LEVELS)


@pytest.mark.parametrize(("cls", "neutral"), [("Car", "Van"), ("Pedestrian", "Person_sitting")])
def test_neutral_ground_truth_is_neither_true_nor_false_positive(cls: str, neutral: str) -> None:
    gt, det = scene(41, cls)
    other = objects([neutral], ELSEWHERE_BBOX, ELSEWHERE_LOCATION)
    on_it = objects([cls], ELSEWHERE_BBOX, ELSEWHERE_LOCATION)
    results = evaluate_kitti(add(gt, "000000", other), add(det, "000000", on_it, [1000.0]))
    assert_all(results, 100.0, cls)


def test_detection_on_a_truck_is_a_false_positive() -> None:
    gt, det = scene(41)
    truck = objects(["Truck"], ELSEWHERE_BBOX, ELSEWHERE_LOCATION)
    on_it = objects(["Car"], ELSEWHERE_BBOX, ELSEWHERE_LOCATION)
    results = evaluate_kitti(add(gt, "000000", truck), add(det, "000000", on_it, [1000.0]))
    assert_all(results, 100 * 41 / 42)


def test_dont_care_regions_excuse_image_detections_only() -> None:
    gt, det = scene(41)
    region = objects(["DontCare"], [[1150, 50, 1400, 300]], [[-1000, -1000, -1000]], alpha=-10,
                     occluded=-1, truncated=-1)  # fmt: skip
    inside = objects(["Car"], ELSEWHERE_BBOX, ELSEWHERE_LOCATION)
    results = evaluate_kitti(add(gt, "000000", region), add(det, "000000", inside, [1000.0]))
    # Inside the region: not an FP in 2d (nor aos); the devkit's region has no 3D box, so it is
    # an FP in bev and 3d.
    assert_all(results, 100.0, metrics=("2d", "aos"))
    assert_all(results, 100 * 41 / 42, metrics=("bev", "3d"))
    # 60 % of the detection inside a region needs > 70 % (Car's overlap): an FP in 2d too.
    half = objects(["DontCare"], [[1240, 50, 1400, 300]], [[-1000, -1000, -1000]], alpha=-10,
                   occluded=-1, truncated=-1)  # fmt: skip
    results = evaluate_kitti(add(gt, "000000", half), add(det, "000000", inside, [1000.0]))
    assert_all(results, 100 * 41 / 42, metrics=("2d",))


def test_detections_below_the_minimum_height_are_ignored() -> None:
    gt, det = scene(41)
    for height, easy, harder in [
        (39.9, 100.0, 100 * 41 / 42),
        (40.0, 100 * 41 / 42, 100 * 41 / 42),
    ]:
        small = objects(["Car"], [[1200, 100, 1300, 100 + height]], ELSEWHERE_LOCATION)
        results = evaluate_kitti(gt, add(det, "000000", small, [1000.0]))
        # easy needs 40 px: 39.9 px is ignored there, and counted (an FP) at moderate and hard.
        assert ap(results, "Car", "2d") == pytest.approx([easy, harder, harder])


def test_ground_truth_outside_a_level_is_ignored() -> None:
    # 41 easy cars found, and 41 occluded (level 1: moderate and hard) cars not found.
    gt, det = scene(41)
    hidden, _ = scene(41, occluded=1)
    gt = {f"{int(k) + 10:06d}": v for k, v in hidden.items()} | gt
    results = evaluate_kitti(gt, det)
    # Moderate: 41 TPs of 82 reach recall 0.5 = 20/40, so 21 thresholds (recall 0 .. 20/40),
    # precision 1 at each: AP40 = 20/40, AP11 = entries 0, 4, ..., 20 = 6/11.
    assert ap(results, "Car", "3d", "AP40") == pytest.approx([100.0, 50.0, 50.0])
    assert ap(results, "Car", "3d", "AP11") == pytest.approx([100.0, 100 * 6 / 11, 100 * 6 / 11])


def test_overlap_must_strictly_exceed_the_minimum() -> None:
    # Car 0's detection keeps 70 of 100 px of width: image IoU exactly 0.7, not > 0.7. At 0.7 it
    # is an FP (scored last, so under every threshold) and car 0 is missed: 40 TPs of 41, each
    # adding recall 1/41 < 1/40, keep 40 thresholds: AP40 = 39/40, AP11 = 10/11.
    gt, det = scene(41)
    labels = det["000000"].labels
    narrowed = labels.bbox.copy()
    narrowed[0, 2] = narrowed[0, 0] + 70
    cut = ObjectLabels(labels.type, labels.truncated, labels.occluded, labels.alpha, narrowed,
                       labels.dimensions, labels.location, labels.rotation_y)  # fmt: skip
    score = det["000000"].score.copy()
    score[0] = -1.0
    results = evaluate_kitti(gt, det | {"000000": ScoredLabels(cut, score)})
    assert ap(results, "Car", "2d", "AP40") == pytest.approx([100 * 39 / 40] * LEVELS)
    assert ap(results, "Car", "2d", "AP11") == pytest.approx([100 * 10 / 11] * LEVELS)
    assert_all(results, 100.0, "Car@0.5", metrics=("2d",))
    assert_all(results, 100.0, "Car", metrics=("bev", "3d"))


def test_aos_from_alpha() -> None:
    # Every detection off by 90 deg in alpha: similarity (1 + cos 90)/2 = 0.5 for each TP.
    gt, det = scene(41, alpha=0.2 + np.pi / 2)
    results = evaluate_kitti(gt, det)
    assert_all(results, 50.0, metrics=("aos",))
    assert_all(results, 100.0, metrics=("2d", "bev", "3d"))


def test_result_lines_carry_scores() -> None:
    line = "Car -1 -1 0.20 10.00 100.00 110.00 160.00 1.50 1.60 3.90 -20.00 1.60 30.00 0.00 0.875\n"
    parsed = parse_results(line * 2)
    assert len(parsed) == 2 and parsed.score.tolist() == [0.875, 0.875]
    with pytest.raises(InputError, match=r"res\.txt:2: .*16"):
        parse_results(line + line.rsplit(" ", 1)[0] + "\n", "res.txt")


# ----------------------------------------------------------------------------- depth, disparity
def test_depth_metrics_by_hand() -> None:
    # (H, W) = (2, 3). Ground truth 90 m is excluded (not clipped), 0 has none; the prediction
    # 100 m is clamped to 80. Pixels left: (g, p) = (10, 12) and (20, 80).
    gt = np.array([[10.0, 20.0, 90.0], [0.0, 0.0, 0.0]])
    pred = np.array([[12.0, 100.0, 5.0], [7.0, 7.0, 7.0]])
    m = depth_metrics(gt, pred)
    assert m["abs_rel"] == pytest.approx((2 / 10 + 60 / 20) / 2)
    assert m["sq_rel"] == pytest.approx((4 / 10 + 3600 / 20) / 2)
    assert m["rmse"] == pytest.approx(np.sqrt((4 + 3600) / 2))
    assert m["rmse_log"] == pytest.approx(np.sqrt((np.log(1.2) ** 2 + np.log(4) ** 2) / 2))
    # ratios 1.2 and 4: 1.2 < 1.25; 4 > 1.25^3 = 1.95.
    assert (m["delta1"], m["delta2"], m["delta3"]) == (0.5, 0.5, 0.5)
    # A prediction of 0 m is clamped to 1e-3 m: abs_rel |10 - 0.001| / 10.
    assert depth_metrics(gt[:1, :1], np.zeros((1, 1)))["abs_rel"] == pytest.approx(0.9999)
    with pytest.raises(ValueError, match="no ground-truth depth"):
        depth_metrics(np.full((2, 3), 85.0), pred)


def test_depth_from_disparity_and_garg_crop() -> None:
    fu, baseline = 700.0, 0.5  # f B = 350 px m
    gt = np.zeros((10, 20))
    gt[5, 4], gt[0, 4] = 35.0, 35.0  # 10 m; row 0 is above Garg's crop
    pred = np.zeros((10, 20))
    pred[5, 4], pred[0, 4] = 17.5, 350.0  # 20 m and 1 m
    full = depth_metrics_from_disparity(gt, pred, fu, baseline)
    assert full["abs_rel"] == pytest.approx((10 / 10 + 9 / 10) / 2)
    cropped = depth_metrics_from_disparity(gt, pred, fu, baseline, garg_crop=True)
    assert cropped["abs_rel"] == pytest.approx(1.0)
    # Rows int(4.08) = 4 .. int(9.92) = 9 (exclusive); columns int(0.72) = 0 .. int(19.28) = 19.
    mask = garg_crop_mask(10, 20)
    assert np.flatnonzero(mask.any(axis=1)).tolist() == [4, 5, 6, 7, 8]
    assert np.flatnonzero(mask.any(axis=0)).tolist() == list(range(19))
    # No predicted disparity is infinitely far: clamped to 80 m.
    assert depth_metrics_from_disparity(gt, np.zeros((10, 20)), fu, baseline)["abs_rel"] == 7.0
    assert mean_metrics([{"rmse": 1.0}, {"rmse": 3.0}]) == {"rmse": 2.0}


def test_disparity_metrics_by_hand() -> None:
    gt = np.array([[10.0, 0.0, 100.0], [50.0, 2.0, 0.0]])
    pred = np.array([[14.0, 5.0, 104.0], [52.0, 6.0, 0.0]])
    # errors 4 (40 %: bad), 4 (4 %: not bad), 2 (not > 3 px), 4 (200 %: bad); 0 = no ground truth.
    assert disparity_metrics(gt, pred) == pytest.approx({"epe": 14 / 4, "d1_all": 50.0})
    pooled = DisparityErrorSums.from_arrays(gt, pred) + DisparityErrorSums.from_arrays(
        np.array([[20.0]]), np.array([[20.0]])
    )
    assert pooled.metrics() == pytest.approx({"epe": 14 / 5, "d1_all": 40.0})


# ----------------------------------------------------------------------------- command line
def test_kitti_command_line(tmp_path: Path, capsys) -> None:
    gt, det = scene(41)
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    for frame, labels in gt.items():
        (tmp_path / "gt" / f"{frame}.txt").write_text(labels.to_text())
    for frame, found in list(det.items())[:-1]:  # the last frame has no result file
        lines = found.labels.to_text().splitlines()
        text = "".join(f"{line} {s:.3f}\n" for line, s in zip(lines, found.score, strict=True))
        (tmp_path / "pred" / f"{frame}.txt").write_text(text)
    out = tmp_path / "ap.json"
    args = ["score", "kitti", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred")]
    assert model_main([*args, "--json", str(out), "--classes", "Car"]) == 0
    results = json.loads(out.read_text())
    assert set(results) == {"Car", "Car@0.5"} and set(results["Car"]) == {"2d", "bev", "3d", "aos"}
    # 40 of 41 found, each adding recall 1/41: 40 thresholds -> AP40 39/40.
    assert results["Car"]["3d"]["AP40"] == pytest.approx([100 * 39 / 40] * LEVELS)
    assert "Car (IoU 0.70)" in capsys.readouterr().out
    (tmp_path / "pred" / "000000.txt").write_text("Car 0 0 0.2 1 2 3\n")
    assert model_main(args) == 2
    assert "000000.txt:1" in capsys.readouterr().err


def test_depth_and_disparity_command_lines(tmp_path: Path, capsys) -> None:
    fu, baseline = 700.0, 0.5
    P2 = np.array([[fu, 0, 600, 0], [0, fu, 180, 0], [0, 0, 1, 0]])
    P3 = P2.copy()
    P3[0, 3] = -fu * baseline
    calib = Calibration(P2, P2, P2, P3, np.eye(3), np.eye(3, 4), np.eye(3, 4))
    for folder in ("gt", "pred", "calib"):
        (tmp_path / folder).mkdir()
    gt = np.zeros((6, 8))
    gt[2, 3], gt[4, 5] = 35.0, 10.0  # 10 m and 35 m
    pred = gt.copy()
    pred[2, 3] = 17.5  # error 17.5 px (bad) -> 20 m
    (tmp_path / "gt" / "000007.png").write_bytes(encode_disparity_png(gt))
    (tmp_path / "pred" / "000007.png").write_bytes(encode_disparity_png(pred))
    (tmp_path / "calib" / "000007.txt").write_text(format_calibration(calib))
    out = tmp_path / "d.json"
    disparity_args = ["score", "disparity", "--gt", str(tmp_path / "gt")]
    assert model_main([*disparity_args, "--pred", str(tmp_path / "pred"),
                 "--json", str(out)]) == 0  # fmt: skip
    assert json.loads(out.read_text())["d1_all"] == pytest.approx(50.0)
    depth_args = ["score", "depth", "--gt-disparity", str(tmp_path / "gt"), "--pred-disparity",
                  str(tmp_path / "pred"), "--calib", str(tmp_path / "calib")]  # fmt: skip
    assert model_main([*depth_args, "--json", str(out)]) == 0
    assert json.loads(out.read_text())["abs_rel"] == pytest.approx((1.0 + 0.0) / 2)
    (tmp_path / "pred" / "000007.png").unlink()
    assert model_main(depth_args) == 2
    assert "pred/000007.png" in capsys.readouterr().err


# ----------------------------------------------------------------------------- box errors
def test_box_errors_name_the_vertical_offset_and_the_missed_object() -> None:
    """Ten cars at 30 m: nine detected 0.5 m too low (bottom y + 0.5), one missed. The bottom's
    error and sign, the shares found and tight, and the 3D IoU with the truth's own vertical
    extent are what the table must say; a perfect centre and size give zero errors."""
    gt, det = scene(10)
    frame = next(iter(det))
    moved = det[frame].labels.location.copy()
    moved[:, 1] += 0.5
    kept = np.arange(9)
    labels = det[frame].labels
    shifted = objects(["Car"] * 9, labels.bbox[kept], moved[kept])
    table = box_errors(gt, {frame: ScoredLabels(shifted, det[frame].score[kept])})
    everything = table["all"]
    assert everything["objects"] == 10 and everything["found"] == pytest.approx(0.9)
    assert everything["abs_bottom_y_m"] == pytest.approx(0.5)
    assert everything["bottom_y_bias_m"] == pytest.approx(0.5)
    assert everything["abs_x_m"] == everything["abs_z_m"] == everything["abs_h_m"] == 0.0
    assert everything["bev_iou"] == pytest.approx(1.0)
    # Vertical overlap 1.0 of 1.5 m: 3D IoU (1.0) / (2.0) = 0.5, below 0.7; own vertical: 1.
    assert everything["iou_3d"] == pytest.approx(0.5)
    assert everything["3d_tight"] == 0.0 and everything["3d_tight_own_vertical"] == 1.0
    assert table["20-40 m"]["objects"] == 10 and table["0-20 m"]["objects"] == 0
    lines = box_error_table({"network": table})
    assert any("| network | all | 10 | 0.90 |" in line for line in lines)
    assert any("0.50 (+0.50)" in line for line in lines)
