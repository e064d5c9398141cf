"""Pictures of a prediction run, since a person checks a detector by looking: for a few frames,
the predicted (red, with scores) and ground-truth (green) 3D boxes over the left image and from
above, and the disparity error map against the ground truth (dense where the shards hold it,
LiDAR otherwise). One PNG a frame in OUT/figures/, drawn from prediction.predict's files alone (its
frames.json calibrations and left/ images): the shards are not read again.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from model.metrics.detections import read_results
from model.prediction.predict import DENSE_TRUTH_FOLDER, LEFT_FOLDER, read_frames_index
from pipeline.drawing import draw_box_edges, frame_birds_eye_axes, plot_footprint
from pipeline.geometry.boxes3d import box_corners
from pipeline.geometry.calibration import Calibration
from pipeline.io.labels import DONT_CARE, ObjectLabels, read_labels
from pipeline.io.png import decode_disparity_png, decode_png

FIGURES_FOLDER = "figures"
TRUTH_BGR, PREDICTED_BGR = (60, 220, 60), (40, 40, 255)
#: Error map colour range, px.
MAX_ERROR_PX = 5.0
_COLUMNS = ["frame_id", "left_png", "P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam",
            "Tr_imu_to_velo"]  # fmt: skip


def _draw(image: np.ndarray, labels: ObjectLabels, calib, colour, scores=None) -> None:
    """Draw labels' 3D boxes (projected with P2) onto a BGR image in place."""
    for n in range(len(labels)):
        if labels.type[n] == DONT_CARE:
            continue
        corners = box_corners(labels.dimensions[n], labels.location[n], labels.rotation_y[n])[0]
        draw_box_edges(
            image, corners, calib, colour, None if scores is None else f"{scores[n]:.2f}"
        )


def _footprints(axes, labels: ObjectLabels, colour: str) -> None:
    for n in range(len(labels)):
        if labels.type[n] == DONT_CARE:
            continue
        corners = box_corners(labels.dimensions[n], labels.location[n], labels.rotation_y[n])[0]
        plot_footprint(axes, corners, colour)


def frame_figure(pred_dir: Path, name: str, record: dict, path: Path) -> Path:
    """One frame's three panels (boxes over the image, bird's eye, disparity error) as a PNG;
    record is the frame's entry of the prediction's frames.json."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    calib = Calibration.from_projections(
        np.reshape(record["P2"], (3, 4)), np.reshape(record["P3"], (3, 4))
    )
    left = pred_dir / LEFT_FOLDER / f"{name}.png"
    image = decode_png(left.read_bytes(), left)
    image = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    truth = read_labels(pred_dir / "gt_label_2" / f"{name}.txt")
    detected = read_results(pred_dir / "data" / f"{name}.txt")
    _draw(image, truth, calib, TRUTH_BGR)
    _draw(image, detected.labels, calib, PREDICTED_BGR, detected.score)
    dense = pred_dir / DENSE_TRUTH_FOLDER / f"{name}.png"
    gt_path = dense if dense.is_file() else pred_dir / "gt_disparity" / f"{name}.png"
    gt = decode_disparity_png(gt_path.read_bytes(), gt_path)
    pred_path = pred_dir / "disparity" / f"{name}.png"
    pred = decode_disparity_png(pred_path.read_bytes(), pred_path)
    error = np.where(gt > 0, np.abs(pred - gt), np.nan)

    figure = plt.figure(figsize=(12, 7))
    top = figure.add_subplot(2, 2, (1, 2))
    top.imshow(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    top.set_title(f"{name}: ground truth (green), detections with scores (red)")
    top.axis("off")
    bev = figure.add_subplot(2, 2, 3)
    _footprints(bev, truth, "tab:green")
    _footprints(bev, detected.labels, "tab:red")
    frame_birds_eye_axes(bev, "from above")
    err = figure.add_subplot(2, 2, 4)
    shown = err.imshow(error, cmap="inferno", vmin=0, vmax=MAX_ERROR_PX)
    err.set_title(f"|disparity error| px vs {'dense' if dense.is_file() else 'LiDAR'} truth")
    err.axis("off")
    figure.colorbar(shown, ax=err, fraction=0.025)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def write_figures(pred_dir: Path) -> list[Path]:
    """The frames whose left image the prediction kept (left/), drawn into pred_dir/figures/."""
    records = read_frames_index(pred_dir)["frames"]
    names = sorted(p.stem for p in (pred_dir / LEFT_FOLDER).glob("*.png"))
    return [frame_figure(pred_dir, name, records[name], pred_dir / FIGURES_FOLDER / f"{name}.png")
            for name in names]  # fmt: skip
