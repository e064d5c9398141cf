"""Batches: make_sample dicts (data.samples) -> the batch of data.batch, and the DataLoader of a
rank's ShardDataset (model.data.dataset).

- batches (collate): samples of different sizes (eval over KITTI's image sizes) are padded to the
  largest by data.samples' padding rule (bottom and right; images and disparity 0, anchor labels
  -1), their positives re-indexed into its grid; positives are padded with PAD_INDEX, objects
  with False / 0.
- make_loader drops a training epoch's last partial batch (the same on every rank).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from model.config import TrainConfig
from model.data.batch import IGNORED, PAD_INDEX, Batch
from model.data.dataset import ShardDataset
from pipeline.geometry.anchors import AnchorIndex


def _pad_sample(sample: dict[str, Any], height: int, width: int) -> dict[str, Any]:
    """A sample padded at the bottom and right to height x width px (multiples of its stride):
    images and disparity 0, anchor labels -1, positives re-indexed into the larger grid."""
    _, h, w = sample["left"].shape
    if (h, w) == (height, width):
        return sample
    labels = sample["anchor_labels"]
    stride = h // labels.shape[2]
    hs, ws = height // stride, width // stride
    out = dict(sample)
    for key in ("left", "right", "disparity"):
        padding = [(0, 0)] * (sample[key].ndim - 2) + [(0, height - h), (0, width - w)]
        out[key] = np.pad(sample[key], padding)
    padding = [(0, 0), (0, 0), (0, hs - labels.shape[2]), (0, ws - labels.shape[3])]
    out["anchor_labels"] = np.pad(labels, padding, constant_values=IGNORED)
    index = AnchorIndex(labels.shape, stride)  # padding: a crop at (0, 0) reaching past the grid
    out["anchor_pos_index"], _ = index.reindex_for_crop(
        sample["anchor_pos_index"], (0, 0), (height, width)
    )
    return out


def _stack_padded(arrays: list[np.ndarray], fill: Any) -> torch.Tensor:
    """(n_b, ...) arrays -> (B, max n_b, ...) tensor, the tail of each row set to fill."""
    length = max(len(a) for a in arrays)
    out = np.full((len(arrays), length, *arrays[0].shape[1:]), fill, dtype=arrays[0].dtype)
    for b, array in enumerate(arrays):
        out[b, : len(array)] = array
    return torch.from_numpy(out)


def collate(samples: list[dict[str, Any]]) -> Batch:
    """make_sample dicts -> the batch of model.data.batch: images of different sizes padded to the
    largest (as _pad_sample), positives padded with PAD_INDEX, objects with False / 0."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    height = max(s["left"].shape[1] for s in samples)
    width = max(s["left"].shape[2] for s in samples)
    samples = [_pad_sample(s, height, width) for s in samples]
    batch: Batch = {
        key: torch.from_numpy(np.stack([s[key] for s in samples]))
        for key in ("left", "right", "disparity", "anchor_labels", "P2", "P3", "crop_offset")
    }
    batch["anchor_pos_index"] = _stack_padded([s["anchor_pos_index"] for s in samples], PAD_INDEX)
    batch["anchor_pos_delta"] = _stack_padded([s["anchor_pos_delta"] for s in samples], 0.0)
    for key in ("objects_box", "objects_center", "objects_size", "objects_yaw"):
        batch[key] = _stack_padded([s[key] for s in samples], 0.0)
    batch["objects_valid"] = _stack_padded([s["objects_valid"] for s in samples], False)
    batch["frame_id"] = [s["frame_id"] for s in samples]
    return batch


def make_loader(dataset: ShardDataset, config: TrainConfig, pin_memory: bool = False) -> DataLoader:
    """The DataLoader of a rank: config.batch_size (which the dataset's worker split must share),
    collate, config.num_workers persistent workers, pinned memory where asked (training on CUDA:
    host-to-GPU copies then overlap the step), and in training the last partial batch dropped
    (the same batch count on every rank either way)."""
    if config.batch_size != dataset.config.batch_size:
        raise ValueError(
            f"batch_size {config.batch_size} differs from the dataset's "
            f"{dataset.config.batch_size}, which splits the batches over workers"
        )
    return DataLoader(
        dataset,
        batch_size=config.batch_size,
        collate_fn=collate,
        num_workers=config.num_workers,
        pin_memory=pin_memory,
        drop_last=dataset.train,
        persistent_workers=config.num_workers > 0,
    )
