"""The flags that several `python -m model` commands share, declared once, and the shard files
they name (a missing split is one clear error, not an empty run)."""

from __future__ import annotations

import argparse

from model.config import AUTO_DEVICE, DEVICE_HELP, check_device_setting
from pipeline.io.shard_set import shard_files
from pipeline.io.store import Location, location

#: Exit status of a command given no usable input: no shards, a bad file (as `python -m pipeline`).
EXIT_BAD_INPUT = 2
DEFAULT_SPLIT = "val"


class NoShardsError(Exception):
    """A command was pointed at a split folder that holds no shard."""


def add_checkpoint_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", required=True, help="checkpoint.pt of a training run")


def add_device_flag(parser: argparse.ArgumentParser, default: str | None = AUTO_DEVICE) -> None:
    """--device: where the command runs (model.network.device); default None leaves it to the
    configuration (training: TrainConfig.device)."""
    parser.add_argument("--device", default=default, type=_device_setting, help=DEVICE_HELP)


def _device_setting(text: str) -> str:
    try:
        return check_device_setting(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from error


def add_shards_flag(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    parser.add_argument(
        "--shards",
        required=True,
        help=help
        or "shard folder (or URI, s3://bucket/prefix/shards) of a pipeline run, e.g. OUT/shards",
    )


def add_split_flags(parser: argparse.ArgumentParser) -> None:
    """--shards and --split: the frames a prediction-side command reads."""
    add_shards_flag(parser)
    parser.add_argument("--split", default=DEFAULT_SPLIT, help="split folder under --shards")


def split_shard_files(args: argparse.Namespace) -> list[Location]:
    """The shard files of args.split under args.shards (a folder or a URI), checked
    (pipeline.io.shard_set: ShardSetError naming a damaged shard); NoShardsError naming the
    folder if none."""
    shards = location(args.shards)
    files = shard_files(shards, [args.split])
    if not files:
        raise NoShardsError(f"no shards in {shards / args.split}")
    return files
