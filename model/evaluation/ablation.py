"""`make ablation` / `python -m model ablation`: the paper's ablation tables, one training a row.

Every row trains the same preset with the same budget (epochs, seed, data) and differs only in
the switches below; each is then predicted and scored on the validation split like `make eval`.
Table 1 (detection modules and RoI sampling) is the paper's methods 1-5, table 2 (input volume
and fusion type) its methods 6-9; method 9 is method 5, trained once.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from model.evaluation.page import write_ablation_page
from model.evaluation.report import evaluate_checkpoint, write_report
from model.flags import add_shards_flag
from model.training.train import main as train_main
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


def row_settings(defaults: Sequence[str], switches: Sequence[str]) -> tuple[str, ...]:
    """The complete, sorted key=value settings of a row: its switches over the table defaults."""
    return tuple(sorted({s.split("=")[0]: s for s in [*defaults, *switches]}.values()))


def _slug(name: str) -> str:
    return name.split(":")[0].strip()


def run_ablation(shards: Path, out_dir: Path, preset: str, budget: Sequence[str]) -> Path:
    """Train, predict and score every row; write out_dir/report.md with both tables."""
    scores: dict[str, dict] = {}
    tables = ((DETECTION_ROWS, DETECTION_DEFAULTS), (FUSION_ROWS, FUSION_DEFAULTS))
    trained: dict[tuple[str, ...], dict] = {}
    for rows, defaults in tables:
        for name, switches in rows:
            settings = row_settings(defaults, switches)
            if settings not in trained:
                run = out_dir / f"method_{_slug(name)}"
                args = ["--shards", str(shards), "--out", str(run), "--preset", preset]
                train_main([*args, *budget, *settings])
                trained[settings] = evaluate_checkpoint(run / "checkpoint.pt", shards, run / "eval")
            scores[name] = trained[settings]
    notes = [f"Preset {preset}, the same budget for every row: {' '.join(budget) or 'defaults'}."]
    detection = {name: scores[name] for name, _ in DETECTION_ROWS}
    fusion = {name: scores[name] for name, _ in FUSION_ROWS}
    first = write_report(out_dir / "detection", "Ablation: detection modules and RoI sampling",
                         detection, notes)  # fmt: skip
    second = write_report(out_dir / "fusion", "Ablation: input volume and fusion type",
                          fusion, notes)  # fmt: skip
    summary = ["# Ablation summary", "", *notes, "", *summary_table(scores), ""]
    html_summary = table(SUMMARY_HEADERS, summary_rows(scores), caption="Summary")
    write_ablation_page(
        out_dir,
        [
            ("Detection modules and RoI sampling", detection),
            ("Input volume and fusion type", fusion),
        ],
        html_summary,
        notes,
    )
    path = out_dir / "report.md"
    path.write_text("\n".join(summary) + "\n" + first.read_text() + "\n" + second.read_text())
    return path


def _cell(value: float | None, pattern: str) -> str:
    return "-" if value is None else pattern.format(value)


#: The summary's columns: disparity EPE (whole image, and in the band around object outlines where
#: the paper says detection helps) next to Car AP40 (moderate) at IoU 0.5.
SUMMARY_HEADERS = ("method", "EPE px", "boundary EPE px", "AP 2D @0.5", "AP BEV @0.5",
                   "AP 3D @0.5")  # fmt: skip


def summary_rows(scores: dict[str, dict]) -> list[tuple[str, ...]]:
    """One row of SUMMARY_HEADERS per method."""
    rows = []
    for name, row in scores.items():
        boundary = (row.get("boundary") or {}).get("disparity", {}).get("epe")
        car = row["detection"].get("Car@0.5", {})
        aps = [car.get(m, {}).get("AP40", [None] * 3)[1] for m in ("2d", "bev", "3d")]
        rows.append((name, _cell(row["disparity"]["epe"], "{:.2f}"), _cell(boundary, "{:.2f}"),
                     *(_cell(ap, "{:.2f}") for ap in aps)))  # fmt: skip
    return rows


def summary_table(scores: dict[str, dict]) -> list[str]:
    """Markdown: SUMMARY_HEADERS, a row per method."""
    lines = ["| " + " | ".join(SUMMARY_HEADERS) + " |", "|" + " --- |" * len(SUMMARY_HEADERS)]
    return lines + ["| " + " | ".join(row) + " |" for row in summary_rows(scores)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_shards_flag(parser, "folder with train/ and val/ shards")
    parser.add_argument("--out", required=True)
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("budget", nargs="*", help="settings shared by every row, e.g. epochs=8")


def run(args: argparse.Namespace) -> int:
    out_dir = Path(args.out)
    for folder in ("detection", "fusion"):
        (out_dir / folder).mkdir(parents=True, exist_ok=True)
    print(run_ablation(Path(args.shards), out_dir, args.preset, list(args.budget)).read_text())
    return 0
