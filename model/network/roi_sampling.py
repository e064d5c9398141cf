"""The header's training RoIs: what it will see at test time, labelled by (u, v, d) IoU.

Per image of a training batch (Faster R-CNN's second-stage sampling, in the cost volume):
- candidates: the RPN's proposals, the header targets' own boxes (objects_box, padded) and
  NetworkConfig.roi_jitters jittered copies of each (centre shifted by roi_jitter_centre times
  the extent, extents scaled by exp of roi_jitter_log_extent, both Gaussian; re-padded to a
  d-extent of at least the disparity stride), so that positives exist from the first step and
  look like imperfect proposals;
- labels: a candidate's best IoU (pipeline.geometry.uvd.pairwise_iou of padded boxes) with the
  image's header targets: >= header_positive_iou positive (assigned that object), <
  header_negative_iou negative, in between never sampled (neither clearly right nor wrong);
- sampling: header_rois RoIs, at most header_positive_fraction of them positive, the rest
  negative, each drawn without replacement from torch's global generator (seeded and saved in
  checkpoints by the trainer); fewer when there are not enough candidates.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from model.config import NetworkConfig
from pipeline.geometry.uvd import (
    boxes_from_centers_extents,
    centers_extents,
    pad_disparity,
    pairwise_iou,
)

#: Assignment of a negative RoI.
NEGATIVE_ROI = -1


class SampledRoIs(NamedTuple):
    """The RoIs of one image and what each was assigned."""

    boxes: torch.Tensor  # (N, 6) float32 padded (u, v, d) px, crop coordinates
    assigned: torch.Tensor  # (N,) int64 row of the image's header targets, NEGATIVE_ROI if none


def jittered_boxes(
    boxes: torch.Tensor, copies: int, centre_std: float, log_extent_std: float, min_extent: float
) -> torch.Tensor:
    """boxes (M, 6) px -> (M * copies, 6) px jittered copies (module docstring), object-major."""
    if not copies or not len(boxes):
        return boxes.new_zeros(0, boxes.shape[1])
    centre, extent = centers_extents(boxes)
    centre = centre.repeat_interleave(copies, dim=0)
    extent = extent.repeat_interleave(copies, dim=0)
    shifted = centre + torch.randn_like(centre) * centre_std * extent
    scaled = extent * torch.exp(torch.randn_like(extent) * log_extent_std)
    return pad_disparity(boxes_from_centers_extents(shifted, scaled), min_extent)


def _pick(index: torch.Tensor, count: int) -> torch.Tensor:
    """A random subset of at most count entries of index (n,)."""
    return index[torch.randperm(len(index), device=index.device)[:count]]


def sample_image_rois(
    proposals: torch.Tensor, targets: torch.Tensor, config: NetworkConfig, min_extent: float
) -> SampledRoIs:
    """proposals (K, 6), targets (M, 6) padded px of one image -> its SampledRoIs."""
    candidates = torch.cat(
        [
            proposals.detach().float(),
            targets.float(),
            jittered_boxes(
                targets.float(),
                config.roi_jitters,
                config.roi_jitter_centre,
                config.roi_jitter_log_extent,
                min_extent,
            ),
        ]
    )
    if len(targets):
        iou = torch.nan_to_num(pairwise_iou(candidates, targets.float()), nan=0.0)
        best_iou, best = iou.max(dim=1)
    else:
        best_iou = candidates.new_zeros(len(candidates))
        best = torch.full((len(candidates),), NEGATIVE_ROI, dtype=torch.int64,
                          device=candidates.device)  # fmt: skip
    positive = torch.nonzero(best_iou >= config.header_positive_iou)[:, 0]
    negative = torch.nonzero(best_iou < config.header_negative_iou)[:, 0]
    positive = _pick(positive, int(config.header_rois * config.header_positive_fraction))
    negative = _pick(negative, config.header_rois - len(positive))
    chosen = torch.cat([positive, negative])
    assigned = torch.cat([best[positive], best.new_full((len(negative),), NEGATIVE_ROI)])
    return SampledRoIs(candidates[chosen], assigned)


def sample_rois(
    proposals: list[torch.Tensor], batch: dict[str, Any], config: NetworkConfig, min_extent: float
) -> list[SampledRoIs]:
    """proposals B x (K_b, 6) px and the batch's header targets (objects_box where
    objects_valid) -> B SampledRoIs; `assigned` indexes the image's valid objects in order."""
    out = []
    for b, boxes in enumerate(proposals):
        valid = batch["objects_valid"][b].to(boxes.device)
        targets = batch["objects_box"][b].to(boxes.device)[valid]
        out.append(sample_image_rois(boxes, targets, config, min_extent))
    return out
