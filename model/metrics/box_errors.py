"""Where boxes lose their overlap: each counted object matched to its best detection in the
bird's-eye view, and the error of each box parameter, by depth.

Why: AP at IoU 0.7 falls when any one of centre, size, yaw or vertical extent is off, and the AP
tables cannot say which. Objects counted: the class's, of the moderate level or easier (devkit
rules, ObjectLabels.difficulty). An object's match is the detection of largest BEV IoU with it,
found when that IoU exceeds MATCH_MIN_BEV_IOU. Per depth bin of the object's z: objects, share
found, and over the found ones the median absolute error of the centre's x and z, the bottom y
(KITTI's location y), h, w, l (rect m) and yaw (rad, modulo pi: a box turned by pi is the same
box), the mean BEV and 3D IoU, the shares at IoU 0.7 or more, and the share at 3D IoU 0.7 or
more that the match would reach with the object's own vertical extent (its y and h): the gap
between the last two is what the vertical extent costs.

Frames: rect camera coordinates (x right, y down, z forward), m; boxes (x, y, z, h, w, l,
rotation_y) as model.metrics.rotated_iou.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from model.metrics.detections import ScoredLabels
from model.metrics.rotated_iou import bev_and_3d_iou_pairs, bev_iou, boxes_from_labels
from pipeline.io.labels import ObjectLabels

#: A best match below this BEV IoU counts as no detection of the object.
MATCH_MIN_BEV_IOU = 0.1
#: The IoU the paper's Car AP is reported at.
TIGHT_IOU = 0.7
#: Bin edges along the object's depth z (m); the last bin is open-ended.
DEPTH_BIN_EDGES_M = (0.0, 20.0, 40.0)
#: The easiest devkit level an object may meet to be counted (1: moderate).
COUNTED_LEVEL = 1
#: Box columns (x, y, z, h, w, l, rotation_y) whose errors are reported, and their names.
ERROR_COLUMNS = {"x": 0, "z": 2, "bottom_y": 1, "h": 3, "w": 4, "l": 5}


def _yaw_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) rad -> (N,) rad in [0, pi / 2]: the angle between two box headings, modulo pi."""
    difference = np.mod(a - b, np.pi)
    return np.minimum(difference, np.pi - difference)


def matched_pairs(
    truth: ObjectLabels, detections: ScoredLabels, cls: str
) -> tuple[np.ndarray, np.ndarray]:
    """One frame -> (n, 7) boxes of its counted objects of cls and (n, 7) boxes of their best
    BEV matches (NaN rows where none overlaps by MATCH_MIN_BEV_IOU)."""
    level = truth.difficulty()
    counted = np.array([t == cls for t in truth.type], dtype=bool)
    counted &= (level >= 0) & (level <= COUNTED_LEVEL)
    gt = boxes_from_labels(truth)[counted]
    matched = np.full_like(gt, np.nan)
    of_class = np.array([t == cls for t in detections.labels.type], dtype=bool)
    det = boxes_from_labels(detections.labels)[of_class]
    if len(gt) and len(det):
        overlap = bev_iou(gt, det)
        best = overlap.argmax(axis=1)
        found = overlap[np.arange(len(gt)), best] > MATCH_MIN_BEV_IOU
        matched[found] = det[best[found]]
    return gt, matched


def _bin_summary(gt: np.ndarray, det: np.ndarray) -> dict[str, Any]:
    """Counted boxes (n, 7) and their matches (n, 7, NaN: none) -> one bin's figures."""
    found = np.isfinite(det[:, 0])
    summary: dict[str, Any] = {
        "objects": len(gt),
        "found": float(found.mean()) if len(gt) else None,
    }
    gt, det = gt[found], det[found]
    if not len(gt):
        return summary
    bev, iou3d = bev_and_3d_iou_pairs(gt, det)
    own_vertical = det.copy()
    own_vertical[:, [1, 3]] = gt[:, [1, 3]]
    _, iou3d_own_vertical = bev_and_3d_iou_pairs(gt, own_vertical)
    for name, column in ERROR_COLUMNS.items():
        summary[f"abs_{name}_m"] = float(np.median(np.abs(det[:, column] - gt[:, column])))
        summary[f"{name}_bias_m"] = float(np.median(det[:, column] - gt[:, column]))
    summary["abs_yaw_rad"] = float(np.median(_yaw_error(det[:, 6], gt[:, 6])))
    summary["bev_iou"], summary["iou_3d"] = float(bev.mean()), float(iou3d.mean())
    summary["bev_tight"] = float((bev >= TIGHT_IOU).mean())
    summary["3d_tight"] = float((iou3d >= TIGHT_IOU).mean())
    summary["3d_tight_own_vertical"] = float((iou3d_own_vertical >= TIGHT_IOU).mean())
    return summary


def _bin_names() -> list[str]:
    edges = DEPTH_BIN_EDGES_M
    names = [f"{low:g}-{high:g} m" for low, high in zip(edges[:-1], edges[1:], strict=True)]
    return [*names, f">= {edges[-1]:g} m"]


def box_errors(
    truth: Mapping[str, ObjectLabels], detections: Mapping[str, ScoredLabels], cls: str = "Car"
) -> dict[str, dict[str, Any]]:
    """Labels and detections by frame (a frame without detections: none) -> {bin name: figures}
    (module docstring), the depth bins then "all"."""
    pairs = [matched_pairs(labels, detections.get(frame, ScoredLabels.empty()), cls)
             for frame, labels in truth.items()]  # fmt: skip
    gt = np.concatenate([g for g, _ in pairs]) if pairs else np.zeros((0, 7))
    det = np.concatenate([d for _, d in pairs]) if pairs else np.zeros((0, 7))
    bins = np.digitize(gt[:, 2], DEPTH_BIN_EDGES_M[1:])
    table = {
        name: _bin_summary(gt[bins == n], det[bins == n]) for n, name in enumerate(_bin_names())
    }
    table["all"] = _bin_summary(gt, det)
    return table


def _cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def box_error_table(rows: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> list[str]:
    """{output: box_errors(...)} -> Markdown table lines, a row per output and depth bin."""
    header = ("| output | depth | objects | found | x | z | bottom y (bias) | h (bias) | w "
              "| l | yaw rad | BEV IoU | 3D IoU | BEV >= 0.7 | 3D >= 0.7 "
              "| 3D >= 0.7, own vertical |")  # fmt: skip
    lines = [header, "|" + " --- |" * 16]
    for output, table in rows.items():
        for depth, s in table.items():
            if s.get("bev_iou") is None:
                lines.append(f"| {output} | {depth} | {s['objects']} | {_cell(s['found'], 2)} |"
                             + " - |" * 12)  # fmt: skip
                continue
            cells = [str(s["objects"]), _cell(s["found"], 2), _cell(s["abs_x_m"], 2),
                     _cell(s["abs_z_m"], 2),
                     f"{s['abs_bottom_y_m']:.2f} ({s['bottom_y_bias_m']:+.2f})",
                     f"{s['abs_h_m']:.2f} ({s['h_bias_m']:+.2f})", _cell(s["abs_w_m"], 2),
                     _cell(s["abs_l_m"], 2), _cell(s["abs_yaw_rad"], 3), _cell(s["bev_iou"], 2),
                     _cell(s["iou_3d"], 2), _cell(s["bev_tight"], 2), _cell(s["3d_tight"], 2),
                     _cell(s["3d_tight_own_vertical"], 2)]  # fmt: skip
            lines.append(f"| {output} | {depth} | " + " | ".join(cells) + " |")
    return lines
