"""`make diagnose` / `python -m model diagnose`: where a trained detector loses its cars.

    python -m model diagnose --ckpt RUN/checkpoint.pt --shards OUT/shards [--split val]
                             [--out DIR] [--json FILE]

Per frame of the split (full images, eval mode), against its header targets (Cars in the volume,
difficulty 0..2: the objects the trainer learns from):
- RPN proposal recall: the share of targets whose best proposal reaches (u, v, d) IoU 0.5 / 0.7
  (padded boxes, pipeline.geometry.uvd.pairwise_iou), by 10 m depth bin. A car without a
  proposal can never be detected.
- header oracle: the targets' own boxes fed to the header as RoIs; mean 3D IoU of the decoded
  boxes with the labels and median yaw error (modulo pi). It separates the header's quality from
  the RPN's.
- disparity oracle: the same with the LiDAR disparity (densified by growing each LiDAR pixel to
  its empty neighbours, nearest surface first) read by RoISelect and the fusion in place of the
  estimate. A gap between the two rows is what disparity errors cost the detector.
- AP: Car AP40 (moderate, devkit rules) of the result files, 2D / BEV / 3D at IoU 0.5 and 0.7,
  with the estimated disparity and with the LiDAR one.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from model.data.batch import to_device
from model.data.collate import collate
from model.data.rows import read_frames
from model.data.samples import whole_frame_sample
from model.evaluation.page import write_model_page
from model.evaluation.report import METRICS_NAME
from model.flags import add_checkpoint_flag, add_device_flag, add_split_flags, split_shard_files
from model.metrics.detections import ScoredLabels
from model.metrics.kitti_ap import evaluate_kitti
from model.metrics.rotated_iou import iou_3d
from model.network.device import autocast, resolve_device
from model.network.stereo_net import INPUT_MULTIPLE
from model.prediction.predict import (
    CPU,
    Detections,
    frame_results,
    load_trained_network,
)
from model.training.precision import resolve_precision
from pipeline.geometry.boxes3d import bottom_centers, wrap_angle
from pipeline.geometry.uvd import pairwise_iou
from pipeline.io.shards import read_shard_footers

#: Upper edges of the depth bins, m (the last bin is open).
DEPTH_BIN_EDGES_M = (10, 20, 30, 40, 50)
#: Proposal IoU thresholds reported.
RECALL_IOUS = (0.5, 0.7)
#: Empty LiDAR pixels take the largest disparity within this window, px, in each growing pass.
DENSIFY_WINDOW_PX = 5
DENSIFY_PASSES = 6
#: Which inputs the two oracle rows give RoISelect.
GUIDES = ("estimated", "lidar")


def depth_bin(depth_m: float) -> str:
    """A depth, m -> its bin label ("0-10", ..., "50+")."""
    low = 0
    for edge in DEPTH_BIN_EDGES_M:
        if depth_m < edge:
            return f"{low}-{edge}"
        low = edge
    return f"{low}+"


def densified(disparity: torch.Tensor) -> torch.Tensor:
    """disparity (B, H, W) px sparse, 0 = none -> (B, H, W) px with every empty pixel within
    DENSIFY_PASSES growing passes given the largest disparity of its DENSIFY_WINDOW_PX window."""
    kernel = np.ones((DENSIFY_WINDOW_PX, DENSIFY_WINDOW_PX), np.uint8)
    out = []
    for image in disparity.cpu().numpy().astype(np.float32):
        filled = image.copy()
        for _ in range(DENSIFY_PASSES):
            grown = cv2.dilate(filled, kernel)
            filled = np.where(filled > 0, filled, grown)
        out.append(filled)
    return torch.from_numpy(np.stack(out)).to(disparity)


def _host(tensor: torch.Tensor) -> np.ndarray:
    """A tensor on any device as a float64 array on the host."""
    return tensor.detach().double().cpu().numpy()


def _rect_boxes(center_uvd: np.ndarray, size: np.ndarray, yaw: np.ndarray, calib) -> np.ndarray:
    """(N, 3) (u, v, d) px centres, (N, 3) sizes m, (N,) yaw -> (N, 7) rect boxes (x, y, z, h, w,
    l, rotation_y), location at the bottom-face centre."""
    location = bottom_centers(size, calib.uvd_to_rect(center_uvd))
    return np.column_stack([location, size, yaw])


class _Tally:
    """Running sums of the diagnosis."""

    def __init__(self) -> None:
        self.recall: dict[str, list[list[float]]] = defaultdict(list)  # bin -> [best IoU]
        self.oracle_iou: dict[str, list[float]] = defaultdict(list)  # guide -> 3D IoUs
        self.oracle_yaw: dict[str, list[float]] = defaultdict(list)  # guide -> |yaw error|
        self.detections: dict[str, dict[str, ScoredLabels]] = defaultdict(dict)
        self.ground_truth: dict[str, Any] = {}


@torch.no_grad()
def diagnose(
    checkpoint: Path,
    shard_files: Sequence[Path],
    overrides: Sequence[str] = (),
    max_frames: int | None = None,
    device: torch.device = CPU,
) -> dict:
    """The module docstring's figures for the frames of shard_files, as a JSON-ready dict; the
    network on device (bf16 autocast on CUDA, model.network.device)."""
    footers = read_shard_footers(shard_files)
    trained = load_trained_network(checkpoint, footers, overrides, device)
    network, config, pipeline_config = trained.network, trained.config, trained.pipeline_config
    if config.network.detection != "rpn+header":
        raise ValueError(f"{checkpoint}: network.detection is {config.network.detection!r}")
    object_type = pipeline_config.anchors.templates[0].object_type
    tally = _Tally()
    rows = list(read_frames(footers))[:max_frames]
    with autocast(device, resolve_precision(config.prediction_precision, device)):
        for row, truth in tqdm(rows, unit="frame", disable=not sys.stderr.isatty()):
            batch = to_device(
                collate([whole_frame_sample(row, pipeline_config, INPUT_MULTIPLE)]), device
            )
            calib = truth.calib
            tally.ground_truth[row.frame_id] = truth.labels
            targets = batch["objects_box"][0][batch["objects_valid"][0]]
            centre = _host(batch["objects_center"][0][batch["objects_valid"][0]])
            size = _host(batch["objects_size"][0][batch["objects_valid"][0]])
            yaw = _host(batch["objects_yaw"][0][batch["objects_valid"][0]])
            truth = _rect_boxes(centre, size, yaw, calib)
            guides = {"estimated": None, "lidar": densified(batch["disparity"])}
            stereo = network.stereo(batch)  # one stereo pass feeds the four detector passes
            for guide, disparity in guides.items():
                outputs = network.detect(batch, stereo, roi_disparity=disparity)
                if guide == "estimated":
                    proposals = outputs["proposals"][0]
                    iou = pairwise_iou(proposals, targets).cpu().numpy() if len(targets) else None
                    best = (
                        iou.max(axis=0)
                        if iou is not None and len(proposals)
                        else np.zeros(len(targets))
                    )
                    for n, value in enumerate(best):
                        depth = truth[n, 2]
                        tally.recall[depth_bin(depth)].append(float(value))
                        tally.recall["all"].append(float(value))
                kept = len(outputs["rois"][0])
                columns = ("header_center", "header_size", "header_rotation_y", "header_score")
                detections = Detections(*(_host(outputs[k][:kept]) for k in columns))
                estimate = _host(outputs["disparity"][0, : row.height, : row.width])
                labels, scores = frame_results(detections, estimate, calib, object_type,
                                               config.network)  # fmt: skip
                tally.detections[guide][row.frame_id] = ScoredLabels(labels, scores)
                if len(targets):
                    oracle = network.detect(batch, stereo, rois=[targets], roi_disparity=disparity)
                    boxes = _rect_boxes(*(_host(oracle[k]) for k in ("header_center",
                                          "header_size", "header_rotation_y")), calib)  # fmt: skip
                    tally.oracle_iou[guide] += np.diag(iou_3d(boxes, truth)).tolist()
                    # Modulo pi, as the header codes it (a box turned by pi is the same box).
                    error = np.abs(wrap_angle(2 * (boxes[:, 6] - truth[:, 6]))) / 2
                    tally.oracle_yaw[guide] += error.tolist()
    return _summary(tally, len(rows))


def _summary(tally: _Tally, frames: int) -> dict[str, Any]:
    """The tally as the JSON of the module docstring."""
    recall = {
        name: {
            "objects": len(values),
            **{
                f"R@{t}": float(np.mean(np.asarray(values) >= t)) if values else None
                for t in RECALL_IOUS
            },
        }  # fmt: skip
        for name, values in sorted(tally.recall.items(), key=lambda kv: _bin_order(kv[0]))
    }
    rows = {}
    for guide in GUIDES:
        ap = evaluate_kitti(tally.ground_truth, tally.detections[guide], classes=("Car",))
        ious = tally.oracle_iou[guide]
        rows[guide] = {
            "header_oracle_mean_iou_3d": float(np.mean(ious)) if ious else None,
            "header_oracle_median_yaw_error_rad": float(np.median(tally.oracle_yaw[guide]))
            if ious
            else None,
            "ap40_moderate": {
                f"{metric}@{name.partition('@')[2] or '0.7'}": ap[name][metric]["AP40"][1]
                for name in ("Car", "Car@0.5")
                for metric in ("2d", "bev", "3d")
                if name in ap
            },
        }
    return {"frames": frames, "proposal_recall": recall, "guides": rows}


def _bin_order(name: str) -> float:
    return float("inf") if name == "all" else float(name.split("-")[0].rstrip("+"))


def format_table(summary: dict[str, Any]) -> str:
    """The summary as the plain-text tables `make diagnose` prints."""
    lines = [f"frames: {summary['frames']}", "", "RPN proposal recall (header targets)"]
    lines.append(f"{'depth m':<10}{'objects':>8}" + "".join(f"{'R@' + str(t):>8}"
                 for t in RECALL_IOUS))  # fmt: skip
    for name, row in summary["proposal_recall"].items():
        cells = "".join(
            f"{row[f'R@{t}']:>8.2f}" if row[f"R@{t}"] is not None else f"{'-':>8}"
            for t in RECALL_IOUS
        )
        lines.append(f"{name:<10}{row['objects']:>8}{cells}")
    lines += ["", "RoISelect guide   oracle IoU3D   oracle yaw err   AP40 moderate (Car)"]
    for guide, row in summary["guides"].items():
        iou, yaw = row["header_oracle_mean_iou_3d"], row["header_oracle_median_yaw_error_rad"]
        aps = "  ".join(f"{k} {v:.1f}" for k, v in row["ap40_moderate"].items())
        iou_text = f"{iou:.3f}" if iou is not None else "-"
        yaw_text = f"{yaw:.3f} rad" if yaw is not None else "-"
        lines.append(f"{guide:<18}{iou_text:>10}{yaw_text:>17}   {aps}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_checkpoint_flag(parser)
    add_split_flags(parser)
    parser.add_argument("--json", help="also write the figures to this JSON file")
    parser.add_argument("--frames", type=int, help="diagnose only the first N frames")
    parser.add_argument(
        "--page", help="a `make eval` folder: redraw its HTML page with these tables (with --json)"
    )
    add_device_flag(parser)
    parser.add_argument("overrides", nargs="*", help="settings as key=value")


def run(args: argparse.Namespace) -> int:
    files = split_shard_files(args)
    device = resolve_device(args.device)
    summary = diagnose(Path(args.ckpt), files, args.overrides, args.frames, device)
    print(format_table(summary))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        if args.page and (Path(args.page) / METRICS_NAME).is_file():
            page = write_model_page(Path(args.page), Path(args.json))
            print(f"wrote {page}")
    return 0
