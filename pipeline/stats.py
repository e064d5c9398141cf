"""`make stats` / `python -m pipeline stats`: anchor coverage and label statistics from shards.

Everything is read from the shard columns; nothing is recomputed from the raw dataset, so the
numbers describe exactly what the trainer will see. Writes stats.json and PNG plots, and returns
a printable table. "Recall at t" is the fraction of objects whose best anchor (over all templates
of their class) reaches IoU t with the object's padded (u, v, d) box.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io.labels import DONT_CARE
from pipeline.io.shard_set import shard_files
from pipeline.io.shards import read_shard_metadata, shard_dataset
from pipeline.io.store import Location
from schemas.occupancy import unpack_occupancy

DEPTH_BINS_M = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, float("inf"))
RECALL_IOUS = (0.3, 0.5, 0.7)
IOU_HISTOGRAM_EDGES = tuple(np.round(np.linspace(0.0, 1.0, 11), 2))
DIFFICULTY_NAMES = {0: "easy", 1: "moderate", 2: "hard", -1: "none"}
STATS_COLUMNS = ("frame_id", "objects", "anchor_grid", "anchor_pos_index", "anchor_pos_object",
                 "anchor_ignore_index")  # fmt: skip
OBJECT_FIELDS = ("type", "difficulty", "location", "in_volume", "best_anchor_iou",
                 "occupancy", "occupancy_points", "num_lidar_points")  # fmt: skip


def depth_bin(depth_m: float) -> str:
    """The name of the depth bin ("0-10", ..., "50+") that a rect z in metres falls in."""
    for low, high in zip(DEPTH_BINS_M[:-1], DEPTH_BINS_M[1:], strict=True):
        if low <= depth_m < high:
            return f"{low:.0f}+" if np.isinf(high) else f"{low:.0f}-{high:.0f}"
    return "behind"


DEPTH_BIN_NAMES = tuple(depth_bin(low) for low in DEPTH_BINS_M[:-1])


@dataclass
class _ObjectRecord:
    type: str
    difficulty: int
    depth: float
    in_volume: bool
    best_iou: float | None
    positives: int
    occupancy_fill: float | None
    lidar_points: int


@dataclass
class _Collected:
    frames: int = 0
    objects: list[_ObjectRecord] = field(default_factory=list)
    positives: list[int] = field(default_factory=list)
    ignored: list[int] = field(default_factory=list)
    negatives: list[int] = field(default_factory=list)


def _collect(shards: Location) -> tuple[_Collected, dict[str, Any]]:
    files = shard_files(shards)
    if not files:
        raise ValueError(f"no shard files under {shards}")
    metadata = read_shard_metadata(files[0])
    resolution = metadata["config"]["occupancy"]["resolution"]
    dataset = shard_dataset(files)
    collected = _Collected()
    for batch in dataset.to_batches(columns=list(STATS_COLUMNS), batch_size=64):
        for row in batch.to_pylist():
            collected.frames += 1
            templates, levels, rows, cols = row["anchor_grid"]
            # Level k = 0 (infinite depth) carries no anchors.
            total = templates * (levels - 1) * rows * cols
            positives, ignored = len(row["anchor_pos_index"]), len(row["anchor_ignore_index"])
            collected.positives.append(positives)
            collected.ignored.append(ignored)
            collected.negatives.append(total - positives - ignored)
            per_object = np.bincount(row["anchor_pos_object"], minlength=len(row["objects"]))
            for n, obj in enumerate(row["objects"]):
                if obj["type"] == DONT_CARE:
                    continue
                collected.objects.append(_record(obj, int(per_object[n]), resolution))
    return collected, metadata


def _record(obj: dict[str, Any], positives: int, resolution: int) -> _ObjectRecord:
    fill = None
    if obj["occupancy"] is not None:
        fill = float(unpack_occupancy(obj["occupancy"], resolution).mean())
    return _ObjectRecord(
        type=obj["type"],
        difficulty=int(obj["difficulty"]),
        depth=float(obj["location"][2]),
        in_volume=bool(obj["in_volume"]),
        best_iou=obj["best_anchor_iou"],
        positives=positives,
        occupancy_fill=fill,
        lidar_points=int(obj["num_lidar_points"]),
    )


def _summary(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "mean": None, "median": None, "min": None, "max": None}
    array = np.asarray(values, dtype=np.float64)
    return {"n": len(array), "mean": float(array.mean()), "median": float(np.median(array)),
            "min": float(array.min()), "max": float(array.max())}  # fmt: skip


def _recall(records: list[_ObjectRecord]) -> dict[str, float | int | None]:
    out: dict[str, float | int | None] = {"n": len(records)}
    for threshold in RECALL_IOUS:
        hits = [r.best_iou is not None and r.best_iou >= threshold for r in records]
        out[f"{threshold}"] = float(np.mean(hits)) if records else None
    return out


def _grouped(records: list[_ObjectRecord], key) -> dict[str, list[_ObjectRecord]]:
    groups: dict[str, list[_ObjectRecord]] = defaultdict(list)
    for record in records:
        groups[key(record)].append(record)
    return groups


def compute_stats(shards: Location) -> dict[str, Any]:
    """The statistics of every shard under `shards`, as a JSON-ready dict."""
    collected, metadata = _collect(shards)
    anchor_types = sorted({t["object_type"] for t in metadata["config"]["anchors"]["templates"]})
    classes: dict[str, Any] = {}
    for name, records in sorted(_grouped(collected.objects, lambda r: r.type).items()):
        entry: dict[str, Any] = {
            "objects": len(records),
            "in_volume": sum(r.in_volume for r in records),
            "with_positive_anchor": sum(r.positives > 0 for r in records),
        }
        if name in anchor_types:
            # Coverage is measured on the objects that can be matched: in the volume, difficulty
            # 0..2 (the others' anchors are ignored by design).
            matchable = [r for r in records if r.in_volume and r.difficulty >= 0]
            ious = [r.best_iou for r in matchable if r.best_iou is not None]
            counts, _ = np.histogram(ious, bins=IOU_HISTOGRAM_EDGES)
            by_depth = _grouped(matchable, lambda r: depth_bin(r.depth))
            by_difficulty = _grouped(matchable, lambda r: DIFFICULTY_NAMES[r.difficulty])
            entry.update(
                matchable=len(matchable),
                matchable_with_positive_anchor=sum(r.positives > 0 for r in matchable),
                best_iou_histogram={"edges": list(IOU_HISTOGRAM_EDGES), "counts": counts.tolist()},
                best_iou=_summary(ious),
                recall=_recall(matchable),
                recall_by_depth={b: _recall(by_depth.get(b, [])) for b in DEPTH_BIN_NAMES},
                recall_by_difficulty={
                    DIFFICULTY_NAMES[d]: _recall(by_difficulty.get(DIFFICULTY_NAMES[d], []))
                    for d in (0, 1, 2)
                },
                positives_per_object_by_depth={
                    b: _summary([r.positives for r in by_depth.get(b, [])]) for b in DEPTH_BIN_NAMES
                },
            )
        classes[name] = entry
    in_volume = [r for r in collected.objects if r.occupancy_fill is not None]
    by_depth = _grouped(in_volume, lambda r: depth_bin(r.depth))
    all_by_depth = _grouped(collected.objects, lambda r: depth_bin(r.depth))
    return {
        "frames": collected.frames,
        "config_hash": metadata["config_hash"],
        "grid": metadata["config"]["grid"],
        "templates": metadata["config"]["anchors"]["templates"],
        "classes": classes,
        "anchors_per_frame": {
            "positive": _summary(collected.positives),
            "negative": _summary(collected.negatives),
            "ignored": _summary(collected.ignored),
        },
        "occupancy_fill_by_depth": {
            b: _summary([r.occupancy_fill for r in by_depth.get(b, [])]) for b in DEPTH_BIN_NAMES
        },
        "lidar_points_by_depth": {
            b: _summary([r.lidar_points for r in all_by_depth.get(b, [])]) for b in DEPTH_BIN_NAMES
        },
        "_records": collected.objects,
    }


def _fmt(value: float | None, pattern: str = "{:.2f}") -> str:
    return "-" if value is None else pattern.format(value)


def _templates_line(templates: list[dict[str, Any]]) -> str:
    """The shards' anchor templates (AnchorTemplate dicts) as "type yaw deg @ offset px"."""
    cells = [f"{t['object_type']} {np.degrees(t['rotation_y']):.0f}@"
             f"{t.get('disparity_offset_px', 0.0):.3g}" for t in templates]  # fmt: skip
    head = f"anchor templates, yaw deg @ disparity offset px (T = {len(cells)}): "
    return head + ", ".join(cells)


def format_table(stats: dict[str, Any]) -> str:
    """A plain-text table of the headline numbers."""
    lines = [f"frames: {stats['frames']}", _templates_line(stats["templates"]), "",
             f"{'class':<16}{'objects':>8}{'in vol':>8}{'with pos':>9}{'matchable':>10}"
             f"{'cover':>7}{'R@0.3':>7}{'R@0.5':>7}{'R@0.7':>7}"]  # fmt: skip
    for name, entry in stats["classes"].items():
        line = f"{name:<16}{entry['objects']:>8}{entry['in_volume']:>8}"
        line += f"{entry['with_positive_anchor']:>9}"
        if "matchable" in entry:
            covered = entry["matchable_with_positive_anchor"] / max(entry["matchable"], 1)
            recall = entry["recall"]
            line += f"{entry['matchable']:>10}{covered:>7.0%}"
            line += "".join(f"{_fmt(recall[str(t)]):>7}" for t in RECALL_IOUS)
        lines.append(line)
    for name, entry in stats["classes"].items():
        if "recall_by_depth" not in entry:
            continue
        lines += ["", f"{name}: recall by depth (m)"]
        lines.append(f"{'depth':<8}{'n':>5}" + "".join(f"{'R@' + str(t):>7}" for t in RECALL_IOUS)
                     + f"{'pos/obj':>9}")  # fmt: skip
        for depth, recall in entry["recall_by_depth"].items():
            positives = entry["positives_per_object_by_depth"][depth]["mean"]
            cells = "".join(f"{_fmt(recall[str(t)]):>7}" for t in RECALL_IOUS)
            lines.append(f"{depth:<8}{recall['n']:>5}{cells}{_fmt(positives, '{:.1f}'):>9}")
        lines += ["", f"{name}: recall by difficulty"]
        for level, recall in entry["recall_by_difficulty"].items():
            cells = "".join(f"{_fmt(recall[str(t)]):>7}" for t in RECALL_IOUS)
            lines.append(f"{level:<8}{recall['n']:>5}{cells}")
    anchors = stats["anchors_per_frame"]
    means = ", ".join(f"{k} {_fmt(v['mean'], '{:.0f}')}" for k, v in anchors.items())
    lines += ["", f"anchors per frame (mean): {means}"]
    return "\n".join(lines)


def write_plots(stats: dict[str, Any], out_dir: Path) -> list[Path]:
    """PNG plots of the distributions; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records: list[_ObjectRecord] = stats["_records"]
    written = []

    def save(figure, name: str) -> None:
        path = out_dir / name
        figure.tight_layout()
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written.append(path)

    anchored = [n for n, e in stats["classes"].items() if "recall" in e]
    figure, (iou_axes, recall_axes) = plt.subplots(1, 2, figsize=(10, 4))
    for name in anchored:
        ious = [r.best_iou for r in records if r.type == name and r.in_volume
                and r.difficulty >= 0 and r.best_iou is not None]  # fmt: skip
        iou_axes.hist(ious, bins=IOU_HISTOGRAM_EDGES, alpha=0.6, label=name)
        for threshold in RECALL_IOUS:
            values = [stats["classes"][name]["recall_by_depth"][b][str(threshold)]
                      for b in DEPTH_BIN_NAMES]  # fmt: skip
            plotted = [np.nan if v is None else v for v in values]
            recall_axes.plot(DEPTH_BIN_NAMES, plotted, marker="o", label=f"{name} IoU {threshold}")
    iou_axes.set(xlabel="best anchor IoU", ylabel="objects", title="Best-anchor IoU")
    recall_axes.set(xlabel="depth bin (m)", ylabel="recall", ylim=(0, 1.05),
                    title="Anchor recall by depth")  # fmt: skip
    iou_axes.legend()
    recall_axes.legend(fontsize=7)
    save(figure, "anchor_coverage.png")

    figure, grid = plt.subplots(1, 3, figsize=(13, 4))
    matched = [r for r in records if r.type in anchored and r.in_volume and r.difficulty >= 0]
    grid[0].scatter([r.depth for r in matched], [r.positives for r in matched], s=8)
    grid[0].set(xlabel="depth z (m)", ylabel="positive anchors", title="Positives per object")
    filled = [r for r in records if r.occupancy_fill is not None]
    grid[1].scatter([r.depth for r in filled], [r.occupancy_fill for r in filled], s=8)
    grid[1].set(xlabel="depth z (m)", ylabel="occupied fraction", title="Occupancy fill")
    points = [r for r in records if r.lidar_points > 0]
    grid[2].scatter([r.depth for r in points], [r.lidar_points for r in points], s=8)
    grid[2].set(xlabel="depth z (m)", ylabel="LiDAR points", yscale="log",
                title="LiDAR points per object")  # fmt: skip
    save(figure, "objects_by_depth.png")

    figure, axes = plt.subplots(figsize=(6, 4))
    anchors = stats["anchors_per_frame"]
    axes.bar(list(anchors), [v["mean"] or 0 for v in anchors.values()], log=True)
    axes.set(ylabel="anchors per frame (mean, log)", title="Anchor labels per frame")
    save(figure, "anchors_per_frame.png")
    return written


def write_stats(shards: Location, out_dir: Path) -> tuple[dict[str, Any], list[Path]]:
    """Compute, write OUT/stats.json and the plots; returns the stats and the files written."""
    stats = compute_stats(shards)
    out_dir.mkdir(parents=True, exist_ok=True)
    public = {k: v for k, v in stats.items() if not k.startswith("_")}
    path = out_dir / "stats.json"
    path.write_text(json.dumps(public, indent=2) + "\n")
    return stats, [path, *write_plots(stats, out_dir)]
