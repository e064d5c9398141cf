"""The CUDA path without a GPU: the training step, proposals, RoI sampling, losses, prediction and
diagnosis on a simulated accelerator (tests/simulated_device.py: real values, CUDA's device
rules, so a CPU tensor mixed in fails), DDP with a car-less rank, a resume on fewer ranks, and
the float32 islands under bf16 autocast."""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from torch.utils.data import DataLoader, IterableDataset

from model.config import TINY, with_overrides
from model.data.batch import NEGATIVE, POSITIVE
from model.data.collate import collate
from model.network.device import DeviceError, resolve_device
from model.network.roi_sampling import sample_image_rois
from model.network.rpn import nms, nms_by_matrix
from model.training.checkpoint import rng_state, saved_cuda_state, set_rng_state
from model.training.train import Distributed, Trainer, init_distributed
from pipeline.io.shards import list_shards
from tests.simulated_device import COUNTERS, DeviceMismatchError, on_sim, simulated_device

#: Small crops and no DataLoader workers keep each step to a fraction of a second on a CPU.
FAST = ["crop_height=64", "crop_width=128", "num_workers=0", "batch_size=1", "val_frames=1",
        "device=cpu"]  # fmt: skip
#: The DDP test: steps, processes, and how long they may take before the test calls it a hang.
DDP_STEPS, DDP_RANKS, DDP_TIMEOUT_S = 8, 2, 240
#: The rank whose crops hold no car.
CARLESS_RANK = 1
#: At most this many host syncs and copies to the host in a training step (one image a batch
#: here): before issue 27, 10 syncs (a float() a loss) and 8 copies.
HOST_SYNCS_A_STEP, COPIES_A_STEP, COPIES_AN_IMAGE = 2, 2, 2


def without_cars(sample: dict[str, Any]) -> dict[str, Any]:
    """A sample of data.samples as a crop that holds no car: no header target, no positive
    anchor (the positives become negatives), what a random crop of an empty road gives."""
    out = dict(sample)
    out["objects_valid"] = np.zeros_like(sample["objects_valid"])
    labels = sample["anchor_labels"].copy()
    labels[labels == POSITIVE] = NEGATIVE
    out["anchor_labels"] = labels
    out["anchor_pos_index"] = sample["anchor_pos_index"][:0]
    out["anchor_pos_delta"] = sample["anchor_pos_delta"][:0]
    return out


def _trainer(config, shards: Path, out: Path, device: torch.device) -> Trainer:  # noqa: ANN001
    """A single-process Trainer whose network and optimizer live on device."""
    return Trainer(config, shards, out, Distributed(), device)


def _first_sample(trainer: Trainer, cars: bool = False) -> dict[str, Any]:
    """The first training crop of epoch 0 (with cars: the first that holds a header target and a
    positive anchor)."""
    trainer.dataset.set_epoch(0)
    for sample in trainer.dataset:
        if not cars or (sample["objects_valid"].any() and len(sample["anchor_pos_index"])):
            return sample
    raise AssertionError("no training crop holds a car")


@pytest.mark.parametrize(
    "cars",
    [True, False],
    ids=["crop-with-cars", "crop-without-cars"],
)
def test_training_step_on_a_device_matches_the_cpu(
    synthetic_shards: Path, tmp_path: Path, cars: bool
) -> None:
    torch.set_num_threads(1)
    # Crops around a random target: most hold a car.
    config = with_overrides(TINY, [*FAST, "object_crop_fraction=1.0"])
    cpu = _trainer(config, synthetic_shards, tmp_path, torch.device("cpu"))
    sample = _first_sample(cpu, cars=True)
    sample = sample if cars else without_cars(sample)
    torch.manual_seed(1)
    expected = cpu.train_step(collate([sample]))
    with simulated_device() as device:
        trainer = _trainer(config, synthetic_shards, tmp_path, device)
        torch.manual_seed(1)
        syncs, copies = COUNTERS.host_syncs, COUNTERS.to_host
        batch = collate([sample])
        losses = trainer.train_step(batch)
        # What waits for the GPU in a step: the header's positive count; the projections and
        # the losses copied to the host once each, an image's top anchors and NMS matrix once.
        assert COUNTERS.host_syncs - syncs <= HOST_SYNCS_A_STEP
        images = len(batch["frame_id"])
        assert COUNTERS.to_host - copies <= COPIES_A_STEP + COPIES_AN_IMAGE * images
        assert all(on_sim(p) for p in trainer.network.parameters())
        moved = [p for p in trainer.network.parameters() if p.grad is not None]
        assert moved and all(on_sim(p.grad) for p in moved)
    # The simulated device runs the CPU's kernels on the CPU's generator: the same numbers.
    assert losses == pytest.approx(expected, rel=1e-5, abs=1e-7)
    assert (losses["rpn_box"] > 0) == cars


def test_roi_sampling_of_a_crop_without_targets_on_a_device() -> None:
    config = TINY.network
    proposals = torch.tensor(
        [[10.0, 10.0, 8.0, 40.0, 30.0, 12.0], [50.0, 5.0, 4.0, 70.0, 25.0, 8.0]]
    )
    with simulated_device() as device:
        sampled = sample_image_rois(proposals.to(device), torch.zeros(0, 6, device=device),
                                    config, min_extent=4.0)  # fmt: skip
        assert on_sim(sampled.boxes) and on_sim(sampled.assigned)
        assert sampled.assigned.cpu().tolist() == [-1, -1]


def test_the_simulated_device_refuses_what_cuda_refuses() -> None:
    """The simulator's own rules: a test of the tests."""
    with simulated_device() as device:
        on_device = torch.arange(4, device=device)
        with pytest.raises(DeviceMismatchError):
            torch.zeros(4)[on_device]  # CUDA indices into a CPU tensor
        with pytest.raises(DeviceMismatchError):
            on_device + torch.ones(4, dtype=torch.int64)
        with pytest.raises(RuntimeError, match="numpy"):
            on_device.numpy()
        assert on_sim(on_device[torch.tensor([1, 2])])  # CPU indices: CUDA copies them over
        assert on_sim(on_device + torch.tensor(1))  # a CPU scalar is fine
        before = COUNTERS.host_syncs
        assert float(on_device.sum()) == 6.0
        assert COUNTERS.host_syncs == before + 1
        assert on_device.cpu().numpy().tolist() == [0, 1, 2, 3]


def test_a_car_less_batch_gives_every_trained_parameter_a_gradient(
    synthetic_shards: Path, tmp_path: Path
) -> None:
    """What DDP needs of a rank whose crop holds no car (no positive anchor, no header target):
    every parameter that trains is on the loss's graph, or the other ranks wait for its
    gradient forever."""
    torch.set_num_threads(1)
    trainer = _trainer(with_overrides(TINY, FAST), synthetic_shards, tmp_path, torch.device("cpu"))
    trainer.train_step(collate([without_cars(_first_sample(trainer))]))
    missing = [
        n for n, p in trainer.network.named_parameters() if p.requires_grad and p.grad is None
    ]
    assert not missing


# ---------------------------------------------------------------------------------------- DDP
class _CarlessCrops(IterableDataset):
    """A rank's ShardDataset with every crop made car-less (without_cars)."""

    def __init__(self, dataset) -> None:  # noqa: ANN001
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self):  # noqa: ANN204
        return (without_cars(sample) for sample in self.dataset)


def _ddp_worker(rank: int, shards: str, out: str, port: int) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(DDP_RANKS), LOCAL_RANK=str(rank))  # fmt: skip
    torch.set_num_threads(1)
    config = with_overrides(TINY, [*FAST, "checkpoint_every=1000"])
    place = init_distributed(config.device)
    trainer = Trainer(config, Path(shards), Path(out), place)
    if rank == CARLESS_RANK:
        trainer.loader = DataLoader(
            _CarlessCrops(trainer.dataset), batch_size=1, collate_fn=collate
        )
    steps = trainer.fit(max_steps=DDP_STEPS, progress=False)
    # Every rank may read the run's checkpoint once fit returns (the schedule copies it).
    saved = torch.load(Path(out) / "checkpoint.pt", weights_only=True)["step"]
    parameters = {name: p.detach() for name, p in trainer.network.named_parameters()}
    torch.save({"steps": steps, "saved_step": saved, "parameters": parameters},
               Path(out) / f"rank{rank}.pt")  # fmt: skip
    torch.distributed.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _spawn_with_timeout(args: tuple, timeout_s: float) -> None:
    """mp.spawn of _ddp_worker on DDP_RANKS processes; the test fails (processes killed) when they
    have not finished within timeout_s: a hang fails, it does not block CI."""
    context = mp.spawn(_ddp_worker, args=args, nprocs=DDP_RANKS, join=False)
    deadline = time.monotonic() + timeout_s
    while not context.join(timeout=max(deadline - time.monotonic(), 0.1)):
        if time.monotonic() > deadline:
            for process in context.processes:
                process.kill()
            pytest.fail(f"DDP run did not finish in {timeout_s} s: a rank hangs")


def test_ddp_with_a_car_less_rank_trains_and_resumes_on_fewer_ranks(
    synthetic_shards: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    _spawn_with_timeout((str(synthetic_shards), str(run), _free_port()), DDP_TIMEOUT_S)
    ranks = [torch.load(run / f"rank{r}.pt", weights_only=True) for r in range(DDP_RANKS)]
    assert [r["steps"] for r in ranks] == [DDP_STEPS] * DDP_RANKS
    assert [r["saved_step"] for r in ranks] == [DDP_STEPS] * DDP_RANKS
    initial = dict(Trainer(with_overrides(TINY, FAST), synthetic_shards, tmp_path,
                           Distributed()).network.named_parameters())  # fmt: skip
    moved = 0
    for name, value in ranks[0]["parameters"].items():
        torch.testing.assert_close(value, ranks[1]["parameters"][name], rtol=0, atol=0)
        moved += int(not torch.equal(value, initial[name].detach()))
    assert moved > 0  # the steps changed parameters, identically on both ranks
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics] == list(range(1, DDP_STEPS + 1))
    # Resume the two-rank run on one process: it continues from its last step, same weights.
    torch.set_num_threads(1)
    config = with_overrides(TINY, [*FAST, "checkpoint_every=1000"])
    resumed = Trainer(config, synthetic_shards, run, Distributed())
    resumed.resume()
    assert resumed.step == DDP_STEPS
    for name, value in resumed.network.named_parameters():
        torch.testing.assert_close(value.detach(), ranks[0]["parameters"][name], rtol=0, atol=0)
    assert resumed.fit(max_steps=DDP_STEPS + 2, progress=False) == DDP_STEPS + 2
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics] == list(range(1, DDP_STEPS + 3))
    assert all(np.isfinite(m["loss_total"]) for m in metrics)


# ------------------------------------------------------------------------------- prediction
#: Prediction settings that keep a whole frame's cost down: fewer proposals, no footprint fit
#: (host-side numpy of the detections, whatever the device).
LEAN = ["network.test_pre_nms_proposals=1000", "network.test_proposals=64",
        "network.footprint_from_disparity=false"]  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(small_synthetic_shards: Path, tmp_path_factory) -> Path:
    """A two-step training run's checkpoint on the small synthetic set (the detector on)."""
    torch.set_num_threads(2)
    out = tmp_path_factory.mktemp("device_run")
    config = with_overrides(TINY, [*FAST, "crop_height=32", "crop_width=64"])
    trainer = Trainer(config, small_synthetic_shards, out, Distributed())
    trainer.fit(max_steps=2, progress=False)
    return out / "checkpoint.pt"


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip


def test_prediction_on_a_device_writes_the_cpu_files(
    checkpoint: Path, small_synthetic_shards: Path, tmp_path: Path
) -> None:
    from model.prediction.predict import predict

    files = list_shards(small_synthetic_shards, ["val"])[:1]
    predict(checkpoint, files, tmp_path / "cpu", LEAN, device=torch.device("cpu"))
    with simulated_device() as device:
        predict(checkpoint, files, tmp_path / "sim", LEAN, device=device)
    expected, got = _files(tmp_path / "cpu"), _files(tmp_path / "sim")
    assert sorted(got) == sorted(expected) and any(k.startswith("data/") for k in got)
    assert got == expected
    assert any(text.strip() for k, text in got.items() if k.startswith("data/"))  # boxes written


def test_diagnosis_on_a_device_matches_the_cpu(
    checkpoint: Path, small_synthetic_shards: Path
) -> None:
    from model.evaluation.diagnose import diagnose

    files = list_shards(small_synthetic_shards, ["val"])[:1]
    expected = diagnose(checkpoint, files, LEAN, max_frames=1, device=torch.device("cpu"))
    with simulated_device() as device:
        got = diagnose(checkpoint, files, LEAN, max_frames=1, device=device)
    assert got == expected and got["frames"] == 1
    assert got["proposal_recall"]["all"]["objects"] > 0  # the oracle passes ran too


# ------------------------------------------------------------------------------------- bf16
def test_float32_islands_under_bf16_autocast(synthetic_shards: Path, tmp_path: Path) -> None:
    """Under bf16 autocast (CPU autocast here, the same policy as CUDA's for convolutions and
    linear layers): the aggregated costs' running sum, the RPN's output convolutions and the
    header's last layers compute in float32."""
    torch.set_num_threads(1)
    trainer = Trainer(with_overrides(TINY, FAST), synthetic_shards, tmp_path, Distributed())
    network = trainer.network
    dtypes: dict[str, torch.dtype] = {}

    def record(name: str):  # noqa: ANN202
        def hook(module, inputs, output) -> None:  # noqa: ANN001
            dtypes[name] = output.dtype

        return hook

    hooks = [network.rpn.objectness.register_forward_hook(record("rpn_objectness")),
             network.rpn.deltas.register_forward_hook(record("rpn_deltas")),
             network.header.body[-1].register_forward_hook(record("header_last")),
             network.header.yaw[-1].register_forward_hook(record("yaw_last"))]  # fmt: skip
    volume = torch.randn(1, 2 * TINY.network.feature_channels, 4, 4, 4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        network.eval()  # batch norm of a 4 x 4 x 4 volume: running statistics
        _, costs = network.regularization(volume)
        network.train()
        network(collate([_first_sample(trainer)]))
    for hook in hooks:
        hook.remove()
    assert all(cost.dtype == torch.float32 for cost in costs)
    assert dtypes == dict.fromkeys(dtypes, torch.float32) and len(dtypes) == len(hooks)


# --------------------------------------------------------------------- settings, parts, RNG
def test_the_device_setting() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    expected = torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    assert resolve_device("auto") == expected
    if not torch.cuda.is_available():
        with pytest.raises(DeviceError, match="CUDA is not available"):
            resolve_device("cuda:1")
    with pytest.raises(ValueError, match="device must be"):
        with_overrides(TINY, ["device=gpu"])


def test_asking_for_a_missing_gpu_is_one_clear_error(
    synthetic_shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from model.cli import main

    args = ["--ckpt", str(tmp_path / "none.pt"), "--shards", str(synthetic_shards)]
    # A GPU this machine lacks (none here; on a GPU machine, the 100th).
    assert main(["predict", *args, "--out", str(tmp_path / "p"), "--device", "cuda:99"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: device") and ("not available" in error or "GPU(s)" in error)
    with pytest.raises(SystemExit):
        main(["diagnose", *args, "--device", "gpu0"])  # argparse: not a device setting
    assert "device must be" in capsys.readouterr().err


def test_nms_by_matrix_keeps_the_greedy_boxes() -> None:
    generator = torch.Generator().manual_seed(0)
    low = torch.rand(600, 3, generator=generator) * torch.tensor([200.0, 60.0, 40.0])
    boxes = torch.cat([low, low + 4 + torch.rand(600, 3, generator=generator) * 30], dim=1)
    for threshold, keep in ((0.7, 100), (0.3, 600), (0.0, 5)):
        expected = nms(boxes, threshold, keep)
        assert torch.equal(nms_by_matrix(boxes, threshold, keep), expected)
    assert len(nms_by_matrix(boxes[:0], 0.7, 10)) == 0


def test_a_resume_on_fewer_gpus_than_saved_restores_the_first_ones_state() -> None:
    """Checkpoints from before this fix hold every GPU's generator state (a list); one takes its
    own GPU's, or the first one's when it saved fewer, never failing as set_rng_state_all did."""
    states = [torch.full((8,), n, dtype=torch.uint8) for n in range(2)]
    assert torch.equal(saved_cuda_state({"cuda": states}, 1), states[1])
    assert torch.equal(saved_cuda_state({"cuda": states}, 3), states[0])
    assert torch.equal(saved_cuda_state({"cuda": states[1]}, 0), states[1])
    assert saved_cuda_state({}, 0) is None
    state = rng_state(torch.device("cpu"))
    assert "cuda" not in state  # a CPU run saves no GPU state
    set_rng_state({**state, "cuda": states}, torch.device("cpu"))  # a GPU run's, on a CPU
