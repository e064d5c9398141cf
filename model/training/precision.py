"""Which arithmetic the network runs in: bfloat16 autocast where it is faster and holds accuracy.

Measured on this project's 2-core AMD EPYC (avx512_bf16), the tiny preset on the recipe's frames
(docs/training.md, "Precision"): a training step under CPU bfloat16 autocast is slower than in
float32 (PyTorch's bfloat16 3D convolution backward), while the forward pass alone, prediction's,
is several times faster. So "auto" trains in bfloat16 on CUDA only, and predicts in bfloat16 on
CUDA and on CPUs with native bfloat16 (x86's avx512_bf16 or AMX; elsewhere it is emulated and
slower than float32), which the CPU's flags (Linux /proc/cpuinfo) tell.
"""

from __future__ import annotations

from pathlib import Path

import torch

#: CPU flags (Linux /proc/cpuinfo) of native bfloat16 arithmetic.
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")
CPUINFO = Path("/proc/cpuinfo")
BFLOAT16, FLOAT32 = "bfloat16", "float32"


def cpu_has_native_bf16(cpuinfo: Path = CPUINFO) -> bool:
    """Whether the CPU lists a native bfloat16 instruction set (False where it cannot be read)."""
    try:
        flags = set(cpuinfo.read_text().split())
    except OSError:
        return False
    return any(flag in flags for flag in NATIVE_BF16_FLAGS)


def training_precision(setting: str, device: torch.device) -> str:
    """TrainConfig.precision -> the training step's "bfloat16" or "float32" ("auto": bfloat16
    on CUDA only)."""
    if setting != "auto":
        return setting
    return BFLOAT16 if device.type == "cuda" else FLOAT32


def prediction_precision(setting: str, device: torch.device) -> str:
    """TrainConfig.prediction_precision -> prediction's "bfloat16" or "float32" ("auto":
    bfloat16 on CUDA and on CPUs with native bfloat16)."""
    if setting != "auto":
        return setting
    native = device.type == "cuda" or (device.type == "cpu" and cpu_has_native_bf16())
    return BFLOAT16 if native else FLOAT32


def autocast(device: torch.device, precision: str) -> torch.autocast:
    """The autocast context of a resolved precision on a device."""
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16,
                          enabled=precision == BFLOAT16)  # fmt: skip
