"""The training batch: what model.data.dataset yields and what the network and losses consume.

A batch is a dict (B samples, crops of H x W px; Hs = H / s, Ws = W / s with the volume stride
s; T templates, D disparity levels; P and O padded per-sample counts):

- left, right (B, 3, H, W) float32: RGB normalised with IMAGE_MEAN / IMAGE_STD.
- disparity (B, H, W) float32 px: sparse LiDAR disparity, 0 = none.
- anchor_labels (B, T, D, Hs, Ws) int8: 1 positive, 0 negative, -1 ignored (level k = 0: -1).
- anchor_pos_index (B, P) int64: positives, flat ((t*D + k)*Hs + j)*Ws + i in the crop's grid;
  -1 is padding.
- anchor_pos_delta (B, P, 6) float32: pipeline.geometry.uvd.encode targets of those positives.
- objects_box (B, O, 6) float32 px: padded (u, v, d) boxes of header targets, crop coordinates.
- objects_center (B, O, 3) float32: uvd_center (u px, v px, d px), crop coordinates.
- objects_size (B, O, 3) float32 m: (h, w, l).
- objects_yaw (B, O) float32 rad: rotation_y.
- objects_valid (B, O) bool: a header target (a template class, in the volume, difficulty
  0..2, centre inside the crop); False is padding or not a target.
- P2, P3 (B, 3, 4) float64: the crop's projections (principal point moved by the offset).
- crop_offset (B, 2) int64 px: (du, dv) of the crop in the full image.
- frame_id: list of B str.
"""

from __future__ import annotations

from typing import Any

import torch

#: ImageNet statistics, as PSMNet normalises its inputs.
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
#: Anchor label values.
POSITIVE, NEGATIVE, IGNORED = 1, 0, -1
#: Padding of index lists.
PAD_INDEX = -1

Batch = dict[str, Any]


def to_device(batch: Batch, device: torch.device) -> Batch:
    """Move every tensor of a batch to a device (non-blocking when pinned)."""
    return {
        k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
        for k, v in batch.items()
    }
