"""The model's page of the report: what `make eval` scored, as HTML beside report.md.

    EVAL_OUT/report/index.html   AP tables (each class's result rows: Car at IoU 0.7 and 0.5),
                                 precision-recall curves by difficulty, depth and disparity (with
                                 the object-boundary band), the diagnosis (`make diagnose`) when
                                 its JSON is there, and the per-frame figures, each linked to the
                                 shard set's page of the frame where `make report` wrote one
    EVAL_OUT/report/figures/     those figures and pr_curves.png

Drawn from metrics.json (and diagnose.json) alone, so `make diagnose` can redraw it after
`make eval`. The HTML is pipeline.report.html's, the page frame that of the shard set's report.
The ablation's page (write_ablation_page) holds its summary, both tables and its figure.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from model.evaluation.report import DEPTH_COLUMNS, result_rows
from model.metrics.kitti_ap import LEVELS, METRICS, N_SAMPLE_PTS
from pipeline.report.gallery import FRAMES_FOLDER
from pipeline.report.html import (
    esc,
    figure,
    image,
    link,
    number,
    paragraph,
    relative,
    table,
    write_page,
)
from pipeline.report.site import METRICS_NAME, MODEL_PAGE, REPORT_FOLDER

DEPTH_HEADERS = ("Abs Rel", "Sq Rel", "RMSE m", "RMSE log", "d<1.25", "d<1.25^2", "d<1.25^3")
PR_NAME = "pr_curves.png"
ABLATION_FIGURE = "ablation.png"
#: The metrics the precision-recall figure draws (aos shares 2d's matching).
CURVE_METRICS = ("2d", "bev", "3d")


def ap_table(rows: dict[str, dict[str, Any]]) -> str:
    """AP40 and AP11 (easy, moderate, hard, percent) of every method, output (the network's own
    boxes; with the disparity fits), result row and metric."""
    body = []
    for method, scores in rows.items():
        for output, detection in result_rows(scores).items():
            for name, metrics in detection.items():
                for metric in METRICS:
                    values = metrics[metric]
                    body.append((method, output, name, metric,
                                 *(number(v) for v in values["AP40"]),
                                 *(number(v) for v in values["AP11"])))  # fmt: skip
    headers = (
        "method",
        "output",
        "result",
        "metric",
        *(f"AP40 {lv}" for lv in LEVELS),
        *(f"AP11 {lv}" for lv in LEVELS),
    )
    return table(headers, body, caption="Detection AP (%)", text_columns=4)


def depth_table(rows: dict[str, dict[str, Any]]) -> str:
    """Depth (Eigen et al.) and disparity errors per method, and in the object-boundary band."""
    body = []
    for method, scores in rows.items():
        parts = [(method, scores)]
        band = scores.get("boundary")
        if band:
            parts.append(
                (
                    f"{method}, object boundaries (+-{band['band_px']} px, {band['truth']} truth)",
                    band,
                )
            )
        for label, part in parts:
            depth, disparity = part["depth"], part["disparity"]
            body.append(
                (
                    label,
                    *(number(depth[c], "{:.3f}") for c in DEPTH_COLUMNS),
                    number(disparity["epe"]),
                    number(disparity["d1_all"]) + " %",
                )
            )
    headers = ("method", *DEPTH_HEADERS, "EPE px", "D1-all")
    return table(headers, body, caption="Depth and disparity")


def diagnosis_tables(summary: dict[str, Any]) -> str:
    """`make diagnose`'s two tables: proposal recall by depth, and the oracle rows."""
    recall_keys = [k for k in next(iter(summary["proposal_recall"].values()), {}) if k != "objects"]
    recall = [
        (name, row["objects"], *(number(row[k]) for k in recall_keys))
        for name, row in summary["proposal_recall"].items()
    ]
    guides = []
    ap_keys = sorted({k for row in summary["guides"].values() for k in row["ap40_moderate"]})
    for guide, row in summary["guides"].items():
        guides.append(
            (
                guide,
                number(row["header_oracle_mean_iou_3d"], "{:.3f}"),
                number(row["header_oracle_median_yaw_error_rad"], "{:.3f}"),
                *(number(row["ap40_moderate"].get(k), "{:.1f}") for k in ap_keys),
            )
        )
    return "\n".join(
        [
            paragraph(f"{summary['frames']} frames diagnosed."),
            table(("depth m", "objects", *recall_keys), recall, caption="RPN proposal recall"),
            table(
                (
                    "RoISelect guide",
                    "oracle IoU 3D",
                    "oracle yaw error rad",
                    *(f"AP40 mod {k}" for k in ap_keys),
                ),
                guides,
                caption="Header and disparity oracles",
            ),
        ]
    )


def pr_figure(detection: dict[str, Any], path: Path) -> Path:
    """Precision against recall (the devkit's 41 samples, made non-increasing) per result row
    (figure row) and metric (column), one line a difficulty."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(detection)
    figure_, grid = plt.subplots(
        len(names),
        len(CURVE_METRICS),
        squeeze=False,
        figsize=(4 * len(CURVE_METRICS), 3.2 * len(names)),
    )
    recall = np.linspace(0.0, 1.0, N_SAMPLE_PTS)
    for row, name in enumerate(names):
        for column, metric in enumerate(CURVE_METRICS):
            axes = grid[row, column]
            for level, curve in zip(LEVELS, detection[name][metric].get("curve", ()), strict=False):
                if curve is not None:
                    monotone = np.maximum.accumulate(np.asarray(curve)[::-1])[::-1]
                    axes.plot(recall, monotone, label=level)
            axes.set(
                xlim=(0, 1),
                ylim=(0, 1.05),
                xlabel="recall",
                ylabel="precision",
                title=f"{name} {metric}",
            )
            axes.legend(fontsize=7)
    figure_.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure_.savefig(path, dpi=90)
    plt.close(figure_)
    return path


def _picture(path: Path, page: Path, caption: str) -> str:
    import cv2

    height, width = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape[:2]
    return figure(image(relative(path, page), path.stem, width, height), caption)


def _frame_figures(metrics: dict[str, Any], root: Path, page: Path) -> list[str]:
    """The per-frame figures, copied into the page's folder, each with a link to the shard
    set's page of that frame where there is one."""
    set_report = Path(metrics["shards"]).parent / REPORT_FOLDER / FRAMES_FOLDER
    cells = []
    for source in map(Path, metrics.get("figures", ())):
        copy = root / "figures" / source.name
        copy.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, copy)
        caption = esc(f"{metrics['split']}/{source.stem}")
        frame_page = set_report / f"{metrics['split']}_{source.stem}.html"
        if frame_page.is_file():
            caption += " " + link(relative(frame_page, page), "(the frame in the shard set)")
        cells.append(_picture(copy, page, caption))
    return cells


def write_model_page(
    eval_dir: Path, diagnose: Path | None = None, title: str | None = None
) -> Path:
    """Write eval_dir/report/ from eval_dir's metrics.json (and a diagnose.json when given and
    there); returns the page."""
    metrics = json.loads((eval_dir / METRICS_NAME).read_text())
    page = eval_dir / MODEL_PAGE
    root = page.parent
    if root.exists():
        shutil.rmtree(root)
    rows = {"this model": metrics}
    set_index = Path(metrics["shards"]).parent / REPORT_FOLDER / "index.html"
    nav = [(page, "The model")] + ([(set_index, "The shard set")] if set_index.is_file() else [])
    parts = [
        paragraph(
            f"{metrics['frames']} frames of {metrics['shards']} ({metrics['split']} split) scored."
        ),
        "<h2>Detection</h2>",
        ap_table(rows),
        _picture(
            pr_figure(metrics["detection"], root / "figures" / PR_NAME),
            page,
            "precision against recall by difficulty (moderate is what the tables quote)",
        ),
        "<h2>Depth and disparity</h2>",
        depth_table(rows),
    ]
    if diagnose is not None and diagnose.is_file():
        parts += [
            "<h2>Diagnosis (make diagnose)</h2>",
            diagnosis_tables(json.loads(diagnose.read_text())),
        ]
    figures = _frame_figures(metrics, root, page)
    if figures:
        parts += [
            "<h2>Frames</h2>",
            paragraph(
                "Ground truth green, detections red with their "
                "scores; the disparity error against the ground truth."
            ),
            '<div class="grid">' + "".join(figures) + "</div>",
        ]
    return write_page(page, title or "The model's evaluation", "\n".join(parts), root, nav)


def write_ablation_page(
    out_dir: Path, tables: Sequence[str], notes: Sequence[str], picture: Path
) -> Path:
    """out_dir/report/index.html: the notes, the ablation's tables (HTML) and its figure (a PNG,
    copied beside the page)."""
    page = out_dir / MODEL_PAGE
    root = page.parent
    if root.exists():
        shutil.rmtree(root)
    copied = root / "figures" / ABLATION_FIGURE
    copied.parent.mkdir(parents=True)
    shutil.copyfile(picture, copied)
    caption = "depth RMSE and boundary-band EPE per method, one dot a seed"
    parts = [*(paragraph(n) for n in notes), *tables, _picture(copied, page, caption)]
    return write_page(page, "Ablation", "\n".join(parts), root, [(page, "Ablation")])
