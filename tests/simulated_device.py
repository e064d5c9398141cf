"""A simulated accelerator for the tests: tensors on device "sim" that hold real CPU values and
obey CUDA's device rules, so that a CPU-only machine catches the CUDA path's device bugs.

Why not PyTorch's fake tensors with a "cuda" device (torch._subclasses.fake_tensor): on this
CPU-only build they run forward ops, but backward aborts the process (autograd asks for a CUDA
device guard: "PyTorch is not linked with support for cuda devices"), `x.to("cuda")` raises the
same, and they hold no values, so nonzero, topk's indices, NMS and `.numpy()` cannot run. The
`meta` device has the same lack of values.

Here PyTorch's PrivateUse1 backend is registered from Python under the name "sim" (a device
guard and hooks: torch.utils.backend_registration), and a tensor on it is a wrapper subclass
(SimTensor) around an ordinary CPU tensor. Every aten op on it (and, inside simulated_device(),
every op, factories with device="sim" included) goes through simulate(), which

- refuses what CUDA refuses: an op mixing a "sim" tensor with a CPU tensor of one or more
  dimensions (a 0-dimensional CPU tensor is a scalar, which CUDA accepts), except the copies
  that move data (to, copy_) and CUDA's one exception, a "sim" tensor indexed by CPU indices;
  the error names the op, as CUDA's "Expected all tensors to be on the same device" does;
- runs the op on the CPU values and wraps the results on "sim" when any input (or the device
  argument) was;
- counts host syncs (item, float(), bool(): aten._local_scalar_dense) and copies to the host
  (.cpu()), which on a GPU wait for the device.

`.numpy()` of a SimTensor raises, as it does for a CUDA tensor; `.cpu().numpy()` works. Results
are the CPU's to the bit, so a test can compare a run on "sim" with one on the CPU exactly.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten, tree_map
from torch.utils.backend_registration import _setup_privateuseone_for_python_backend

SIM_NAME = "sim"
CPU = torch.device("cpu")
aten = torch.ops.aten

#: Ops that move data between devices: a mix of devices is what they are for.
_COPIES = {aten._to_copy.default, aten.copy_.default, aten._copy_from.default}
#: Indexing ops, whose CPU indices CUDA accepts on a device tensor (never the other way round).
_INDEXING = {
    aten.index.Tensor,
    aten.index_put.default,
    aten.index_put_.default,
    aten._index_put_impl_.default,
}
#: The op every host sync of a scalar goes through (item, float, int, bool, tolist).
_HOST_SYNC = aten._local_scalar_dense.default


class DeviceMismatchError(RuntimeError):
    """An op mixed a simulated-device tensor with a CPU one where CUDA would refuse it."""


class SimTensor(torch.Tensor):
    """A tensor on device "sim": a wrapper around a CPU tensor `value` of the same metadata."""

    value: torch.Tensor

    @staticmethod
    def __new__(cls, value: torch.Tensor) -> SimTensor:
        wrapper = torch.Tensor._make_wrapper_subclass(
            cls, value.size(), strides=value.stride(), storage_offset=value.storage_offset(),
            dtype=value.dtype, device=SIM, requires_grad=value.requires_grad,
        )  # fmt: skip
        wrapper.value = value
        return wrapper

    def __repr__(self, *, tensor_contents: Any = None) -> str:
        return f"SimTensor({self.value!r})"

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN206
        return simulate(func, args, kwargs or {})


class _Counters:
    host_syncs = 0  # scalars read on the host (item, float, bool, tolist)
    to_host = 0  # tensors copied from the device to the host (.cpu(), .to("cpu"))


COUNTERS = _Counters()


def _is_sim_device(device: Any) -> bool:
    return device is not None and torch.device(device).type == SIM_NAME


def _devices(values: Any) -> tuple[bool, bool]:
    """(any SimTensor, any CPU tensor of >= 1 dimension) among the tensors of values."""
    flat, _ = tree_flatten(values)
    tensors = [v for v in flat if isinstance(v, torch.Tensor)]
    on_sim = any(isinstance(t, SimTensor) for t in tensors)
    on_cpu = any(not isinstance(t, SimTensor) and t.dim() > 0 for t in tensors)
    return on_sim, on_cpu


def _check(func: Any, args: tuple, kwargs: dict) -> bool:
    """DeviceMismatchError where CUDA would refuse func's arguments; -> whether any is on sim."""
    on_sim, on_cpu = _devices((args, kwargs))
    if func in _COPIES or not (on_sim and on_cpu):
        return on_sim
    if func in _INDEXING and isinstance(args[0], SimTensor):
        values = _devices((args[2:], kwargs))  # the indices (args[1]) may be on the CPU
        if not values[1]:
            return on_sim
    raise DeviceMismatchError(
        f"{func}: Expected all tensors to be on the same device, but found at least two "
        f"devices, {SIM} and cpu (a CPU tensor mixed with device tensors)"
    )


def _unwrap(value: Any) -> Any:
    return value.value if isinstance(value, SimTensor) else value


def simulate(func: Any, args: tuple, kwargs: dict) -> Any:
    """Run one aten op with the simulated device's rules (module docstring)."""
    on_sim = _check(func, args, kwargs)
    kwargs = dict(kwargs)
    if "device" in kwargs and kwargs["device"] is not None:
        on_sim = _is_sim_device(kwargs["device"])
        kwargs["device"] = CPU
    if func in (aten.copy_.default, aten._copy_from.default):
        on_sim = isinstance(args[0 if func is aten.copy_.default else 1], SimTensor)
    if func is _HOST_SYNC and on_sim:
        COUNTERS.host_syncs += 1
    if func is aten._to_copy.default and isinstance(args[0], SimTensor) and not on_sim:
        COUNTERS.to_host += 1
    result = func(*tree_map(_unwrap, args), **tree_map(_unwrap, kwargs))
    if not on_sim:
        return result
    return tree_map(lambda v: SimTensor(v) if isinstance(v, torch.Tensor) else v, result)


class _SimulatedDeviceMode(TorchDispatchMode):
    """Routes every op (factories included) through simulate()."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN206
        return simulate(func, args, kwargs or {})


class _SimModule:
    """torch.sim: what autocast and device queries ask of a backend (bfloat16 autocast, as on
    CUDA)."""

    @staticmethod
    def is_available() -> bool:
        return True

    @staticmethod
    def device_count() -> int:
        return 1

    @staticmethod
    def current_device() -> int:
        return 0

    @staticmethod
    def get_amp_supported_dtype() -> list[torch.dtype]:
        return [torch.bfloat16, torch.float16]

    @staticmethod
    def _is_in_bad_fork() -> bool:
        return False

    @staticmethod
    def manual_seed_all(seed: int) -> None:
        """No generator of its own: random ops run on the CPU's."""


def _register_backend() -> None:
    """PrivateUse1 as "sim" (once a process, at import), with the two kernels that torch.tensor(...,
    device="sim") and friends reach below the dispatch mode: an empty tensor and a copy into it."""
    if torch._C._get_privateuse1_backend_name() == SIM_NAME:
        return
    _setup_privateuseone_for_python_backend(SIM_NAME, backend_module=_SimModule())
    library = torch.library.Library("aten", "IMPL")
    _register_backend.library = library  # kept alive: the registrations live with it

    def empty_strided(size, stride, dtype=None, layout=None, device=None, pin_memory=None):  # noqa: ANN001, ANN202
        return SimTensor(torch.empty_strided(size, stride, dtype=dtype))

    def empty(size, dtype=None, layout=None, device=None, pin_memory=None, memory_format=None):  # noqa: ANN001, ANN202
        return SimTensor(torch.empty(size, dtype=dtype))

    def copy_from(source, destination, non_blocking=False):  # noqa: ANN001, ANN202
        destination.value.copy_(_unwrap(source))
        return destination

    library.impl("empty_strided", empty_strided, "PrivateUse1")
    library.impl("_copy_from", copy_from, "PrivateUse1")
    library.impl("empty.memory_format", empty, "PrivateUse1")


_register_backend()
SIM = torch.device(SIM_NAME, 0)


@contextlib.contextmanager
def simulated_device() -> Iterator[torch.device]:
    """Inside: "sim" tensors behave as CUDA ones would (module docstring); yields the device."""
    with _SimulatedDeviceMode():
        yield SIM


def on_sim(value: Any) -> bool:
    """Whether a tensor lives on the simulated device."""
    return isinstance(value, SimTensor)
