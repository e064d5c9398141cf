"""Training configuration: one frozen, typed object with two presets, loaded from JSON + overrides.

Presets:
- "tiny": a few channels, one hourglass, small crops: trains on 2 CPU cores in minutes (tests, CI,
  the synthetic set);
- "full": PSMNet's sizes (32 channels, three hourglasses, 256 x 512 crops) for a GPU on KITTI.
Learning-rate stages follow the paper: "pretrain" 0.001 (disparity only), "kitti" 0.0005
(disparity only), "finetune" 0.0001 (the whole network, detection included).
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.config import AnchorConfig

DETECTION_MODES = ("none", "rpn", "rpn+header")
SAMPLING_MODES = ("trilinear", "deep", "deep+select")
FUSION_MODES = ("none", "2d", "occupancy")
DETECTION_INPUTS = ("volume", "aggregated")
LEARNING_RATE_STAGES = {"pretrain": 1e-3, "kitti": 5e-4, "finetune": 1e-4}
RPN_LOSSES = ("focal", "sampled")
#: Batch norm of the stereo network in training: "batch" normalises with each batch's statistics
#: and updates the running ones (PSMNet); "running" uses and keeps the running statistics while
#: the weights train (StereoObjectMatchingNet.keep_stereo_running_statistics).
BATCH_NORM_MODES = ("batch", "running")
#: Arithmetic of the training step's and of prediction's forward (model.training.precision):
#: "auto" is bfloat16 autocast on CUDA, float32 elsewhere.
PRECISIONS = ("auto", "float32", "bfloat16")
#: What a sample's disparity target is (model.data.rows.uses_dense_truth): "auto" the dense ground
#: truth for rows without LiDAR (Scene Flow, Virtual KITTI 2), the LiDAR disparity otherwise;
#: "lidar" always the sparse LiDAR disparity_png; "dense" always disparity_dense_png.
DISPARITY_TARGETS = ("auto", "lidar", "dense")
#: Where the model runs (model.network.device): auto (a GPU when there is one), cpu, cuda, cuda:N.
AUTO_DEVICE = "auto"
DEVICE_PATTERN = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")
DEVICE_HELP = "auto (a GPU when there is one), cpu, cuda (this rank's GPU) or cuda:N"


def check_device_setting(setting: str) -> str:
    """The setting if it is one of DEVICE_PATTERN's forms; ValueError otherwise."""
    if not DEVICE_PATTERN.match(setting):
        raise ValueError(f"device must be {DEVICE_HELP}, got {setting!r}")
    return setting


@dataclass(frozen=True)
class NetworkConfig:
    """The stereo object matching network; every part switchable for the paper's ablations."""

    feature_channels: int = 32  # channels of the quarter-resolution features (PSMNet: 32)
    volume_channels: int = 32  # channels of the 3D cost-volume convolutions
    hourglasses: int = 3  # stacked 3D hourglasses refining V_init into V
    max_disparity: int = 192  # px; D = max_disparity / stride levels in the volume
    stride: int = 4  # spatial and disparity stride of the volume (must match the shards' grid)
    # Anchor templates per voxel: the pipeline's default design (must match the shards' T).
    num_templates: int = len(AnchorConfig().templates)
    detection: str = "rpn+header"  # one of DETECTION_MODES; "none" is plain PSMNet
    sampling: str = "deep+select"  # one of SAMPLING_MODES (RoISelect)
    fusion: str = "occupancy"  # one of FUSION_MODES
    detect_on: str = "volume"  # one of DETECTION_INPUTS: V, or the aggregated volume
    # The detector also reads each voxel's rect height and depth (model.network.voxel_geometry).
    voxel_geometry: bool = False
    roi_size: int = 16  # R: RoIs are sampled onto R x R x R grids
    # The header's yaw from the RoI's metric shape by a small MLP (model.network.header).
    yaw_from_roi_shape: bool = False
    rpn_channels: int = 0  # hidden width of the 3D-RPN head (0: volume_channels)
    rpn_layers: int = 1  # 3D convolutions of the head, dilations 1, 2, 4, ...
    pre_nms_proposals: int = 4000  # top-scoring anchors decoded per image before NMS
    proposals: int = 100  # K proposals kept per image after 3D NMS
    # The same two at prediction (the network in eval mode), where they set the RPN's recall;
    # 0: as in training. In training the proposals are only candidates for the sampled RoIs.
    test_pre_nms_proposals: int = 0
    test_proposals: int = 0
    nms_iou: float = 0.7  # (u, v, d) IoU of padded boxes above which NMS drops a proposal
    proposal_min_score: float = 0.0  # anchors scoring below this probability propose nothing
    # Header RoIs in training (network.roi_sampling): proposals plus jittered ground-truth boxes,
    # labelled by (u, v, d) IoU with the header targets.
    header_rois: int = 64  # RoIs sampled per image
    header_positive_fraction: float = 0.5  # at most this share of them positive
    header_positive_iou: float = 0.5  # IoU >= this: positive, regressed to its object
    header_negative_iou: float = 0.3  # IoU < this: negative; between the two: never sampled
    roi_jitters: int = 8  # jittered copies of each ground-truth box among the candidates
    roi_jitter_centre: float = 0.15  # std of the centre shift, as a fraction of the extent
    roi_jitter_log_extent: float = 0.15  # std of the log extent change
    # Detections (model.prediction.postprocess): header score threshold and bird's-eye-view NMS.
    detection_min_score: float = 0.05
    detection_nms_iou: float = 0.25  # rotated BEV IoU above which the lower-scored box goes
    # Each detection's depth from the estimated disparity in its 2D box (prediction.object_depth):
    # the median over the central surface_inner_fraction of the box is the visible surface,
    # the centre lies surface_to_centre of the footprint's depth extent behind it.
    depth_from_disparity: bool = False
    surface_inner_fraction: float = 0.5
    surface_to_centre: float = 0.35
    # Each detection's yaw and ground position fitted to the rect points of the estimated
    # disparity around it (model.prediction.footprint_fit).
    footprint_from_disparity: bool = False

    def __post_init__(self) -> None:
        choices = {"detection": DETECTION_MODES, "sampling": SAMPLING_MODES,
                   "fusion": FUSION_MODES, "detect_on": DETECTION_INPUTS}  # fmt: skip
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"network.{name} must be one of {allowed}")
        if min(self.test_pre_nms_proposals, self.test_proposals) < 0:
            raise ValueError("network.test_pre_nms_proposals and test_proposals must be >= 0")
        if self.max_disparity % self.stride:
            raise ValueError("network.max_disparity must be a multiple of network.stride")

    def proposal_counts(self, training: bool) -> tuple[int, int]:
        """(anchors decoded before NMS, proposals kept) per image: in training, or at prediction
        (the test_ counts where set)."""
        if training:
            return self.pre_nms_proposals, self.proposals
        return (self.test_pre_nms_proposals or self.pre_nms_proposals,
                self.test_proposals or self.proposals)  # fmt: skip

    @property
    def num_disparities(self) -> int:
        """D, the disparity levels of the cost volume."""
        return self.max_disparity // self.stride


@dataclass(frozen=True)
class TrainConfig:
    """Everything that shapes a training run."""

    preset: str = "full"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    crop_height: int = 256  # px, multiple of 16 (and of the stride: anchor indices stay exact)
    crop_width: int = 512
    batch_size: int = 2  # per rank
    object_crop_fraction: float = 0.0  # share of training crops placed around a random target
    epochs: int = 20
    lr_stage: str = "finetune"  # one of LEARNING_RATE_STAGES
    learning_rate: float | None = None  # None: the stage's rate
    lr_decay_epochs: tuple[int, ...] = ()  # epochs after which the rate is halved
    head_lr_scale: float = 1.0  # the RPN's and header's rate is this times the network's
    rpn_loss: str = "focal"  # one of RPN_LOSSES: focal over every anchor, or a sampled BCE
    focal_alpha: float = 0.25  # RetinaNet's focal loss: weight of the positives
    focal_gamma: float = 2.0  # and the focusing exponent
    rpn_anchors_per_image: int = 256  # "sampled": anchor minibatch for L_rpn
    rpn_positive_fraction: float = 0.5
    header_weight: float = 2.0  # L = L_disp + L_rpn + header_weight * L_header
    disparity_output_weights: tuple[float, ...] = (0.5, 0.7, 1.0)  # PSMNet's intermediate outputs
    checkpoint_every: int = 200  # steps
    seed: int = 0
    num_workers: int = 2  # DataLoader workers per rank
    val_frames: int = 8  # held-out frames scored for disparity EPE after training
    disparity_target: str = "auto"  # one of DISPARITY_TARGETS: which shard column L_disp fits
    # Train the detector heads only (StereoObjectMatchingNet.freeze_stereo): the stereo network
    # of --init runs without gradients, a step costs a fraction of a joint one.
    freeze_stereo: bool = False
    batch_norm: str = "batch"  # one of BATCH_NORM_MODES, for the stereo network's batch norms
    precision: str = "auto"  # one of PRECISIONS, of the training step
    prediction_precision: str = "auto"  # one of PRECISIONS, of prediction and diagnosis
    device: str = AUTO_DEVICE  # where training runs: DEVICE_PATTERN (model.network.device)

    def __post_init__(self) -> None:
        if self.lr_stage not in LEARNING_RATE_STAGES:
            raise ValueError(f"lr_stage must be one of {tuple(LEARNING_RATE_STAGES)}")
        if self.rpn_loss not in RPN_LOSSES:
            raise ValueError(f"rpn_loss must be one of {RPN_LOSSES}")
        for name in ("precision", "prediction_precision"):
            if getattr(self, name) not in PRECISIONS:
                raise ValueError(f"{name} must be one of {PRECISIONS}")
        if self.batch_norm not in BATCH_NORM_MODES:
            raise ValueError(f"batch_norm must be one of {BATCH_NORM_MODES}")
        if self.disparity_target not in DISPARITY_TARGETS:
            raise ValueError(f"disparity_target must be one of {DISPARITY_TARGETS}")
        check_device_setting(self.device)
        if self.freeze_stereo and self.network.detection == "none":
            raise ValueError("freeze_stereo trains the detector heads: network.detection is none")
        for name in ("crop_height", "crop_width"):
            if getattr(self, name) % 16:
                raise ValueError(f"{name} must be a multiple of 16")

    @property
    def lr(self) -> float:
        """The initial learning rate."""
        return self.learning_rate or LEARNING_RATE_STAGES[self.lr_stage]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The inverse of to_dict (as saved in checkpoints)."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        values["network"] = NetworkConfig(**data["network"])
        unknown = set(values) - set(fields)
        if unknown:
            raise ValueError(f"unknown training settings {sorted(unknown)}")
        return cls(**values)


TINY = TrainConfig(
    preset="tiny",
    network=NetworkConfig(
        feature_channels=8,
        volume_channels=8,
        hourglasses=1,
        roi_size=8,
        pre_nms_proposals=2000,
        proposals=64,
        # Measured on the CPU recipe (docs/results.md): with 64 proposals the 3D-RPN reaches 0.61 of
        # the val cars at IoU 0.5, with 512 of 8,000 0.80 (1,000 of 16,000: 0.90), and Car AP40 @0.5
        # 2D / BEV / 3D goes from 69.2 / 24.7 / 21.5 to 72.1 / 25.7 / 22.3.
        test_pre_nms_proposals=8000,
        test_proposals=512,
        # Measured on the CPU recipe (docs/results.md): on the fixed
        # 8-channel volume the 3D-RPN learns where cars are only with a car-sized view (three
        # layers, dilations 1, 2, 4: 15 voxels) and each voxel's height and depth.
        rpn_channels=16,
        rpn_layers=3,
        voxel_geometry=True,
        # Measured on the CPU recipe (docs/results.md): the header does not correct proposals a
        # level off in d; the depth the estimated disparity shows inside each box does.
        depth_from_disparity=True,
        footprint_from_disparity=True,
        yaw_from_roi_shape=True,
    ),
    crop_height=128,
    crop_width=256,
    batch_size=2,
    epochs=36,
    lr_stage="pretrain",
    # Measured on the CPU recipe (docs/results.md): heads from scratch learn faster at twice the
    # rate (at 5x the 3D-RPN's loss jumped and it never learned), with focal weights balanced.
    # Object-centred crops (object_crop_fraction 0.8) made the 3D-RPN's loss rise and its recall
    # collapse: left at 0.
    head_lr_scale=2.0,
    focal_alpha=0.5,
    checkpoint_every=100,
)
FULL = TrainConfig()
PRESETS = {"tiny": TINY, "full": FULL}


def _coerce(text: str, current: Any) -> Any:
    """Parse an override's text into the type of the value it replaces."""
    if isinstance(current, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"expected true or false, got {text!r}")
        return text.lower() in ("true", "1")
    if isinstance(current, tuple):
        return tuple(json.loads(text))
    if current is None:
        return json.loads(text)
    return type(current)(text)


def with_overrides(config: TrainConfig, overrides: list[str]) -> TrainConfig:
    """Apply "key=value" overrides; nested keys as "network.fusion=2d"."""
    for override in overrides:
        key, sep, text = override.partition("=")
        if not sep:
            raise ValueError(f"override {override!r} is not key=value")
        path = key.split(".")
        if path[0] == "network" and len(path) == 2:
            network = config.network
            if not hasattr(network, path[1]):
                raise ValueError(f"unknown setting {key!r}")
            value = _coerce(text, getattr(network, path[1]))
            config = dataclasses.replace(
                config, network=dataclasses.replace(network, **{path[1]: value})
            )
        elif len(path) == 1 and hasattr(config, key) and key != "network":
            config = dataclasses.replace(config, **{key: _coerce(text, getattr(config, key))})
        else:
            raise ValueError(f"unknown setting {key!r}")
    return config


def load_config(path: str | Path | None, preset: str, overrides: list[str]) -> TrainConfig:
    """A preset, then the settings of a JSON config file (if any), then the overrides."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {tuple(PRESETS)}")
    config = PRESETS[preset]
    if path is not None:
        data = json.loads(Path(path).read_text())
        network = data.pop("network", {})
        flat = [f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in data.items()]
        flat += [
            f"network.{k}={json.dumps(v) if not isinstance(v, str) else v}"
            for k, v in network.items()
        ]
        config = with_overrides(config, flat)
    return with_overrides(config, overrides)


def follow_shards(config: TrainConfig, grid_max_disparity: int, templates: int) -> TrainConfig:
    """The configuration with the network's disparity range and template count taken from the
    shards' grid and anchors (the network is built to the shards' layout, whatever the preset
    says; a checkpoint of another layout is refused when loaded)."""
    network = dataclasses.replace(
        config.network, max_disparity=grid_max_disparity, num_templates=templates
    )
    return dataclasses.replace(config, network=network)
