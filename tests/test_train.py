"""The training loop: checkpoint resume is exact, two-process DDP stays in step, a run's outputs."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from model.config import TINY, with_overrides
from model.data.collate import collate
from model.training.train import METRICS_NAME, Distributed, Trainer, init_distributed, main

#: Small crops and no DataLoader workers keep each step to a fraction of a second on a CPU.
FAST = ["crop_height=64", "crop_width=128", "num_workers=0", "batch_size=1", "val_frames=1"]


@pytest.fixture(scope="module")
def shards(synthetic_shards: Path) -> Path:
    return synthetic_shards


def _losses(run: Path) -> dict[int, float]:
    lines = (run / METRICS_NAME).read_text().splitlines()
    return {r["step"]: r["loss_total"] for r in map(json.loads, lines)}


def test_resumed_checkpoint_reproduces_the_next_step(shards: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    config = with_overrides(TINY, [*FAST, "checkpoint_every=2"])
    straight = Trainer(config, shards, tmp_path / "straight", Distributed())
    (tmp_path / "straight").mkdir()
    straight.fit(max_steps=2, progress=False)  # checkpoint at step 2
    (tmp_path / "resumed").mkdir()
    (tmp_path / "resumed" / "checkpoint.pt").write_bytes(
        (tmp_path / "straight" / "checkpoint.pt").read_bytes()
    )
    straight.fit(max_steps=4, progress=False)
    resumed = Trainer(config, shards, tmp_path / "resumed", Distributed())
    resumed.resume()
    assert (resumed.step, resumed.step_in_epoch) == (2, 2)
    resumed.fit(max_steps=4, progress=False)
    expected, got = _losses(tmp_path / "straight"), _losses(tmp_path / "resumed")
    assert sorted(got) == [3, 4]
    assert got[3] == pytest.approx(expected[3], rel=1e-6)
    assert got[4] == pytest.approx(expected[4], rel=1e-6)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _ddp_worker(rank: int, shards: str, out: str, port: int) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE="2", LOCAL_RANK=str(rank))  # fmt: skip
    torch.set_num_threads(1)
    place = init_distributed()
    config = with_overrides(TINY, FAST)
    trainer = Trainer(config, Path(shards), Path(out), place)
    trainer.dataset.set_epoch(0)
    trainer.train_step(collate([next(iter(trainer.dataset))]))
    # Parameters, not buffers: BatchNorm running statistics are each rank's own until the next
    # forward, where DDP broadcasts rank 0's.
    parameters = {name: p.detach() for name, p in trainer.network.named_parameters()}
    torch.save(parameters, Path(out) / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_two_process_ddp_keeps_parameters_identical(shards: Path, tmp_path: Path) -> None:
    mp.spawn(_ddp_worker, args=(str(shards), str(tmp_path), _free_port()), nprocs=2)
    first = torch.load(tmp_path / "rank0.pt", weights_only=True)
    second = torch.load(tmp_path / "rank1.pt", weights_only=True)
    initial = Trainer(with_overrides(TINY, FAST), shards, tmp_path, Distributed()).network
    moved = 0
    for name, value in first.items():
        torch.testing.assert_close(value, second[name], rtol=0, atol=0)
        moved += int(not torch.equal(value, dict(initial.named_parameters())[name].detach()))
    assert moved > 0  # the step changed parameters, identically on both ranks


def test_a_short_run_writes_its_outputs(shards: Path, tmp_path: Path) -> None:
    torch.set_num_threads(2)
    run = tmp_path / "run"
    args = ["--shards", str(shards), "--out", str(run), "--max-steps", "3", *FAST]
    assert main(args) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["val_epe_px_after"] > 0
    assert sorted(_losses(run)) == [1, 2, 3]
    assert (run / "loss_curve.png").stat().st_size > 5_000
    payload = torch.load(run / "checkpoint.pt", weights_only=True)
    assert payload["step"] == 3 and set(payload) >= {"model", "optimizer", "scheduler", "rng"}
    assert main([*args[: -len(FAST)], "--resume", "--max-steps", "4", *FAST]) == 0
    assert sorted(_losses(run)) == [1, 2, 3, 4]


def test_frozen_stereo_network_stays_fixed_while_the_heads_train(
    shards: Path, tmp_path: Path
) -> None:
    torch.set_num_threads(1)
    config = with_overrides(TINY, [*FAST, "freeze_stereo=true"])
    trainer = Trainer(config, shards, tmp_path, Distributed())
    network = trainer.network
    before = {name: t.detach().clone() for name, t in network.state_dict().items()}
    trainer.dataset.set_epoch(0)
    losses = trainer.train_step(collate([next(iter(trainer.dataset))]))
    assert losses["rpn_class"] > 0
    after = network.state_dict()
    stereo = [n for n in before if n.split(".")[0] in ("features", "regularization")]
    heads = [n for n in before if n.split(".")[0] in ("rpn", "header")]
    # Weights and batch-norm running statistics alike: the stereo part ran in eval mode.
    assert stereo and all(torch.equal(before[n], after[n]) for n in stereo)
    assert any(not torch.equal(before[n], after[n]) for n in heads)
    assert network.training and not network.features.training
    # Adam holds the heads only.
    trained = {id(p) for group in trainer.optimizer.param_groups for p in group["params"]}
    assert trained == {id(p) for n, p in network.named_parameters() if n.split(".")[0] in
                       ("rpn", "header")}  # fmt: skip
