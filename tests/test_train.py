"""The training loop: checkpoint resume is exact, a run's outputs, a frozen stereo network (DDP:
tests/test_device.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from model.config import TINY, with_overrides
from model.data.collate import collate
from model.training.gradients import _cosine, _summed
from model.training.train import METRICS_NAME, Distributed, Trainer, main

#: Small crops and no DataLoader workers keep each step to a fraction of a second on a CPU.
FAST = ["crop_height=64", "crop_width=128", "num_workers=0", "batch_size=1", "val_frames=1",
        "device=cpu"]  # fmt: skip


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
    # --max-steps 0 from a checkpoint: the gradient probe of its weights alone, no training.
    probe = tmp_path / "probe"
    init = ["--init", str(run / "checkpoint.pt"), "--max-steps", "0"]
    assert main(["--shards", str(shards), "--out", str(probe), *init, *FAST]) == 0
    summary = json.loads((probe / "summary.json").read_text())
    assert summary["steps"] == 0 and not (probe / "loss_curve.png").exists()
    cosines = summary["gradients_at_start"]["cosine_disp_detection"]
    assert all(-1 <= cosines[part] <= 1 for part in ("volume", "features")), cosines
    probed = torch.load(probe / "checkpoint.pt", weights_only=True)["model"]
    trained = torch.load(run / "checkpoint.pt", weights_only=True)["model"]
    changed = [name for name in trained if not torch.equal(probed[name], trained[name])]
    assert not changed, changed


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


def test_the_gradient_cosine_takes_a_set_of_gradients_as_one_vector() -> None:
    """gradients._cosine over parameter lists with absent gradients (a head's unused branch):
    the same direction 1, reversed -1, across 0, and NaN where one side sends nothing."""
    first = [torch.tensor([1.0, 0.0]), None, torch.tensor([[2.0]])]
    assert _cosine(first, [2 * first[0], None, 2 * first[2]]) == pytest.approx(1.0)
    assert _cosine(first, [-first[0], None, -first[2]]) == pytest.approx(-1.0)
    # A part only one side has counts in that side's norm: -5 / (sqrt(5) sqrt(5 + 3)).
    assert _cosine(first, [-first[0], torch.ones(3), -first[2]]) == pytest.approx(-5 / 40**0.5)
    assert _cosine(first, [torch.tensor([0.0, 5.0]), None, None]) == pytest.approx(0.0)
    assert torch.isnan(torch.tensor(_cosine(first, [None, None, None])))
    summed = _summed(first, [torch.ones(2), None, None])
    assert torch.equal(summed[0], torch.tensor([2.0, 1.0])) and summed[1] is None
    assert torch.equal(summed[2], first[2])
