"""(u, v, d) boxes in the stereo cost volume: projection of 3D boxes, padding, IoU and encoding.

Conventions, written once here:
- (u, v, d): u image column px, v image row px, d = u_left - u_right disparity px, all in the
  full-resolution left image (image 2), pixel centres at integer coordinates
  (pipeline.geometry.calibration owns the projection). Larger d is nearer.
- A box set is (N, 6) float64 (u_min, v_min, d_min, u_max, v_max, d_max), axis-aligned in (u, v, d).
  Centres and extents are (N, 3) float64 in the same (u, v, d) order.
- The (u, v, d) box of a 3D box is the extent of its 8 corners, each projected with P2 for (u, v)
  and with P2 and P3 for d (corner_extents). A box with a corner less than a given depth in front of
  the camera (rect z) would project to meaningless or infinite values: its row is NaN instead.
- Padding: for matching and encoding every d-extent is widened symmetrically about its middle to at
  least the disparity stride (pad_disparity); a car at 40 m spans under 1 px of disparity. u and v
  are never padded. IoU and the encoding below expect padded boxes.
- Encoding (Faster R-CNN in three axes) of a target box g on an anchor a, both padded, with c the
  centre and e the extent per axis (u, v, d):
      delta = ((g_c - a_c) / a_e, log(g_e / a_e))    (N, 6) float64 (du, dv, dd, lu, lv, ld),
  and decode(encode(g, a), a) == g up to rounding: decode is its exact inverse.
- Arrays: check_boxes, centers_extents, boxes_from_centers_extents, pad_disparity, pairwise_iou,
  encode and decode take numpy arrays (computed in float64) or torch tensors (the trainer's,
  differentiable, keeping their floating dtype and device; integer tensors become float64). Where
  one argument is a tensor the others are converted to its dtype and device. This module never
  imports torch: a tensor can only exist once the caller has imported it.
"""

from __future__ import annotations

import sys
from types import ModuleType
from typing import Any

import numpy as np

from pipeline.geometry.calibration import Calibration

#: Columns of a box set: (u_min, v_min, d_min, u_max, v_max, d_max).
BOX_COLUMNS = 6
#: Column of the disparity axis within the (u, v, d) order.
D_AXIS = 2


def array_namespace(*arrays: Any) -> ModuleType:
    """torch where one of the arrays is a torch.Tensor, numpy otherwise."""
    torch = sys.modules.get("torch")
    if torch is not None and any(isinstance(a, torch.Tensor) for a in arrays):
        return torch
    return np


def as_arrays(*arrays: Any) -> tuple[Any, ...]:
    """Numpy arrays unchanged; with a tensor among them, all as tensors of the first tensor's
    floating dtype (float64 for an integer tensor) and device."""
    xp = array_namespace(*arrays)
    if xp is np:
        return arrays
    ref = next(a for a in arrays if isinstance(a, xp.Tensor))
    dtype = ref.dtype if ref.is_floating_point() else xp.float64
    return tuple(xp.as_tensor(a, dtype=dtype, device=ref.device) for a in arrays)


def _with_columns(boxes: Any, columns: dict[int, Any]) -> Any:
    """boxes (N, 6) -> a copy with the given columns (N,) replaced (a new tensor for torch, so
    that gradients flow through the replacements)."""
    if array_namespace(boxes) is np:
        boxes = boxes.copy()
        for column, values in columns.items():
            boxes[:, column] = values
        return boxes
    parts = list(boxes.unbind(1))
    for column, values in columns.items():
        parts[column] = values
    return array_namespace(boxes).stack(parts, dim=1)


def check_boxes(boxes: np.ndarray, name: str = "boxes") -> np.ndarray:
    """boxes (N, 6) -> (N, 6) float64 (a tensor: floating, see the module docstring); ValueError
    naming the bad shape otherwise."""
    (boxes,) = as_arrays(boxes)
    if array_namespace(boxes) is np:
        boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != BOX_COLUMNS:
        raise ValueError(f"{name} must have shape (N, {BOX_COLUMNS}), got {tuple(boxes.shape)}")
    return boxes


def centers_extents(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """boxes (N, 6) px -> centres (N, 3) float64 (u, v, d) px and extents (N, 3) float64 px (a
    tensor keeps its dtype)."""
    boxes = check_boxes(boxes)
    return (boxes[:, :3] + boxes[:, 3:]) / 2, boxes[:, 3:] - boxes[:, :3]


def boxes_from_centers_extents(centers: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """centres (N, 3) and extents (N, 3) (u, v, d) px -> boxes (N, 6) float64 px."""
    centers, extents = as_arrays(centers, extents)
    xp = array_namespace(centers)
    if xp is np:
        centers, extents = np.asarray(centers, np.float64), np.asarray(extents, np.float64)
    half = extents / 2
    return xp.concatenate([centers - half, centers + half], axis=-1)


def pad_disparity(boxes: np.ndarray, min_extent: float) -> np.ndarray:
    """boxes (N, 6) px -> (N, 6) float64 px, each d-extent widened about its middle to >= min_extent
    px (u, v untouched; NaN rows stay NaN)."""
    boxes = check_boxes(boxes)
    d_min, d_max = boxes[:, D_AXIS], boxes[:, D_AXIS + 3]
    middle = (d_min + d_max) / 2
    half = array_namespace(boxes).clip(d_max - d_min, min_extent, None) / 2
    return _with_columns(boxes, {D_AXIS: middle - half, D_AXIS + 3: middle + half})


def pairwise_iou(boxes1: np.ndarray, boxes2: np.ndarray) -> np.ndarray:
    """boxes1 (N, 6), boxes2 (M, 6) px -> (N, M) float64 3D axis-aligned IoU, sized [N, M].

    0 where the union is empty; NaN where either box is NaN.
    """
    boxes1, boxes2 = as_arrays(boxes1, boxes2)
    boxes1, boxes2 = check_boxes(boxes1, "boxes1"), check_boxes(boxes2, "boxes2")
    xp = array_namespace(boxes1)
    low = xp.maximum(boxes1[:, None, :3], boxes2[None, :, :3])
    high = xp.minimum(boxes1[:, None, 3:], boxes2[None, :, 3:])
    intersection = _volume(xp.clip(high - low, 0, None))
    volume1 = _volume(boxes1[:, 3:] - boxes1[:, :3])
    volume2 = _volume(boxes2[:, 3:] - boxes2[:, :3])
    return _iou_of(intersection, volume1[:, None] + volume2[None, :] - intersection, xp)


def column_iou(columns: tuple[np.ndarray, ...], box: np.ndarray) -> np.ndarray:
    """columns: six (n,) float64 arrays (u_min, v_min, d_min, u_max, v_max, d_max) px of n boxes,
    box (6,) px -> (n,) float64 3D IoU of each with box: pairwise_iou's values to the last bit
    (the same operations in the same order), without building an (n, 6) array."""
    box = np.asarray(box, dtype=np.float64).reshape(BOX_COLUMNS)
    overlap = [np.clip(np.minimum(columns[a + 3], box[a + 3]) - np.maximum(columns[a], box[a]),
                       0, None) for a in range(3)]  # fmt: skip
    intersection = overlap[0] * overlap[1] * overlap[2]
    volume = (columns[3] - columns[0]) * (columns[4] - columns[1]) * (columns[5] - columns[2])
    return _iou_of(intersection, volume + _volume(box[3:] - box[:3]) - intersection, np)


def _iou_of(intersection: np.ndarray, union: np.ndarray, xp: ModuleType) -> np.ndarray:
    """intersection and union volumes (...) px^3 -> (...) their ratio, the IoU: 0 where the union
    is empty, NaN where it is NaN (a NaN box)."""
    positive = union > 0
    # Dividing by 1 where the union is empty keeps torch's gradients finite.
    ratio = intersection / xp.where(positive, union, 1.0)
    return xp.where(positive, ratio, xp.where(xp.isnan(union), union, 0.0))


def _volume(extents: np.ndarray) -> np.ndarray:
    """extents (..., 3) px -> (...) their product, as two multiplies: the same values as a
    product reduction (left to right), which numpy runs several times slower over an axis of 3."""
    return extents[..., 0] * extents[..., 1] * extents[..., 2]


def encode(targets: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """targets (N, 6), anchors (N, 6) padded px -> (N, 6) float64 deltas (du, dv, dd, lu, lv, ld)
    as in the module docstring."""
    targets, anchors = as_arrays(targets, anchors)
    xp = array_namespace(targets)
    target_c, target_e = centers_extents(check_boxes(targets, "targets"))
    anchor_c, anchor_e = centers_extents(check_boxes(anchors, "anchors"))
    if target_c.shape != anchor_c.shape:
        raise ValueError(
            f"targets {tuple(targets.shape)} and anchors {tuple(anchors.shape)} must match"
        )
    return xp.concatenate([(target_c - anchor_c) / anchor_e, xp.log(target_e / anchor_e)], axis=1)


def decode(deltas: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """deltas (N, 6), anchors (N, 6) padded px -> (N, 6) float64 boxes px; inverse of encode."""
    deltas, anchors = as_arrays(deltas, anchors)
    xp = array_namespace(deltas)
    deltas = check_boxes(deltas, "deltas")
    anchor_c, anchor_e = centers_extents(check_boxes(anchors, "anchors"))
    if tuple(deltas.shape) != (anchor_c.shape[0], BOX_COLUMNS):
        raise ValueError(
            f"deltas {tuple(deltas.shape)} and anchors {tuple(anchors.shape)} must match"
        )
    return boxes_from_centers_extents(
        anchor_c + deltas[:, :3] * anchor_e, anchor_e * xp.exp(deltas[:, 3:])
    )


def corner_extents(calib: Calibration, corners: np.ndarray, min_depth_m: float) -> np.ndarray:
    """corners (N, 8, 3) rect m -> (N, 6) float64 unpadded (u, v, d) boxes px in image 2.

    Rows with a corner less than min_depth_m in front of the camera (rect z) are NaN; only the
    other rows are projected, so no inf or garbage is ever computed. Corner-major input (a view
    of an (8, N, 3) array, as AnchorGrid makes) is projected without a copy.
    """
    corners = np.asarray(corners, dtype=np.float64)
    if corners.ndim != 3 or corners.shape[1:] != (8, 3):
        raise ValueError(f"corners must have shape (N, 8, 3), got {corners.shape}")
    by_corner = np.moveaxis(corners, 1, 0)  # (8, N, 3)
    valid = by_corner[:, :, 2].min(axis=0) >= min_depth_m
    if not valid.all():
        by_corner = by_corner[:, valid]
    uvd = calib.project_rect_to_uvd(by_corner.reshape(-1, 3)).reshape(8, -1, 3)
    boxes = np.full((len(valid), BOX_COLUMNS), np.nan)
    boxes[valid] = np.concatenate([uvd.min(axis=0), uvd.max(axis=0)], axis=1)
    return boxes
