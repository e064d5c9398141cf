"""Detections from the header's boxes: a score threshold, then non-maximum suppression in the
bird's-eye view.

Why BEV and not (u, v, d): the header's boxes on one car differ most along d, where a far car's
padded extent is a single disparity level, so two boxes of one car can have a small (u, v, d)
IoU and both survive; in the ground plane cars never overlap, so any BEV overlap above
NetworkConfig.detection_nms_iou between two Car boxes is a duplicate. The overlap is the exact
rotated-rectangle IoU of model.metrics.rotated_iou, the one the evaluator uses.
"""

from __future__ import annotations

import numpy as np

from model.config import NetworkConfig
from model.metrics.rotated_iou import bev_iou, boxes_from_labels
from pipeline.io.labels import ObjectLabels


def labels_subset(labels: ObjectLabels, rows: np.ndarray) -> ObjectLabels:
    """The label rows (M,) int of labels, in that order."""
    rows = np.asarray(rows, dtype=np.int64)
    return ObjectLabels(
        type=tuple(labels.type[r] for r in rows),
        truncated=labels.truncated[rows],
        occluded=labels.occluded[rows],
        alpha=labels.alpha[rows],
        bbox=labels.bbox[rows],
        dimensions=labels.dimensions[rows],
        location=labels.location[rows],
        rotation_y=labels.rotation_y[rows],
    )


def greedy_nms(overlap: np.ndarray, threshold: float) -> np.ndarray:
    """overlap (N, N) of boxes sorted best first -> (M,) int64 kept rows, best first: each box
    is dropped when its overlap with a kept one exceeds threshold."""
    suppressed = np.zeros(len(overlap), dtype=bool)
    kept = []
    for n in range(len(overlap)):
        if suppressed[n]:
            continue
        kept.append(n)
        suppressed |= overlap[n] > threshold
    return np.asarray(kept, dtype=np.int64)


def selected_rows(labels: ObjectLabels, scores: np.ndarray, network: NetworkConfig) -> np.ndarray:
    """Result objects (N) and their scores (N,) -> (M,) int64 rows of those scoring at least
    network.detection_min_score that survive BEV NMS at network.detection_nms_iou, best first."""
    scores = np.asarray(scores, dtype=np.float64)
    order = np.argsort(-scores, kind="stable")
    order = order[scores[order] >= network.detection_min_score]
    boxes = boxes_from_labels(labels_subset(labels, order))
    return order[greedy_nms(bev_iou(boxes, boxes), network.detection_nms_iou)]


def select_detections(
    labels: ObjectLabels, scores: np.ndarray, network: NetworkConfig
) -> tuple[ObjectLabels, np.ndarray]:
    """Result objects (N) and their scores (N,) -> the selected_rows' objects and scores."""
    kept = selected_rows(labels, scores, network)
    return labels_subset(labels, kept), np.asarray(scores, dtype=np.float64)[kept]
