"""model.network (stereo_net, rpn, roi, header) and model.training.losses on hand-built batches.

Batches follow model/data/batch.py: asymmetric 64 x 128 px crops of the real testing calibration
(P2/P3 cropped as A @ P), one or two Cars placed in (u, v, d) and back-projected, anchor targets
matched here with AnchorGrid.all_boxes and pipeline.geometry.uvd (a simplified stages.rpn_targets),
and a synthetic stereo pair whose left image is the right one shifted by the true disparity.
Fast tests use max_disparity 64 (D = 16) with a pipeline grid to match.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from model.config import FULL, TINY, TrainConfig
from model.data.batch import IGNORED, NEGATIVE, PAD_INDEX, POSITIVE
from model.network.roi import cubic_weights, roi_select, sample_volume
from model.network.rpn import nms
from model.network.stereo_net import StereoObjectMatchingNet, concatenation_volume
from model.training.losses import compute_losses
from pipeline.config import PipelineConfig, VolumeGridConfig
from pipeline.geometry.anchors import AnchorGrid
from pipeline.geometry.boxes3d import box_corners
from pipeline.geometry.calibration import Calibration
from pipeline.geometry.uvd import corner_extents, decode, encode, pad_disparity, pairwise_iou
from pipeline.io.calib import read_calibration
from pipeline.testdata import SAMPLE_KITTI_OBJECT

CALIB = SAMPLE_KITTI_OBJECT / "testing/calib/000000.txt"
HEIGHT, WIDTH = 64, 128  # px, crop (H != W on purpose)
FAST_MAX_DISPARITY = 64  # px: D = 16 levels for the fast tests
#: Crop offsets (du, dv) px per sample, multiples of the stride; different per sample.
CROP_OFFSETS = ((560, 168), (540, 176))
#: Cars per sample as (u px, v px, d px) centre in the crop, rotation_y rad.
CARS = (((60.0, 34.0, 16.0, math.pi / 2),), ((72.0, 30.0, 18.0, 0.3), (30.0, 40.0, 40.0, 1.4)))
CAR_HWL = (1.526, 1.629, 3.883)  # m
BACKGROUND_DISPARITY = 6.0  # px
LIDAR_FRACTION = 0.3  # share of pixels with a disparity target
POSITIVE_IOU, NEGATIVE_IOU = 0.5, 0.35
THREADS = 2
#: Overfitting: the mean of the last steps' losses against the first step's.


@pytest.fixture(autouse=True)
def _threads() -> None:
    torch.set_num_threads(THREADS)


def fast_configs(**network: object) -> tuple[TrainConfig, PipelineConfig]:
    """The tiny preset at FAST_MAX_DISPARITY with the given network overrides, and its grid."""
    net = dataclasses.replace(TINY.network, max_disparity=FAST_MAX_DISPARITY, **network)
    pipeline = PipelineConfig(grid=VolumeGridConfig(max_disparity=FAST_MAX_DISPARITY))
    return dataclasses.replace(TINY, network=net), pipeline


def crop_projections(offset: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """-> P2, P3 (3, 4) of the crop at offset (du, dv) px of the testing frame."""
    calib = read_calibration(CALIB)
    crop = np.array([[1.0, 0, -offset[0]], [0, 1, -offset[1]], [0, 0, 1]])
    return crop @ calib.P2, crop @ calib.P3


def _car(calib: Calibration, uvd: tuple[float, float, float], yaw: float) -> dict[str, np.ndarray]:
    """A Car whose 3D centre projects to uvd in the crop -> its padded box, centre, size, yaw."""
    centre = calib.uvd_to_rect(np.array(uvd))
    h, w, length = CAR_HWL
    location = centre + np.array([0.0, h / 2, 0.0])
    corners = box_corners([[h, w, length]], location[None], [yaw])
    box = pad_disparity(corner_extents(calib, corners, 0.5), 4.0)[0]
    return {"box": box, "center": np.array(uvd), "size": np.array(CAR_HWL), "yaw": yaw}


def _anchor_targets(grid: AnchorGrid, boxes: np.ndarray) -> tuple[np.ndarray, ...]:
    """-> labels (T, D, Hs, Ws) int8 and positives' flat indices (P,), deltas (P, 6)."""
    anchors = grid.all_boxes(np.float64).reshape(-1, 6)
    iou = np.nan_to_num(pairwise_iou(anchors, boxes), nan=0.0)
    best = iou.max(axis=1)
    labels = np.where(best >= POSITIVE_IOU, POSITIVE,
                      np.where(best >= NEGATIVE_IOU, IGNORED, NEGATIVE))  # fmt: skip
    labels[iou.argmax(axis=0)] = POSITIVE  # each object's best anchor
    labels = labels.reshape(grid.shape).astype(np.int8)
    labels[:, 0] = IGNORED
    positive = np.flatnonzero(labels.reshape(-1) == POSITIVE)
    deltas = encode(boxes[iou[positive].argmax(axis=1)], anchors[positive])
    return labels, positive, deltas


def _stereo_pair(disparity: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """disparity (H, W) px -> left, right (3, H, W) float32: left(u) = right(u - d)."""
    height, width = disparity.shape
    right = rng.normal(size=(3, height, width)).astype(np.float32)
    columns = np.arange(width)[None, :] - np.rint(disparity).astype(np.int64)
    left = np.take_along_axis(right, np.clip(columns, 0, width - 1)[None].repeat(3, 0), axis=2)
    return left, right


def make_batch(
    pipeline: PipelineConfig, seed: int = 0, height: int = HEIGHT, width: int = WIDTH
) -> dict:
    """A batch of len(CROP_OFFSETS) height x width px samples as model/data/batch.py says."""
    rng = np.random.default_rng(seed)
    samples = []
    for offset, cars in zip(CROP_OFFSETS, CARS, strict=True):
        P2, P3 = crop_projections(offset)
        calib = Calibration.from_projections(P2, P3)
        grid = AnchorGrid.for_image(calib, height, width, pipeline)
        objects = [_car(calib, car[:3], car[3]) for car in cars]
        boxes = np.stack([o["box"] for o in objects])
        labels, positive, deltas = _anchor_targets(grid, boxes)
        disparity = np.full((height, width), BACKGROUND_DISPARITY)
        for o in sorted(objects, key=lambda o: o["center"][2]):  # nearest painted last
            u0, v0, _, u1, v1, _ = np.rint(o["box"]).astype(int)
            disparity[max(v0, 0) : v1, max(u0, 0) : u1] = o["center"][2]
        left, right = _stereo_pair(disparity, rng)
        lidar = np.where(rng.random(disparity.shape) < LIDAR_FRACTION, disparity, 0.0)
        samples.append(dict(left=left, right=right, disparity=lidar, labels=labels, P2=P2, P3=P3,
                            positive=positive, deltas=deltas, objects=objects,
                            offset=offset))  # fmt: skip
    count = len(samples)
    most_pos = max(len(s["positive"]) for s in samples)
    most_obj = max(len(s["objects"]) for s in samples)
    batch = {
        "anchor_pos_index": torch.full((count, most_pos), PAD_INDEX, dtype=torch.int64),
        "anchor_pos_delta": torch.zeros(count, most_pos, 6),
        "objects_box": torch.zeros(count, most_obj, 6),
        "objects_center": torch.zeros(count, most_obj, 3),
        "objects_size": torch.ones(count, most_obj, 3),
        "objects_yaw": torch.zeros(count, most_obj),
        "objects_valid": torch.zeros(count, most_obj, dtype=torch.bool),
    }
    for b, s in enumerate(samples):
        batch["anchor_pos_index"][b, : len(s["positive"])] = torch.from_numpy(s["positive"])
        batch["anchor_pos_delta"][b, : len(s["positive"])] = torch.from_numpy(s["deltas"])
        for n, o in enumerate(s["objects"]):
            batch["objects_box"][b, n] = torch.from_numpy(o["box"])
            batch["objects_center"][b, n] = torch.from_numpy(o["center"])
            batch["objects_size"][b, n] = torch.from_numpy(o["size"])
            batch["objects_yaw"][b, n] = o["yaw"]
            batch["objects_valid"][b, n] = True

    def stack(key: str, dtype: torch.dtype) -> torch.Tensor:
        return torch.stack([torch.as_tensor(s[key]) for s in samples]).to(dtype)

    batch.update(left=stack("left", torch.float32), right=stack("right", torch.float32),
                 disparity=stack("disparity", torch.float32),
                 anchor_labels=stack("labels", torch.int8), P2=stack("P2", torch.float64),
                 P3=stack("P3", torch.float64), crop_offset=torch.tensor([s["offset"]
                 for s in samples]), frame_id=[f"{b:06d}" for b in range(count)])  # fmt: skip
    return batch


def _seeded_model(train: TrainConfig, pipeline: PipelineConfig) -> StereoObjectMatchingNet:
    torch.manual_seed(0)
    return StereoObjectMatchingNet(train.network, pipeline)


# ----------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("preset", ["tiny", "full"])
def test_output_shapes(preset: str) -> None:
    train = {"tiny": TINY, "full": FULL}[preset]
    pipeline = PipelineConfig()
    net = train.network
    model = StereoObjectMatchingNet(net, pipeline).train()
    batch = make_batch(pipeline)
    with torch.no_grad():
        out = model(batch)
    B, T, D = len(CROP_OFFSETS), net.num_templates, net.num_disparities
    Hs, Ws, R = HEIGHT // 4, WIDTH // 4, net.roi_size
    assert out["disparity"].shape == (B, HEIGHT, WIDTH)
    assert len(out["disparities"]) == net.hourglasses
    assert all(d.shape == (B, HEIGHT, WIDTH) for d in out["disparities"])
    assert out["rpn_logits"].shape == (B, T, D, Hs, Ws)
    assert out["rpn_deltas"].shape == (B, T, D, Hs, Ws, 6)
    assert all(len(p) <= net.proposals for p in out["proposals"])
    rois = sum(len(r) for r in out["rois"])
    assert 0 < rois <= net.header_rois * B
    for rois_b, assigned in zip(out["rois"], out["roi_assigned"], strict=True):
        assert assigned.shape == (len(rois_b),) and int((assigned >= 0).sum()) > 0
    for key, shape in {"header_logits": (rois,), "header_codes": (rois, 8),
                       "header_center": (rois, 3), "header_size": (rois, 3),
                       "header_rotation_y": (rois,), "header_score": (rois,)}.items():  # fmt: skip
        assert out[key].shape == shape, key
    # Proposals are padded boxes with an extent along every axis, d-extent >= one level.
    for boxes in out["proposals"]:
        extent = boxes[:, 3:] - boxes[:, :3]
        assert torch.isfinite(boxes).all() and (extent > 0).all()
        assert (extent[:, 2] >= pipeline.grid.disparity_stride - 1e-4).all()
    # Sampling a small volume of known shape: (N, c, R, R, R).
    volume = torch.zeros(1, net.volume_channels, D, Hs, Ws)
    samples = roi_select(volume, out["disparity"][:1], out["rois"][:1], net, pipeline.grid)
    assert samples.features.shape == (len(out["rois"][0]), net.volume_channels, R, R, R)
    model.eval()
    with torch.no_grad():
        evaluated = model({k: batch[k] for k in ("left", "right", "P2", "P3")})
    assert "disparities" not in evaluated and evaluated["disparity"].shape == (B, HEIGHT, WIDTH)
    # At prediction the header reads every proposal, up to the test count (tiny: 512).
    kept = net.proposal_counts(training=False)[1]
    assert all(0 < len(r) <= kept for r in evaluated["rois"])
    assert [len(r) for r in evaluated["rois"]] == [len(p) for p in evaluated["proposals"]]


def test_parameter_counts() -> None:
    pipeline = PipelineConfig()
    counts = {
        name: sum(p.numel() for p in StereoObjectMatchingNet(t.network, pipeline).parameters())
        for name, t in {"tiny": TINY, "full": FULL}.items()
    }
    assert counts["tiny"] < 400_000 < 5_000_000 < counts["full"] < 7_000_000


def test_bad_inputs_and_configs() -> None:
    train, pipeline = fast_configs()
    model = _seeded_model(train, pipeline)
    batch = make_batch(pipeline)
    with pytest.raises(ValueError, match="multiples of 16"):
        model({**batch, "left": batch["left"][..., :120], "right": batch["right"][..., :120]})
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model({**batch, "left": batch["left"][:, :2]})
    with pytest.raises(ValueError, match="max_disparity"):
        StereoObjectMatchingNet(train.network, PipelineConfig())
    with pytest.raises(ValueError, match="num_templates"):
        StereoObjectMatchingNet(dataclasses.replace(train.network, num_templates=3), pipeline)


# ----------------------------------------------------------------------------- ablations
ABLATIONS = {
    "psmnet": dict(detection="none"),
    "rpn": dict(detection="rpn"),
    "rpn_aggregated": dict(detection="rpn", detect_on="aggregated"),
    "header_trilinear": dict(sampling="trilinear", fusion="none"),
    "header_deep": dict(sampling="deep", fusion="none"),
    "header_select": dict(sampling="deep+select", fusion="none"),
    "fusion_2d": dict(fusion="2d"),
    "fusion_occupancy": dict(fusion="occupancy"),
    "aggregated_occupancy": dict(detect_on="aggregated"),
    "aggregated_trilinear_2d": dict(detect_on="aggregated", sampling="trilinear", fusion="2d"),
    "two_hourglasses": dict(hourglasses=2),
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_ablation_forward_backward(name: str) -> None:
    train, pipeline = fast_configs(**ABLATIONS[name])
    model = _seeded_model(train, pipeline).train()
    batch = make_batch(pipeline)
    losses = compute_losses(model(batch), batch, train)
    assert set(losses) >= {"total", "disp", "rpn", "header"}
    assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    first = model.features.firstconv[0][0].weight.grad
    assert first is not None and first.abs().sum() > 0
    detection = train.network.detection
    assert (losses["rpn"] > 0) == (detection != "none")
    assert (losses["header"] > 0) == (detection == "rpn+header")
    if detection != "none":
        assert model.rpn.objectness.weight.grad.abs().sum() > 0
    if detection == "rpn+header":
        assert model.header.body[-1].weight.grad.abs().sum() > 0


def test_bfloat16_autocast() -> None:
    train, pipeline = fast_configs()
    model = _seeded_model(train, pipeline).train()
    batch = make_batch(pipeline)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        outputs = model(batch)
        losses = compute_losses(outputs, batch, train)
    assert outputs["disparity"].dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in outputs["proposals"])
    assert outputs["header_codes"].dtype == torch.float32
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    assert model.features.firstconv[0][0].weight.grad.abs().sum() > 0


def test_rpn_loss_alone_reaches_first_conv() -> None:
    train, pipeline = fast_configs(detection="rpn")
    model = _seeded_model(train, pipeline).train()
    batch = make_batch(pipeline)
    losses = compute_losses(model(batch), batch, train)
    losses["rpn"].backward()
    assert model.features.firstconv[0][0].weight.grad.abs().sum() > 0
    assert losses["rpn_box"] > 0 and losses["rpn_class"] > 0


# ----------------------------------------------------------------------------- RoISelect
def _bilinear(level: np.ndarray, i: float, j: float) -> np.ndarray:
    """level (c, Hs, Ws), index coordinates (i column, j row) -> (c,) bilinear, zero outside."""
    out = np.zeros(level.shape[0])
    i0, j0 = math.floor(i), math.floor(j)
    for jj, wj in ((j0, 1 - (j - j0)), (j0 + 1, j - j0)):
        for ii, wi in ((i0, 1 - (i - i0)), (i0 + 1, i - i0)):
            if 0 <= jj < level.shape[1] and 0 <= ii < level.shape[2]:
                out += wj * wi * level[:, jj, ii]
    return out


@pytest.mark.parametrize("mode", ["deep", "trilinear"])
def test_sampling_at_integer_levels_is_bilinear(mode: str) -> None:
    grid = VolumeGridConfig(max_disparity=FAST_MAX_DISPARITY)
    s, size = grid.stride, 4
    rng = np.random.default_rng(1)
    volume = rng.normal(size=(3, grid.num_disparities, 10, 14))
    # d cell centres at d_min + (r + 1/2) * s = levels 3, 4, 5, 6; u, v off the voxel centres.
    box = np.array([[7.3, 5.1, s * 2.5, 41.9, 30.2, s * 6.5]])
    out = sample_volume(torch.from_numpy(volume), torch.from_numpy(box), size, mode, grid)
    assert out.shape == (1, 3, size, size, size)
    for a in range(size):
        for b in range(size):
            for c in range(size):
                u = box[0, 0] + (c + 0.5) * (box[0, 3] - box[0, 0]) / size
                v = box[0, 1] + (b + 0.5) * (box[0, 4] - box[0, 1]) / size
                i, j = (u - (s - 1) / 2) / s, (v - (s - 1) / 2) / s
                expected = _bilinear(volume[:, 3 + a], i, j)
                np.testing.assert_allclose(out[0, :, a, b, c].numpy(), expected, atol=1e-9)


def test_cubic_weights() -> None:
    fraction = torch.linspace(0, 0.99, 50, dtype=torch.float64)
    weights = torch.stack(cubic_weights(fraction))
    torch.testing.assert_close(weights.sum(0), torch.ones(50, dtype=torch.float64))
    torch.testing.assert_close(torch.stack(cubic_weights(torch.zeros(1))), torch.tensor(
        [[0.0], [1.0], [0.0], [0.0]]))  # fmt: skip
    # Keys' kernel (a = -1/2) reproduces a quadratic along d exactly.
    levels = torch.tensor([-1.0, 0.0, 1.0, 2.0], dtype=torch.float64)
    values = levels**2 - 3 * levels
    torch.testing.assert_close((weights * values[:, None]).sum(0), fraction**2 - 3 * fraction)


def test_select_masks_pass_exactly_zero_gradient() -> None:
    train, pipeline = fast_configs(sampling="deep+select", roi_size=8)
    net, grid = train.network, pipeline.grid
    s = grid.disparity_stride
    torch.manual_seed(0)
    volume = torch.randn(1, 2, grid.num_disparities, 12, 20, dtype=torch.float64)
    volume.requires_grad_(True)
    # RoI d-range [8, 56] px (levels 2..14); the estimate: 48 px on the left half, 100 px
    # (outside the range) on the right; the u/v extent lies inside the volume.
    box = torch.tensor([[10.0, 8.0, 8.0, 60.0, 36.0, 56.0]], dtype=torch.float64)
    disparity = torch.full((1, 48, 80), 48.0, dtype=torch.float64)
    disparity[:, :, 35:] = 100.0
    samples = roi_select(volume, disparity, [box], net, grid)
    samples.raw.retain_grad()
    weights = torch.randn_like(samples.features)
    (samples.features * weights).sum().backward()
    mask = samples.mask.expand_as(samples.raw).bool()
    assert samples.raw.grad[~mask].abs().max() == 0  # exactly zero
    assert (samples.raw.grad[mask] != 0).all()
    # Expected mask, computed from the cell centres: columns with u < 35 px keep d >= 48 - s.
    d = 8.0 + (torch.arange(8) + 0.5) * 6
    u = 10.0 + (torch.arange(8) + 0.5) * 50 / 8
    expected = (d[:, None, None] >= 48 - s) & (u[None, None, :] < 34.5)
    assert torch.equal(samples.mask[0, 0].bool(), expected.expand(8, 8, 8))
    # V entries that feed only masked samples get exactly zero gradient: deep sampling at a cell
    # of level k reads levels floor(k) - 1 .. floor(k) + 2, so levels below the first kept cell
    # (d = 47 px, k = 11.75: levels 10..13) minus 2 are never read by a kept cell.
    grad = volume.grad[0]
    kept_low = math.floor(float(d[expected.any(-1).any(-1)].min()) / s) - 1
    assert grad[:, :kept_low].abs().max() == 0
    assert grad[:, kept_low:].abs().max() > 0
    # Columns right of the cut (u >= 35 px) are all masked; voxels i >= 10 are read by no other.
    assert grad[:, :, :, 10:].abs().max() == 0


def test_nms_and_concatenation_volume() -> None:
    boxes = torch.tensor([[0, 0, 0, 10, 10, 10.0], [1, 0, 0, 11, 10, 10.0],
                          [20, 0, 0, 30, 10, 10.0], [0, 0, 0, 10, 10, 9.0]])  # fmt: skip
    assert nms(boxes, 0.7, 10).tolist() == [0, 2]
    assert nms(boxes, 0.95, 2).tolist() == [0, 1]
    left = torch.arange(2 * 3 * 5, dtype=torch.float32).view(1, 2, 3, 5)
    right = -left
    volume = concatenation_volume(left, right, 4)
    assert volume.shape == (1, 4, 4, 3, 5)
    assert torch.equal(volume[0, :2, 2, :, 2:], left[0, :, :, 2:])
    assert torch.equal(volume[0, 2:, 2, :, 2:], right[0, :, :, :3])
    assert volume[0, :, 3, :, :3].abs().max() == 0


def test_uvd_on_tensors_matches_numpy() -> None:
    rng = np.random.default_rng(2)
    low = rng.uniform([0, 0, 1], [100, 60, 40], (6, 3))
    anchors = np.concatenate([low, low + rng.uniform(1, 30, (6, 3))], axis=1)
    targets = anchors + rng.normal(0, 2, (6, 6))
    targets[:, 3:] = np.maximum(targets[:, 3:], targets[:, :3] + 0.5)
    deltas = torch.tensor(encode(targets, anchors), dtype=torch.float32, requires_grad=True)
    decoded = decode(deltas, anchors)  # numpy anchors follow the tensor's dtype
    assert decoded.dtype == torch.float32
    np.testing.assert_allclose(decoded.detach().numpy(), targets, rtol=1e-5, atol=1e-4)
    padded = pad_disparity(decoded, 4.0)
    np.testing.assert_allclose(padded.detach().numpy(), pad_disparity(targets, 4.0), atol=1e-4)
    iou = pairwise_iou(padded, torch.from_numpy(anchors))
    np.testing.assert_allclose(iou.detach().numpy(), pairwise_iou(pad_disparity(targets, 4.0),
                                                                  anchors), atol=1e-5)  # fmt: skip
    iou.sum().backward()
    assert torch.isfinite(deltas.grad).all() and deltas.grad.abs().sum() > 0


def test_losses_known_values() -> None:
    train, pipeline = fast_configs()
    batch = make_batch(pipeline)
    B, T, D = len(CROP_OFFSETS), train.network.num_templates, train.network.num_disparities
    grid = (B, T, D, HEIGHT // 4, WIDTH // 4)
    # Disparity: a constant error of 0.5 px (smooth-L1 0.125) and 3 px (2.5) on the last output.
    target = batch["disparity"]
    outputs = {"disparities": [target + 0.5, target + 3.0], "disparity": target + 3.0}
    # RPN: zero logits (p = 1/2) give the focal loss alpha/4 log 2 per positive and
    # (1 - alpha)/4 log 2 per negative, over the positives; ignored anchors (+20) count nothing.
    labels = batch["anchor_labels"]
    logits = torch.where(labels == IGNORED, 20.0, 0.0)
    outputs.update(rpn_logits=logits, rpn_deltas=torch.zeros(*grid, 6))
    # Header: one RoI on each object (positive) and one far away (negative) per image.
    rois, assigned = [], []
    for b in range(B):
        objects = batch["objects_box"][b][batch["objects_valid"][b]]
        far = torch.tensor([[0.0, 0.0, 1.0, 4.0, 4.0, 5.0]])
        rois.append(torch.cat([objects, far]))
        assigned.append(torch.cat([torch.arange(len(objects)), torch.tensor([-1])]))
    count = sum(len(r) for r in rois)
    reference = torch.tensor([1.5, 1.6, 3.9])
    outputs.update(rois=rois, roi_assigned=assigned, header_logits=torch.zeros(count),
                   header_codes=torch.zeros(count, 8), header_reference_size=reference)  # fmt: skip
    losses = compute_losses(outputs, batch, train)
    weights = train.disparity_output_weights[-2:]
    assert losses["disp"].item() == pytest.approx(weights[0] * 0.125 + weights[1] * 2.5)
    positives, negatives = int((labels == POSITIVE).sum()), int((labels == NEGATIVE).sum())
    alpha = train.focal_alpha
    focal = math.log(2) / 4 * (alpha * positives + (1 - alpha) * negatives) / positives
    assert losses["rpn_class"].item() == pytest.approx(focal, rel=1e-5)
    sampled = dataclasses.replace(train, rpn_loss="sampled")
    assert compute_losses(outputs, batch, sampled)["rpn_class"].item() == pytest.approx(
        math.log(2), rel=1e-6
    )
    valid = batch["anchor_pos_index"] >= 0
    delta = batch["anchor_pos_delta"][valid].abs()
    beta = 1.0 / 9

    def smooth_l1(x: torch.Tensor) -> torch.Tensor:
        x = x.abs()
        return torch.where(x < beta, 0.5 * x**2 / beta, x - 0.5 * beta)

    assert losses["rpn_box"].item() == pytest.approx(float(smooth_l1(delta).sum() / valid.sum()))
    assert losses["header_class"].item() == pytest.approx(math.log(2), rel=1e-6)
    # Positives: RoI = object box, so the code is the uvd centre's offset from the box middle
    # over its extent, log size ratios to the reference, (sin, cos) of twice the yaw; predicted 0.
    errors = []
    for b in range(B):
        keep = batch["objects_valid"][b]
        box, centre = batch["objects_box"][b][keep], batch["objects_center"][b][keep]
        middle, extent = (box[:, :3] + box[:, 3:]) / 2, box[:, 3:] - box[:, :3]
        angle = batch["objects_yaw"][b][keep]
        code = torch.cat([(centre - middle) / extent,
                          (batch["objects_size"][b][keep] / reference).log(),
                          (2 * angle).sin()[:, None], (2 * angle).cos()[:, None]],
                         dim=1)  # fmt: skip
        errors.append(smooth_l1(code).sum(1))
    assert losses["header_box"].item() == pytest.approx(float(torch.cat(errors).mean()), rel=1e-5)
    total = losses["disp"] + losses["rpn"] + train.header_weight * losses["header"]
    assert losses["total"].item() == pytest.approx(total.item())
    # Switched-off parts are exact zeros.
    psmnet = dataclasses.replace(train, network=dataclasses.replace(train.network,
                                                                    detection="none"))  # fmt: skip
    off = compute_losses(outputs, batch, psmnet)
    assert off["rpn"].item() == 0 and off["header"].item() == 0
    assert off["total"].item() == pytest.approx(losses["disp"].item())


# ----------------------------------------------------------------------------- training
def test_disparity_loss_without_targets_still_backpropagates() -> None:
    train, pipeline = fast_configs(detection="none")
    model = _seeded_model(train, pipeline).train()
    batch = make_batch(pipeline)
    batch["disparity"] = torch.zeros_like(batch["disparity"])
    losses = compute_losses(model(batch), batch, train)
    assert losses["total"].item() == 0.0
    losses["total"].backward()  # raised "does not require grad" before
