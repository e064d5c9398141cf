"""`make ablation` / `python -m model ablation`: the paper's ablation tables, answered with seeds.

Every row starts from one shared disparity checkpoint (stage 1, trained once, `shared/`; with
--shared, `make train`'s stage 1 adopted, so the two share it) and gets the same number of
steps after it (AblationBudget.row_steps):
- method 1 (plain PSMNet) continues disparity-only training for all of them, at the joint rate;
- methods 2-9 warm their detector modules up on the fixed stereo network (warmup_steps), then
  train the whole network jointly with L_disp + L_rpn + 2 L_header (joint_steps), as `make train`.
Methods 1, 2 and 5 run with SEEDED_METHODS_SEEDS seeds (a seed sets the new heads' initialisation
and the data order), the others with one. Each run is predicted and scored on the validation
split like `make eval`, both result rows ("network", "network + fits"). Table 1 (detection
modules and RoI sampling) is the paper's methods 1-5, table 2 (input volume and fusion type) its
methods 6-9; method 9 is method 5, trained once. A finished run (its eval/metrics.json) is not
run again, so an interrupted ablation continues where it stopped.

Writes OUT/report.md (per method the mean and min-max over seeds, beside the paper's figures),
OUT/ablation.json and OUT/ablation.png (depth RMSE and boundary-band EPE per method, one dot a
seed).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.evaluation.page import write_ablation_page
from model.evaluation.report import (
    FITS_ROW,
    NETWORK_ROW,
    evaluate_checkpoint,
    moderate_ap,
    result_rows,
)
from model.flags import add_shards_flag
from model.prediction.predict import CPU
from model.training.checkpoint import CHECKPOINT_NAME
from model.training.precision import BFLOAT16, FLOAT32, native_bfloat16
from model.training.schedule import JOINT_STAGE_SETTINGS, run_stage
from model.training.train import SUMMARY_NAME
from pipeline.report.html import table

#: (method, switches) of the paper's Table "detection modules and RoI sampling".
DETECTION_ROWS = (
    ("1: PSMNet (no detection)", ["network.detection=none"]),
    ("2: + 3D-RPN", ["network.detection=rpn"]),
    ("3: + header, trilinear", ["network.sampling=trilinear"]),
    ("4: + deep sample", ["network.sampling=deep"]),
    ("5: + select (RoISelect)", ["network.sampling=deep+select"]),
)
#: (method, switches) of the paper's Table "2D-3D fusion in different volumes".
FUSION_ROWS = (
    ("6: cost volume V, no fusion", ["network.detect_on=volume", "network.fusion=none"]),
    ("7: aggregation A, no fusion", ["network.detect_on=aggregated", "network.fusion=none"]),
    ("8: V, 2D fusion", ["network.detect_on=volume", "network.fusion=2d"]),
    ("9: V, fusion-by-occupancy", ["network.detect_on=volume", "network.fusion=occupancy"]),
)
#: Methods 3-5 use fusion-by-occupancy, methods 6-9 RoISelect, as the paper's full model does.
DETECTION_DEFAULTS = [
    "network.detection=rpn+header",
    "network.fusion=occupancy",
    "network.detect_on=volume",
]
FUSION_DEFAULTS = ["network.detection=rpn+header", "network.sampling=deep+select"]
#: What the paper reports (Tables "ablation-sampling" and "ablation-fusion"): method -> (depth
#: RMSE, AP BEV, AP 3D moderate at IoU 0.7); table 2's depth column is another metric than table
#: 1's RMSE (its values are near 0.11), so it is quoted as printed.
PAPER_ROWS = {
    "1": (2.847, None, None),
    "1*": (None, None, None),
    "2": (1.938, None, None),
    "3": (1.934, 21.77, 13.72),
    "4": (1.924, 25.80, 16.90),
    "5": (1.842, 30.92, 19.88),
    "6": (0.139, 28.94, 17.96),
    "7": (0.116, 25.73, 12.08),
    "8": (0.113, 24.49, 15.71),
    "9": (0.111, 30.92, 19.88),
}
#: Methods run with several seeds (the paper's baseline, its first detection row and its model).
SEEDED_METHODS = ("1", "2", "5")
SEEDED_METHODS_SEEDS = 3
#: Method 1 after as many stereo updates as a joint stage gives (joint_steps), beside method 1
#: after as many steps as every row (row_steps): the first has the stereo network of methods
#: 2-9 updated as often, the second their compute.
EQUAL_UPDATES_ROW = "1*: PSMNet, joint_steps only"
#: Where a method-1 run scores its equal-updates checkpoint.
EQUAL_UPDATES_FOLDER = "eval_equal_updates"
#: Folder of the shared disparity stage under OUT.
SHARED_FOLDER = "shared"
#: The shared stage's settings (the "cpu" schedule's stage 1 rate; its steps are the budget's).
DISPARITY_SETTINGS = ("network.detection=none", "lr_stage=pretrain")
WARMUP_SETTINGS = ("freeze_stereo=true", "lr_stage=pretrain")
#: Method 1's continuation: disparity only, at the joint stage's rate and with its batch norm
#: mode (running statistics), so that only the detection losses differ from a joint row's.
CONTINUATION_SETTINGS = ("network.detection=none", "lr_stage=finetune", "batch_norm=running")
#: Epochs a run may last at most; its steps are set by --max-steps (the budget).
UNBOUNDED_EPOCHS = "epochs=1000"


@dataclass(frozen=True)
class AblationBudget:
    """Steps of each part; `scale` multiplies all of them (ABLATION_BUDGET)."""

    disparity_steps: int = 840  # the shared stage 1, as the "cpu" schedule's (7 epochs of 120)
    # Methods 2-9: detector modules on the fixed stereo network, then the whole network. 80 + 80
    # fit the default within 2 hours on 2 cores (docs/results.md, "The ablation", from its rows'
    # times at 120 + 120: a detector row 218 s + 3.22 s a warm-up and joint step pair, a method-1
    # row 200 s + 2.12 s a pair, so 14 rows take 2998 s + 41.8 s a pair; the shared stage 500 s).
    warmup_steps: int = 80
    joint_steps: int = 80

    def scaled(self, scale: float) -> AblationBudget:
        if scale <= 0:
            raise ValueError(f"budget scale must be > 0, got {scale}")
        return AblationBudget(*(max(1, round(n * scale)) for n in asdict(self).values()))

    @property
    def row_steps(self) -> int:
        """Steps every row trains after the shared stage."""
        return self.warmup_steps + self.joint_steps


def row_settings(defaults: Sequence[str], switches: Sequence[str]) -> tuple[str, ...]:
    """The complete, sorted key=value settings of a row: its switches over the table defaults."""
    return tuple(sorted({s.split("=")[0]: s for s in [*defaults, *switches]}.values()))


def method_id(name: str) -> str:
    return name.split(":")[0].strip()


def _train(shards: Path, out: Path, preset: str, steps: int, settings: Sequence[str],
           init: Path | None) -> Path:  # fmt: skip
    """One training run of `steps` steps into out (skipped when its checkpoint is there)."""
    checkpoint = out / CHECKPOINT_NAME
    if checkpoint.is_file():
        return checkpoint
    # Unbounded last: the joint stage's own epochs (make train's) must not cap a larger budget.
    return run_stage(shards, out, preset, [*settings, UNBOUNDED_EPOCHS], init, max_steps=steps)


def adopt_shared(source: Path, folder: Path, shards: Path) -> Path:
    """Copy a trained disparity-only checkpoint and its summary.json into folder as the shared
    stage; SystemExit when it is not a disparity-only run, or was trained on other shards."""
    summary_path = source.parent / SUMMARY_NAME
    if not source.is_file() or not summary_path.is_file():
        raise SystemExit(f"--shared {source}: needs a checkpoint with its {SUMMARY_NAME} beside it")
    summary = json.loads(summary_path.read_text())
    if summary["config"]["network"]["detection"] != "none":
        raise SystemExit(f"--shared {source}: not a disparity-only run (detection "
                         f"{summary['config']['network']['detection']!r})")  # fmt: skip
    trained_on = summary.get("shards")
    if trained_on is not None and Path(trained_on).resolve() != shards.resolve():
        raise SystemExit(f"--shared {source}: trained on {trained_on}, not on {shards}")
    folder.mkdir(parents=True, exist_ok=True)
    summary["adopted_from"] = str(source)
    (folder / SUMMARY_NAME).write_text(json.dumps(summary, indent=2) + "\n")
    shutil.copyfile(source, folder / CHECKPOINT_NAME)
    return folder / CHECKPOINT_NAME


def evaluation_precision() -> str:
    """The rows' prediction precision: bfloat16 where the CPU has it natively (2.5x faster
    prediction, the same depth; model.training.precision), float32 elsewhere."""
    return BFLOAT16 if native_bfloat16(CPU) else FLOAT32


def _scored(checkpoint: Path, shards: Path, out: Path, train_seconds: float) -> dict[str, Any]:
    """evaluate_checkpoint into out, with the training time; written to out/metrics.json."""
    precision = f"prediction_precision={evaluation_precision()}"
    scores = evaluate_checkpoint(checkpoint, shards, out, overrides=[precision])
    scores["train_seconds"] = train_seconds
    (out / "metrics.json").write_text(json.dumps(scores, indent=2) + "\n")
    return scores


def run_method(
    shards: Path, run: Path, preset: str, budget: AblationBudget, settings: Sequence[str],
    shared: Path, extra: Sequence[str],
) -> dict[str, Any]:  # fmt: skip
    """Train one row (one seed) from the shared checkpoint and score it; its metrics.json.
    Method 1 is scored twice: after joint_steps (as many stereo updates as a joint stage gives,
    in EQUAL_UPDATES_FOLDER) and after row_steps (as many steps as every row)."""
    metrics = run / "eval" / "metrics.json"
    if metrics.is_file():
        return json.loads(metrics.read_text())
    start = time.perf_counter()
    if "network.detection=none" in settings:
        continuation = [*settings, *CONTINUATION_SETTINGS, *extra]
        equal = _train(shards, run / "continued", preset, budget.joint_steps, continuation, shared)
        if not (run / EQUAL_UPDATES_FOLDER / "metrics.json").is_file():
            _scored(equal, shards, run / EQUAL_UPDATES_FOLDER, time.perf_counter() - start)
        final = _train(shards, run / "continued_more", preset, budget.warmup_steps,
                       continuation, equal)  # fmt: skip
    else:
        warm = _train(shards, run / "warmup", preset, budget.warmup_steps,
                      [*settings, *WARMUP_SETTINGS, *extra], shared)  # fmt: skip
        final = _train(shards, run / "joint", preset, budget.joint_steps,
                       [*settings, *JOINT_STAGE_SETTINGS, *extra], warm)  # fmt: skip
    return _scored(final, shards, run / "eval", time.perf_counter() - start)


def seed_folder(out_dir: Path, method: str, seed: int) -> Path:
    """OUT/method_<m>/seed_<s>: one training run of a row."""
    return out_dir / f"method_{method}" / f"seed_{seed}"


def equal_updates_figures(run: Path) -> dict[str, float | None]:
    """Method 1's figures after joint_steps (run_method's first scoring)."""
    return run_figures(json.loads((run / EQUAL_UPDATES_FOLDER / "metrics.json").read_text()))


# ----------------------------------------------------------------------------- figures of a run
def _ap(detection: dict[str, Any] | None, overlap: str, metric: str) -> float | None:
    """Car AP40 moderate of one result row at an IoU ("0.5" or "0.7"), None without it."""
    return moderate_ap(detection, "Car@0.5" if overlap == "0.5" else "Car", metric)


def run_figures(scores: dict[str, Any]) -> dict[str, float | None]:
    """The figures a seed contributes: depth and disparity over the image and in the boundary
    band, and AP40 moderate BEV / 3D at IoU 0.5 and 0.7 of both result rows."""
    boundary = scores.get("boundary") or {}
    figures: dict[str, float | None] = {
        "rmse_m": scores["depth"]["rmse"],
        "abs_rel": scores["depth"]["abs_rel"],
        "epe_px": scores["disparity"]["epe"],
        "boundary_epe_px": (boundary.get("disparity") or {}).get("epe"),
        "boundary_rmse_m": (boundary.get("depth") or {}).get("rmse"),
    }
    rows = result_rows(scores) if scores.get("detection_network") is not None else {}
    for output in (NETWORK_ROW, FITS_ROW):
        for overlap in ("0.5", "0.7"):
            for metric in ("bev", "3d"):
                figures[f"{output} {metric} @{overlap}"] = _ap(rows.get(output), overlap, metric)
    return figures


def aggregate(per_seed: Sequence[dict[str, float | None]]) -> dict[str, dict[str, Any]]:
    """figure -> mean, min, max over the seeds that have it, and the values themselves."""
    summary = {}
    for key in per_seed[0]:
        values = [s[key] for s in per_seed if s[key] is not None]
        summary[key] = {"mean": float(np.mean(values)) if values else None,
                        "min": min(values) if values else None,
                        "max": max(values) if values else None, "values": values}  # fmt: skip
    return summary


def run_ablation(
    shards: Path, out_dir: Path, preset: str, budget: AblationBudget, extra: Sequence[str] = (),
    methods_run: Sequence[str] | None = None, seeds: int = SEEDED_METHODS_SEEDS,
    shared_from: Path | None = None,
) -> Path:  # fmt: skip
    """The shared stage, every row (of methods_run, all by default) and seed (`seeds` for the
    SEEDED_METHODS), then report.md, ablation.json and ablation.png."""
    start = time.perf_counter()
    shared_dir = out_dir / SHARED_FOLDER
    if shared_from is not None and not (shared_dir / CHECKPOINT_NAME).is_file():
        adopt_shared(shared_from, shared_dir, shards)
    shared = _train(shards, shared_dir, preset, budget.disparity_steps,
                    [*DISPARITY_SETTINGS, *extra], None)  # fmt: skip
    shared_summary = json.loads((shared_dir / SUMMARY_NAME).read_text())
    tables = ((DETECTION_ROWS, DETECTION_DEFAULTS), (FUSION_ROWS, FUSION_DEFAULTS))
    trained: dict[tuple[str, ...], dict[str, Any]] = {}
    methods: dict[str, dict[str, Any]] = {}
    for rows, defaults in tables:
        for name, switches in rows:
            if methods_run is not None and method_id(name) not in methods_run:
                continue
            settings = row_settings(defaults, switches)
            if settings not in trained:
                per_seed = []
                for seed in range(seeds if method_id(name) in SEEDED_METHODS else 1):
                    run = seed_folder(out_dir, method_id(name), seed)
                    per_seed.append(run_figures(run_method(shards, run, preset, budget,
                                                           [*settings, f"seed={seed}"], shared,
                                                           extra)))  # fmt: skip
                trained[settings] = {"settings": list(settings), "seeds": len(per_seed),
                                     "figures": aggregate(per_seed)}  # fmt: skip
            methods[name] = trained[settings]
            if method_id(name) == "1":
                equal = [equal_updates_figures(seed_folder(out_dir, "1", seed))
                         for seed in range(methods[name]["seeds"])]  # fmt: skip
                methods[EQUAL_UPDATES_ROW] = {"settings": list(settings), "seeds": len(equal),
                                              "figures": aggregate(equal)}  # fmt: skip
    result = {"preset": preset, "budget": asdict(budget), "extra_settings": list(extra),
              "prediction_precision": evaluation_precision(),
              "shared_stage": {"steps": shared_summary["steps"],
                               "adopted_from": shared_summary.get("adopted_from"),
                               "held_out_after": shared_summary["held_out_after"]},
              "seconds": time.perf_counter() - start, "methods": methods}  # fmt: skip
    (out_dir / "ablation.json").write_text(json.dumps(result, indent=2) + "\n")
    plot_ablation(methods, out_dir / "ablation.png")
    path = out_dir / "report.md"
    path.write_text("\n".join(report_lines(result)) + "\n")
    write_page(result, out_dir)
    return path


# ----------------------------------------------------------------------------- report
def _spread(figure: dict[str, Any], pattern: str) -> str:
    if figure["mean"] is None:
        return "-"
    text = pattern.format(figure["mean"])
    if len(figure["values"]) > 1:
        text += f" ({pattern.format(figure['min'])}-{pattern.format(figure['max'])})"
    return text


def _paper(value: float | None) -> str:
    return "-" if value is None else f"{value:g}"


DEPTH_HEADERS = ("method", "seeds", "RMSE m", "Abs Rel", "EPE px", "boundary EPE px",
                 "boundary RMSE m", "paper RMSE")  # fmt: skip
DETECTION_HEADERS = ("method", "output", "BEV @0.5", "3D @0.5", "BEV @0.7", "3D @0.7",
                     "paper BEV / 3D @0.7")  # fmt: skip


def summary_note(result: dict[str, Any]) -> str:
    budget = result["budget"]
    shared = result.get("shared_stage") or {"steps": budget["disparity_steps"]}
    adopted = f" (adopted: {shared['adopted_from']})" if shared.get("adopted_from") else ""
    return (
        f"Preset {result['preset']}; shared disparity stage {shared['steps']} steps"
        f"{adopted}; every row {budget['warmup_steps'] + budget['joint_steps']} steps after it "
        f"(methods 2-9: {budget['warmup_steps']} warm-up on the fixed stereo network, then "
        f"{budget['joint_steps']} joint; method 1: disparity only, scored after "
        f"{budget['joint_steps']} steps (1*: as many stereo updates as a joint stage) and after "
        f"all of them); predicted in {result.get('prediction_precision', FLOAT32)}; "
        f"{result['seconds'] / 60:.0f} min in all. Means over seeds, min-max in brackets."
    )


def depth_rows(result: dict[str, Any]) -> list[tuple[str, ...]]:
    """A row of DEPTH_HEADERS per method: its figures (mean, min-max over seeds), the paper's."""
    rows = []
    for name, method in result["methods"].items():
        f = method["figures"]
        rows.append((name, str(method["seeds"]), _spread(f["rmse_m"], "{:.3f}"),
                     _spread(f["abs_rel"], "{:.4f}"), _spread(f["epe_px"], "{:.3f}"),
                     _spread(f["boundary_epe_px"], "{:.3f}"),
                     _spread(f["boundary_rmse_m"], "{:.3f}"),
                     _paper(PAPER_ROWS[method_id(name)][0])))  # fmt: skip
    return rows


def detection_rows(result: dict[str, Any]) -> list[tuple[str, ...]]:
    """A row of DETECTION_HEADERS per method with a detector and result row (network, network +
    fits)."""
    rows = []
    for name, method in result["methods"].items():
        if "network.detection=none" in method["settings"]:
            continue  # no detector: no boxes to score
        f = method["figures"]
        paper = PAPER_ROWS[method_id(name)]
        for output in (NETWORK_ROW, FITS_ROW):
            cells = [_spread(f[f"{output} {m} @{o}"], "{:.2f}")
                     for o in ("0.5", "0.7") for m in ("bev", "3d")]  # fmt: skip
            rows.append((name, output, *cells, f"{_paper(paper[1])} / {_paper(paper[2])}"))
    return rows


def _markdown(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(headers) + " |", "|" + " --- |" * len(headers)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def report_lines(result: dict[str, Any]) -> list[str]:
    """Markdown: the settings, then per method its figures (mean, min-max over seeds) beside
    the paper's."""
    return ["# Ablation", "", summary_note(result), "", "## Depth and disparity", "",
            *_markdown(DEPTH_HEADERS, depth_rows(result)), "",
            "## Detection: Car AP40, moderate", "",
            *_markdown(DETECTION_HEADERS, detection_rows(result)), "",
            "![depth RMSE and boundary EPE per method, one dot a seed](ablation.png)"]  # fmt: skip


def write_page(result: dict[str, Any], out_dir: Path) -> Path:
    """The ablation's HTML page (model.evaluation.page) with report_lines' tables."""
    tables = [table(DEPTH_HEADERS, depth_rows(result), caption="Depth and disparity",
                    text_columns=2),
              table(DETECTION_HEADERS, detection_rows(result),
                    caption="Detection: Car AP40, moderate", text_columns=2)]  # fmt: skip
    return write_ablation_page(out_dir, tables, [summary_note(result)], out_dir / "ablation.png")


def plot_ablation(methods: dict[str, dict[str, Any]], path: Path) -> None:
    """Depth RMSE and boundary-band EPE per method, one dot a seed, the mean as a bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(11, 4))
    names = list(methods)
    for ax, key, label in ((axes[0], "rmse_m", "depth RMSE (m)"),
                           (axes[1], "boundary_epe_px", "boundary-band EPE (px)")):  # fmt: skip
        for x, name in enumerate(names):
            figure_of = methods[name]["figures"][key]
            values = figure_of["values"]
            ax.scatter([x] * len(values), values, color="tab:blue", s=18, zorder=3)
            if figure_of["mean"] is not None:
                ax.hlines(figure_of["mean"], x - 0.3, x + 0.3, color="tab:red")
        ax.set_xticks(range(len(names)), [method_id(n) for n in names])
        ax.set_xlabel("method")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    figure.suptitle("Ablation: one dot a seed, the red bar their mean")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_shards_flag(parser, "folder with train/ and val/ shards")
    parser.add_argument("--out", required=True)
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--budget", type=float, default=1.0,
                        help="scale of every part's steps (ABLATION_BUDGET; 1: the default, "
                        "under 2 hours on 2 CPU cores)")  # fmt: skip
    parser.add_argument("--methods", help="comma-separated methods to run (all by default)")
    parser.add_argument("--seeds", type=int, default=SEEDED_METHODS_SEEDS,
                        help=f"seeds of methods {', '.join(SEEDED_METHODS)}")  # fmt: skip
    parser.add_argument(
        "--shared",
        help="a disparity-only checkpoint trained on the same shards "
        "(make train's stage 1) to start every row from, instead of training one",
    )
    parser.add_argument("settings", nargs="*", help="key=value settings shared by every run")


def run(args: argparse.Namespace) -> int:
    budget = AblationBudget().scaled(args.budget)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = args.methods.split(",") if args.methods else None
    report = run_ablation(Path(args.shards), out_dir, args.preset, budget, list(args.settings),
                          methods, args.seeds,
                          Path(args.shared) if args.shared else None)  # fmt: skip
    print(report.read_text())
    return 0
