"""Training checkpoints: everything needed to resume exactly, saved atomically, loaded safely.

A checkpoint holds the model, optimizer and scheduler states, the RNG states, the data position
(epoch and steps taken in it), the global step and the configuration. It is made of tensors,
numbers, strings, lists and dicts only, so `torch.load(weights_only=True)` reads it.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.io.shards import atomic_write_bytes

CHECKPOINT_NAME = "checkpoint.pt"


def rng_state(device: torch.device) -> dict[str, Any]:
    """The torch CPU and numpy global RNG states and, training on a GPU, that GPU's generator
    state (one, whatever the machine's GPU count: a run may resume on fewer GPUs), as tensors
    and numbers."""
    kind, keys, position, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(keys.astype(np.int64)),
        "numpy_rest": [kind, int(position), int(has_gauss), float(cached)],
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def saved_cuda_state(state: dict[str, Any], index: int) -> torch.Tensor | None:
    """The CUDA generator state rng_state saved for GPU `index`, None if it saved none: one
    tensor (this module's form), or the list of every GPU's state that checkpoints held before,
    of which GPU index's, or the first's where it saved fewer."""
    saved = state.get("cuda")
    if saved is None or isinstance(saved, torch.Tensor):
        return saved
    return saved[index] if index < len(saved) else (saved[0] if saved else None)


def set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    """Restore what rng_state returned, the CUDA state into device's generator (if on a GPU)."""
    torch.set_rng_state(state["torch"])
    kind, position, has_gauss, cached = state["numpy_rest"]
    keys = state["numpy_keys"].numpy().astype(np.uint32)
    np.random.set_state((kind, keys, position, has_gauss, cached))
    if device.type == "cuda":
        cuda = saved_cuda_state(state, device.index or 0)
        if cuda is not None:
            torch.cuda.set_rng_state(cuda, device)


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write a checkpoint durably through a hidden temporary and a rename, never a half file
    (pipeline.io.shards.atomic_write_bytes, as for every file the pipeline writes)."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint with weights_only=True (no arbitrary code runs on load)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint to resume from")
    return torch.load(path, map_location="cpu", weights_only=True)


#: Key of a checkpoint's pipeline configuration (the shards' grid and anchors), as JSON text.
PIPELINE_CONFIG_KEY = "pipeline_config"
#: The pipeline settings a network's weights are tied to: the volume grid and the anchors.
_WEIGHT_BOUND_SECTIONS = ("grid", "anchors")
#: State-dict prefixes of the detector (model.network.stereo_net), whose outputs follow the anchors.
_DETECTOR_PREFIXES = ("rpn.", "header.")


@dataclass(frozen=True)
class InitReport:
    """What loading weights only (--init) took and left."""

    checkpoint: Path
    loaded: int  # parameter and buffer tensors copied
    missing: tuple[str, ...]  # in the network, not in the checkpoint: left as initialised
    unexpected: tuple[str, ...]  # in the checkpoint, not in the network: ignored

    @property
    def stereo_complete(self) -> bool:
        """Whether every stereo weight came from the checkpoint (only detector heads are new), so
        the network's disparity is the checkpoint's."""
        return all(key.startswith(_DETECTOR_PREFIXES) for key in self.missing)

    def lines(self) -> list[str]:
        """A human-readable account, one line each."""

        def names(keys: tuple[str, ...]) -> str:
            return ", ".join(keys) if keys else "none"

        return [
            f"initialised from {self.checkpoint}: {self.loaded} tensors loaded",
            f"  missing keys (kept as initialised): {names(self.missing)}",
            f"  unexpected keys (ignored): {names(self.unexpected)}",
        ]


def init_weights(
    network: torch.nn.Module, path: Path, pipeline_config: dict[str, Any]
) -> InitReport:
    """Load only the weights of the checkpoint at path into network (optimizer, step and schedule
    stay fresh). ValueError when the checkpoint's grid (or, if it holds a detector, anchors)
    contradict pipeline_config (the shards'), or when a tensor of the same name has another shape
    (another network size)."""
    payload = load_checkpoint(path)
    theirs = json.loads(payload.get(PIPELINE_CONFIG_KEY, "null") or "null")
    pipeline_config = json.loads(json.dumps(pipeline_config))  # tuples as JSON lists, as theirs
    state = payload["model"]
    # A disparity-only checkpoint has no detector whose outputs the anchors lay out.
    detects = any(key.startswith(_DETECTOR_PREFIXES) for key in state)
    sections = _WEIGHT_BOUND_SECTIONS if detects else ("grid",)
    if theirs is not None:
        for section in sections:
            if theirs.get(section) != pipeline_config.get(section):
                raise ValueError(
                    f"{path}: trained on shards whose {section} is {theirs.get(section)}, "
                    f"but these shards have {pipeline_config.get(section)}"
                )
    own = network.state_dict()
    reshaped = [k for k in state if k in own and tuple(state[k].shape) != tuple(own[k].shape)]
    if reshaped:
        shapes = ", ".join(
            f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in reshaped[:3]
        )
        raise ValueError(f"{path}: weights of another network size ({shapes})")
    result = network.load_state_dict(state, strict=False)
    loaded = sum(1 for k in state if k in own)
    return InitReport(Path(path), loaded, tuple(result.missing_keys), tuple(result.unexpected_keys))
