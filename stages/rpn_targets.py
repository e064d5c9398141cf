"""Stage: 3D-RPN targets, the anchors of pipeline.geometry.anchors matched to label objects in (u,
v, d).

Matching, per class (the object_type of one or more templates), with padded (u, v, d) boxes
(pipeline.geometry.uvd) and their 3D IoU; difficulty is frame.labels.difficulty(), the boxes and
in_volume come from stages.uvd_boxes in upstream:
- matched objects: type == the class, in the volume and of difficulty 0..2.
  An anchor of the class is positive at IoU >= positive_iou with one of them (assigned the one of
  highest IoU); each matched object's best anchor over all templates of its class is positive
  too when its IoU > 0 (assigned that object; where objects share a best anchor, the higher IoU
  wins); anchors with negative_iou <= IoU < positive_iou are ignored.
- ignored as well ("overlap" is IoU >= negative_iou throughout):
  - anchors overlapping a blocking object: of the class but not matched (difficulty -1 or not
    in the volume), or of a neutral class of it (AnchorConfig.neutral_types: Van for Car,
    Person_sitting for Pedestrian). A blocking object without a box (a corner too near the
    camera) blocks instead every anchor whose centre (u, v) lies in its label 2D box and whose
    centre d is at least its least corner disparity;
  - anchors whose centre (u, v) lies in a DontCare label 2D box (closed), at every d;
  - invalid anchors (pipeline.geometry.anchors) whose centre (u, v, s_d*k + o_t) lies in the
    padded box of a matched or blocking object.
  The search for the anchors near an object is one call, AnchorGrid.anchors_near (exact: a
  superset of the anchors reaching the threshold, then their IoU).
- positive beats ignored beats negative. All other anchors are negative, objects of other classes
  (a Truck for a Car template) included.

Outputs (P positives, I ignored; flat anchor index ((t*D + k)*Hs + j)*Ws + i of
pipeline.geometry.anchors.AnchorIndex, never k = 0):

| key                 | type    | shape  | meaning                                                |
|---------------------|---------|--------|--------------------------------------------------------|
| anchor_grid         | int32   | (4,)   | (T, D, Hs, Ws) of the anchor grid                      |
| anchor_pos_index    | int64   | (P,)   | positive anchors, sorted                               |
| anchor_pos_object   | int32   | (P,)   | matched label row (index into the frame's objects)     |
| anchor_pos_box      | float32 | (P, 6) | the anchor's padded (u, v, d) min and max, px          |
| anchor_pos_delta    | float32 | (P, 6) | uvd.encode(padded object box, padded anchor box)       |
| anchor_ignore_index | int64   | (I,)   | ignored anchors, sorted, disjoint from the positives   |

and per object, objects.best_anchor_iou ((N,) float64): the IoU of each matched object's best
anchor (0 when no anchor overlaps it), NaN for objects that are not matched.

The trainer reproduces anchor_pos_box as AnchorGrid.boxes(anchor_pos_index) (to float32 rounding)
and the object's padded box as uvd.decode(anchor_pos_delta, anchor_pos_box).

Crops: for a crop whose offsets (du, dv) px are multiples of the stride s, voxel (k, j, i) becomes
(k, j - dv/s, i - du/s) in the crop's (Hs, Ws) grid, and AnchorIndex.reindex_for_crop recomputes
the flat index with the new Hs, Ws; box u and v shift by -du and -dv, d and the deltas are
unchanged, and anchors falling out of the crop are dropped (an object can lose its best anchor
so). This is exact because anchor boxes depend on the calibration only through P2/P3, and a crop
shifts the principal point: its P is A @ P with A = [[1, 0, -du], [0, 1, -dv], [0, 0, 1]], which
moves every projection by (-du, -dv), so the crop's anchors equal the uncropped ones shifted
(tested in tests/test_anchors.py). (A @ P also changes P[0,3] and P[1,3] by -du*P[2,3] and
-dv*P[2,3]; moving cu and cv alone is off by under 0.01 px for KITTI's P[2,3] of a few mm.)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from pipeline.config import PipelineConfig
from pipeline.geometry.anchors import AnchorGrid
from pipeline.geometry.boxes3d import box_corners
from pipeline.geometry.uvd import BOX_COLUMNS, encode, pad_disparity
from pipeline.io.frame import Frame
from pipeline.io.labels import DONT_CARE
from stages.uvd_boxes import read_upstream

_NO_INDEX = np.zeros(0, dtype=np.int64)
#: Fractions of negative_iou searched in turn for an object's best anchor while no anchor reaches
#: the last threshold searched (AnchorGrid.anchors_near); the final 0 takes every anchor that
#: overlaps the object at all.
_LOWER_SEARCHES = (0.5, 0.0)


class _Candidates(NamedTuple):
    """Anchors of a class's templates near one object."""

    anchors: np.ndarray  # (n,) int64 flat anchor indices, sorted
    iou: np.ndarray  # (n,) float64 IoU with the object
    row: int  # the object's label row


class _Match(NamedTuple):
    """One class's targets, as flat anchor indices."""

    positive: np.ndarray  # (P,) int64 sorted
    rows: np.ndarray  # (P,) int64 matched label rows
    boxes: np.ndarray  # (P, 6) float64 padded anchor boxes px
    ignored: np.ndarray  # (I,) int64 sorted, disjoint from positive
    best_iou: dict[int, float]  # matched label row -> IoU of its best anchor (0 when none)


def run(frame: Frame, config: PipelineConfig, upstream: Mapping[str, Any]) -> dict[str, Any]:
    """The sparse 3D-RPN targets of the module docstring."""
    labels = frame.labels
    uvd_min, uvd_max, in_volume = read_upstream(upstream, len(labels))
    boxes = pad_disparity(np.concatenate([uvd_min, uvd_max], axis=1), config.grid.disparity_stride)
    matched = in_volume & (labels.difficulty() >= 0)
    grid = AnchorGrid.for_image(frame.calib, frame.height, frame.width, config)
    dont_care = [_column_region(labels.bbox[n]) for n in range(len(labels))
                 if labels.type[n] == DONT_CARE]  # fmt: skip
    kinds = dict.fromkeys(template.object_type for template in grid.templates)
    matches = [_match_class(grid, kind, frame, boxes, matched, dont_care) for kind in kinds]
    pos_index = np.concatenate([_NO_INDEX, *(m.positive for m in matches)])
    order = np.argsort(pos_index, kind="stable")
    pos_object = np.concatenate([_NO_INDEX, *(m.rows for m in matches)])[order].astype(np.int32)
    pos_box = np.concatenate([np.zeros((0, BOX_COLUMNS)), *(m.boxes for m in matches)])[order]
    best_iou = np.full(len(labels), np.nan)
    for match in matches:
        for row, iou in match.best_iou.items():
            best_iou[row] = iou
    return {
        "objects.best_anchor_iou": best_iou,
        "anchor_grid": np.array(grid.shape, dtype=np.int32),
        "anchor_pos_index": pos_index[order],
        "anchor_pos_object": pos_object,
        "anchor_pos_box": pos_box.astype(np.float32),
        "anchor_pos_delta": encode(boxes[pos_object], pos_box).astype(np.float32),
        "anchor_ignore_index": _sorted_union([m.ignored for m in matches]),
    }


def _match_class(
    grid: AnchorGrid,
    kind: str,
    frame: Frame,
    boxes: np.ndarray,
    matched: np.ndarray,
    dont_care: list[np.ndarray],
) -> _Match:
    """The targets of the templates whose object_type is `kind`, as flat anchor indices;
    dont_care: (6,) (u, v, d) regions px of the frame's DontCare boxes."""
    templates = [t for t, template in enumerate(grid.templates) if template.object_type == kind]
    neutral = {pair[1] for pair in grid.anchors.neutral_types if pair[0] == kind}
    negative_iou = grid.anchors.negative_iou
    regions = list(dont_care)  # regions whose anchors of the class are ignored
    ignored: list[np.ndarray] = []  # flat anchor indices
    candidates: list[_Candidates] = []
    for n, name in enumerate(frame.labels.type):
        if name != kind and name not in neutral:
            continue  # background for this class
        if np.isnan(boxes[n, 0]):  # blocking: in_volume, hence matching, needs a box
            regions += _blocked_without_box(grid, frame, n)
            continue
        ignored.append(grid.invalid_anchors_inside(boxes[n], templates))
        if name == kind and matched[n]:
            near = grid.anchors_near(boxes[n], templates, negative_iou, _LOWER_SEARCHES)
            candidates.append(_Candidates(*near, row=n))
        else:
            near = grid.anchors_near(boxes[n], templates, negative_iou)
            ignored.append(near.index[near.iou >= negative_iou])
    ignored += [grid.anchors_inside(region, templates) for region in regions]
    match = _assign(grid, candidates, negative_iou)
    return match._replace(
        ignored=_without(_sorted_union([match.ignored, *ignored]), match.positive),
        best_iou={c.row: float(c.iou.max(initial=0.0)) for c in candidates},
    )


def _assign(grid: AnchorGrid, candidates: list[_Candidates], negative_iou: float) -> _Match:
    """Anchors near each matched object -> positives (with their boxes) and the anchors between
    the thresholds."""
    anchor = np.concatenate([_NO_INDEX, *(c.anchors for c in candidates)])
    if not len(anchor):
        return _Match(_NO_INDEX, _NO_INDEX, np.zeros((0, BOX_COLUMNS)), _NO_INDEX, {})
    iou = np.concatenate([c.iou for c in candidates])
    row = np.concatenate([np.full(len(c.anchors), c.row, dtype=np.int64) for c in candidates])
    # Per anchor, the object of highest IoU (the earlier object on a tie). Each object's anchors
    # are sorted, so a stable sort merges them; only anchors near several objects need the IoU.
    best = np.argsort(anchor, kind="stable")
    if (anchor[best][1:] == anchor[best][:-1]).any():
        best = np.lexsort((-iou, anchor))
        best = best[np.r_[True, anchor[best][1:] != anchor[best][:-1]]]
    anchor, iou, row = anchor[best], iou[best], row[best]
    positive = iou >= grid.anchors.positive_iou
    # Each object's best anchor, weakest first so that a shared anchor goes to the higher IoU.
    forced = [(c.iou.max(), c.anchors[c.iou.argmax()], c.row) for c in candidates
              if c.iou.max(initial=0.0) > 0]  # fmt: skip
    for _, forced_anchor, forced_row in sorted(forced):
        at = np.searchsorted(anchor, forced_anchor)
        positive[at], row[at] = True, forced_row
    between = anchor[(iou >= negative_iou) & ~positive]
    return _Match(anchor[positive], row[positive], grid.boxes(anchor[positive]), between, {})


def _sorted_union(parts: list[np.ndarray]) -> np.ndarray:
    """Sorted arrays of distinct flat indices -> (n,) int64 their sorted union, each index once.
    A stable sort (timsort for int64) merges the sorted runs rather than sorting anew."""
    parts = [part for part in parts if len(part)]
    if len(parts) <= 1:
        return parts[0] if parts else _NO_INDEX
    union = np.sort(np.concatenate(parts), kind="stable")
    return union[np.r_[True, union[1:] != union[:-1]]]


def _without(index: np.ndarray, removed: np.ndarray) -> np.ndarray:
    """index (n,) and removed (m,) sorted distinct int64 -> index without the values in removed;
    m is small (the positives), so each is looked up rather than every index searched."""
    if not len(index) or not len(removed):
        return index
    at = np.searchsorted(index, removed)
    found = at[(at < len(index)) & (index[np.minimum(at, len(index) - 1)] == removed)]
    keep = np.ones(len(index), dtype=bool)
    keep[found] = False
    return index[keep]


def _column_region(bbox: np.ndarray) -> np.ndarray:
    """bbox (4,) px (x1, y1, x2, y2) -> (6,) (u, v, d) region over it at every disparity."""
    return np.array([bbox[0], bbox[1], -np.inf, bbox[2], bbox[3], np.inf])


def _blocked_without_box(grid: AnchorGrid, frame: Frame, row: int) -> list[np.ndarray]:
    """The (u, v, d) regions px (zero or one, (6,)) blocked by label row `row`, which has no
    (u, v, d) box: its 2D box at a d no less than its least corner disparity (over corners far
    enough in front)."""
    labels = frame.labels
    corners = box_corners(labels.dimensions[row], labels.location[row], labels.rotation_y[row])[0]
    ahead = corners[corners[:, 2] >= grid.anchors.min_corner_depth_m]
    if not len(ahead):
        return []
    region = _column_region(labels.bbox[row])
    region[2] = frame.calib.project_rect_to_uvd(ahead)[:, 2].min()
    return [region]
