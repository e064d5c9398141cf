"""`make eval` / `python -m model eval`: predict the validation split, score it, write report.md.

    python -m model eval --ckpt RUN/checkpoint.pt --shards OUT/shards --out OUT/eval

The report's tables follow the paper's layout: depth (Abs Rel, Sq Rel, RMSE, with the rest of
Eigen et al.'s metrics), disparity (EPE, D1-all) and detection (AP 2D / BEV / 3D, moderate, of
the template class at IoU 0.7 and 0.5, AP40 and AP11). Everything is computed from the files that
model.prediction.predict writes, with model.metrics, so the numbers can be reproduced with
`python -m model score` on the same folders.

Ground truth of the depth and disparity table: each frame's LiDAR disparity (gt_disparity/), or,
for a frame without LiDAR (an empty map: Scene Flow, Virtual KITTI 2), its dense ground truth
(gt_dense_disparity/); the report says how many frames used which. When the evaluated shards are
Virtual KITTI 2 ones, a second table in the layout of the paper's Virtual KITTI 2 table scores
their depth against the dense truth (the dataset's depth maps, as f b / depth), beside the
numbers the paper reports.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.evaluation.figures import write_figures
from model.flags import add_checkpoint_flag, add_device_flag, add_split_flags
from model.metrics.boundary import BAND_PX, masked_truth, outline_band
from model.metrics.box_errors import box_error_table, box_errors
from model.metrics.depth import (
    MAX_DEPTH_M,
    MIN_DEPTH_M,
    depth_metrics_from_disparity,
    mean_metrics,
)
from model.metrics.detections import read_results
from model.metrics.disparity import disparity_metrics
from model.metrics.kitti_ap import evaluate_kitti
from model.network.device import resolve_device
from model.prediction.predict import (
    CPU,
    DENSE_TRUTH_FOLDER,
    NETWORK_RESULTS_FOLDER,
    RESULTS_FOLDER,
    predict,
    read_frames_index,
)
from pipeline.io.labels import read_labels
from pipeline.io.png import decode_disparity_png
from pipeline.io.refs import VKITTI2
from pipeline.io.shard_set import shard_files
from pipeline.io.store import Location, location

REPORT_NAME = "report.md"
METRICS_NAME = "metrics.json"
#: The two result rows of one checkpoint (result_rows).
NETWORK_ROW = "network"
FITS_ROW = "network + fits"
#: The class whose boxes' errors the report breaks down (the paper's).
ERRORS_CLASS = "Car"
MODERATE = 1
DEPTH_COLUMNS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
#: The ground truths a depth table can use: LiDAR (gt_disparity/), dense (gt_dense_disparity/).
LIDAR_TRUTH, DENSE_TRUTH = "LiDAR", "dense"
#: The paper's Virtual KITTI 2 table (15-deg-left, no fine-tuning) as it reports it: method,
#: modality (S stereo), Abs Rel, Sq Rel, RMSE m; * marks results the authors reproduced.
PAPER_VKITTI2_ROWS = (
    ("PSMNet* (paper)", "S", 0.050, 0.517, 4.909),
    ("PseudoLiDAR (paper)", "S", 0.080, 1.044, 5.137),
    ("DSGN (paper)", "S", 0.059, 0.503, 4.748),
    ("Ours (paper)", "S", 0.044, 0.557, 4.619),
)


def score_predictions(pred_dir: Path, calibrations: dict[str, tuple[float, float]],
                      classes: Sequence[str]) -> dict[str, Any]:  # fmt: skip
    """Depth, disparity and KITTI AP of a model.prediction.predict output folder.

    calibrations: frame id -> (fu px, baseline m) of the frame's own calibration. Depth and
    disparity are scored against each frame's LiDAR disparity, or its dense truth where the
    LiDAR map is empty; "truth" counts the frames of each, "unscored" those with neither.
    """
    gt_frames = {p.stem: read_labels(p) for p in sorted((pred_dir / "gt_label_2").glob("*.txt"))}
    depth, disparity, band_depth, band_disparity, band_truth = [], [], [], [], set()
    truths, unscored = dict.fromkeys((LIDAR_TRUTH, DENSE_TRUTH), 0), []
    for gt_path in sorted((pred_dir / "gt_disparity").glob("*.png")):
        gt = decode_disparity_png(gt_path.read_bytes(), gt_path)
        pred_path = pred_dir / "disparity" / gt_path.name
        pred = decode_disparity_png(pred_path.read_bytes(), pred_path)
        fu, baseline = calibrations[gt_path.stem]
        dense_path = pred_dir / DENSE_TRUTH_FOLDER / gt_path.name
        dense = None
        if dense_path.is_file():
            dense = decode_disparity_png(dense_path.read_bytes(), dense_path)
        scored, scored_kind = gt, LIDAR_TRUTH
        if not (gt > 0).any() and dense is not None:  # no LiDAR: the dense truth instead
            scored, scored_kind = dense, DENSE_TRUTH
        if not (scored > 0).any():
            unscored.append(gt_path.stem)
            continue
        truths[scored_kind] += 1
        depth.append(depth_metrics_from_disparity(scored, pred, fu, baseline))
        disparity.append(disparity_metrics(scored, pred))
        truth, kind = gt, LIDAR_TRUTH
        if dense is not None:
            truth, kind = dense, DENSE_TRUTH
        labels = gt_frames.get(gt_path.stem)
        if labels is None:
            continue
        band = masked_truth(truth, outline_band(labels, tuple(classes), *truth.shape))
        if (band > 0).any():
            band_truth.add(kind)
            band_depth.append(depth_metrics_from_disparity(band, pred, fu, baseline))
            band_disparity.append(disparity_metrics(band, pred))
    detection, errors = _detection_scores(pred_dir / RESULTS_FOLDER, gt_frames, classes)
    own = pred_dir / NETWORK_RESULTS_FOLDER
    detection_network = None
    errors_by_output = {FITS_ROW: errors}
    if own.is_dir():
        detection_network, errors_by_output[NETWORK_ROW] = _detection_scores(
            own, gt_frames, classes
        )
    boundary = None
    if band_depth:
        boundary = {"frames": len(band_depth), "truth": " and ".join(sorted(band_truth)),
                    "band_px": BAND_PX, "depth": mean_metrics(band_depth),
                    "disparity": mean_metrics(band_disparity)}  # fmt: skip
    if not depth:
        raise ValueError(f"{pred_dir}: no frame has LiDAR or dense ground truth to score")
    return {
        "frames": len(depth),
        "truth": truths,
        "unscored": unscored,
        "depth": mean_metrics(depth),
        "disparity": mean_metrics(disparity),
        "boundary": boundary,
        "detection": detection,
        "detection_network": detection_network,
        "box_errors": errors_by_output,
    }


def _detection_scores(
    results: Path, gt_frames: dict, classes: Sequence[str]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """KITTI AP of a folder of result files against the frames' labels, and its box errors
    (model.metrics.box_errors) for Car, or the first class where Car is not labelled."""
    det_frames = {p.stem: read_results(p) for p in sorted(results.glob("*.txt"))}
    cls = ERRORS_CLASS if ERRORS_CLASS in classes else classes[0]
    return evaluate_kitti(gt_frames, det_frames, classes=tuple(classes)), box_errors(
        gt_frames, det_frames, cls
    )


def dense_depth_scores(pred_dir: Path, calibrations: dict[str, tuple[float, float]],
                       frames: Sequence[str]) -> dict[str, Any] | None:  # fmt: skip
    """Eigen et al.'s depth metrics (model.metrics.depth, per frame then averaged) of the
    predicted disparity of `frames` against their dense truth (gt_dense_disparity/), depth
    f b / d from each frame's (fu px, baseline m); None when none of them has dense truth."""
    per_frame = []
    for frame in frames:
        dense_path = pred_dir / DENSE_TRUTH_FOLDER / f"{frame}.png"
        if not dense_path.is_file():
            continue
        dense = decode_disparity_png(dense_path.read_bytes(), dense_path)
        pred_path = pred_dir / "disparity" / f"{frame}.png"
        pred = decode_disparity_png(pred_path.read_bytes(), pred_path)
        per_frame.append(depth_metrics_from_disparity(dense, pred, *calibrations[frame]))
    if not per_frame:
        return None
    return {"frames": len(per_frame), "truth": DENSE_TRUTH, "depth": mean_metrics(per_frame)}


def moderate_ap(
    detection: dict[str, Any] | None, name: str, metric: str, key: str = "AP40"
) -> float | None:
    """The moderate AP (%) of a class key ("Car", "Car@0.5"), metric ("2d", "bev", "3d") and
    measure ("AP40", "AP11") of a detection result; None where it has none."""
    try:
        return float(detection[name][metric][key][MODERATE])  # type: ignore[index]
    except (KeyError, IndexError, TypeError):
        return None


def _ap(detection: dict[str, Any], name: str, metric: str, key: str = "AP40") -> str:
    value = moderate_ap(detection, name, metric, key)
    return "-" if value is None else f"{value:.2f}"


def depth_table(rows: dict[str, dict[str, Any]]) -> list[str]:
    """Markdown table: one row per method, Eigen et al.'s depth metrics and disparity errors."""
    lines = ["| method | Abs Rel | Sq Rel | RMSE | RMSE log | d<1.25 | d<1.25^2 | d<1.25^3 "
             "| EPE px | D1-all |", "|" + " --- |" * 10]  # fmt: skip
    for name, scores in rows.items():
        parts = [(name, scores)]
        if scores.get("boundary"):
            band = scores["boundary"]
            parts.append((f"{name}, object boundaries (+-{band['band_px']} px, "
                          f"{band['truth']} truth)", band))  # fmt: skip
        for label, part in parts:
            depth, disparity = part["depth"], part["disparity"]
            cells = [f"{depth[c]:.3f}" for c in DEPTH_COLUMNS]
            cells += [f"{disparity['epe']:.2f}", f"{disparity['d1_all']:.2f} %"]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def truth_notes(rows: dict[str, dict[str, Any]]) -> list[str]:
    """One line per method: which ground truth the depth and disparity table used, on how many
    frames."""
    folders = {
        LIDAR_TRUTH: "gt_disparity/",
        DENSE_TRUTH: "gt_dense_disparity/, frames without LiDAR",
    }
    lines = []
    for name, scores in rows.items():
        counts = scores.get("truth")
        if not counts:
            continue
        used = [f"{kind} ({folders[kind]}) on {n} frames" for kind, n in counts.items() if n]
        unscored = len(scores.get("unscored", ()))
        tail = f"; {unscored} frames without either, not scored" if unscored else ""
        lines.append(f"Ground truth, {name}: {' and '.join(used)}{tail}.")
    return lines


def vkitti2_table(rows: dict[str, dict[str, Any]]) -> list[str]:
    """Markdown table in the layout of the paper's Virtual KITTI 2 depth table (method, modality,
    Abs Rel, Sq Rel, RMSE m; then RMSE log and the delta accuracies), the paper's own rows first
    (it reports the first three metrics only), then each method scored on Virtual KITTI 2."""
    lines = ["| Method | Modality | Abs Rel | Sq Rel | RMSE | RMSE log | d<1.25 | d<1.25^2 "
             "| d<1.25^3 |", "|" + " --- |" * 9]  # fmt: skip
    missing = len(DEPTH_COLUMNS) - 3
    for method, modality, *reported in PAPER_VKITTI2_ROWS:
        cells = [f"{value:.3f}" for value in reported] + ["-"] * missing
        lines.append(f"| {method} | {modality} | " + " | ".join(cells) + " |")
    for name, scores in rows.items():
        if scores.get("vkitti2"):
            depth = scores["vkitti2"]["depth"]
            cells = [f"{depth[c]:.3f}" for c in DEPTH_COLUMNS]
            lines.append(f"| {name} | S | " + " | ".join(cells) + " |")
    return lines


def result_rows(scores: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """A method's detection scores by output: "network" (the header's own boxes) and, where the
    prediction fitted them to the estimated disparity, "network + fits"."""
    own = scores.get("detection_network")
    if own is None:  # a run scored before both outputs were written
        return {"as predicted": scores["detection"]}
    rows = {NETWORK_ROW: own}
    if scores.get("fits", True):
        rows[FITS_ROW] = scores["detection"]
    return rows


def detection_table(rows: dict[str, dict[str, Any]]) -> list[str]:
    """Markdown table: AP 2D / BEV / 3D (moderate) per method, output (the network's own boxes,
    and with the disparity fits) and class (and IoU), AP40 (AP11)."""
    lines = ["| method | output | class | AP 2D | AP BEV | AP 3D | AOS |", "|" + " --- |" * 7]
    for name, scores in rows.items():
        for output, detection in result_rows(scores).items():
            for cls in detection:
                cells = [f"{_ap(detection, cls, m)} ({_ap(detection, cls, m, 'AP11')})"
                         for m in ("2d", "bev", "3d", "aos")]  # fmt: skip
                lines.append(f"| {name} | {output} | {cls} | " + " | ".join(cells) + " |")
    return lines


def write_report(out_dir: Path, title: str, rows: dict[str, dict[str, Any]],
                 notes: Sequence[str] = (), figures: Sequence[Path] = ()) -> Path:  # fmt: skip
    """report.md with the depth and detection tables of these rows, and links to figures."""
    frames = {scores["frames"] for scores in rows.values()}
    lines = [f"# {title}", "", f"Validation frames: {', '.join(map(str, sorted(frames)))}.", ""]
    lines += [*notes, "", "## Depth and disparity", "", *truth_notes(rows), "", *depth_table(rows)]
    lines += [""]
    evaluated = [scores["vkitti2"] for scores in rows.values() if scores.get("vkitti2")]
    if evaluated:
        counted = ", ".join(sorted({str(v["frames"]) for v in evaluated}))
        lines += ["## Virtual KITTI 2 depth (the paper's table)", "",
                  f"Ground truth: dense, the Virtual KITTI 2 depth maps (disparity_dense_png, "
                  f"f b / depth; sky invalid), {counted} frames, depth in ({MIN_DEPTH_M:g}, "
                  f"{MAX_DEPTH_M:g}) m, full image, no fine-tuning. The paper's rows are the "
                  "numbers it reports on 15-deg-left (2,303 images; Abs Rel, Sq Rel and RMSE "
                  "only).", "", *vkitti2_table(rows), ""]  # fmt: skip
    lines += ["## Detection (moderate; AP40, AP11 in brackets)", ""]
    lines += [*detection_table(rows), ""]
    errors = {(f"{name}: {output}" if len(rows) > 1 else output): table
              for name, scores in rows.items()
              for output, table in scores.get("box_errors", {}).items()}  # fmt: skip
    if errors:
        lines += [f"## Where the boxes lose overlap ({ERRORS_CLASS}, moderate and easy; "
                  "model.metrics.box_errors)", "",
                  "Each object matched to its detection of largest BEV IoU; medians of absolute "
                  "errors (m, rad) over the objects found, median signed errors in brackets; "
                  "the last column: the share at 3D IoU 0.7 with the object's own bottom and "
                  "height.", "", *box_error_table(errors), ""]  # fmt: skip
    if figures:
        lines += ["## Figures", "", "Ground truth green, detections red with their scores; the "
                  "disparity error against the ground truth.", ""]  # fmt: skip
        lines += [f"![{p.stem}]({p.relative_to(out_dir).as_posix()})" for p in figures] + [""]
    path = out_dir / REPORT_NAME
    path.write_text("\n".join(lines) + "\n")
    return path


def evaluate_checkpoint(checkpoint: Path, shards: Location, out_dir: Path, split: str = "val",
                        overrides: Sequence[str] = (),
                        device: torch.device = CPU) -> dict[str, Any]:  # fmt: skip
    """Predict a split with a checkpoint into out_dir (the network on device) and score it."""
    files = shard_files(shards, [split])
    if not files:
        raise FileNotFoundError(f"no shards in {shards / split}")
    predict(checkpoint, files, out_dir, list(overrides), device)
    index = read_frames_index(out_dir)  # what scoring needs of the shards, read by predict
    classes, records = index["object_types"], index["frames"]
    calibrations = {frame: (r["fu"], r["baseline"]) for frame, r in records.items()}
    scores = score_predictions(out_dir, calibrations, classes)
    scores["classes"] = classes
    scores["fits"] = index["fits"]
    if not scores["fits"]:  # data/ then holds the network's own boxes: no "network + fits" row
        scores["box_errors"].pop(FITS_ROW, None)
    vkitti2_frames = [frame for frame, r in records.items() if r["dataset"] == VKITTI2]
    if vkitti2_frames:
        scores["vkitti2"] = dense_depth_scores(out_dir, calibrations, vkitti2_frames)
    scores["figures"] = [str(p) for p in write_figures(out_dir)]
    # What ties the scores to their frames: the shard set's report links its frame pages here.
    scores["shards"], scores["split"] = str(shards.resolve()), split
    (out_dir / METRICS_NAME).write_text(json.dumps(scores, indent=2, default=_jsonable) + "\n")
    return scores


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot write {type(value)} as JSON")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_checkpoint_flag(parser)
    add_split_flags(parser)
    parser.add_argument("--out", required=True)
    parser.add_argument(
        "--diagnose", help="a `make diagnose` JSON: its tables join the HTML page when it exists"
    )
    add_device_flag(parser)
    parser.add_argument("overrides", nargs="*", help="prediction settings as key=value")


def run(args: argparse.Namespace) -> int:
    from model.evaluation.page import write_model_page

    out_dir = Path(args.out)
    scores = evaluate_checkpoint(Path(args.ckpt), location(args.shards), out_dir, args.split,
                                 args.overrides, resolve_device(args.device))  # fmt: skip
    figures = [Path(p) for p in scores["figures"]]
    path = write_report(out_dir, f"Evaluation of {args.ckpt}", {"this model": scores},
                        figures=figures)  # fmt: skip
    print(path.read_text())
    diagnose = Path(args.diagnose) if args.diagnose else None
    page = write_model_page(out_dir, diagnose, f"Evaluation of {args.ckpt}")
    print(f"wrote {page}: open it in a browser (file://{page.resolve()})")
    return 0
