"""Which arithmetic the network runs in: bfloat16 autocast where it is known to pay.

Measured on this project's 2-core AMD EPYC (it has native bfloat16, avx512_bf16), the tiny preset
on the recipe's frames (docs/training.md, "Precision"): a training step under CPU bfloat16
autocast is 3-5x slower than in float32 (PyTorch's bfloat16 3D convolution backward), while the
stereo forward pass alone, prediction's, is 4.7x faster. Whether bfloat16 holds prediction's
accuracy on the recipe has not been measured yet, so "auto" is bfloat16 on CUDA only, for both;
`prediction_precision=bfloat16` asks for the CPU's fast forward (model.network.device.autocast).
"""

from __future__ import annotations

import torch

BFLOAT16, FLOAT32 = "bfloat16", "float32"


def resolve_precision(setting: str, device: torch.device) -> str:
    """TrainConfig.precision or prediction_precision -> "bfloat16" or "float32" on a device
    ("auto": bfloat16 on CUDA only)."""
    if setting != "auto":
        return setting
    return BFLOAT16 if device.type == "cuda" else FLOAT32
