"""`python -m model train`: one training run of the stereo object matching network on shards (each
stage of `make train`'s schedule, model.training.schedule, is one).

    python -m model train --shards OUT/shards --out RUN [--preset tiny|full] [--config FILE]
                          [--resume] [key=value ...]
    torchrun --nproc_per_node N -m model train ...      (DDP: NCCL on GPUs, gloo on CPUs)

One step, in this order: next batch -> to device -> forward (bf16 autocast on CUDA) -> losses ->
backward (DDP all-reduces gradients) -> optimizer step -> hooks (metrics.jsonl line, progress bar,
checkpoint every `checkpoint_every` steps). TrainConfig.device (or --device) says where:
model.network.device, a GPU when there is one by default. Under DDP every rank waits at the end
of a run until rank 0 has written the checkpoint, so that whatever reads it next finds it. The
scheduler steps once an epoch. A run writes RUN/checkpoint.pt (atomically), RUN/metrics.jsonl,
RUN/loss_curve.png and RUN/summary.json (disparity end-point error on held-out frames before and
after training).
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tqdm import tqdm

from model.config import AUTO_DEVICE, TrainConfig, follow_shards, load_config
from model.data.batch import to_device
from model.data.collate import make_loader
from model.data.dataset import ShardDataset, read_pipeline_config
from model.flags import add_device_flag, add_shards_flag
from model.network.device import autocast, prepare, resolve_device
from model.network.stereo_net import StereoObjectMatchingNet
from model.training.checkpoint import (
    CHECKPOINT_NAME,
    PIPELINE_CONFIG_KEY,
    InitReport,
    init_weights,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from model.training.gradients import PROBE_BATCHES, loss_gradient_norms
from model.training.losses import compute_losses
from model.training.plots import plot_loss_curve
from model.training.precision import resolve_precision
from model.training.validate import BAND_EPE, WHOLE_EPE, held_out_errors
from pipeline.io.shard_set import shard_files
from pipeline.io.shards import read_shard_footers
from pipeline.io.store import Location, location

log = logging.getLogger("model.training.train")
METRICS_NAME = "metrics.jsonl"
SUMMARY_NAME = "summary.json"
TRAIN_SPLITS = ("train", "training")
VAL_SPLITS = ("val",)
#: Learning-rate decay factor at each of TrainConfig.lr_decay_epochs.
LR_DECAY = 0.5


@dataclass(frozen=True)
class Distributed:
    """This process's place in a (possibly single-process) run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = AUTO_DEVICE) -> Distributed:
    """Join the process group torchrun describes in the environment, if any: NCCL where the
    device setting (TrainConfig.device) resolves to a GPU, gloo on CPUs."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return Distributed()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    resolved = resolve_device(device, local_rank)
    prepare(resolved)  # NCCL binds to the current GPU
    dist.init_process_group(backend="nccl" if resolved.type == "cuda" else "gloo")
    return Distributed(dist.get_rank(), dist.get_world_size(), local_rank)


#: Modules of the detector heads, whose rate TrainConfig.head_lr_scale sets apart.
HEAD_MODULES = ("rpn", "header")


def parameter_groups(network: torch.nn.Module, config: TrainConfig) -> list[dict[str, Any]]:
    """Adam's parameter groups of the parameters that train (freeze_stereo leaves the stereo
    network out): the stereo network at config.lr, the detector heads (trained from scratch on
    top of it) at head_lr_scale times that."""
    trained = [(name, p) for name, p in network.named_parameters() if p.requires_grad]
    heads = [p for name, p in trained if name.split(".")[0] in HEAD_MODULES]
    body = [p for name, p in trained if name.split(".")[0] not in HEAD_MODULES]
    groups = [{"params": body, "lr": config.lr}] if body else []
    if heads:
        groups.append({"params": heads, "lr": config.lr * config.head_lr_scale})
    return groups


class Trainer:
    """The model, its optimizer and data, and the loop that trains them."""

    def __init__(
        self,
        config: TrainConfig,
        shards: Location,
        out_dir: Path,
        place: Distributed,
        device: torch.device | None = None,
    ) -> None:
        """device: where to train; None resolves config.device (model.network.device)."""
        self.config, self.out_dir, self.place = config, out_dir, place
        self.device = device or resolve_device(config.device, place.local_rank)
        prepare(self.device)
        self.precision = resolve_precision(config.precision, self.device)
        train_files = shard_files(shards, TRAIN_SPLITS)  # checked: pipeline.io.shard_set
        if not train_files:
            raise FileNotFoundError(f"no training shards under {shards}/{{train,training}}/")
        self.val_files = shard_files(shards, VAL_SPLITS)
        layout = read_pipeline_config(train_files[0])
        config = follow_shards(config, layout.grid.max_disparity, len(layout.anchors.templates))
        self.config = config
        self.dataset = ShardDataset(
            train_files, config, rank=place.rank, world_size=place.world_size, train=True
        )
        # One loader for the whole run: its workers persist and read the epoch from shared memory.
        self.loader = make_loader(self.dataset, config, pin_memory=self.device.type == "cuda")
        torch.manual_seed(config.seed)
        network = StereoObjectMatchingNet(config.network, self.dataset.pipeline_config)
        self.network = network.to(self.device)
        if config.freeze_stereo:
            self.network.freeze_stereo()
        elif config.batch_norm == "running":
            self.network.keep_stereo_running_statistics()
        self.model: torch.nn.Module = self.network
        if place.world_size > 1:
            # Every trained parameter is on every step's loss graph (model.training.losses keeps
            # even a car-less crop's zero losses on it), so DDP need not search for unused ones.
            self.model = torch.nn.parallel.DistributedDataParallel(
                self.network,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=False,
            )
        self.optimizer = torch.optim.Adam(parameter_groups(self.network, config), lr=config.lr)
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones=list(config.lr_decay_epochs), gamma=LR_DECAY
        )
        self.step = 0
        self.epoch = 0
        self.step_in_epoch = 0

    # ------------------------------------------------------------------ one step
    def train_step(self, batch: dict[str, Any]) -> dict[str, float]:
        """Forward, losses, backward and an optimizer step on one batch; returns the losses."""
        self.model.train()
        batch = to_device(batch, self.device)
        with autocast(self.device, self.precision):
            outputs = self.model(batch)
            losses = compute_losses(outputs, batch, self.config)
        self.optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        self.optimizer.step()
        # One copy to the host (a GPU sync) for all the losses, not one a loss.
        values = torch.stack([value.detach().float() for value in losses.values()]).cpu().tolist()
        return dict(zip(losses, values, strict=True))

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        return {
            "model": self.network.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": rng_state(self.device),
            "step": self.step,
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "config": self.config.to_dict(),
            PIPELINE_CONFIG_KEY: json.dumps(self.dataset.pipeline_config.to_dict()),
        }

    def save(self) -> None:
        if self.place.is_main:
            save_checkpoint(self.out_dir / CHECKPOINT_NAME, self.state())

    def resume(self) -> None:
        """Continue from OUT/checkpoint.pt: weights, optimizer, scheduler, RNG, data position."""
        payload = load_checkpoint(self.out_dir / CHECKPOINT_NAME)
        self.network.load_state_dict(payload["model"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.scheduler.load_state_dict(payload["scheduler"])
        set_rng_state(payload["rng"], self.device)
        self.step, self.epoch = payload["step"], payload["epoch"]
        self.step_in_epoch = payload["step_in_epoch"]
        if self.place.is_main:  # the one rank that writes metrics.jsonl
            _keep_metrics_until(self.out_dir / METRICS_NAME, self.step)

    # ------------------------------------------------------------------ the loop
    def total_steps(self, max_steps: int | None = None) -> int:
        """Steps of the whole run: config.epochs epochs, or max_steps if fewer."""
        total = self.config.epochs * (len(self.dataset) // self.config.batch_size)
        return total if max_steps is None else min(total, max_steps)

    def fit(self, max_steps: int | None = None, progress: bool | None = None) -> int:
        """Train until config.epochs (or max_steps total steps); returns the steps taken."""
        total = self.total_steps(max_steps)
        show = (sys.stderr.isatty() if progress is None else progress) and self.place.is_main
        metrics = self.out_dir / METRICS_NAME if self.place.is_main else None
        with tqdm(total=total, initial=self.step, unit="step", disable=not show) as bar:
            while self.step < total:
                if self._run_epoch(total, metrics, bar):
                    self.epoch += 1
                    self.step_in_epoch = 0
                    self.scheduler.step()
        self.save()
        if self.place.world_size > 1:
            dist.barrier()  # the checkpoint is on disk before any rank reads or copies it
        return self.step

    def _run_epoch(self, total: int, metrics: Path | None, bar: tqdm) -> bool:
        """Train on the rest of the current epoch; True when the epoch was finished."""
        self.dataset.set_epoch(self.epoch)
        # A resumed epoch skips the batches already trained on (decoding them: simple and exact).
        batches = itertools.islice(iter(self.loader), self.step_in_epoch, None)
        fetched = time.perf_counter()
        for batch in batches:
            start = time.perf_counter()
            losses = self.train_step(batch)
            self.step += 1
            self.step_in_epoch += 1
            timing = {"data_seconds": start - fetched, "step_seconds": time.perf_counter() - start}
            if metrics is not None:
                self._log(metrics, losses, timing)
            bar.update(1)
            bar.set_postfix(loss=f"{losses['total']:.3f}")
            if self.step % self.config.checkpoint_every == 0:
                self.save()
            if self.step >= total:
                return False
            fetched = time.perf_counter()
        return True

    def _log(self, path: Path, losses: dict[str, float], timing: dict[str, float]) -> None:
        lr = self.optimizer.param_groups[0]["lr"]
        record = {"step": self.step, "epoch": self.epoch, "lr": lr,
                  **{f"loss_{k}": v for k, v in losses.items()}, **timing}  # fmt: skip
        with open(path, "a") as handle:
            handle.write(json.dumps(record) + "\n")


def _keep_metrics_until(path: Path, step: int) -> None:
    """Drop metrics lines of steps after `step` (a resumed run writes them again)."""
    if not path.is_file():
        return
    lines = [line for line in path.read_text().splitlines() if json.loads(line)["step"] <= step]
    path.write_text("".join(line + "\n" for line in lines))


def validation_errors(trainer: Trainer) -> dict[str, Any] | None:
    """held_out_errors of the network on the first val_frames held-out frames (None if none)."""
    if not trainer.val_files:
        return None
    pipeline_config = trainer.dataset.pipeline_config
    classes = sorted({t.object_type for t in pipeline_config.anchors.templates})
    footers = read_shard_footers(trainer.val_files)
    return held_out_errors(trainer.network, footers, pipeline_config, trainer.device,
                           trainer.config.val_frames, classes)  # fmt: skip


def inherited_errors(report: InitReport | None, shards: str,
                     trainer: Trainer) -> dict[str, Any] | None:  # fmt: skip
    """The held-out errors the --init checkpoint's own run measured after it (its summary.json),
    where they are this network's before training: every stereo weight loaded, the same shards,
    frames and precision. None where they are not, and the errors are measured again."""
    if report is None or not report.stereo_complete:
        return None
    summary_path = report.checkpoint.parent / SUMMARY_NAME
    if not summary_path.is_file():
        return None
    summary = json.loads(summary_path.read_text())
    same_frames = summary.get("config", {}).get("val_frames") == trainer.config.val_frames
    if summary.get("shards") != shards or summary.get("precision") != trainer.precision:
        return None
    return summary.get("held_out_after") if same_frames else None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_shards_flag(parser, "folder with train/ (and val/) shards")
    parser.add_argument("--out", required=True, help="run folder: checkpoint, metrics, plots")
    parser.add_argument("--preset", default="tiny", choices=("tiny", "full"))
    parser.add_argument("--config", help="JSON file of settings applied over the preset")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument(
        "--init",
        help="start from this checkpoint's weights only (optimizer, step, schedule fresh)",
    )
    parser.add_argument("--max-steps", type=int, help="stop after this many steps in all")
    add_device_flag(parser, default=None)  # None: TrainConfig.device (auto unless set)
    parser.add_argument("overrides", nargs="*", help="settings as key=value, network.x=value")


def main(argv: Sequence[str]) -> int:
    """One training run from `python -m model train`'s arguments: what the schedule's stages and
    the ablation's rows call."""
    parser = argparse.ArgumentParser(prog="python -m model train", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    overrides = [*args.overrides, *([f"device={args.device}"] if args.device else [])]
    config = load_config(args.config, args.preset, overrides)
    place = init_distributed(config.device)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(config, location(args.shards), out_dir, place)
    config = trainer.config  # the network follows the shards' grid and anchors
    if args.resume and args.init:
        raise SystemExit("--resume continues a run; --init starts a new one: give one of them")
    report = None
    if args.resume:
        trainer.resume()
    else:
        if args.init:
            report = init_weights(
                trainer.network, Path(args.init), trainer.dataset.pipeline_config.to_dict()
            )
            if place.is_main:
                print("\n".join(report.lines()))
        if place.is_main:
            (out_dir / METRICS_NAME).unlink(missing_ok=True)
    before, inherited = None, False
    if place.is_main:
        previous = out_dir / SUMMARY_NAME
        if args.resume and previous.is_file():
            before = json.loads(previous.read_text()).get("held_out_before")
        elif not args.resume:
            before = inherited_errors(report, str(args.shards), trainer)
            inherited = before is not None
            before = before if inherited else validation_errors(trainer)
    probe = None
    if place.is_main and not args.resume and joint_with_detection(config):
        trainer.dataset.set_epoch(0)
        batches = itertools.islice(iter(trainer.loader), PROBE_BATCHES)
        probe = loss_gradient_norms(trainer.network, config, batches, trainer.device)
    start = time.perf_counter()
    steps = trainer.fit(args.max_steps)
    seconds = time.perf_counter() - start
    if place.is_main:
        after = validation_errors(trainer)
        summary = {"preset": config.preset, "shards": str(args.shards), "steps": steps,
                   "train_seconds": seconds,
                   "init_checkpoint": args.init, "freeze_stereo": config.freeze_stereo,
                   "batch_norm": config.batch_norm, "precision": trainer.precision,
                   "held_out_before": before, "held_out_after": after,
                   "held_out_before_inherited": inherited,
                   "gradients_at_start": probe,
                   "val_epe_px_before": _whole(before), "val_epe_px_after": _whole(after),
                   "config": config.to_dict()}  # fmt: skip
        (out_dir / SUMMARY_NAME).write_text(json.dumps(summary, indent=2) + "\n")
        if (out_dir / METRICS_NAME).is_file():  # none after --max-steps 0 (a probe only)
            plot_loss_curve(out_dir / METRICS_NAME, out_dir / "loss_curve.png")
        whole = f"{_px(_whole(before))} -> {_px(_whole(after))}"
        band = f"{_px(_band(before))} -> {_px(_band(after))}"
        print(f"trained {steps} steps in {seconds:.0f} s ({trainer.precision}); held-out "
              f"disparity EPE {whole}, in the band around the objects {band}; "
              f"wrote {out_dir}")  # fmt: skip
    if place.world_size > 1:
        dist.destroy_process_group()
    return 0


def joint_with_detection(config: TrainConfig) -> bool:
    """Whether a run trains the stereo network with a detector on it: where the detection
    losses can reach the disparity (and gradients.loss_gradient_norms measures how much)."""
    return not config.freeze_stereo and config.network.detection != "none"


def _whole(errors: dict[str, Any] | None) -> float | None:
    return None if errors is None else errors[WHOLE_EPE]


def _band(errors: dict[str, Any] | None) -> float | None:
    return None if errors is None else errors[BAND_EPE]


def _px(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f} px"
