"""`python -m pipeline anchors sweep`: candidate anchor designs against best-anchor recall.

For each design (an AnchorConfig: templates of size, yaw and disparity offset, and thresholds)
the label stages that depend on the anchors (stages.uvd_boxes, stages.rpn_targets) run on every
frame, LiDAR left out, and the sweep reports, for the matchable Cars (in the volume, difficulty
0..2, as `make stats` counts them):

- R@0.5, R@0.7: the share whose best anchor (objects.best_anchor_iou: IoU of axis-aligned padded
  (u, v, d) boxes) reaches that IoU, overall and per 10 m depth bin (rect z of the label);
- templates T and anchors per frame, T * (D - 1) * Hs * Ws (level 0 carries none);
- positives per object: positive anchors per matchable Car, mean;
- label ms per frame: median over frames of uvd_boxes + rpn_targets, one run each on one core,
  after the anchor search tables of every calibration are built (they are cached per
  calibration); the occupancy stage does not depend on the anchors.

Frames come from a KITTI layout (--data), shards (--shards: calibration and labels of each row),
or by default the synthetic set that `make stages` generates (32 frames, seed 0).
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from pipeline.config import (
    HALVES_OFFSETS_PX,
    KITTI_MEAN_CAR_HWL,
    THIRDS_OFFSETS_PX,
    YAW_ACROSS,
    YAW_ALONG,
    YAW_DIAGONAL,
    AnchorConfig,
    AnchorTemplate,
    PipelineConfig,
    car_templates,
)
from pipeline.io.frame import Frame
from pipeline.io.kitti import discover_frames, read_frame
from pipeline.io.rows import calibration_from_row, labels_from_objects
from pipeline.io.shard_set import shard_files
from pipeline.io.shards import shard_dataset
from pipeline.io.store import Location
from pipeline.stats import DEPTH_BIN_NAMES, depth_bin
from stages import rpn_targets, uvd_boxes

#: The class whose recall the sweep measures.
SWEEP_CLASS = "Car"
#: IoU thresholds of the recall columns.
SWEEP_IOUS = (0.5, 0.7)
#: Depth bins shown (10 m each up to 50 m, then the rest).
SWEEP_BINS = DEPTH_BIN_NAMES
#: The name of the default design (pipeline.config.AnchorConfig) in the table.
DEFAULT_NAME = "default: 90 @0,4/3,8/3 + 0 @0,2 + 45 @0"
_EMPTY_VELODYNE = np.zeros((0, 4), dtype=np.float32)
#: Car sizes (h, w, l m) of a two-size design: KITTI's mean scaled by -/+ 7 % (about one
#: standard deviation of KITTI Car lengths).
_SMALL_CAR_HWL = tuple(round(x * 0.93, 3) for x in KITTI_MEAN_CAR_HWL)
_LARGE_CAR_HWL = tuple(round(x * 1.07, 3) for x in KITTI_MEAN_CAR_HWL)


@dataclass(frozen=True)
class Design:
    """One candidate anchor design."""

    name: str
    anchors: AnchorConfig


def _design(name: str, templates: Iterable[AnchorTemplate], **thresholds: float) -> Design:
    return Design(name, AnchorConfig(templates=tuple(templates), **thresholds))


def candidate_designs() -> tuple[Design, ...]:
    """The designs the sweep compares, named "yaws (deg) @ disparity offsets (px)" of KITTI-mean
    Car templates: the earlier default first, the default (DEFAULT_NAME) among them."""
    two = (YAW_ACROSS, YAW_ALONG)
    three = (YAW_ACROSS, YAW_DIAGONAL, YAW_ALONG)
    four = (*three, YAW_ALONG + YAW_DIAGONAL)
    quarters = (0.0, 1.0, 2.0, 3.0)
    without_diagonal = AnchorConfig().templates[:-1]
    return (
        _design("0,90 @0 (earlier default)", car_templates(two)),
        _design("0,90 @0,2", car_templates(two, HALVES_OFFSETS_PX)),
        _design("0,90 @0,4/3,8/3", car_templates(two, THIRDS_OFFSETS_PX)),
        _design("0,90 @0,1,2,3", car_templates(two, quarters)),
        _design("0,45,90,135 @0", car_templates(four)),
        _design("0,45,90 @0,2", car_templates(three, HALVES_OFFSETS_PX)),
        _design("0,45,90,135 @0,2", car_templates(four, HALVES_OFFSETS_PX)),
        _design("2 sizes x 0,90 @0,2",
                car_templates(two, HALVES_OFFSETS_PX, (_SMALL_CAR_HWL, _LARGE_CAR_HWL))),
        _design("90 @0,4/3,8/3 + 0 @0,2", without_diagonal),
        _design(DEFAULT_NAME, AnchorConfig().templates),
        _design("default, pos 0.6 neg 0.45", AnchorConfig().templates, positive_iou=0.6,
                negative_iou=0.45),
    )  # fmt: skip


@dataclass(frozen=True)
class DesignResult:
    """What the sweep measured for one design."""

    name: str
    templates: int
    cars: int
    recall: dict[str, float | None]  # str(IoU) -> share of matchable Cars
    recall_by_depth: dict[str, dict[str, Any]]  # bin -> {"n": count, str(IoU): share or None}
    anchors_per_frame: float
    positives_per_object: float | None
    label_ms_per_frame: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------- frames
def frames_from_dataset(root: Path) -> list[Frame]:
    """Every frame of a KITTI object layout (right images optional), read as the pipeline does."""
    return [read_frame(ref, allow_missing_right=True) for ref in discover_frames(root)]


def frames_from_shards(shards: Location) -> list[Frame]:
    """The calibration, image size and labels of every shard row under `shards` as frames (no
    images, no LiDAR: the anchor stages need neither)."""
    files = shard_files(shards)
    if not files:
        raise ValueError(f"no shard files under {shards}")
    columns = ["frame_id", "split", "source", "width", "height", "objects", "P0", "P1", "P2", "P3",
               "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]  # fmt: skip
    frames = []
    for batch in shard_dataset(files).to_batches(columns=columns):
        for row in batch.to_pylist():
            frames.append(
                Frame(frame_id=row["frame_id"], split=row["split"], source=row["source"],
                      left_png=b"", right_png=None, width=row["width"], height=row["height"],
                      calib=calibration_from_row(row), velodyne=_EMPTY_VELODYNE,
                      labels=labels_from_objects(row["objects"]), has_labels=True)
            )  # fmt: skip
    return frames


# ----------------------------------------------------------------------------- measuring
def label_frame(frame: Frame, config: PipelineConfig) -> dict[str, Any]:
    """stages.uvd_boxes then stages.rpn_targets on one frame -> their outputs, merged."""
    out = uvd_boxes.run(frame, config, {})
    out.update(rpn_targets.run(frame, config, out))
    return out


def evaluate(frames: Sequence[Frame], design: Design, base: PipelineConfig) -> DesignResult:
    """Run the anchor label stages of one design on every frame and measure it."""
    with threadpool_limits(1):
        return _evaluate(frames, design, base.replace(anchors=design.anchors))


def _evaluate(frames: Sequence[Frame], design: Design, config: PipelineConfig) -> DesignResult:
    """evaluate, on one core."""
    seen: set[tuple[bytes, bytes, int, int]] = set()
    for frame in frames:  # build each calibration's search tables once, untimed
        key = (frame.calib.P2.tobytes(), frame.calib.P3.tobytes(), frame.width, frame.height)
        if key not in seen:
            seen.add(key)
            label_frame(frame, config)
    ious, depths, positives, anchors, times = [], [], [], [], []
    for frame in frames:
        start = time.perf_counter()
        out = label_frame(frame, config)
        times.append((time.perf_counter() - start) * 1e3)
        templates, depth, rows, cols = (int(x) for x in out["anchor_grid"])
        anchors.append(templates * (depth - 1) * rows * cols)
        labels = frame.labels
        matchable = (
            (np.array(labels.type) == SWEEP_CLASS)
            & out["objects.in_volume"]
            & (labels.difficulty() >= 0)
        )
        per_object = np.bincount(out["anchor_pos_object"], minlength=len(labels))
        ious += out["objects.best_anchor_iou"][matchable].tolist()
        depths += labels.location[matchable, 2].tolist()
        positives += per_object[matchable].tolist()
    iou, names = np.asarray(ious), np.array([depth_bin(z) for z in depths])
    by_depth = {name: _recall(iou[names == name]) for name in SWEEP_BINS}
    return DesignResult(
        name=design.name,
        templates=len(design.anchors.templates),
        cars=len(iou),
        recall={k: v for k, v in _recall(iou).items() if k != "n"},
        recall_by_depth=by_depth,
        anchors_per_frame=float(np.mean(anchors)) if anchors else 0.0,
        positives_per_object=float(np.mean(positives)) if positives else None,
        label_ms_per_frame=statistics.median(times) if times else 0.0,
    )


def _recall(iou: np.ndarray) -> dict[str, Any]:
    """(n,) best-anchor IoUs -> {"n": n, "0.5": share >= 0.5, "0.7": ...} (None when n = 0)."""
    out: dict[str, Any] = {"n": len(iou)}
    for threshold in SWEEP_IOUS:
        out[str(threshold)] = float(np.mean(iou >= threshold)) if len(iou) else None
    return out


def sweep(
    frames: Sequence[Frame], designs: Sequence[Design], base: PipelineConfig | None = None
) -> list[DesignResult]:
    """Every design measured on the same frames, in order."""
    base = PipelineConfig() if base is None else base
    return [evaluate(frames, design, base) for design in designs]


# ----------------------------------------------------------------------------- output
def _cell(value: float | None, width: int, pattern: str = "{:.2f}") -> str:
    """A right-aligned table cell, "-" for None."""
    return f"{'-' if value is None else pattern.format(value):>{width}}"


def format_sweep(results: Sequence[DesignResult], default: str | None = None) -> str:
    """A plain-text table, one design a line: recall at each IoU of SWEEP_IOUS per depth bin, then
    overall, anchors per frame (millions), positives per object and label ms per frame; `default`
    (a design's name) is marked with *."""
    name_width = max(len(r.name) for r in results) + 2
    cell = 6
    group = cell * len(SWEEP_BINS)
    groups = "".join(f" {f'R@{t} by depth (m)':^{group}}" for t in SWEEP_IOUS)
    bins = "".join(" " + "".join(f"{b:>{cell}}" for b in SWEEP_BINS) for _ in SWEEP_IOUS)
    overall = "".join(f"{f'R@{t}':>{cell + 1}}" for t in SWEEP_IOUS)
    lines = [
        f"{'':<{name_width}}{'':>3}{groups}",
        f"{'design':<{name_width}}{'T':>3}{bins}{overall}{'anchors':>9}{'pos/obj':>8}{'ms':>6}",
    ]
    for r in results:
        cells = "".join(
            " " + "".join(_cell(r.recall_by_depth[b][str(t)], cell) for b in SWEEP_BINS)
            for t in SWEEP_IOUS
        )
        totals = "".join(_cell(r.recall[str(t)], cell + 1) for t in SWEEP_IOUS)
        mark = "*" if r.name == default else " "
        lines.append(
            f"{mark}{r.name:<{name_width - 1}}{r.templates:>3}{cells}{totals}"
            f"{r.anchors_per_frame / 1e6:>8.2f}M{_cell(r.positives_per_object, 8, '{:.0f}')}"
            f"{r.label_ms_per_frame:>6.1f}"
        )
    counts = ", ".join(f"{b}: {results[0].recall_by_depth[b]['n']}" for b in SWEEP_BINS)
    lines.append(f"matchable {SWEEP_CLASS}s: {results[0].cars} ({counts})")
    lines.append("anchors: per frame; pos/obj: positives per matchable Car; ms: label ms per frame")
    if default is not None and any(r.name == default for r in results):
        lines.append("* the default (pipeline.config.AnchorConfig)")
    return "\n".join(lines)


def plot_sweep(
    results: Sequence[DesignResult], path: Path, default: str | None = DEFAULT_NAME
) -> Path:
    """PNG: recall at each IoU of SWEEP_IOUS per depth bin, one line a design (the default thick
    and black, the first design dashed grey), and overall R@0.7 against anchors per frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ratios = [1.0] * len(SWEEP_IOUS) + [0.8]
    figure, axes = plt.subplots(1, len(ratios), figsize=(17, 5), width_ratios=ratios)
    greys = (14, 15)  # tab20's greys, kept for the first design
    colours = [c for n, c in enumerate(plt.get_cmap("tab20").colors) if n not in greys]
    shown = [b for b in SWEEP_BINS if results[0].recall_by_depth[b]["n"]]

    def style(n: int, result: DesignResult) -> dict[str, Any]:
        if result.name == default:
            return {"color": "black", "linewidth": 3, "zorder": 3}
        if n == 0:
            return {"color": "grey", "linestyle": "--", "linewidth": 2}
        return {"color": colours[n % len(colours)], "linewidth": 1.2}

    for ax, threshold in zip(axes, SWEEP_IOUS, strict=False):
        for n, r in enumerate(results):
            values = [r.recall_by_depth[b][str(threshold)] for b in shown]
            ax.plot(shown, [np.nan if v is None else v for v in values], marker="o",
                    label=f"{r.name} (T={r.templates})", **style(n, r))  # fmt: skip
        ax.set(xlabel="depth bin (m)", ylabel="best-anchor recall", ylim=(0, 1.05),
               title=f"{SWEEP_CLASS} recall at IoU {threshold}")  # fmt: skip
        ax.grid(alpha=0.3)
    trade = axes[-1]
    for n, r in enumerate(results):
        point = (r.anchors_per_frame / 1e6, r.recall[str(SWEEP_IOUS[-1])] or 0.0)
        trade.scatter(
            *point, s=60, color=style(n, r)["color"], zorder=4 if r.name == default else 3
        )
        trade.annotate(f"T={r.templates}", point, textcoords="offset points", xytext=(5, 3),
                       fontsize=7)  # fmt: skip
    trade.set(xlabel="anchors per frame (millions)", ylabel=f"R@{SWEEP_IOUS[-1]} overall",
              title="Recall against anchors")  # fmt: skip
    trade.grid(alpha=0.3)
    figure.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=4, fontsize=8)
    figure.tight_layout(rect=(0, 0.16, 1, 1))
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def select_designs(names: Sequence[str] | None) -> tuple[Design, ...]:
    """The candidate designs with these names (all when None); ValueError naming an unknown one."""
    designs = candidate_designs()
    if not names:
        return designs
    by_name = {design.name: design for design in designs}
    unknown = [name for name in names if name not in by_name]
    if unknown:
        raise ValueError(f"unknown anchor designs {unknown}; the sweep has {list(by_name)}")
    return tuple(by_name[name] for name in names)


def run_sweep(
    frames: Sequence[Frame], out_dir: Path, designs: Sequence[Design] | None = None
) -> tuple[list[DesignResult], list[Path]]:
    """Sweep the designs (all candidates by default) over the frames; write OUT/anchor_sweep.json,
    anchor_sweep.txt (the table) and anchor_sweep.png. Returns the results and the files."""
    if not frames:
        raise ValueError("the anchor sweep needs at least one frame")
    results = sweep(frames, candidate_designs() if designs is None else designs)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = out_dir / "anchor_sweep.txt"
    table.write_text(format_sweep(results, DEFAULT_NAME) + "\n")
    summary = out_dir / "anchor_sweep.json"
    payload = {"frames": len(frames), "default": DEFAULT_NAME,
               "designs": [r.to_dict() for r in results]}  # fmt: skip
    summary.write_text(json.dumps(payload, indent=2) + "\n")
    return results, [summary, table, plot_sweep(results, out_dir / "anchor_sweep.png")]
