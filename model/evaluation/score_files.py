"""The evaluation command line: `python -m model score {kitti,depth,disparity} ...` (--help).

- kitti: KITTI object AP (2d, bev, 3d, aos; AP40 and AP11; easy / moderate / hard) of result files
  (label lines with a 16th field, the score) against label_2 files. The frames are the label files
  in --gt; a frame without a result file in --pred has no detections.
- depth: Eigen et al.'s depth metrics of predicted against ground-truth disparity PNGs (KITTI
  uint16), depth = fu * baseline / d from each frame's calibration file in --calib.
- disparity: end-point error and D1-all of predicted against ground-truth disparity PNGs.

PNGs are matched by file name. Each command prints a table and, with --json FILE, writes its
numbers as JSON. A file that cannot be used stops the run with a message naming it (exit 2).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from model.flags import EXIT_BAD_INPUT
from model.metrics.depth import METRIC_NAMES, depth_metrics_from_disparity, mean_metrics
from model.metrics.detections import ScoredLabels, read_results
from model.metrics.disparity import DisparityErrorSums, read_disparity_png
from model.metrics.kitti_ap import (
    CLASS_OVERLAPS,
    DEFAULT_CLASSES,
    LEVELS,
    METRICS,
    KittiResults,
    evaluate_kitti,
    result_names,
)
from pipeline.io.calib import read_calibration
from pipeline.io.errors import InputError
from pipeline.io.labels import ObjectLabels, read_labels
from pipeline.io.shards import atomic_write_bytes


def _files(directory: Path, suffix: str, what: str) -> list[Path]:
    """The files `*suffix` in directory, sorted by name; InputError when there are none."""
    if not directory.is_dir():
        raise InputError(directory, f"{what} folder is missing")
    files = sorted(p for p in directory.iterdir() if p.suffix == suffix and p.is_file())
    if not files:
        raise InputError(directory, f"{what} folder holds no {suffix} file")
    return files


def _write_json(path: Path, data: object) -> None:
    """Write data as JSON durably and atomically (pipeline.io.shards.atomic_write_bytes)."""
    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())


# ----------------------------------------------------------------------------- kitti
def load_kitti_frames(
    gt_dir: Path, pred_dir: Path
) -> tuple[dict[str, ObjectLabels], dict[str, ScoredLabels], int]:
    """Label and result folders -> ({frame: labels}, {frame: detections}, result files that
    match no label file)."""
    labels = _files(gt_dir, ".txt", "label")
    if not pred_dir.is_dir():
        raise InputError(pred_dir, "result folder is missing")
    gt_frames = {path.stem: read_labels(path) for path in labels}
    det_frames = {
        stem: read_results(pred_dir / f"{stem}.txt")
        for stem in gt_frames
        if (pred_dir / f"{stem}.txt").is_file()
    }
    unmatched = sum(1 for p in pred_dir.glob("*.txt") if p.stem not in gt_frames)
    return gt_frames, det_frames, unmatched


def _cell(value: float | None) -> str:
    return "     -" if value is None else f"{value:6.2f}"


def format_kitti_table(results: KittiResults) -> str:
    """The results as a table: one row per class and metric, AP40 then AP11 for each level."""
    names = result_names(tuple(CLASS_OVERLAPS))
    levels = " ".join(f"{level[:6]:>6}" for level in LEVELS)
    lines = [f"{'class':<22}{'metric':<7} AP40: {levels} | AP11: {levels}"]
    for name, metrics in results.items():
        cls, overlap = names[name]
        label = f"{cls} (IoU {overlap:.2f})"
        for metric in METRICS:
            ap40 = " ".join(_cell(v) for v in metrics[metric]["AP40"])
            ap11 = " ".join(_cell(v) for v in metrics[metric]["AP11"])
            lines.append(f"{label:<22}{metric:<7}       {ap40} |       {ap11}")
    return "\n".join(lines)


def command_kitti(args: argparse.Namespace) -> int:
    gt_frames, det_frames, unmatched = load_kitti_frames(Path(args.gt), Path(args.pred))
    results = evaluate_kitti(gt_frames, det_frames, classes=tuple(args.classes))
    print(
        f"KITTI object AP (%): {len(gt_frames)} frames, {len(det_frames)} with a result file"
        + (f", {unmatched} result files without a label file (not used)" if unmatched else "")
    )
    print(format_kitti_table(results))
    if args.json:
        _write_json(Path(args.json), results)
    return 0


# ----------------------------------------------------------------------------- depth, disparity
def _png_pairs(gt_dir: Path, pred_dir: Path) -> list[tuple[Path, Path]]:
    """(ground truth, prediction) PNG paths matched by name; InputError for a missing prediction."""
    pairs = [(gt, pred_dir / gt.name) for gt in _files(gt_dir, ".png", "ground-truth disparity")]
    for _, pred in pairs:
        if not pred.is_file():
            raise InputError(pred, "predicted disparity PNG is missing")
    return pairs


def _calibration_path(calib_dir: Path, stem: str) -> Path:
    """calib_dir/<stem>.txt, or for stereo names such as 000000_10 the frame's 000000.txt."""
    path = calib_dir / f"{stem}.txt"
    frame = calib_dir / f"{stem.split('_')[0]}.txt"
    return path if path.is_file() or not frame.is_file() else frame


def _read_pair(gt_path: Path, pred_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Both disparity PNGs -> (H, W) float32 px each; InputError when their sizes differ."""
    gt, pred = read_disparity_png(gt_path), read_disparity_png(pred_path)
    if gt.shape != pred.shape:
        raise InputError(pred_path, f"prediction is {pred.shape}, ground truth {gt.shape}")
    return gt, pred


def command_depth(args: argparse.Namespace) -> int:
    per_image = []
    pairs = _png_pairs(Path(args.gt_disparity), Path(args.pred_disparity))
    for gt_path, pred_path in pairs:
        calib = read_calibration(_calibration_path(Path(args.calib), gt_path.stem))
        gt, pred = _read_pair(gt_path, pred_path)
        try:
            per_image.append(
                depth_metrics_from_disparity(gt, pred, calib.fu, calib.baseline, args.garg_crop)
            )
        except ValueError as error:
            raise InputError(gt_path, str(error)) from None
    metrics = mean_metrics(per_image)
    crop = "Garg crop" if args.garg_crop else "full image"
    print(f"depth (Eigen et al., per image then averaged): {len(pairs)} frames, {crop}")
    print("  ".join(f"{name:>8}" for name in METRIC_NAMES))
    print("  ".join(f"{metrics[name]:8.4f}" for name in METRIC_NAMES))
    if args.json:
        _write_json(Path(args.json), {"frames": len(pairs), "garg_crop": args.garg_crop, **metrics})
    return 0


def command_disparity(args: argparse.Namespace) -> int:
    total = DisparityErrorSums(0.0, 0, 0)
    pairs = _png_pairs(Path(args.gt), Path(args.pred))
    for gt_path, pred_path in pairs:
        total = total + DisparityErrorSums.from_arrays(*_read_pair(gt_path, pred_path))
    metrics = total.metrics()
    print(f"disparity: {len(pairs)} frames, {total.pixels} pixels with ground truth (pooled)")
    print(f"{'EPE px':>8}  {'D1-all %':>8}")
    print(f"{metrics['epe']:8.4f}  {metrics['d1_all']:8.4f}")
    if args.json:
        _write_json(Path(args.json), {"frames": len(pairs), "pixels": total.pixels, **metrics})
    return 0


# ----------------------------------------------------------------------------- parser
def add_arguments(parser: argparse.ArgumentParser) -> None:
    commands = parser.add_subparsers(dest="metric", required=True)

    kitti = commands.add_parser("kitti", help="KITTI object AP of result files")
    kitti.add_argument("--gt", required=True, help="label_2 folder: the frames evaluated")
    kitti.add_argument("--pred", required=True, help="result folder: <frame>.txt with scores")
    kitti.add_argument("--classes", nargs="+", default=list(DEFAULT_CLASSES),
                       choices=sorted(CLASS_OVERLAPS), help="classes to evaluate")  # fmt: skip
    kitti.set_defaults(handler=command_kitti)

    depth = commands.add_parser("depth", help="Eigen depth metrics from disparity PNGs")
    depth.add_argument("--gt-disparity", required=True, help="ground-truth disparity PNG folder")
    depth.add_argument("--pred-disparity", required=True, help="predicted disparity PNG folder")
    depth.add_argument("--calib", required=True, help="KITTI object calibration folder")
    depth.add_argument("--garg-crop", action="store_true", help="evaluate inside Garg's crop")
    depth.set_defaults(handler=command_depth)

    disparity = commands.add_parser("disparity", help="EPE and D1-all of disparity PNGs")
    disparity.add_argument("--gt", required=True, help="ground-truth disparity PNG folder")
    disparity.add_argument("--pred", required=True, help="predicted disparity PNG folder")
    disparity.set_defaults(handler=command_disparity)

    for command in (kitti, depth, disparity):
        command.add_argument("--json", help="also write the numbers to this JSON file")


def run(args: argparse.Namespace) -> int:
    try:
        return args.handler(args)
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
