"""Disparity end-point error of a network on held-out shard frames (full images, no crop)."""

from __future__ import annotations

import itertools

import numpy as np
import torch

from model.data.batch import to_device
from model.data.collate import collate
from model.data.dataset import ShardDataset
from model.metrics.disparity import disparity_metrics
from model.network.stereo_net import StereoObjectMatchingNet


@torch.no_grad()
def endpoint_error(
    network: StereoObjectMatchingNet, dataset: ShardDataset, device: torch.device, max_frames: int
) -> float:
    """Mean over frames of the mean |predicted - LiDAR| disparity, px, at pixels with LiDAR
    disparity in (0, max_disparity); the first max_frames frames of the dataset's order."""
    was_training = network.training
    network.eval()
    max_disparity = dataset.config.network.max_disparity
    errors = []
    for sample in itertools.islice(iter(dataset), max_frames):
        batch = to_device(collate([sample]), device)
        # The stereo pass alone: the detector's proposals and header do not change the disparity.
        predicted = network.stereo(batch)["disparity"].float()[0].cpu().numpy()
        target = batch["disparity"][0].cpu().numpy()
        target = np.where(target < max_disparity, target, 0)  # beyond the network's range: unscored
        if (target > 0).any():
            errors.append(disparity_metrics(target, predicted)["epe"])
    network.train(was_training)
    if not errors:
        raise ValueError("no held-out frame has LiDAR disparity to score")
    return float(np.mean(errors))
