"""Disparity and depth errors of a network on held-out shard frames (full images, no crop): over
the whole image and in the band around object outlines (model.metrics.boundary), the figures a
training stage's summary.json reports before and after it, so that a user sees what a stage did
to depth where the paper says detection helps."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.data.batch import to_device
from model.data.collate import collate
from model.data.rows import read_frames
from model.data.samples import whole_frame_sample
from model.metrics.boundary import masked_truth, outline_band
from model.metrics.depth import depth_metrics_from_disparity
from model.metrics.disparity import disparity_metrics
from model.network.stereo_net import INPUT_MULTIPLE, StereoObjectMatchingNet
from pipeline.config import PipelineConfig
from pipeline.io.png import decode_disparity_png

#: summary.json keys of held_out_errors' figures, with the unit in the name.
WHOLE_EPE = "epe_px"
BAND_EPE = "boundary_epe_px"
BAND_RMSE = "boundary_rmse_m"


def _band_truth(truth_png: bytes | None, lidar: np.ndarray, band: np.ndarray) -> np.ndarray:
    """The truth scored in the band: the dense ground truth where the frame has one (synthetic
    frames' exact disparity), the LiDAR disparity otherwise, outside the band 0."""
    truth = lidar if truth_png is None else decode_disparity_png(truth_png, "dense truth")
    return masked_truth(truth, band)


@torch.no_grad()
def held_out_errors(
    network: StereoObjectMatchingNet,
    footers: Mapping[Path, Any],
    pipeline_config: PipelineConfig,
    device: torch.device,
    max_frames: int,
    classes: Sequence[str],
) -> dict[str, float | int | None]:
    """Means over the first max_frames frames of the shards (path -> footer) of: the whole
    image's disparity EPE px against the sample's disparity target within (0, max_disparity);
    and, in the band around the outlines of the objects of `classes`, the disparity EPE px and
    the depth RMSE m (Eigen et al.'s, f b / d with the frame's own calibration). None where no
    frame has truth there."""
    was_training = network.training
    network.eval()
    max_disparity = network.config.max_disparity
    whole, band_epe, band_rmse, frames = [], [], [], 0
    for row, truth in itertools.islice(read_frames(footers), max_frames):
        batch = to_device(collate([whole_frame_sample(row, pipeline_config, INPUT_MULTIPLE)]),
                          device)  # fmt: skip
        # The stereo pass alone: the detector's proposals and header do not change the disparity.
        predicted = network.stereo(batch)["disparity"].float()[0].cpu().numpy()
        predicted = predicted[: row.height, : row.width]
        target = batch["disparity"][0].cpu().numpy()[: row.height, : row.width]
        target = np.where(target < max_disparity, target, 0)  # beyond the network's range: unscored
        frames += 1
        if (target > 0).any():
            whole.append(disparity_metrics(target, predicted)["epe"])
        lidar = decode_disparity_png(row.disparity_png, row.frame_id)
        band = outline_band(truth.labels, tuple(classes), row.height, row.width)
        scored = _band_truth(truth.dense_png, lidar, band)
        scored = np.where(scored < max_disparity, scored, 0)
        if (scored > 0).any():
            band_epe.append(disparity_metrics(scored, predicted)["epe"])
            depth = depth_metrics_from_disparity(scored, predicted, truth.calib.fu,
                                                 truth.calib.baseline)  # fmt: skip
            band_rmse.append(depth["rmse"])
    network.train(was_training)
    if not whole:
        raise ValueError("no held-out frame has disparity to score")

    def mean(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    return {"frames": frames, WHOLE_EPE: mean(whole), BAND_EPE: mean(band_epe),
            BAND_RMSE: mean(band_rmse)}  # fmt: skip
