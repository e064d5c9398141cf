"""pipeline.geometry.anchors (grid, anchor boxes, search) and stages.rpn_targets (3D-RPN
targets)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.anchor_sweep import DEFAULT_NAME
from pipeline.cli import main
from pipeline.config import AnchorConfig, AnchorTemplate, PipelineConfig, car_templates
from pipeline.geometry.anchors import AnchorGrid, AnchorIndex
from pipeline.geometry.boxes3d import box_corners
from pipeline.geometry.uvd import decode, pad_disparity, pairwise_iou
from pipeline.io.frame import Frame
from pipeline.io.labels import ObjectLabels
from pipeline.testdata import make_stereo_dataset
from stages import rpn_targets, uvd_boxes
from tests.test_uvd import (
    BASELINE,
    CU,
    CV,
    FU,
    FV,
    HEIGHT,
    REAL_FRAMES,
    WIDTH,
    real_frame,
    simple_calibration,
)

CAR_HWL = (1.526, 1.629, 3.883)
#: The earlier default: Car templates at yaw 0 and pi/2, no disparity offset.
TWO_YAWS = PipelineConfig(anchors=AnchorConfig(templates=car_templates((0.0, math.pi / 2))))
#: Two Car templates (the second between the levels) and a Pedestrian one, also offset, so that
#: classes are kept apart and the brute force sees offsets of both.
CARS = (AnchorTemplate("Car", *CAR_HWL, 0.0), AnchorTemplate("Car", *CAR_HWL, math.pi / 2, 8 / 3))
PEDESTRIAN = AnchorTemplate("Pedestrian", 1.76, 0.66, 0.84, 0.0, 2.0)
THREE_TEMPLATES = PipelineConfig(anchors=AnchorConfig(templates=(*CARS, PEDESTRIAN)))
#: Its Car templates alone (the real frames' brute force shares THREE_TEMPLATES' boxes).
CAR_TEMPLATES = PipelineConfig(anchors=AnchorConfig(templates=CARS))


def padded_boxes(out: dict) -> np.ndarray:
    """stages.uvd_boxes output -> (N, 6) padded object boxes px."""
    boxes = np.concatenate([out["objects.uvd_min"], out["objects.uvd_max"]], axis=1)
    return pad_disparity(boxes, PipelineConfig().grid.disparity_stride)


# ----------------------------------------------------------------------------- the grid
def test_grid_shape_and_indexing() -> None:
    grid = AnchorGrid.for_image(simple_calibration(), HEIGHT, WIDTH, PipelineConfig())
    templates = len(PipelineConfig().anchors.templates)
    assert grid.shape == (templates, 48, 93, 310)  # ceil(370 / 4) = 93 rows, 1240 / 4 = 310
    assert grid.size == templates * 48 * 93 * 310
    voxel = (3 * 93 + 5) * 310 + 7
    np.testing.assert_array_equal(grid.voxel_uvd([voxel]), [[4 * 7 + 1.5, 4 * 5 + 1.5, 12.0]])
    template, found = grid.split_index([grid.num_voxels + voxel])
    assert (template[0], found[0]) == (1, voxel)
    assert grid.flatten(1, 3, 5, 7) == grid.num_voxels + voxel == grid.anchor_index(1, [voxel])
    with pytest.raises(ValueError, match="anchor indices"):
        grid.split_index([grid.size])
    with pytest.raises(ValueError, match="anchor k"):
        grid.flatten(0, 48, 0, 0)


def test_flat_index_round_trip() -> None:
    """flatten and unflatten are inverses over the whole (T, D, Hs, Ws) grid of an asymmetric
    shape, and the flat index is the C order of that shape."""
    index = AnchorIndex((3, 5, 7, 11), stride=4)
    flat = np.arange(index.size)
    coords = index.unflatten(flat)
    np.testing.assert_array_equal(index.flatten(*coords), flat)
    np.testing.assert_array_equal(np.stack(coords), np.indices((3, 5, 7, 11)).reshape(4, -1))
    t, k, j, i = (np.array([2]), np.array([4]), np.array([6]), np.array([10]))
    assert index.flatten(t, k, j, i)[0] == ((2 * 5 + 4) * 7 + 6) * 11 + 10 == index.size - 1
    with pytest.raises(ValueError, match="anchor j"):
        index.flatten(0, 0, 7, 0)


def _crop_arithmetic(index: np.ndarray, shape: tuple, offset: tuple, size: tuple, stride: int):
    """The crop re-indexing as the loader wrote it before AnchorIndex owned it (model/data)."""
    _, _, rows, cols = shape
    dj, di = offset[1] // stride, offset[0] // stride
    hs, ws = size[0] // stride, size[1] // stride
    level, rest = np.divmod(index, rows * cols)
    j, i = np.divmod(rest, cols)
    j, i = j - dj, i - di
    inside = (j >= 0) & (j < hs) & (i >= 0) & (i < ws)
    return (level * hs + j) * ws + i, inside


@pytest.mark.parametrize(("offset", "size"), [((64, 40), (256, 512)), ((0, 0), (384, 1248)),
                                               ((1000, 200), (256, 512))])  # fmt: skip
def test_reindex_for_crop_equals_crop_arithmetic(offset: tuple, size: tuple) -> None:
    """Crops inside the grid, padding past it (collate) and a crop reaching past its corner."""
    index = AnchorIndex((6, 48, 94, 311), stride=4)
    flat = np.random.default_rng(3).integers(0, index.size, 20_000)
    got, inside = index.reindex_for_crop(flat, offset, size)
    expected, expected_inside = _crop_arithmetic(flat, index.shape, offset, size, 4)
    np.testing.assert_array_equal(inside, expected_inside)
    np.testing.assert_array_equal(got[inside], expected[inside])
    assert inside.sum() > 0 and (size != (384, 1248) or inside.all())
    crop = index.crop(size)
    assert crop.shape == (6, 48, size[0] // 4, size[1] // 4)
    t, k, j, i = index.unflatten(flat[inside])
    np.testing.assert_array_equal(crop.unflatten(got[inside]),
                                  (t, k, j - offset[1] // 4, i - offset[0] // 4))  # fmt: skip
    with pytest.raises(ValueError, match="multiples of the stride"):
        index.reindex_for_crop(flat, (2, 0), size)


def test_hand_computed_anchor_boxes() -> None:
    """Template h=2, w=1, l=4, yaw 0 in the simple camera: centre z = fu*b/d, x = (u-cu) z/fu,
    y = (v-cv) z/fv; the box lies right of and below the optical axis, so the extremes are
    u from (x -+ 2)/(z +- 0.5), v from (y -+ 1)/(z +- 0.5), d from z -+ 0.5."""
    config = PipelineConfig(anchors=AnchorConfig(templates=(AnchorTemplate("Car", 2, 1, 4, 0),)))
    grid = AnchorGrid.for_image(simple_calibration(), HEIGHT, WIDTH, config)
    _, rows, cols = grid.voxel_shape
    for k, j, i in ((10, 70, 200), (3, 80, 300)):
        u, v, d = 4 * i + 1.5, 4 * j + 1.5, 4.0 * k
        z = FU * BASELINE / d
        x, y = (u - CU) * z / FU, (v - CV) * z / FV
        assert x > 2 and y > 1
        low = [
            CU + FU * (x - 2) / (z + 0.5),
            CV + FV * (y - 1) / (z + 0.5),
            FU * BASELINE / (z + 0.5),
        ]
        high = [
            CU + FU * (x + 2) / (z - 0.5),
            CV + FV * (y + 1) / (z - 0.5),
            FU * BASELINE / (z - 0.5),
        ]
        middle, half = (low[2] + high[2]) / 2, max(high[2] - low[2], 4.0) / 2
        low[2], high[2] = middle - half, middle + half
        box = grid.voxel_boxes([(k * rows + j) * cols + i])[0, 0]
        np.testing.assert_allclose(box, low + high, rtol=1e-10)
    assert high[2] - low[2] == pytest.approx(4.0)  # the far voxel is padded


def test_invalid_anchors_and_k0() -> None:
    """In the simple camera the centre depth is fu*b/d exactly: with the yaw pi/2 template the
    corners reach z - l/2, invalid below 0.5 m, i.e. for d > 350 / (0.5 + l/2) = 143.3 px."""
    grid = AnchorGrid.for_image(simple_calibration(), 64, 96, TWO_YAWS)
    boxes = grid.all_boxes(np.float64)
    assert boxes.shape == (2, 48, 16, 24, 6) and np.isnan(boxes[:, 0]).all()
    d = 4.0 * np.arange(48)
    expected_invalid = (FU * BASELINE / np.maximum(d, 1e-9) - CAR_HWL[2] / 2 < 0.5) & (d > 0)
    np.testing.assert_array_equal(np.isnan(boxes[1, :, :, :, 0]).all(axis=(1, 2)),
                                  expected_invalid | (d == 0))  # fmt: skip
    assert expected_invalid.sum() == 12  # k = 36 .. 47
    assert not np.isnan(boxes[0, 1:]).any()
    columns = np.broadcast_to(~expected_invalid[1:, None], (47, 24))
    np.testing.assert_array_equal(grid.valid_columns(1)[1:], columns)
    # A 4.5 m long template is invalid for d > 350 / (0.5 + 2.25) = 127.3 px: from k = 32 at
    # d = 4k, from k = 31 when its anchors sit at d = 4k + 3.5.
    for offset_px, first in ((0.0, 32), (3.5, 31)):
        template = AnchorTemplate("Car", 1.5, 1.6, 4.5, math.pi / 2, offset_px)
        config = PipelineConfig(anchors=AnchorConfig(templates=(template,)))
        shifted = AnchorGrid.for_image(simple_calibration(), 64, 96, config)
        invalid = ~shifted.valid_columns(0)[1:, 0]
        np.testing.assert_array_equal(np.flatnonzero(invalid) + 1, np.arange(first, 48))
    with pytest.raises(ValueError, match="disparity_offset_px"):
        AnchorGrid.for_image(simple_calibration(), 64, 96, PipelineConfig(anchors=AnchorConfig(
            templates=car_templates((0.0,), (4.0,)))))  # fmt: skip


def test_invalid_anchors_inside_equal_their_definition() -> None:
    """invalid_anchors_inside, found from the invalid columns alone, lists exactly the anchors of
    anchors_inside without a box, for regions reaching into, beside and short of the invalid
    levels (k >= 36 of the yaw pi/2 template in the simple camera)."""
    grid = AnchorGrid.for_image(simple_calibration(), 64, 96, TWO_YAWS)
    boxes = grid.all_boxes(np.float64).reshape(-1, 6)
    everywhere_near = [-np.inf, -np.inf, 140, np.inf, np.inf, np.inf]
    regions = ([10, 5, 100, 60, 40, 190], everywhere_near, [30, 20, 0, 31, 21, 150],
               [0, 0, 10, 90, 60, 130], [50, 70, 150, 60, 80, 190])  # fmt: skip
    found = 0
    for region in regions:
        inside = grid.anchors_inside(np.array(region, dtype=float), [0, 1])
        expected = inside[np.isnan(boxes[inside, 0])]
        invalid = grid.invalid_anchors_inside(np.array(region, dtype=float), [0, 1])
        np.testing.assert_array_equal(invalid, expected)
        found += len(invalid)
    assert found > 1000  # the regions do reach invalid anchors


def test_boxes_agree_with_all_boxes() -> None:
    frame = real_frame("000002")
    grid = AnchorGrid.for_image(frame.calib, 96, 160, PipelineConfig())
    full = grid.all_boxes(np.float64).reshape(-1, 6)
    picks = np.random.default_rng(1).integers(0, grid.size, 500)
    np.testing.assert_array_equal(grid.boxes(picks), full[picks])
    assert grid.all_boxes().dtype == np.float32


def test_object_centred_on_a_voxel_matches_its_anchor() -> None:
    """An object whose centre back-projects from a voxel, given its own size and yaw as template,
    is its anchor: IoU 1; half a pixel off in u and v and 0.2 px in d it stays near 1."""
    frame = real_frame("000002")
    rng = np.random.default_rng(2)
    for _ in range(6):
        h, w, length, yaw = *rng.uniform([1.4, 1.5, 3.5], [1.8, 1.9, 4.5]), rng.uniform(-3, 3)
        config = PipelineConfig(
            anchors=AnchorConfig(templates=(AnchorTemplate("Car", h, w, length, yaw),))
        )
        grid = AnchorGrid.for_image(frame.calib, frame.height, frame.width, config)
        k, j, i = rng.integers([2, 40, 60], [30, 60, 250])
        voxel = (k * grid.voxel_shape[1] + j) * grid.voxel_shape[2] + i
        anchor = grid.voxel_boxes([voxel])[0]
        for offset, least in (((0.0, 0.0, 0.0), 1 - 1e-9), ((0.5, -0.5, 0.2), 0.85)):
            centre = frame.calib.uvd_to_rect(grid.voxel_uvd([voxel])[0] + offset)
            location = centre + [0, h / 2, 0]
            objects = _labels(frame, [("Car", location, (h, w, length), yaw, 0)])
            out = uvd_boxes.run(dataclasses.replace(frame, labels=objects), config, {})
            assert pairwise_iou(anchor, padded_boxes(out))[0, 0] >= least


def test_crop_shifts_anchors() -> None:
    """A crop by (du, dv) = multiples of the stride maps P to A @ P; the crop's anchor at voxel
    (k, j, i) is the full frame's anchor at (k, j + dv/s, i + du/s) shifted by (-du, -dv)."""
    frame = real_frame("000002")
    du, dv, crop_w, crop_h = 64, 40, 512, 256
    shift = np.array([[1, 0, -du], [0, 1, -dv], [0, 0, 1.0]])
    cropped = dataclasses.replace(frame.calib, P2=shift @ frame.calib.P2, P3=shift @ frame.calib.P3)
    assert cropped.cu == pytest.approx(frame.calib.cu - du)
    config = PipelineConfig()
    full = AnchorGrid.for_image(frame.calib, frame.height, frame.width, config)
    crop = AnchorGrid.for_image(cropped, crop_h, crop_w, config)
    depth, rows, cols = crop.voxel_shape
    k, j, i = (a.reshape(-1) for a in np.meshgrid([1, 7, 25, 44], np.arange(rows),
                                                  np.arange(cols), indexing="ij"))  # fmt: skip
    _, full_rows, full_cols = full.voxel_shape
    s = config.grid.stride
    expected = full.voxel_boxes((k * full_rows + j + dv // s) * full_cols + i + du // s)
    expected -= [du, dv, 0, du, dv, 0]
    got = crop.voxel_boxes((k * rows + j) * cols + i)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    assert np.isnan(got[1, k == 44]).all()  # the near yaw pi/2 anchors are invalid in both
    np.testing.assert_allclose(got, expected, atol=1e-7)


def test_candidates_hold_every_anchor_reaching_the_threshold() -> None:
    """candidate_anchors against the IoU of every anchor of a small grid, for boxes far, near
    (anchors much larger than the box are cut by column and row), huge, thin and off the image,
    at the thresholds the targets use: never one missing, and few extra."""
    frame = real_frame("000002")
    config = PipelineConfig()
    grid = AnchorGrid.for_image(frame.calib, 96, 160, config)
    every = grid.all_boxes(np.float64).reshape(-1, 6)
    boxes = [[60, 30, 10, 90, 50, 14.0], [20, 10, 60, 150, 90, 120.0], [-50, -20, 30, 300, 200,
             170.0], [70, 40, 2, 74, 44, 6.0], [100, 20, 40, 180, 70, 44.0], [5, 5, 140, 30, 30,
             150.0]]  # fmt: skip
    templates = list(range(len(config.anchors.templates)))
    found = 0
    for box in boxes:
        iou = np.nan_to_num(pairwise_iou(every, np.array([box]))[:, 0])
        for threshold in (0.5, 0.35, 0.175, 0.0):
            candidates = grid.candidate_anchors(np.array(box), templates, threshold)
            reaching = np.flatnonzero(iou >= threshold if threshold > 0 else iou > 0)
            assert np.isin(reaching, candidates).all(), (box, threshold)
            assert (np.diff(candidates) > 0).all()
            assert len(candidates) <= 2 * len(reaching) + 50, (box, threshold)
            found += len(reaching)
    assert found > 5_000


def test_candidate_search_needs_rectified_form() -> None:
    calib = simple_calibration()
    skewed = dataclasses.replace(calib, P2=calib.P2 + [[0, 1, 0, 0], [0] * 4, [0] * 4])
    grid = AnchorGrid.for_image(skewed, HEIGHT, WIDTH, PipelineConfig())
    with pytest.raises(ValueError, match="rectified"):
        grid.candidate_voxels(np.array([500, 100, 10, 600, 200, 14.0]), 0, 0.35)


# ----------------------------------------------------------------------------- brute force
def _labels(frame: Frame, objects: list[tuple]) -> ObjectLabels:
    """(type, location, (h, w, l), rotation_y, occluded[, bbox]) rows -> labels whose 2D boxes
    are their projected corners clipped to the image (or the bbox given)."""
    count = len(objects)
    location = np.array([o[1] for o in objects], dtype=np.float64)
    dimensions = np.array([o[2] for o in objects], dtype=np.float64)
    rotation_y = np.array([o[3] for o in objects], dtype=np.float64)
    corners = box_corners(dimensions, location, rotation_y)
    bbox = np.zeros((count, 4))
    for n, row in enumerate(objects):
        if len(row) > 5:
            bbox[n] = row[5]
            continue
        uv = frame.calib.project_rect_to_uvd(corners[n])[:, :2]
        bbox[n] = np.clip([*uv.min(axis=0), *uv.max(axis=0)], 0,
                          [frame.width - 1, frame.height - 1] * 2)  # fmt: skip
    return ObjectLabels(tuple(o[0] for o in objects), np.zeros(count),
                        np.array([o[4] for o in objects], np.int8), np.zeros(count), bbox,
                        dimensions, location, rotation_y)  # fmt: skip


def synthetic_scene(crop: tuple[int, int, int, int] | None = None) -> Frame:
    """Frame 000002's calibration with objects that exercise every matching rule; with crop
    (du, dv, W, H) px, of the W x H crop at offset (du, dv) (P2, P3 -> A @ P, 2D boxes moved)."""
    frame = real_frame("000002")
    du, dv = crop[:2] if crop else (0, 0)
    if crop:
        move = np.array([[1.0, 0, -du], [0, 1.0, -dv], [0, 0, 1.0]])
        calib = dataclasses.replace(frame.calib, P2=move @ frame.calib.P2, P3=move @ frame.calib.P3)
        frame = dataclasses.replace(frame, calib=calib, width=crop[2], height=crop[3])
    car = CAR_HWL
    objects = [
        ("Car", (0.5, 1.65, 3.2), car, 0.1, 0),  # near: invalid yaw pi/2 anchors inside
        ("Car", (-3.0, 1.65, 8.0), car, 1.5, 0),
        ("Car", (4.0, 1.65, 15.0), car, -0.4, 1),
        ("Car", (-6.0, 1.65, 40.0), car, 1.6, 0),  # far: only its best anchor is positive
        ("Car", (2.0, 1.65, 25.0), car, 0.0, 3),  # difficulty -1: blocking
        ("Car", (-12.0, 1.65, 6.0), car, 0.3, 0),  # centre left of the image: blocking
        ("Car", (3.0, 1.65, 1.2), car, math.pi / 2, 0, (800 - du, 150 - dv, 1241 - du, 374 - dv)),
        ("Van", (-1.5, 1.9, 12.0), (2.2, 1.9, 5.1), 0.3, 0),  # neutral for Car
        ("Truck", (-8.0, 1.9, 20.0), (3.0, 2.5, 10.0), 1.5, 0),  # background
        ("Pedestrian", (2.0, 1.65, 10.0), (1.76, 0.66, 0.84), 0.5, 0),
        ("Person_sitting", (-2.0, 1.65, 7.0), (1.2, 0.6, 0.9), 0.0, 0),  # neutral: Pedestrian
        ("Cyclist", (5.0, 1.65, 18.0), (1.74, 0.6, 1.76), 1.0, 0),
        (
            "DontCare",
            (-1000, -1000, -1000),
            (-1, -1, -1),
            -10,
            0,
            (1000 - du, 160 - dv, 1100 - du, 200 - dv),
        ),
    ]
    return dataclasses.replace(frame, labels=_labels(frame, objects))


def reference_anchor_boxes(frame: Frame, config: PipelineConfig) -> np.ndarray:
    """(T, D, Hs, Ws, 6) float64 padded anchor boxes px of the frame, computed from scratch: each
    template's 8 corners about its centre uvd_to_rect(u, v, 4k + its disparity offset), projected
    with P2 and P3 term by term; NaN at k = 0 and where a corner is nearer than 0.5 m."""
    grid = config.grid
    depth, rows, cols = grid.grid_shape(frame.height, frame.width)
    templates = config.anchors.templates
    j, i = (a.reshape(-1) for a in np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij"))
    signs = np.array(np.meshgrid([-1, 1], [0, 1], [-1, 1], indexing="ij")).reshape(3, 8)
    out = np.full((len(templates), depth, rows, cols, 6), np.nan)

    def project(P: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple:
        w = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]
        u = (P[0, 0] * x + P[0, 1] * y + P[0, 2] * z + P[0, 3]) / w
        return u, (P[1, 0] * x + P[1, 1] * y + P[1, 2] * z + P[1, 3]) / w

    for k in range(1, depth):
        for t, template in enumerate(templates):
            d = np.full(len(i), 4.0 * k + template.disparity_offset_px)
            centre = frame.calib.uvd_to_rect(np.stack([4 * i + 1.5, 4 * j + 1.5, d], axis=1))
            c, s = math.cos(template.rotation_y), math.sin(template.rotation_y)
            along, up, across = signs[0] * template.l / 2, signs[1] - 0.5, signs[2] * template.w / 2
            x = centre[:, :1] + c * along + s * across
            y = centre[:, 1:2] - up * template.h
            z = centre[:, 2:] - s * along + c * across
            u, v = project(frame.calib.P2, x, y, z)
            d = u - project(frame.calib.P3, x, y, z)[0]
            box = np.stack([u.min(1), v.min(1), d.min(1), u.max(1), v.max(1), d.max(1)], axis=1)
            box = pad_disparity(box, grid.disparity_stride)
            box[z.min(axis=1) < config.anchors.min_corner_depth_m] = np.nan
            out[t, k] = box.reshape(rows, cols, 6)
    return out


def test_all_boxes_equal_reference() -> None:
    frame = dataclasses.replace(real_frame("000002"), width=160, height=96)
    grid = AnchorGrid.for_image(frame.calib, frame.height, frame.width, THREE_TEMPLATES)
    reference = reference_anchor_boxes(frame, THREE_TEMPLATES)
    got = grid.all_boxes(np.float64)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(reference))
    np.testing.assert_allclose(got, reference, rtol=1e-10, atol=1e-9)


@pytest.fixture(scope="module")
def full_grid_boxes() -> np.ndarray:
    """(3, D, Hs, Ws, 6) reference boxes of THREE_TEMPLATES on frame 000002's calibration."""
    return reference_anchor_boxes(real_frame("000002"), THREE_TEMPLATES)


def _iou_with(boxes: np.ndarray, box: np.ndarray) -> np.ndarray:
    """boxes (A, 6), box (6,) padded px -> (A,) IoU, 0 for NaN boxes (only overlaps computed)."""
    iou = np.zeros(len(boxes))
    with np.errstate(invalid="ignore"):
        near = np.flatnonzero(np.all(boxes[:, :3] < box[3:], 1) & np.all(boxes[:, 3:] > box[:3], 1))
    iou[near] = pairwise_iou(boxes[near], box[None])[:, 0]
    return iou


def reference_targets(
    frame: Frame, config: PipelineConfig, all_boxes: np.ndarray
) -> tuple[dict[int, int], np.ndarray]:
    """The matching rules applied to every anchor of the grid: {positive: label row}, ignored."""
    templates = len(config.anchors.templates)
    depth, rows, cols = config.grid.grid_shape(frame.height, frame.width)
    voxels = depth * rows * cols
    k, j, i = (a.reshape(-1) for a in np.meshgrid(np.arange(depth), np.arange(rows),
                                                  np.arange(cols), indexing="ij"))  # fmt: skip
    out = uvd_boxes.run(frame, config, {})
    objects, labels = padded_boxes(out), frame.labels
    matched = out["objects.in_volume"] & (labels.difficulty() >= 0)
    neutral = dict(config.anchors.neutral_types)
    positives: dict[int, int] = {}
    ignored: list[np.ndarray] = []
    for kind in dict.fromkeys(t.object_type for t in config.anchors.templates):
        ts = [t for t in range(templates) if config.anchors.templates[t].object_type == kind]
        flat = np.concatenate([t * voxels + np.arange(voxels) for t in ts])
        boxes = all_boxes[ts].reshape(-1, 6)
        # Every anchor's centre (u, v, 4k + the template's offset), in the order of flat.
        offsets = [config.anchors.templates[t].disparity_offset_px for t in ts]
        uvd = np.concatenate([np.stack([4 * i + 1.5, 4 * j + 1.5, 4.0 * k + o], axis=1)
                              for o in offsets])  # fmt: skip
        placed = np.tile(k > 0, len(ts))
        best_iou, best_row = np.zeros(len(flat)), np.full(len(flat), -1)
        ignore = np.zeros(len(flat), bool)
        forced = []
        for n, name in enumerate(labels.type):
            x1, y1, x2, y2 = labels.bbox[n]
            in_2d = (uvd[:, 0] >= x1) & (uvd[:, 0] <= x2) & (uvd[:, 1] >= y1) & (uvd[:, 1] <= y2)
            if name == "DontCare":
                ignore |= in_2d & placed
            if name != kind and name != neutral.get(kind):
                continue
            if np.isnan(objects[n, 0]):
                c = box_corners(labels.dimensions[n], labels.location[n], labels.rotation_y[n])[0]
                least = frame.calib.project_rect_to_uvd(c[c[:, 2] >= 0.5])[:, 2].min()
                ignore |= in_2d & (uvd[:, 2] >= least) & placed
                continue
            in_box = np.all((uvd >= objects[n, :3]) & (uvd <= objects[n, 3:]), axis=1) & placed
            ignore |= in_box & np.isnan(boxes[:, 0])
            iou = _iou_with(boxes, objects[n])
            if name == kind and matched[n]:
                better = iou > best_iou
                best_iou[better], best_row[better] = iou[better], n
                if iou.max() > 0:
                    forced.append((iou.max(), int(np.argmax(iou)), n))
            else:
                ignore |= iou >= config.anchors.negative_iou
        positive = best_iou >= config.anchors.positive_iou
        for _, at, n in sorted(forced):
            positive[at], best_row[at] = True, n
        ignore |= best_iou >= config.anchors.negative_iou
        positives.update(zip(flat[positive].tolist(), best_row[positive].tolist(), strict=True))
        ignored.append(flat[ignore & ~positive])
    return positives, np.sort(np.concatenate(ignored))


def run_stage(frame: Frame, config: PipelineConfig) -> dict:
    """stages.uvd_boxes then stages.rpn_targets."""
    return rpn_targets.run(frame, config, uvd_boxes.run(frame, config, {}))


@pytest.mark.parametrize("case", ["synthetic", "000001", "000002"])
def test_targets_equal_brute_force(case: str, full_grid_boxes: np.ndarray) -> None:
    frame = synthetic_scene() if case.startswith("synthetic") else real_frame(case)
    config = THREE_TEMPLATES if case == "synthetic" else CAR_TEMPLATES
    out = run_stage(frame, config)
    positives, ignored = reference_targets(frame, config, full_grid_boxes)
    assert dict(zip(out["anchor_pos_index"].tolist(), out["anchor_pos_object"].tolist(),
                    strict=True)) == positives  # fmt: skip
    np.testing.assert_array_equal(out["anchor_ignore_index"], ignored)
    if case == "synthetic":  # every rule had something to do
        assert set(positives.values()) == {0, 1, 2, 3, 9}  # the in-volume Cars and Pedestrian
        assert np.isnan(full_grid_boxes.reshape(-1, 6)[ignored, 0]).any()  # invalid, near row 0


def test_default_targets_equal_brute_force() -> None:
    """The default templates (yaws and disparity offsets) on a 704 x 192 crop of the scene, small
    enough for the brute force to hold every box."""
    frame = synthetic_scene(crop=(400, 100, 704, 192))
    config = PipelineConfig()
    out = run_stage(frame, config)
    positives, ignored = reference_targets(frame, config, reference_anchor_boxes(frame, config))
    assert dict(zip(out["anchor_pos_index"].tolist(), out["anchor_pos_object"].tolist(),
                    strict=True)) == positives  # fmt: skip
    np.testing.assert_array_equal(out["anchor_ignore_index"], ignored)
    templates, _ = AnchorGrid.for_image(frame.calib, 192, 704, config).split_index(
        out["anchor_pos_index"]
    )
    offset = [config.anchors.templates[t].disparity_offset_px > 0 for t in templates]
    assert set(positives.values()) == {2, 3} and any(offset)  # the Cars inside the crop


# ----------------------------------------------------------------------------- invariants
@pytest.mark.parametrize("frame_id", [*REAL_FRAMES, "synthetic"])
def test_target_invariants(frame_id: str) -> None:
    frame = synthetic_scene() if frame_id == "synthetic" else real_frame(frame_id)
    config = PipelineConfig()
    upstream = uvd_boxes.run(frame, config, {})
    out = rpn_targets.run(frame, config, upstream)
    grid = AnchorGrid.for_image(frame.calib, frame.height, frame.width, config)
    positive, ignore = out["anchor_pos_index"], out["anchor_ignore_index"]
    assert out["anchor_grid"].dtype == np.int32 and tuple(out["anchor_grid"]) == grid.shape
    assert positive.dtype == ignore.dtype == np.int64
    assert out["anchor_pos_object"].dtype == np.int32
    assert out["anchor_pos_box"].dtype == out["anchor_pos_delta"].dtype == np.float32
    assert out["anchor_pos_box"].shape == out["anchor_pos_delta"].shape == (len(positive), 6)
    for index in (positive, ignore):
        assert np.all(np.diff(index) > 0)  # sorted, unique
        assert index.size == 0 or (index.min() >= 0 and index.max() < grid.size)
        _, voxel = grid.split_index(index)
        assert np.all(np.unravel_index(voxel, grid.voxel_shape)[0] > 0)  # never k = 0
    assert np.intersect1d(positive, ignore).size == 0
    # Every in-volume Car of difficulty 0..2 has a positive anchor.
    is_car = np.array(frame.labels.type) == "Car"
    difficulty = frame.labels.difficulty()
    wanted = np.flatnonzero(is_car & upstream["objects.in_volume"] & (difficulty >= 0)).tolist()
    assert set(wanted) <= set(out["anchor_pos_object"].tolist())
    # The trainer reproduces the anchors and decodes the objects' padded boxes.
    np.testing.assert_allclose(out["anchor_pos_box"], grid.boxes(positive), rtol=1e-6)
    decoded = decode(out["anchor_pos_delta"], out["anchor_pos_box"])
    objects = padded_boxes(upstream)[out["anchor_pos_object"]]
    np.testing.assert_allclose(decoded, objects, rtol=1e-5, atol=1e-3)
    if frame_id == "000002":
        assert wanted == [1] and len(positive) > 0


def test_dont_care_ignores_every_level() -> None:
    frame = real_frame("000001")
    config = PipelineConfig()
    out = rpn_targets.run(frame, config, uvd_boxes.run(frame, config, {}))
    grid = AnchorGrid.for_image(frame.calib, frame.height, frame.width, config)
    u, v, _ = grid.axis_centres
    columns = np.zeros((len(v), len(u)), bool)
    for n in np.flatnonzero(np.array(frame.labels.type) == "DontCare"):
        x1, y1, x2, y2 = frame.labels.bbox[n]
        columns |= ((v >= y1) & (v <= y2))[:, None] & ((u >= x1) & (u <= x2))[None, :]
    templates, depth, _, _ = grid.shape
    ignored = np.zeros(grid.shape, bool).reshape(-1)
    ignored[out["anchor_ignore_index"]] = True
    ignored = ignored.reshape(grid.shape)
    assert ignored[:, 1:, columns].all() and not ignored[:, 0].any()
    assert columns.sum() * (depth - 1) * templates <= len(out["anchor_ignore_index"])


# ----------------------------------------------------------------------------- the sweep
def test_anchor_sweep_command(kitti_object: Path, tmp_path: Path, capsys) -> None:
    """`pipeline anchors sweep` on two real stereo frames (one matchable Car each, 34 m): the
    default design's best anchor beats the earlier one's, and the counts are the grid's."""
    data = make_stereo_dataset(kitti_object, tmp_path / "kitti", frames=2)
    earlier = "0,90 @0 (earlier default)"
    args = ["anchors", "sweep", "--data", str(data), "--out", str(tmp_path / "sweep")]
    assert main([*args, "--design", earlier, "--design", DEFAULT_NAME]) == 0
    printed = capsys.readouterr().out
    assert f"*{DEFAULT_NAME}" in printed and "matchable Cars: 2" in printed
    summary = json.loads((tmp_path / "sweep" / "anchor_sweep.json").read_text())
    old, new = summary["designs"]
    assert (summary["frames"], old["templates"], new["templates"]) == (2, 2, 6)
    assert old["cars"] == new["cars"] == 2 and new["recall_by_depth"]["30-40"]["n"] == 2
    assert (old["recall"]["0.5"], old["recall"]["0.7"]) == (1.0, 0.0)  # best IoU 0.57
    assert (new["recall"]["0.5"], new["recall"]["0.7"]) == (1.0, 1.0)  # best IoU 0.71
    _, depth, rows, cols = AnchorGrid.for_image(
        simple_calibration(), 375, 1242, PipelineConfig()
    ).shape
    assert new["anchors_per_frame"] == 6 * (depth - 1) * rows * cols == 3 * old["anchors_per_frame"]
    assert new["positives_per_object"] > old["positives_per_object"] >= 1
    assert (tmp_path / "sweep" / "anchor_sweep.png").stat().st_size > 10_000
    assert main([*args, "--design", "no such design"]) == 2
