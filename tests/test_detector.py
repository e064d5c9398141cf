"""The detector's pieces that turn labels into boxes: the header's object code, RoI sampling,
post-header NMS, weights-only initialisation, and the schedule."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from model.config import TINY
from model.network.roi_sampling import NEGATIVE_ROI, jittered_boxes, sample_image_rois
from model.network.rpn import propose
from model.network.stereo_net import StereoObjectMatchingNet
from model.prediction.postprocess import greedy_nms, select_detections
from model.training.checkpoint import PIPELINE_CONFIG_KEY, init_weights, save_checkpoint
from pipeline.config import PipelineConfig, VolumeGridConfig
from pipeline.geometry.anchors import AnchorGrid
from pipeline.geometry.object_code import decode_objects, encode_objects
from pipeline.geometry.uvd import pairwise_iou
from pipeline.io.calib import read_calibration
from pipeline.io.labels import ObjectLabels

REFERENCE_HWL = np.array([1.526, 1.629, 3.883])


def random_objects(count: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    low = rng.uniform([0, 0, 2], [1000, 300, 60], size=(count, 3))
    rois = np.concatenate([low, low + rng.uniform([10, 10, 4], [200, 120, 12], (count, 3))], 1)
    centres = rois[:, :3] + rng.uniform(0, 1, (count, 3)) * (rois[:, 3:] - rois[:, :3])
    sizes = rng.uniform([1.2, 1.4, 3.0], [2.0, 2.0, 5.0], (count, 3))
    yaws = rng.uniform(-math.pi, math.pi, count)
    return rois, centres, sizes, yaws


def test_object_code_round_trip_numpy_and_torch() -> None:
    rois, centres, sizes, yaws = random_objects(200)
    codes = encode_objects(rois, centres, sizes, yaws, REFERENCE_HWL)
    assert codes.shape == (200, 8)
    back = decode_objects(codes, rois, REFERENCE_HWL)
    for decoded, original in zip(back[:2], (centres, sizes), strict=True):
        np.testing.assert_allclose(decoded, original, rtol=1e-12, atol=1e-9)
    # The yaw comes back modulo pi (the same box), in [-pi/2, pi/2).
    np.testing.assert_allclose(np.cos(2 * (back[2] - yaws)), 1.0, atol=1e-9)
    assert (back[2] >= -math.pi / 2).all() and (back[2] < math.pi / 2).all()
    # An object centred in its RoI with the reference size and yaw 0 codes to (0,0,0,0,0,0,0,1);
    # yaw pi/2 and -pi/2 (the same box) code alike.
    centred = encode_objects(rois[:1], (rois[:1, :3] + rois[:1, 3:]) / 2, REFERENCE_HWL[None],
                             np.zeros(1), REFERENCE_HWL)  # fmt: skip
    np.testing.assert_allclose(centred, [[0, 0, 0, 0, 0, 0, 0, 1]], atol=1e-12)
    both = encode_objects(rois[:2], centres[:2], sizes[:2], np.array([math.pi / 2, -math.pi / 2]),
                          REFERENCE_HWL)  # fmt: skip
    np.testing.assert_allclose(both[0, 6:], both[1, 6:], atol=1e-12)
    tensors = [torch.tensor(a, requires_grad=True) for a in (rois, centres, sizes, yaws)]
    torch_codes = encode_objects(*tensors, torch.tensor(REFERENCE_HWL))
    np.testing.assert_allclose(torch_codes.detach().numpy(), codes, rtol=1e-12)
    torch_codes.sum().backward()
    assert tensors[1].grad is not None and torch.isfinite(tensors[1].grad).all()
    decoded = decode_objects(torch_codes.detach(), tensors[0].detach(), REFERENCE_HWL)
    np.testing.assert_allclose(decoded[2].numpy(), back[2], atol=1e-9)


def test_yaw_decodes_modulo_pi() -> None:
    rois, centres, sizes, _ = random_objects(3)
    yaws = np.array([-math.pi, math.pi - 1e-12, 0.0])
    _, _, back = decode_objects(encode_objects(rois, centres, sizes, yaws, REFERENCE_HWL),
                                rois, REFERENCE_HWL)  # fmt: skip
    assert (back >= -math.pi / 2).all() and (back < math.pi / 2).all()
    np.testing.assert_allclose(np.cos(2 * (back - yaws)), 1.0, atol=1e-9)


def test_roi_sampling_labels_and_fractions() -> None:
    torch.manual_seed(0)
    net = dataclasses.replace(TINY.network, header_rois=40, header_positive_fraction=0.25)
    targets = torch.tensor([[100.0, 50, 20, 180, 110, 28], [400.0, 60, 8, 440, 90, 12]])
    far = torch.tensor([[0.0, 0, 1, 10, 10, 5]]).repeat(60, 1)  # negatives: no overlap
    sampled = sample_image_rois(far, targets, net, min_extent=4.0)
    assert len(sampled.boxes) == 40
    positive = sampled.assigned != NEGATIVE_ROI
    assert int(positive.sum()) == 10  # 25 % of 40; there are 2 + 2 * 8 positive candidates
    iou = pairwise_iou(sampled.boxes, targets)
    rows = torch.arange(len(iou))[positive]
    assert (iou[rows, sampled.assigned[positive]] >= net.header_positive_iou).all()
    assert (iou[~positive].max(dim=1).values < net.header_negative_iou).all()
    # With no targets every RoI is negative.
    none = sample_image_rois(far, targets[:0], net, min_extent=4.0)
    assert (none.assigned == NEGATIVE_ROI).all() and len(none.boxes) == 40


def test_jittered_boxes_stay_near_and_padded() -> None:
    torch.manual_seed(1)
    box = torch.tensor([[100.0, 50, 18, 180, 110, 22]])  # padded, as header targets are
    jittered = jittered_boxes(box, 500, 0.1, 0.1, min_extent=4.0)
    assert jittered.shape == (500, 6)
    assert ((jittered[:, 5] - jittered[:, 2]) >= 4.0 - 1e-5).all()
    iou = pairwise_iou(jittered, box)[:, 0]
    assert float(iou.median()) > 0.5 and float(iou.min()) > 0.05


def labels_at(locations: np.ndarray, yaws: np.ndarray) -> ObjectLabels:
    count = len(locations)
    return ObjectLabels(
        type=("Car",) * count,
        truncated=np.zeros(count),
        occluded=np.zeros(count, dtype=np.int8),
        alpha=np.zeros(count),
        bbox=np.tile([0.0, 0, 10, 10], (count, 1)),
        dimensions=np.tile(REFERENCE_HWL, (count, 1)),
        location=np.asarray(locations, dtype=np.float64),
        rotation_y=np.asarray(yaws, dtype=np.float64),
    )


def test_bev_nms_drops_duplicates_and_low_scores() -> None:
    # Two boxes on one car (0.2 m apart), one car 5 m away, one low-scoring box elsewhere.
    locations = np.array([[0.0, 1.6, 20], [0.2, 1.6, 20], [5, 1.6, 20], [-5, 1.6, 30]])
    labels = labels_at(locations, np.array([0.0, 0.05, 1.0, 0.0]))
    scores = np.array([0.6, 0.9, 0.8, 0.01])
    kept, kept_scores = select_detections(labels, scores, TINY.network)
    np.testing.assert_array_equal(kept_scores, [0.9, 0.8])
    np.testing.assert_allclose(kept.location[:, 0], [0.2, 5.0])
    assert greedy_nms(np.array([[1.0, 0.3], [0.3, 1.0]]), 0.25).tolist() == [0]


def small_network(**changes: object) -> tuple[StereoObjectMatchingNet, PipelineConfig]:
    pipeline = PipelineConfig(grid=VolumeGridConfig(max_disparity=64))
    net = dataclasses.replace(TINY.network, max_disparity=64, **changes)
    return StereoObjectMatchingNet(net, pipeline), pipeline


def test_init_loads_weights_only_and_refuses_other_grids(tmp_path) -> None:
    torch.manual_seed(0)
    disparity_only, pipeline = small_network(detection="none")
    path = tmp_path / "checkpoint.pt"
    state = {"model": disparity_only.state_dict(),
             PIPELINE_CONFIG_KEY: json.dumps(pipeline.to_dict())}  # fmt: skip
    save_checkpoint(path, state)
    torch.manual_seed(1)
    joint, _ = small_network()
    report = init_weights(joint, path, pipeline.to_dict())
    assert report.loaded == len(disparity_only.state_dict())
    assert report.missing and all(k.startswith(("rpn.", "header.")) for k in report.missing)
    assert report.unexpected == ()
    for key, value in disparity_only.state_dict().items():
        assert torch.equal(joint.state_dict()[key], value), key
    other = PipelineConfig(grid=VolumeGridConfig(max_disparity=96)).to_dict()
    with pytest.raises(ValueError, match="grid"):
        init_weights(joint, path, other)
    wider, _ = small_network(feature_channels=16)
    with pytest.raises(ValueError, match="another network size"):
        init_weights(wider, path, pipeline.to_dict())


def test_prediction_keeps_more_proposals_than_training(kitti_object) -> None:
    """Faster R-CNN's split: training decodes pre_nms_proposals and keeps `proposals` (candidates
    for the sampled RoIs); prediction uses the test_ counts, which set the RPN's recall."""
    calib = read_calibration(kitti_object / "training" / "calib" / "000000.txt")
    config = PipelineConfig()
    grid = AnchorGrid.for_image(calib, 128, 256, config)
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn((1, *grid.shape), generator=generator)
    deltas = 0.1 * torch.randn((1, *grid.shape, 6), generator=generator)
    network = TINY.network
    assert network.proposal_counts(True) == (2000, 64)
    assert network.proposal_counts(False) == (8000, 512)
    trained, _ = propose(logits, deltas, [grid], network, training=True)
    predicted, scores = propose(logits, deltas, [grid], network, training=False)
    assert len(trained[0]) == 64
    assert 64 < len(predicted[0]) <= 512
    assert torch.all(scores[0][:-1] >= scores[0][1:])  # best first
    as_trained = dataclasses.replace(network, test_pre_nms_proposals=0, test_proposals=0)
    assert as_trained.proposal_counts(False) == (2000, 64)
    with pytest.raises(ValueError, match="test_proposals"):
        dataclasses.replace(network, test_proposals=-1)
