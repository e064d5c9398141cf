"""What each loss sends into the stereo network: the measurement behind the joint stage's claim.

The paper's point is that detection losses shape depth; they can only do so through gradients
that reach the cost volume V and the feature extractor. On a few batches, in training mode, this
measures the norm of each weighted loss term's gradient (L_disp, L_rpn, header_weight * L_header)
with respect to the detector's input volume (V, or the aggregated cost) and to the feature
extractor's parameters, the cosine between the disparity loss's gradient and the detection
losses' (L_rpn + header_weight * L_header: whether detection pulls the stereo network the way the
disparity loss does, against it, or across it), and the share of the RoI voxels that RoISelect
keeps (the header's gradient reaches only those). The global RNG states and the network's
buffers (batch norm's running statistics) are restored afterwards, so a probed run trains
exactly as an unprobed one.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import torch

from model.config import TrainConfig
from model.data.batch import to_device
from model.network.stereo_net import StereoObjectMatchingNet
from model.training.checkpoint import rng_state, set_rng_state
from model.training.losses import compute_losses

#: Loss terms probed, each with its weight in L (header: TrainConfig.header_weight).
LOSS_TERMS = ("disp", "rpn", "header")
#: Batches of the run's first epoch the probe reads.
PROBE_BATCHES = 4
#: The terms whose summed gradient is compared with L_disp's.
DETECTION_TERMS = ("rpn", "header")


def _norm(gradients: Iterable[torch.Tensor | None]) -> float:
    """The L2 norm of a set of gradients taken together (absent ones count 0)."""
    squares = [float(g.double().pow(2).sum()) for g in gradients if g is not None]
    return float(np.sqrt(sum(squares)))


def _cosine(first: Sequence[torch.Tensor | None], second: Sequence[torch.Tensor | None]) -> float:
    """The cosine between two sets of gradients taken as one vector each (NaN if either is 0)."""
    pairs = [(a, b) for a, b in zip(first, second, strict=True) if a is not None and b is not None]
    dot = sum(float((a.double() * b.double()).sum()) for a, b in pairs)
    norms = _norm(first) * _norm(second)
    return dot / norms if norms > 0 else float("nan")


def _summed(*sets: Sequence[torch.Tensor | None]) -> list[torch.Tensor | None]:
    """Element-wise sums of gradient sets (absent ones count 0)."""
    summed: list[torch.Tensor | None] = []
    for parts in zip(*sets, strict=True):
        present = [g for g in parts if g is not None]
        summed.append(torch.stack(present).sum(0) if present else None)
    return summed


def loss_gradient_norms(
    network: StereoObjectMatchingNet, config: TrainConfig, batches: Iterable[dict[str, Any]],
    device: torch.device,
) -> dict[str, Any]:  # fmt: skip
    """Medians over the batches of each weighted loss term's gradient norm into the detector's
    input volume ("volume") and into the feature extractor's parameters ("features"), of the
    loss values, of the cosine between L_disp's gradient and the detection terms' sum into each
    ("cosine_disp_detection"), and of the share of RoI voxels RoISelect keeps (None without a
    header)."""
    state, was_training = rng_state(device), network.training
    # Forward passes in training mode move batch norm's running statistics: kept, put back.
    buffers = {name: buffer.clone() for name, buffer in network.named_buffers()}
    network.train()
    features = [p for p in network.features.parameters() if p.requires_grad]
    weights = {"disp": 1.0, "rpn": 1.0, "header": config.header_weight}
    found: dict[str, list[float]] = {}
    for batch in batches:
        batch = to_device(batch, device)
        outputs = network(batch)
        losses = compute_losses(outputs, batch, config)
        volume = outputs["detection_source"]
        by_term = {}
        for term in LOSS_TERMS:
            loss = weights[term] * losses[term]
            found.setdefault(f"{term}_loss", []).append(float(loss.detach()))
            grads: tuple[torch.Tensor | None, ...] = (None,) * (1 + len(features))
            if loss.requires_grad:
                grads = torch.autograd.grad(loss, [volume, *features], retain_graph=True,
                                            allow_unused=True)  # fmt: skip
            found.setdefault(f"{term}_volume", []).append(_norm(grads[:1]))
            found.setdefault(f"{term}_features", []).append(_norm(grads[1:]))
            by_term[term] = grads
        detection = _summed(*(by_term[term] for term in DETECTION_TERMS))
        for part, picked in (("volume", slice(0, 1)), ("features", slice(1, None))):
            cosine = _cosine(by_term["disp"][picked], detection[picked])
            found.setdefault(f"cosine_{part}", []).append(cosine)
        if "roi_kept_share" in outputs:
            found.setdefault("roi_kept_share", []).append(float(outputs["roi_kept_share"]))
        network.zero_grad(set_to_none=True)
    network.train(was_training)
    with torch.no_grad():
        for name, buffer in network.named_buffers():
            buffer.copy_(buffers[name])
    set_rng_state(state, device)
    medians = {key: float(np.nanmedian(values)) if np.isfinite(values).any() else None
               for key, values in found.items()}  # fmt: skip
    return {"batches": len(found.get("disp_loss", [])), "gradient_norm": {
        term: {"loss": medians[f"{term}_loss"], "volume": medians[f"{term}_volume"],
               "features": medians[f"{term}_features"]} for term in LOSS_TERMS},
        "cosine_disp_detection": {"volume": medians["cosine_volume"],
                                  "features": medians["cosine_features"]},
        "roi_kept_share": medians.get("roi_kept_share")}  # fmt: skip
