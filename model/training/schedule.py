"""`make train` / `python -m model schedule`: training in stages, each initialised from the last.

    python -m model schedule --shards OUT/shards --out RUN [--schedule cpu] [--preset tiny]
                             [key=value ...]
    python -m model schedule --schedule paper --shards sceneflow=SF/shards
                             --shards raw=RAW/shards --shards object=OBJ/shards --out RUN
                             [--preset tiny|full] [key=value ...]

The paper trains disparity first and detection last: with a disparity network trained from
scratch next to the detector, RoISelect masks nearly every voxel of a far RoI early on (the
estimate is far off), so the header learns from empty RoIs. A schedule is a list of stages; stage
n runs `model.training.train` into RUN/<n>-<name>/ with the preset, the stage's settings, then the
command line's, and `--init` from stage n - 1's checkpoint (weights only: a fresh optimizer,
step and schedule). Each stage's summary.json names the checkpoint it started from. The last
stage's checkpoint is copied to RUN/checkpoint.pt, which `make eval` reads.

Each stage reads one shard set, by name: `--shards NAME=DIR` (repeatable) gives the sets, a plain
`--shards DIR` the "default" set the "cpu" and "joint-only" stages read. The "paper" schedule
(`make train-paper`) is the paper's (Implementation): disparity pre-training on Scene Flow
(lr 0.001, 15 epochs), disparity on the KITTI raw Eigen split (lr 0.0005, 30 epochs), then the
whole network with detection on KITTI object (lr 0.0001, 20 epochs); those epochs are the "full"
preset's, and the "tiny" preset gets PAPER_TINY_EPOCHS a stage (a smoke budget for 2 CPU cores).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from model.training import train
from model.training.checkpoint import CHECKPOINT_NAME
from model.training.train import SUMMARY_NAME
from model.training.validate import BAND_EPE, WHOLE_EPE
from pipeline.io.store import Location, location

#: The shard set a stage reads when it names none (a plain `--shards DIR`).
DEFAULT_SHARDS = "default"
#: A `--shards` value NAME=DIR names its set; NAME is letters, digits, "_" or "-".
_NAMED_SHARDS = re.compile(r"^(?P<name>[A-Za-z][\w-]*)=(?P<path>.+)$")


@dataclass(frozen=True)
class Stage:
    """One training run of a schedule."""

    name: str
    settings: tuple[str, ...]  # key=value overrides on top of the preset
    shards: str = DEFAULT_SHARDS  # the shard set it reads: a key of run_schedule's mapping
    # (preset, key=value overrides) applied after settings for that preset only (the budget).
    per_preset: tuple[tuple[str, tuple[str, ...]], ...] = ()

    def overrides(self, preset: str) -> tuple[str, ...]:
        """The stage's settings for a preset: its settings, then that preset's."""
        return (*self.settings, *dict(self.per_preset).get(preset, ()))


#: The paper's three stages: (name, shard set, lr_stage, disparity only, epochs of the full
#: preset). lr_stage gives the paper's rates (model.config.LEARNING_RATE_STAGES: 0.001, 0.0005,
#: 0.0001); the last stage trains the preset's (or --config's, or the overrides') detector,
#: rpn+header by default, as the "cpu" schedule's detector stage does.
PAPER_STAGES = (
    ("sceneflow", "sceneflow", "pretrain", True, 15),
    ("raw", "raw", "kitti", True, 30),
    ("object", "object", "finetune", False, 20),
)
#: Epochs a stage of the paper schedule with the tiny preset: a smoke budget for 2 CPU cores.
PAPER_TINY_EPOCHS = 2


def _paper_schedule() -> tuple[Stage, ...]:
    """PAPER_STAGES as Stages: the full preset's epochs, PAPER_TINY_EPOCHS for the tiny one."""
    return tuple(
        Stage(name, (*(("network.detection=none",) if disparity_only else ()),
                     f"lr_stage={lr_stage}"), shards,
              (("full", (f"epochs={epochs}",)), ("tiny", (f"epochs={PAPER_TINY_EPOCHS}",))))
        for name, shards, lr_stage, disparity_only, epochs in PAPER_STAGES
    )  # fmt: skip


#: The "cpu" schedule's last stage: everything trains, at the paper's fine-tuning rate.
JOINT_STAGE_SETTINGS = (
    "freeze_stereo=false",
    "batch_norm=running",
    "epochs=5",
    "lr_stage=finetune",
)
#: The schedules; "cpu" is the recipe `make train` runs on the synthetic set (docs/training.md): the
#: disparity network; then a warm-up of the detector heads on it held fixed (freeze_stereo: a step
#: costs what the heads cost, and heads trained from scratch next to a moving stereo network learn
#: from RoIs that RoISelect empties); then the paper's last stage, the whole network jointly with
#: L_disp + L_rpn + 2 L_header at the fine-tuning rate, so that the detection losses reach the
#: disparity. Its batch norms keep their running statistics (batch_norm=running): the heads were
#: warmed up on them, and two 128 x 256 crops make noisy batch statistics. "joint-only" trains
#: everything at once from scratch, the paper's last stage alone. The "cpu" rates of the first two
#: stages halve for their last two epochs (measured, docs/results.md: 5 + 6 epochs at one rate
#: gave held-out EPE 1.27 px and Car AP40 @0.5 BEV 12.5; 7 + 8 with the halving 1.17 px and 24.7).
SCHEDULES: dict[str, tuple[Stage, ...]] = {
    "cpu": (
        Stage(
            "disparity",
            ("network.detection=none", "epochs=7", "lr_decay_epochs=[5]", "lr_stage=pretrain"),
        ),
        Stage(
            "detector",
            ("freeze_stereo=true", "epochs=8", "lr_decay_epochs=[6]", "lr_stage=pretrain"),
        ),
        Stage("joint", JOINT_STAGE_SETTINGS),
    ),
    "joint-only": (Stage("joint", ()),),
    "paper": _paper_schedule(),
}


def stage_folder(out: Path, index: int, stage: Stage) -> Path:
    """RUN/<n>-<name>, n from 1."""
    return out / f"{index + 1}-{stage.name}"


def shard_sets(shards: Location | Mapping[str, Location]) -> dict[str, Location]:
    """A folder or URI (the default set) or a mapping of set name -> folder, as a mapping."""
    if isinstance(shards, Mapping):
        return {name: location(folder) for name, folder in shards.items()}
    return {DEFAULT_SHARDS: location(shards)}


def parse_shard_sets(values: Sequence[str]) -> dict[str, Location]:
    """`--shards` values, each NAME=DIR or DIR (the default set) -> {name: folder}; ValueError
    for a set given twice."""
    sets: dict[str, Location] = {}
    for value in values:
        match = _NAMED_SHARDS.match(value)
        name, path = (match["name"], match["path"]) if match else (DEFAULT_SHARDS, value)
        if name in sets:
            raise ValueError(f"shard set {name!r} is given twice ({sets[name]} and {path})")
        sets[name] = location(path)
    return sets


def run_stage(
    shards: Location, folder: Path, preset: str, settings: Sequence[str], init: Path | None = None,
    config_file: Path | None = None, max_steps: int | None = None,
) -> Path:  # fmt: skip
    """One training run (`model.training.train`) into folder, from init's weights when given;
    returns its checkpoint. SystemExit naming the folder when the run fails."""
    argv = ["--shards", str(shards), "--out", str(folder), "--preset", preset]
    if config_file is not None:
        argv += ["--config", str(config_file)]
    if init is not None:
        argv += ["--init", str(init)]
    if max_steps is not None:
        argv += ["--max-steps", str(max_steps)]
    status = train.main([*argv, *settings])
    if status:
        raise SystemExit(f"training run {folder} failed with status {status}")
    return folder / CHECKPOINT_NAME


def run_schedule(
    schedule: Sequence[Stage],
    shards: Location | Mapping[str, Location],
    out: Path,
    preset: str,
    overrides: Sequence[str] = (),
    init: Path | None = None,
    config_file: Path | None = None,
) -> Path:
    """Run the stages in order, stage s on shards[s.shards] (a single folder is the default set);
    returns RUN/checkpoint.pt (a copy of the last stage's). ValueError before any training when
    a stage's shard set is not given."""
    sets = shard_sets(shards)
    missing = sorted({stage.shards for stage in schedule} - set(sets))
    if missing:
        raise ValueError(f"no shard folder given for the shard sets {missing} "
                         f"(given: {sorted(sets)}; --shards NAME=DIR)")  # fmt: skip
    previous = init
    for index, stage in enumerate(schedule):
        folder = stage_folder(out, index, stage)
        print(f"== stage {index + 1}/{len(schedule)}: {stage.name} on {sets[stage.shards]} "
              f"-> {folder}", flush=True)  # fmt: skip
        settings = [*stage.overrides(preset), *overrides]
        previous = run_stage(sets[stage.shards], folder, preset, settings, previous, config_file)
    final = out / CHECKPOINT_NAME
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, one copy (rank 0's)
        temporary = final.with_name(f".{final.name}.tmp-{os.getpid()}")
        shutil.copyfile(previous, temporary)
        os.replace(temporary, final)
    return final


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--shards",
        required=True,
        action="append",
        help="folder with train/ (and val/) shards; repeatable as NAME=DIR for the shard set "
        "NAME a stage reads (paper: sceneflow, raw, object)",
    )
    parser.add_argument("--out", required=True, help="run folder; one subfolder a stage")
    parser.add_argument("--schedule", default="cpu", choices=sorted(SCHEDULES))
    parser.add_argument("--preset", default="tiny", choices=("tiny", "full"))
    parser.add_argument("--init", help="checkpoint whose weights the first stage starts from")
    parser.add_argument("--config", help="JSON file of settings applied over the preset")
    parser.add_argument("overrides", nargs="*", help="key=value settings for every stage")


def run(args: argparse.Namespace) -> int:
    try:
        sets = parse_shard_sets(args.shards)
    except ValueError as error:
        raise SystemExit(f"error: --shards: {error}") from error
    final = run_schedule(
        SCHEDULES[args.schedule],
        sets,
        Path(args.out),
        args.preset,
        args.overrides,
        Path(args.init) if args.init else None,
        Path(args.config) if args.config else None,
    )
    print("\n".join(held_out_lines(SCHEDULES[args.schedule], Path(args.out))))
    print(f"schedule {args.schedule} done: {final}")
    return 0


def held_out_lines(schedule: Sequence[Stage], out: Path) -> list[str]:
    """One line a stage: its held-out disparity EPE and boundary-band EPE after it (px), read
    from its summary.json, so that what each stage did to depth is seen side by side."""
    lines = ["held-out disparity after each stage (EPE px, whole image / boundary band):"]
    for index, stage in enumerate(schedule):
        summary = json.loads((stage_folder(out, index, stage) / SUMMARY_NAME).read_text())
        after = summary["held_out_after"]  # None where the stage's shards hold no val frames
        figures = "n/a" if after is None else f"{after[WHOLE_EPE]:.3f} / {after[BAND_EPE]:.3f}"
        lines.append(f"  {index + 1} {stage.name:<10} {figures}")
    return lines
