"""The report's labels page: objects per class, difficulty and depth, and `make stats`'s anchor
coverage (its table, stats.json and plots, written into the site by pipeline.stats itself)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline.report.frames import FrameSummary
from pipeline.report.html import figure, image, number, paragraph, relative, table
from pipeline.stats import DEPTH_BIN_NAMES, DIFFICULTY_NAMES, RECALL_IOUS, depth_bin

#: Difficulty levels in table order: KITTI's three, then the objects that meet none.
DIFFICULTY_ORDER = (0, 1, 2, -1)


def _object_tables(frames: Sequence[FrameSummary]) -> str:
    objects = [o for f in frames for o in f.objects]
    classes = sorted({o.type for o in objects})
    by_difficulty = Counter((o.type, o.difficulty) for o in objects)
    by_depth = Counter((o.type, depth_bin(o.depth_m)) for o in objects)
    difficulty_rows = [
        (
            c,
            *(by_difficulty[c, d] for d in DIFFICULTY_ORDER),
            sum(by_difficulty[c, d] for d in DIFFICULTY_ORDER),
        )
        for c in classes
    ]
    depth_rows = [(c, *(by_depth[c, b] for b in DEPTH_BIN_NAMES)) for c in classes]
    difficulty_headers = ("class", *(DIFFICULTY_NAMES[d] for d in DIFFICULTY_ORDER), "all")
    return "\n".join(
        [
            table(difficulty_headers, difficulty_rows, caption="Objects per class and difficulty"),
            table(
                ("class", *(f"{b} m" for b in DEPTH_BIN_NAMES)),
                depth_rows,
                caption="Objects per class and depth (rect z)",
            ),
        ]
    )


def coverage_table(stats: dict[str, Any]) -> str:
    """`make stats`'s headline table (pipeline.stats.format_table) as HTML."""
    rows = []
    for name, entry in stats["classes"].items():
        row = [name, entry["objects"], entry["in_volume"], entry["with_positive_anchor"]]
        if "matchable" in entry:
            covered = entry["matchable_with_positive_anchor"] / max(entry["matchable"], 1)
            row += [entry["matchable"], f"{covered:.0%}"]
            row += [number(entry["recall"][str(t)]) for t in RECALL_IOUS]
        else:
            row += ["-"] * (2 + len(RECALL_IOUS))
        rows.append(row)
    headers = (
        "class",
        "objects",
        "in volume",
        "with positive",
        "matchable",
        "covered",
        *(f"R@{t}" for t in RECALL_IOUS),
    )
    return table(headers, rows, caption="Anchor coverage (recall: best anchor IoU at least t)")


def _depth_tables(stats: dict[str, Any]) -> list[str]:
    parts = []
    for name, entry in stats["classes"].items():
        if "recall_by_depth" not in entry:
            continue
        rows = []
        for depth, recall in entry["recall_by_depth"].items():
            positives = entry["positives_per_object_by_depth"][depth]["mean"]
            rows.append(
                (
                    f"{depth} m",
                    recall["n"],
                    *(number(recall[str(t)]) for t in RECALL_IOUS),
                    number(positives, "{:.1f}"),
                )
            )
        headers = ("depth", "objects", *(f"R@{t}" for t in RECALL_IOUS), "positives / object")
        parts.append(table(headers, rows, caption=f"{name}: recall and positives by depth"))
        rows = [
            (level, recall["n"], *(number(recall[str(t)]) for t in RECALL_IOUS))
            for level, recall in entry["recall_by_difficulty"].items()
        ]
        headers = ("difficulty", "objects", *(f"R@{t}" for t in RECALL_IOUS))
        parts.append(table(headers, rows, caption=f"{name}: recall by difficulty"))
    anchors = stats["anchors_per_frame"]
    rows = [
        (kind, number(v["mean"], "{:.0f}"), number(v["min"], "{:.0f}"), number(v["max"], "{:.0f}"))
        for kind, v in anchors.items()
    ]
    parts.append(table(("anchors", "mean", "min", "max"), rows, caption="Anchor labels per frame"))
    return parts


def labels_body(
    stats: dict[str, Any],
    plots: Sequence[Path],
    frames: Sequence[FrameSummary],
    page: Path,
    stats_json: Path,
) -> str:
    """The labels page's HTML; plots are `make stats`'s PNGs, stats_json its stats.json."""
    import cv2

    pictures = []
    for plot in plots:
        height, width = cv2.imread(str(plot), cv2.IMREAD_UNCHANGED).shape[:2]
        pictures.append(figure(image(relative(plot, page), plot.stem, width, height), plot.stem))
    source = f'<a href="{relative(stats_json, page)}">stats.json</a>'
    return "\n".join(
        [
            _object_tables(frames),
            "<h2>Anchor coverage (make stats)</h2>",
            paragraph(
                f"{stats['frames']} frames. Matchable: in the cost volume, difficulty 0..2, "
                "of an anchored class; their anchors are what the detector learns from."
            ),
            coverage_table(stats),
            *_depth_tables(stats),
            f"<p>The numbers as JSON: {source}.</p>",
            '<div class="grid">' + "".join(pictures) + "</div>",
        ]
    )
