"""Training losses: L = L_disp + L_rpn + header_weight * L_header (the paper's total, weight 2).

- L_disp: PSMNet's weighted sum over the hourglass outputs (TrainConfig.disparity_output_weights,
  the last ones when there are fewer outputs) of the mean smooth-L1 (beta 1 px) over the pixels
  with LiDAR disparity, 0 < d < max_disparity px.
- L_rpn = L_class + L_anc. L_class, TrainConfig.rpn_loss "focal" (default): RetinaNet's focal
  loss (focal_alpha, focal_gamma) over every anchor that is not ignored, summed and divided by
  the batch's positives (at least FOCAL_MIN_POSITIVES_PER_IMAGE an image): a dense loss sees
  every hard negative, where a sample of a few hundred out of millions of anchors misses nearly
  all of them. "sampled": binary
  cross-entropy on rpn_anchors_per_image anchors sampled per image (at most
  rpn_positive_fraction positive), averaged per image and over the images. L_anc: smooth-L1
  (beta 1/9, Faster R-CNN's sigma 3) on the deltas of every positive (anchor_pos_index /
  anchor_pos_delta), summed over the 6 deltas and averaged over the batch's positives.
- L_header, over the RoIs network.roi_sampling drew (outputs roi_assigned): binary cross-entropy of
  every RoI's confidence (positive: assigned an object), plus, on positives only, smooth-L1 (beta
  1/9) between the predicted code and pipeline.geometry.object_code.encode_objects of the
  assigned object (centre offsets, log size ratios, sin and cos of the yaw) against the RoI,
  summed over the 8 numbers and averaged over the positives.
A part switched off (NetworkConfig.detection) or without samples contributes an exact zero; one
without samples (a crop without a car: no positive anchor, no positive RoI) a zero that stays on
the graph (_graph_zero), so that every parameter that trains gets a (zero) gradient: under DDP
a rank whose parameter got none would leave the other ranks waiting for it.
Everything is computed in float32, also under autocast.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 - PyTorch's own spelling

from model.config import TrainConfig
from model.data.batch import IGNORED, NEGATIVE, PAD_INDEX, POSITIVE
from pipeline.geometry.object_code import CODE_COLUMNS, encode_objects
from pipeline.geometry.uvd import BOX_COLUMNS

#: Smooth-L1 transition points: PSMNet's disparity (px) and Faster R-CNN's RPN deltas.
DISPARITY_BETA = 1.0
RPN_DELTA_BETA = 1.0 / 9
#: The focal loss is divided by the batch's positive anchors, but by at least this many per
#: image: a crop without a car (hundreds of thousands of negatives, no positive) would otherwise
#: be divided by 1, a step hundreds of times larger than usual, and it threw the 3D-RPN off
#: (detectron2 keeps a running mean of the count for the same reason). About a car's positives.
FOCAL_MIN_POSITIVES_PER_IMAGE = 50.0
#: Smooth-L1 transition point of the header's object code (as the RPN's deltas).
HEADER_CODE_BETA = 1.0 / 9


def _zero(like: torch.Tensor) -> torch.Tensor:
    """A scalar 0 on like's device and dtype."""
    return like.new_zeros(())


def _graph_zero(prediction: torch.Tensor) -> torch.Tensor:
    """A scalar 0 that depends on prediction (any shape, also empty): backward() reaches the
    parameters that made it, with zero gradients."""
    return prediction.float().sum() * 0


def disparity_loss(
    outputs: dict[str, Any], batch: dict[str, Any], config: TrainConfig
) -> torch.Tensor:
    """The weighted smooth-L1 over the hourglass outputs (B, H, W) px -> scalar."""
    predictions = [p.float() for p in outputs.get("disparities", [outputs["disparity"]])]
    weights = config.disparity_output_weights[-len(predictions) :]
    if len(weights) != len(predictions):
        raise ValueError(
            f"{len(predictions)} disparity outputs but disparity_output_weights has {len(weights)}"
        )
    target = batch["disparity"].to(predictions[-1])
    if target.shape != predictions[-1].shape:
        raise ValueError(f"disparity {tuple(target.shape)} != {tuple(predictions[-1].shape)}")
    valid = (target > 0) & (target < config.network.max_disparity)
    if not valid.any():
        # A zero that stays on the graph (of every output): a crop without targets must not
        # break backward(), nor leave a parameter without a gradient under DDP.
        return torch.stack([_graph_zero(p) for p in predictions]).sum()
    terms = [w * F.smooth_l1_loss(p[valid], target[valid], beta=DISPARITY_BETA)
             for w, p in zip(weights, predictions, strict=True)]  # fmt: skip
    return torch.stack(terms).sum()


def _sample_anchors(labels: torch.Tensor, config: TrainConfig) -> tuple[torch.Tensor, int]:
    """labels (n,) int8 of one image -> (m,) int64 sampled anchor indices, positives first, and
    the number of positives among them."""
    positive = torch.nonzero(labels == POSITIVE)[:, 0]
    negative = torch.nonzero(labels == NEGATIVE)[:, 0]
    wanted = int(config.rpn_anchors_per_image * config.rpn_positive_fraction)
    positive = positive[torch.randperm(len(positive), device=labels.device)[:wanted]]
    rest = config.rpn_anchors_per_image - len(positive)
    negative = negative[torch.randperm(len(negative), device=labels.device)[:rest]]
    return torch.cat([positive, negative]), len(positive)


def _sampled_class_loss(
    logits: torch.Tensor, labels: torch.Tensor, config: TrainConfig
) -> torch.Tensor:
    """logits (B, n), labels (B, n) -> the sampled binary cross-entropy (module docstring)."""
    terms = []
    for b in range(len(logits)):
        index, positives = _sample_anchors(labels[b], config)
        if len(index):
            target = torch.zeros(len(index), dtype=logits.dtype, device=logits.device)
            target[:positives] = 1
            terms.append(F.binary_cross_entropy_with_logits(logits[b, index], target))
    return torch.stack(terms).mean() if terms else _graph_zero(logits)


def focal_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    alpha: float,
    gamma: float,
    min_normalizer: float = 1.0,
) -> torch.Tensor:
    """logits (...) and labels (...) int (POSITIVE, NEGATIVE, IGNORED) -> the focal loss summed
    over the anchors not ignored, over the number of positives (at least min_normalizer)."""
    kept = labels != IGNORED
    logits, target = logits[kept], (labels[kept] == POSITIVE).to(logits.dtype)
    probability = logits.sigmoid()
    cross_entropy = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_true = probability * target + (1 - probability) * (1 - target)
    weight = alpha * target + (1 - alpha) * (1 - target)
    loss = (weight * (1 - p_true) ** gamma * cross_entropy).sum()
    return loss / target.sum().clamp(min=min_normalizer)


def rpn_losses(
    outputs: dict[str, Any], batch: dict[str, Any], config: TrainConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """-> L_class and L_anc (scalars) of the module docstring."""
    logits, deltas = outputs["rpn_logits"].float(), outputs["rpn_deltas"].float()
    labels = batch["anchor_labels"]
    if labels.shape != logits.shape:
        raise ValueError(f"anchor_labels {tuple(labels.shape)} != rpn_logits {logits.shape}")
    flat_logits = logits.reshape(len(logits), -1)
    flat_labels = labels.reshape(len(labels), -1)
    if config.rpn_loss == "focal":
        normalizer = FOCAL_MIN_POSITIVES_PER_IMAGE * len(flat_logits)
        class_loss = focal_loss(flat_logits, flat_labels, config.focal_alpha, config.focal_gamma,
                                normalizer)  # fmt: skip
    else:
        class_loss = _sampled_class_loss(flat_logits, flat_labels, config)

    flat_deltas = deltas.reshape(len(deltas), -1, BOX_COLUMNS)
    pos_index = batch["anchor_pos_index"].to(logits.device)
    keep = pos_index != PAD_INDEX
    rows = torch.arange(len(deltas), device=logits.device)[:, None].expand_as(pos_index)
    predicted = flat_deltas[rows[keep], pos_index[keep]]
    target = batch["anchor_pos_delta"].to(deltas)[keep]
    if not len(predicted):
        return class_loss, _graph_zero(flat_deltas)
    box_loss = F.smooth_l1_loss(predicted, target, beta=RPN_DELTA_BETA, reduction="sum")
    return class_loss, box_loss / len(predicted)


def header_targets(
    outputs: dict[str, Any], batch: dict[str, Any], reference_size: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Over the concatenated RoIs (N): label (N,) float 0/1, positive (N,) bool, and codes (P, 8)
    of the P positives' assigned objects (pipeline.geometry.object_code.encode_objects)."""
    labels, codes = [], []
    for b, (rois, assigned) in enumerate(
        zip(outputs["rois"], outputs["roi_assigned"], strict=True)
    ):
        positive = assigned >= 0
        labels.append(positive)
        valid = batch["objects_valid"][b].to(rois.device)
        chosen = assigned[positive]
        centre = batch["objects_center"][b].to(rois.device)[valid][chosen].float()
        size = batch["objects_size"][b].to(rois.device)[valid][chosen].float()
        yaw = batch["objects_yaw"][b].to(rois.device)[valid][chosen].float()
        codes.append(encode_objects(rois[positive].float(), centre, size, yaw, reference_size))
    like = outputs["header_logits"]
    positive = torch.cat(labels) if labels else torch.zeros(0, dtype=torch.bool, device=like.device)
    joined = torch.cat(codes) if codes else like.new_zeros(0, CODE_COLUMNS)
    return {"label": positive.to(like.dtype), "positive": positive, "codes": joined}


def header_losses(
    outputs: dict[str, Any], batch: dict[str, Any], reference_size: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """-> the header's confidence BCE and code smooth-L1 (scalars) of the module docstring."""
    logits = outputs["header_logits"]
    if not len(logits):
        return _graph_zero(logits), _graph_zero(outputs["header_codes"])
    targets = header_targets(outputs, batch, reference_size.to(logits.device))
    class_loss = F.binary_cross_entropy_with_logits(logits, targets["label"])
    positive = targets["positive"]
    count = int(positive.sum())
    if not count:
        return class_loss, _graph_zero(outputs["header_codes"])
    predicted = outputs["header_codes"][positive]
    box_loss = F.smooth_l1_loss(predicted, targets["codes"], beta=HEADER_CODE_BETA, reduction="sum")
    return class_loss, box_loss / count


def compute_losses(
    outputs: dict[str, Any], batch: dict[str, Any], config: TrainConfig
) -> dict[str, torch.Tensor]:
    """Network outputs and the batch -> scalar losses: total, disp, rpn, header (0 when switched
    off) and their parts rpn_class, rpn_box, header_class, header_box."""
    disp = disparity_loss(outputs, batch, config)
    zero = _zero(disp)
    parts = {"rpn_class": zero, "rpn_box": zero, "header_class": zero, "header_box": zero}
    detection = config.network.detection
    if detection != "none":
        parts["rpn_class"], parts["rpn_box"] = rpn_losses(outputs, batch, config)
    if detection == "rpn+header":
        reference = outputs["header_reference_size"]
        parts["header_class"], parts["header_box"] = header_losses(outputs, batch, reference)
    rpn = parts["rpn_class"] + parts["rpn_box"]
    header = parts["header_class"] + parts["header_box"]
    total = disp + rpn + config.header_weight * header
    return {"total": total, "disp": disp, "rpn": rpn, "header": header, **parts}
