"""The whole label -> target -> loss -> decode chain, end to end: a tiny network overfits one crop
of one synthetic frame; every part of its loss must fall, and it must then find its car, as a
proposal and as a decoded 3D box.

A break anywhere (anchors and their targets, the crop re-indexing, the focal loss, RoI sampling,
the object code, proposal decoding, the result-line geometry) leaves the car unfound.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from model.config import TINY, follow_shards
from model.data.collate import collate
from model.data.dataset import read_pipeline_config
from model.data.rows import read_row_group
from model.data.samples import make_sample
from model.metrics.rotated_iou import iou_3d
from model.network.stereo_net import StereoObjectMatchingNet
from model.prediction.predict import Detections, result_labels
from model.training.losses import compute_losses
from pipeline.geometry.boxes3d import bottom_centers
from pipeline.geometry.calibration import Calibration
from pipeline.geometry.uvd import pairwise_iou
from tests.conftest import synthetic_shards_of

#: The synthetic frame is rendered at half KITTI's resolution with a 96 px disparity range.
SCALE, MAX_DISPARITY = 0.5, 96
#: The crop trained on (px) and the optimisation.
CROP = (96, 192)
STEPS, LEARNING_RATE = 70, 3e-3
#: What the overfit network must reach on its own crop.
MIN_PROPOSAL_IOU, MIN_BOX_IOU_3D = 0.5, 0.5
#: Each loss part, averaged over the last LAST_STEPS steps, must end below LOSS_DROP of its first.
LAST_STEPS, LOSS_DROP = 5, 0.75


@pytest.fixture(scope="module")
def half_resolution_shards(tmp_path_factory) -> Path:
    return synthetic_shards_of(tmp_path_factory, "half", 2, 3, SCALE, MAX_DISPARITY, 2,
                               val_fraction=0.5)  # fmt: skip


def crop_around_nearest_car(row, crop: tuple[int, int], stride: int) -> tuple[int, int]:
    """(du, dv) px, multiples of stride, of a crop holding the nearest matchable car's centre."""
    cars = [n for n, kind in enumerate(row.object_type)
            if kind == "Car" and row.in_volume[n] and row.difficulty[n] >= 0]  # fmt: skip
    assert cars, "the synthetic frame has no matchable car"
    u, v = row.uvd_center[max(cars, key=lambda n: row.uvd_center[n, 2]), :2]
    height, width = crop
    du = int(np.clip((u - width / 2) // stride * stride, 0, (row.width - width) // stride * stride))
    dv = int(np.clip((v - height / 2) // stride * stride, 0, (row.height - height) // stride
                     * stride))  # fmt: skip
    return du, dv


def test_tiny_detector_overfits_one_crop(half_resolution_shards: Path) -> None:
    files = sorted((half_resolution_shards / "train").glob("*.parquet"))
    pipeline = read_pipeline_config(files[0])
    config = follow_shards(TINY, pipeline.grid.max_disparity, len(pipeline.anchors.templates))
    row = read_row_group(files[0], 0)[0]
    offset = crop_around_nearest_car(row, CROP, pipeline.grid.stride)
    batch = collate([make_sample(row, pipeline, offset, CROP)])
    valid = batch["objects_valid"][0]
    assert valid.any() and (batch["anchor_labels"] == 1).any()

    torch.manual_seed(0)
    network = StereoObjectMatchingNet(config.network, pipeline).train()
    optimiser = torch.optim.Adam(network.parameters(), lr=LEARNING_RATE)
    start, history = time.perf_counter(), []
    for _ in range(STEPS):
        losses = compute_losses(network(batch), batch, config)
        optimiser.zero_grad()
        losses["total"].backward()
        optimiser.step()
        history.append({k: float(v.detach()) for k, v in losses.items()})
    seconds = time.perf_counter() - start
    first = history[0]
    last = {k: np.mean([h[k] for h in history[-LAST_STEPS:]]) for k in first}
    for part in ("total", "disp", "rpn", "header"):  # every part learns, not only the dominant one
        assert last[part] < LOSS_DROP * first[part], (part, first, last, seconds)

    network.eval()
    with torch.no_grad():
        outputs = network(batch)
    targets = batch["objects_box"][0][valid]
    recall = pairwise_iou(outputs["proposals"][0], targets).max(dim=0).values
    assert (recall >= MIN_PROPOSAL_IOU).all(), (recall, seconds)

    # The best-scoring header box, decoded to a KITTI result line's geometry, on the label.
    best = int(outputs["header_score"].argmax())
    detections = Detections(*(outputs[k][best : best + 1].double().numpy() for k in
                              ("header_center", "header_size", "header_rotation_y",
                               "header_score")))  # fmt: skip
    calib = Calibration.from_projections(batch["P2"][0].numpy(), batch["P3"][0].numpy())
    labels, _ = result_labels(detections, calib, CROP[1], CROP[0], "Car")
    truth = np.column_stack([
        bottom_centers(batch["objects_size"][0][valid].double().numpy(),
                       calib.uvd_to_rect(batch["objects_center"][0][valid].double().numpy())),
        batch["objects_size"][0][valid].double().numpy(),
        batch["objects_yaw"][0][valid].double().numpy(),
    ])  # fmt: skip
    predicted = np.column_stack([labels.location, labels.dimensions, labels.rotation_y])
    assert len(predicted) == 1
    assert iou_3d(predicted, truth).max() >= MIN_BOX_IOU_3D, (predicted, truth, seconds)
