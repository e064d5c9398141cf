"""`make predict` / `python -m model predict`: disparity maps and KITTI result files from a model.

For every frame of the chosen shards, in OUT:
- disparity/<frame>.png: the estimated disparity, KITTI uint16 PNG (256 d, 0 = none);
- data/<frame>.txt: KITTI result lines `type truncated occluded alpha x1 y1 x2 y2 h w l x y z
  rotation_y score` (truncated and occluded -1), from the header's (u, v, d) centre, size and yaw
  (where NetworkConfig.depth_from_disparity is set, the centre's d from the estimated disparity
  inside the box: prediction.object_depth) decoded into rect coordinates with the frame's own P2/P3,
  above the score threshold and after bird's-eye-view NMS (model.prediction.postprocess); where
  NetworkConfig.footprint_from_disparity is set, the survivors' yaw and ground position then
  fitted to the estimated disparity (model.prediction.footprint_fit) and NMS again (location at the
  bottom-face centre,
  2D box from the projected corners clipped to the image, alpha = rotation_y - atan2(x, z));
- data_network/<frame>.txt: the same lines of the network's own output, the header's boxes with
  no fit to the estimated disparity (network_output_only), from the same forward pass;
- gt_label_2/<frame>.txt and gt_disparity/<frame>.png: the shards' labels and LiDAR disparity, and
  gt_dense_disparity/<frame>.png the dense ground truth where the shards hold one (synthetic
  frames, Scene Flow, Virtual KITTI 2), so that `python -m model score` can score the run from
  these folders alone;
- frames.json: each frame's dataset, focal length fu (px), baseline (m), P2 and P3, and the
  object types the shards label, and left/<frame>.png the left image of the first FIGURE_FRAMES
  frames: what scoring and figures need, so that nothing reads the shards a second time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from model.config import NetworkConfig, TrainConfig, with_overrides
from model.data.batch import to_device
from model.data.collate import collate
from model.data.dataset import check_shards
from model.data.rows import FrameRow, read_frames
from model.data.samples import whole_frame_sample
from model.flags import add_checkpoint_flag, add_device_flag, add_split_flags, split_shard_files
from model.network.device import autocast, prepare, resolve_device
from model.network.stereo_net import INPUT_MULTIPLE, StereoObjectMatchingNet
from model.prediction.footprint_fit import fit_box
from model.prediction.object_depth import centre_disparity, inner_boxes, surface_disparity
from model.prediction.postprocess import select_detections, selected_rows
from model.training.checkpoint import load_checkpoint
from model.training.precision import resolve_precision
from pipeline.config import PipelineConfig
from pipeline.geometry.boxes3d import (
    alpha_from_rotation_y,
    bottom_centers,
    box_centers,
    box_corners,
    clip_boxes_2d,
    projected_boxes_2d,
    wrap_angle,
)
from pipeline.geometry.calibration import Calibration
from pipeline.io.labels import ObjectLabels
from pipeline.io.png import MAX_STORABLE_DISPARITY, MIN_STORABLE_DISPARITY, encode_disparity_png
from pipeline.io.shards import atomic_write_bytes, read_shard_footers

#: The run's index of frames (the module docstring) and the folder of its left images.
FRAMES_INDEX = "frames.json"
LEFT_FOLDER = "left"
#: The result files: of the configured post-processing ("network + fits" where the fits are on),
#: and of the network's own output (network_output_only), from the same forward pass.
RESULTS_FOLDER = "data"
NETWORK_RESULTS_FOLDER = "data_network"
#: Frames whose left image is kept for the figures, the first in file order.
FIGURE_FRAMES = 4
#: Detections below this header score are not written (the KITTI evaluation sweeps scores itself).
MIN_SCORE = 0.0
#: Where the shards' dense ground-truth disparity (where a frame has one) is copied.
DENSE_TRUTH_FOLDER = "gt_dense_disparity"
#: KITTI result files give -1 for the truncation and occlusion they do not estimate.
UNKNOWN = -1
#: Where prediction runs when a caller names no device (the command line's default is "auto").
CPU = torch.device("cpu")


@dataclass(frozen=True)
class Detections:
    """Header detections of one frame in rect coordinates (N objects)."""

    center_uvd: np.ndarray  # (N, 3) px (u, v, d), full image
    size: np.ndarray  # (N, 3) m (h, w, l)
    rotation_y: np.ndarray  # (N,) rad
    score: np.ndarray  # (N,) in [0, 1]


def detection_corners(detections: Detections, calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """Detections with d > 0 -> location (N, 3) rect m (bottom-face centre) and corners
    (N, 8, 3) rect m, from P2/P3."""
    location = bottom_centers(detections.size, calib.uvd_to_rect(detections.center_uvd))
    return location, box_corners(detections.size, location, detections.rotation_y)


def _rows(detections: Detections, rows: np.ndarray) -> Detections:
    return Detections(*(getattr(detections, f.name)[rows] for f in dataclasses.fields(Detections)))


def _result_rows(
    detections: Detections, calib: Calibration
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detections -> the rows (M,) int64 that become result objects (score >= MIN_SCORE, d at
    least the smallest storable disparity, a finite centre and a finite positive size, every
    corner in front of the camera), their locations (M, 3) and corners (M, 8, 3) rect m. An
    untrained header's boxes can overflow, or lie so far that the rays of P2 and P3 are parallel
    in float64."""
    finite = np.isfinite(detections.center_uvd).all(axis=1) & np.isfinite(detections.size).all(
        axis=1
    )
    near_enough = detections.center_uvd[:, 2] >= MIN_STORABLE_DISPARITY
    keep = (detections.score >= MIN_SCORE) & near_enough & finite
    keep &= (detections.size > 0).all(axis=1) & np.isfinite(detections.rotation_y)
    rows = np.flatnonzero(keep)
    location, corners = detection_corners(_rows(detections, rows), calib)
    in_front = corners[..., 2].min(axis=1) > 0
    return rows[in_front], location[in_front], corners[in_front]


def result_labels(
    detections: Detections, calib: Calibration, width: int, height: int, object_type: str
) -> tuple[ObjectLabels, np.ndarray]:
    """Detections -> KITTI result objects and their scores (M,) of their _result_rows: location,
    2D box clipped to the image and alpha, from P2."""
    rows, location, corners = _result_rows(detections, calib)
    size, yaw = detections.size[rows], detections.rotation_y[rows]
    bbox = clip_boxes_2d(projected_boxes_2d(calib, corners), width, height)
    count = len(location)
    labels = ObjectLabels(
        type=(object_type,) * count,
        truncated=np.full(count, UNKNOWN, dtype=np.float64),
        occluded=np.full(count, UNKNOWN, dtype=np.int8),
        alpha=alpha_from_rotation_y(yaw, location),
        bbox=bbox,
        dimensions=size,
        location=location,
        rotation_y=yaw,
    )
    return labels, detections.score[rows]


def with_surface_depth(
    detections: Detections,
    disparity: np.ndarray,
    calib: Calibration,
    network: NetworkConfig,
) -> Detections:
    """Detections and the estimated disparity (H, W) px of their frame -> the detections with
    the centre disparity of prediction.object_depth wherever their 2D box (in front of the camera)
    shows one; the others unchanged."""
    height, width = disparity.shape
    rows, _, corners = _result_rows(detections, calib)
    boxes = clip_boxes_2d(projected_boxes_2d(calib, corners), width, height)
    ranges = inner_boxes(boxes, network.surface_inner_fraction, width, height)
    surface = surface_disparity(disparity, ranges)
    size, yaw = detections.size[rows], detections.rotation_y[rows]
    centre = centre_disparity(surface, size, yaw, calib, network.surface_to_centre)
    found = np.isfinite(centre) & (centre > 0)
    center_uvd = detections.center_uvd.copy()
    center_uvd[rows[found], 2] = centre[found]
    return dataclasses.replace(detections, center_uvd=center_uvd)


def with_fitted_footprint(
    detections: Detections, disparity: np.ndarray, calib: Calibration
) -> Detections:
    """Detections and the estimated disparity (H, W) px of their frame -> the detections with
    the yaw and ground position of prediction.footprint_fit wherever their pixels show enough of
    the car; size, height and the others unchanged. Of the two yaws of one footprint (pi
    apart) the one nearer the header's is kept, since the points cannot tell front from back."""
    rows, locations, _ = _result_rows(detections, calib)
    center_uvd = detections.center_uvd.copy()
    rotation_y = detections.rotation_y.copy()
    for row, location in zip(rows, locations, strict=True):
        size = detections.size[row]
        fit = fit_box(disparity, calib, location, size, rotation_y[row])
        if fit is None:
            continue
        turned = wrap_angle(fit.rotation_y - rotation_y[row])
        rotation_y[row] = wrap_angle(rotation_y[row] + wrap_angle(2 * turned) / 2)
        moved = np.array([[fit.centre_xz[0], location[1], fit.centre_xz[1]]])
        center_uvd[row] = calib.project_rect_to_uvd(box_centers(size[None], moved))[0]
    return dataclasses.replace(detections, center_uvd=center_uvd, rotation_y=rotation_y)


def frame_results(
    detections: Detections,
    disparity: np.ndarray,
    calib: Calibration,
    object_type: str,
    network: NetworkConfig,
) -> tuple[ObjectLabels, np.ndarray]:
    """The header's detections of one frame and its estimated disparity (H, W) px -> the result
    objects and scores written for it: surface depth (network.depth_from_disparity), rect
    objects, score threshold and BEV NMS (model.prediction.postprocess); then, with
    network.footprint_from_disparity, the survivors' footprints fitted and NMS once more (a
    fit costs tens of ms, so duplicates go first)."""
    if network.depth_from_disparity:
        detections = with_surface_depth(detections, disparity, calib, network)
    height, width = disparity.shape
    labels, scores = result_labels(detections, calib, width, height, object_type)
    if network.footprint_from_disparity:
        survivors = _result_rows(detections, calib)[0][selected_rows(labels, scores, network)]
        fitted = with_fitted_footprint(_rows(detections, survivors), disparity, calib)
        labels, scores = result_labels(fitted, calib, width, height, object_type)
    return select_detections(labels, scores, network)


@dataclass(frozen=True)
class TrainedNetwork:
    """A checkpoint's network in eval mode, with its configuration over the prediction settings
    and the shards' pipeline configuration, checked against each other."""

    network: StereoObjectMatchingNet
    config: TrainConfig
    pipeline_config: PipelineConfig


def load_trained_network(
    checkpoint: Path,
    footers: Mapping[Path, Any],
    overrides: Sequence[str],
    device: torch.device = CPU,
) -> TrainedNetwork:
    """The network of a checkpoint, for the shards of footers (read_shard_footers), on device."""
    payload = load_checkpoint(checkpoint)
    config = with_overrides(TrainConfig.from_dict(payload["config"]), list(overrides))
    pipeline_config = check_shards(footers, config)
    network = StereoObjectMatchingNet(config.network, pipeline_config)
    network.load_state_dict(payload["model"])
    prepare(device)
    network.to(device).eval()
    return TrainedNetwork(network, config, pipeline_config)


def _frame_record(row: FrameRow, calib: Calibration) -> dict[str, Any]:
    return {"dataset": row.dataset, "fu": calib.fu, "baseline": calib.baseline,
            "P2": calib.P2.ravel().tolist(), "P3": calib.P3.ravel().tolist()}  # fmt: skip


@torch.no_grad()
def predict(
    checkpoint: Path,
    shard_files: Sequence[Path],
    out_dir: Path,
    overrides: list[str],
    device: torch.device = CPU,
) -> int:
    """Write the module docstring's files for every frame, the network on device (bf16 autocast
    on CUDA, model.network.device); returns the number of frames."""
    footers = read_shard_footers(shard_files)  # each footer read once
    trained = load_trained_network(checkpoint, footers, overrides, device)
    network, config, pipeline_config = trained.network, trained.config, trained.pipeline_config
    object_types = sorted({t.object_type for t in pipeline_config.anchors.templates})
    object_type = pipeline_config.anchors.templates[0].object_type
    own = network_output_only(config.network)
    precision = resolve_precision(config.prediction_precision, device)
    frames = 0
    records: dict[str, dict[str, Any]] = {}
    rows = list(read_frames(footers))  # each row group read once
    for row, truth in tqdm(rows, unit="frame", disable=not sys.stderr.isatty()):
        sample = whole_frame_sample(row, pipeline_config, INPUT_MULTIPLE)
        records[row.frame_id] = _frame_record(row, truth.calib)
        if frames < FIGURE_FRAMES:
            atomic_write_bytes(out_dir / LEFT_FOLDER / f"{row.frame_id}.png", row.left_png)
        with autocast(device, precision):
            outputs = network(to_device(collate([sample]), device))
        disparity = outputs["disparity"][0, : row.height, : row.width].float().cpu().numpy()
        disparity = np.clip(disparity, 0, MAX_STORABLE_DISPARITY)
        name = row.frame_id
        atomic_write_bytes(out_dir / "disparity" / f"{name}.png", encode_disparity_png(disparity))
        calib = truth.calib
        text = network_text = ""
        if "header_center" in outputs:
            detections = Detections(
                outputs["header_center"].float().cpu().numpy().astype(np.float64),
                outputs["header_size"].float().cpu().numpy().astype(np.float64),
                outputs["header_rotation_y"].float().cpu().numpy().astype(np.float64),
                outputs["header_score"].float().cpu().numpy().astype(np.float64),
            )
            labels, scores = frame_results(
                detections, disparity, calib, object_type, config.network
            )
            text = labels.to_text(scores)
            labels, scores = frame_results(detections, disparity, calib, object_type, own)
            network_text = labels.to_text(scores)
        atomic_write_bytes(out_dir / RESULTS_FOLDER / f"{name}.txt", text.encode())
        atomic_write_bytes(out_dir / NETWORK_RESULTS_FOLDER / f"{name}.txt", network_text.encode())
        gt = truth.labels.to_text()
        atomic_write_bytes(out_dir / "gt_label_2" / f"{name}.txt", gt.encode())
        atomic_write_bytes(out_dir / "gt_disparity" / f"{name}.png", row.disparity_png)
        if truth.dense_png:
            dense = out_dir / DENSE_TRUTH_FOLDER / f"{name}.png"
            atomic_write_bytes(dense, truth.dense_png)
        frames += 1
    index = {"object_types": object_types, "fits": uses_fits(config.network),
             "precision": precision, "frames": records}  # fmt: skip
    atomic_write_bytes(out_dir / FRAMES_INDEX, (json.dumps(index, indent=1) + "\n").encode())
    return frames


def uses_fits(network: NetworkConfig) -> bool:
    """Whether the results of data/ move the header's boxes to the estimated disparity."""
    return network.depth_from_disparity or network.footprint_from_disparity


def network_output_only(network: NetworkConfig) -> NetworkConfig:
    """The prediction settings of the network's own output: the header's boxes decoded with the
    frame's P2/P3 as the paper does, score threshold and NMS, no fit to the disparity."""
    return dataclasses.replace(network, depth_from_disparity=False, footprint_from_disparity=False)


def read_frames_index(pred_dir: Path) -> dict[str, Any]:
    """The frames.json of a prediction folder: {"object_types": [...], "frames": {id: record}}."""
    return json.loads((pred_dir / FRAMES_INDEX).read_text())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_checkpoint_flag(parser)
    add_split_flags(parser)
    parser.add_argument("--out", required=True)
    add_device_flag(parser)
    parser.add_argument("overrides", nargs="*", help="settings as key=value")


def run(args: argparse.Namespace) -> int:
    files = split_shard_files(args)
    device = resolve_device(args.device)
    frames = predict(Path(args.ckpt), files, Path(args.out), list(args.overrides), device)
    print(f"predicted {frames} frames into {args.out}")
    return 0
