"""`make report` / `python -m pipeline report OUT`: the shard set as a static site, OUT/report/.

    OUT/report/index.html          the set (overview.py) and the gallery's first page
    OUT/report/labels.html         objects, anchor coverage and `make stats`'s plots
    OUT/report/gallery/page-*.html the gallery's other pages
    OUT/report/frames/*.html       a page per frame; frames/img/ its pictures
    OUT/report/stats/              stats.json and plots, as `make stats` writes them
    OUT/report/model/              prediction figures of an evaluation of these shards (--eval)

Plain HTML and one style sheet, relative links only: it opens from file:// wherever the folder is
copied, without a server, network or JavaScript. The folder is rewritten whole on each run.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from pipeline.io.manifest import SELECTION_NAME, read_manifest
from pipeline.io.shards import list_shards, read_shard_metadata
from pipeline.report.frames import draw_details, read_frames
from pipeline.report.gallery import (
    ModelFigure,
    gallery_order,
    quarantine_neighbours,
    write_frame_page,
    write_gallery,
)
from pipeline.report.html import write_page
from pipeline.report.labels_page import labels_body
from pipeline.report.overview import overview_body
from pipeline.report.settings import ReportConfig
from pipeline.stats import write_stats

REPORT_FOLDER = "report"
#: Where `make eval` writes a model's page inside its output folder (model.evaluation.page).
MODEL_PAGE = Path(REPORT_FOLDER) / "index.html"
#: The evaluation's metrics file, and the keys that tie it to the shards it scored.
METRICS_NAME = "metrics.json"
MODEL_FOLDER = "model"


def model_figures(
    eval_dirs: Sequence[Path], shards: Path, root: Path
) -> dict[tuple[str, str], ModelFigure]:
    """(split, frame id) -> the prediction figure of an evaluation of these very shards (its
    metrics.json names them), copied into root/model/; evaluations of other shards are skipped."""
    found: dict[tuple[str, str], ModelFigure] = {}
    for eval_dir in eval_dirs:
        path = eval_dir / METRICS_NAME
        try:
            metrics = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: not a readable evaluation ({error})") from None
        if Path(metrics.get("shards", "")).resolve() != shards.resolve():
            continue
        page = eval_dir / MODEL_PAGE
        for figure_path in map(Path, metrics.get("figures", ())):
            picture = root / MODEL_FOLDER / f"{metrics['split']}_{figure_path.name}"
            picture.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(figure_path, picture)
            found[metrics["split"], figure_path.stem] = ModelFigure(
                picture, page if page.is_file() else None
            )
    return found


def _selection(shards: Path) -> dict[str, Any] | None:
    path = shards / SELECTION_NAME
    return json.loads(path.read_text()) if path.is_file() else None


def write_report(
    out: Path,
    settings: ReportConfig | None = None,
    eval_dirs: Sequence[Path] = (),
    workers: int | None = None,
) -> Path:
    """Write OUT/report/ from OUT/shards (module docstring), the pictures drawn by `workers`
    processes (default: the core count); returns index.html's path."""
    settings = settings or ReportConfig()
    shards = out / "shards"
    files = list_shards(shards)
    if not files:
        raise ValueError(f"{shards}: no shard files; build them first (make stages OUT={out})")
    root = out / REPORT_FOLDER
    if root.exists():
        shutil.rmtree(root)
    pictures = root / "frames" / "img"
    # One pool for every picture: the stats plots (submitted first, so one worker starts them
    # while the others draw frames), the frames a shard a task, then the detail frames.
    with ProcessPoolExecutor(max(1, workers or os.cpu_count() or 1)) as pool:
        stats_job = pool.submit(write_stats, shards, root / "stats")
        frames = read_frames(files, pictures, settings, pool)
        entries = read_manifest(shards)
        neighbours = quarantine_neighbours(entries)
        ordered = gallery_order(frames, neighbours)
        draw_details(ordered[: settings.detail_frames], pictures, pool)
        stats, stats_files = stats_job.result()
    models = model_figures(eval_dirs, shards, root)

    index, labels = root / "index.html", root / "labels.html"
    nav = [(index, "The set"), (labels, "Labels and anchors"), (index, "Frames")]
    nav += sorted({(f.model_page, "The model") for f in models.values() if f.model_page})
    write_page(
        labels,
        "Labels and anchor coverage",
        labels_body(stats, stats_files[1:], frames, labels, stats_files[0]),
        root,
        nav,
    )
    for n, frame in enumerate(ordered):
        around = (ordered[n - 1] if n else None, ordered[n + 1] if n + 1 < len(ordered) else None)
        write_frame_page(
            frame, root, nav, neighbours, around, models.get((frame.split, frame.frame_id)), shards
        )
    front = overview_body(
        shards, read_shard_metadata(files[0]), entries, frames, _selection(shards)
    )
    write_gallery(ordered, root, settings.frames_per_page, nav, neighbours, front)
    return index
