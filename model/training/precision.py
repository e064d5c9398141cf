"""Which arithmetic the network runs in: bfloat16 autocast where it is known to pay.

Measured on this project's 2-core AMD EPYC (it has native bfloat16, avx512_bf16), the tiny preset
on the recipe's frames (docs/training.md, "Precision"): a training step under CPU bfloat16
autocast is 3-5x slower than in float32 (PyTorch's bfloat16 3D convolution backward), while the
stereo forward pass alone, prediction's, is 4.7x faster. On the recipe's 80 val
frames (docs/training.md, "Precision") bfloat16 prediction took 156 s against 387 s and kept
the depth (EPE 1.02 against 1.01 px, RMSE 4.921 m both) but not the boxes (Car AP40 @0.5 BEV
34.4 against 38.3, @0.7 2D 37.0 against 49.2), so "auto" is bfloat16 on CUDA only, for both;
`prediction_precision=bfloat16` asks for the CPU's fast forward (model.network.device.autocast),
which the ablation uses where the CPU has it natively (native_bfloat16): its rows are compared
with each other, at one precision.
"""

from __future__ import annotations

from pathlib import Path

import torch

BFLOAT16, FLOAT32 = "bfloat16", "float32"


def resolve_precision(setting: str, device: torch.device) -> str:
    """TrainConfig.precision or prediction_precision -> "bfloat16" or "float32" on a device
    ("auto": bfloat16 on CUDA only)."""
    if setting != "auto":
        return setting
    return BFLOAT16 if device.type == "cuda" else FLOAT32


#: /proc/cpuinfo flags of CPUs that compute bfloat16 natively (AVX512-BF16, AMX).
NATIVE_BFLOAT16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})
CPUINFO = Path("/proc/cpuinfo")


def native_bfloat16(device: torch.device, cpuinfo: Path = CPUINFO) -> bool:
    """Whether device computes bfloat16 natively: CUDA, or a CPU whose flags (cpuinfo, Linux)
    name NATIVE_BFLOAT16_FLAGS; False where the file is not there."""
    if device.type == "cuda":
        return True
    if device.type != "cpu" or not cpuinfo.is_file():
        return False
    flags = {flag for line in cpuinfo.read_text().splitlines() if line.startswith("flags")
             for flag in line.split(":", 1)[1].split()}  # fmt: skip
    return bool(flags & NATIVE_BFLOAT16_FLAGS)
