"""Where the model runs: the one `device` setting (TrainConfig.device for training, the
`--device` flag of model.flags for every command) and what running there implies.

- "auto" (the default): the process's GPU (cuda:LOCAL_RANK under torchrun) when CUDA is
  available, else the CPU; "cpu"; "cuda" (cuda:LOCAL_RANK) or "cuda:N". Asking for CUDA where
  there is none is one clear error, not a run that silently trains on the CPU.
- Mixed precision: bf16 autocast on CUDA by default (autocast(); model.training.precision says
  where else: prediction on CPUs with native bf16); the parts whose precision sets the
  accuracy (disparity regression, proposals, RoI coordinates, the heads' output layers, losses)
  compute in float32 inside it (float32()).
- cuDNN picks its fastest convolution algorithms for the shapes it sees (cudnn.benchmark), on
  CUDA only: crops of one size in training, a few image sizes in prediction.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from model.config import AUTO_DEVICE, check_device_setting

#: The autocast dtype on CUDA: bf16 keeps float32's range, so no loss scaling is needed.
AUTOCAST_DTYPE = torch.bfloat16


class DeviceError(ValueError):
    """A device setting that names a device this machine lacks."""


def resolve_device(setting: str, local_rank: int = 0) -> torch.device:
    """A device setting (module docstring) -> the torch.device of this process (rank)."""
    check_device_setting(setting)
    if setting == AUTO_DEVICE:
        setting = "cuda" if torch.cuda.is_available() else "cpu"
    if setting == "cpu":
        return torch.device("cpu")
    index = int(setting.partition(":")[2] or local_rank)
    if not torch.cuda.is_available():
        raise DeviceError(f"device {setting!r}: CUDA is not available on this machine")
    if index >= torch.cuda.device_count():
        raise DeviceError(
            f"device cuda:{index}: this machine has {torch.cuda.device_count()} GPU(s)"
        )
    return torch.device("cuda", index)


def prepare(device: torch.device) -> None:
    """Make device the process's current one and let cuDNN tune for it (CUDA only)."""
    if device.type == "cuda":
        torch.cuda.set_device(device)
        torch.backends.cudnn.benchmark = True


def autocast(
    device: torch.device, precision: str | None = None
) -> contextlib.AbstractContextManager:
    """bf16 autocast where precision (model.training.precision's resolved "bfloat16" or
    "float32") says so; without one, on CUDA only. Elsewhere nothing (full float32)."""
    enabled = device.type == "cuda" if precision is None else precision == "bfloat16"
    if not enabled or device.type not in ("cpu", "cuda"):
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=AUTOCAST_DTYPE)


@contextlib.contextmanager
def float32(tensor: torch.Tensor) -> Iterator[None]:
    """Inside: autocast off for tensor's device, so that ops compute in their inputs' dtype (cast
    them with .float()). Nothing to switch off where autocast is not on."""
    kind = tensor.device.type
    if kind in ("cpu", "cuda") and torch.is_autocast_enabled(kind):
        with torch.autocast(device_type=kind, enabled=False):
            yield
    else:
        yield
