"""The loss curve of a training run, from its metrics.jsonl."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

LOSS_PARTS = ("total", "disp", "rpn", "header")
#: Steps averaged in the smoothed curve drawn over the raw one.
SMOOTHING_STEPS = 10


def plot_loss_curve(metrics_path: Path, out_path: Path) -> None:
    """Write a PNG of every loss part against the step (raw, and a running mean)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in metrics_path.read_text().splitlines()]
    steps = np.array([r["step"] for r in records])
    figure, axes = plt.subplots(figsize=(8, 4.5))
    for part in LOSS_PARTS:
        values = np.array([r.get(f"loss_{part}", np.nan) for r in records], dtype=np.float64)
        if not np.any(values > 0):
            continue
        (line,) = axes.plot(steps, values, alpha=0.3, linewidth=0.8)
        if len(values) >= SMOOTHING_STEPS:
            kernel = np.ones(SMOOTHING_STEPS) / SMOOTHING_STEPS
            smooth = np.convolve(values, kernel, mode="valid")
            axes.plot(steps[SMOOTHING_STEPS - 1 :], smooth, color=line.get_color(), label=part)
        else:
            line.set_label(part)
    axes.set(xlabel="step", ylabel="loss", yscale="log", title="Training loss")
    axes.legend()
    figure.tight_layout()
    figure.savefig(out_path, dpi=110)
    plt.close(figure)
