"""The command line: `python -m model <command> ...` (--help of each), the one entry point of the
model's steps, so that commands stay put when modules move.

Each command is a module with add_arguments(parser) and run(args) -> exit status; the flags that
several share (--ckpt, --shards, --split) come from model.flags.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from model.flags import EXIT_BAD_INPUT, NoShardsError
from model.network.device import DeviceError
from pipeline.io.shard_set import ShardSetError
from pipeline.io.store import StoreError

#: command -> (module, one line of help), in the order of the flow.
COMMANDS = {
    "train": ("model.training.train", "one training run on shards (a stage of `schedule`)"),
    "schedule": ("model.training.schedule", "training in stages, each from the last (make train)"),
    "predict": ("model.prediction.predict", "disparity maps and KITTI result files of a split"),
    "eval": ("model.evaluation.report", "predict a split, score it, write report.md (make eval)"),
    "score": ("model.evaluation.score_files", "score result files: kitti, depth, disparity"),
    "diagnose": ("model.evaluation.diagnose", "where a trained detector loses its cars"),
    "ablation": ("model.evaluation.ablation", "the paper's ablation tables (make ablation)"),
}


def build_parser() -> argparse.ArgumentParser:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        prog="python -m model", description=__doc__, formatter_class=raw
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="command")
    for name, (module_name, help_line) in COMMANDS.items():
        module = importlib.import_module(module_name)
        sub = commands.add_parser(name, help=help_line, description=module.__doc__,
                                  formatter_class=raw)  # fmt: skip
        module.add_arguments(sub)
        sub.set_defaults(run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    # One line, never a traceback (StoreError: a URI pyarrow.fs cannot open, a store that fails).
    except (NoShardsError, ShardSetError, DeviceError, StoreError) as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
