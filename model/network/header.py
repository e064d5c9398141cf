"""The header network: 2D-3D fusion of each RoI with the estimated disparity, then a confidence
and the object's centre, size and yaw.

Fusion (NetworkConfig.fusion), of RoISamples (model.network.roi):
- "occupancy" (fusion-by-occupancy): the 2D RoI of the estimated disparity back-projected into a
  binary R x R x R occupancy aligned with the RoI (model.network.roi.occupancy) guides a SPADE-like
  normalisation: the features are instance-normalised, then scaled and shifted per voxel by a
  small 3D convolution of the guide;
- "2d": the same fusion guided by the 2D RoI normalised to the RoI's d-range,
  (disparity - d_min) / (d_max - d_min), repeated along d (the paper's Method 8);
- "none": the features as sampled.
Guides are detached: the disparity enters the detector as an input, not as a gradient path.

Yaw (NetworkConfig.yaw_from_roi_shape): the RoI grid is normalised to R x R x R cells, so the
convolutions cannot tell a car seen from behind (1.6 m wide, 3.9 m deep) from one seen side on
(3.9 m wide, 1.6 m deep): both show a flat surface across the RoI. The RoI's own metric shape
does (roi_shape_features: width and height in metres, relative depth extent, bearing and depth),
and a small MLP of it alone predicts the two yaw columns of the code. Measured on the CPU recipe
(docs/results.md): from the pooled convolutions the header learnt one constant yaw (along the road).

Predictions per RoI (targets in model.training.losses):
- header_logits (N,): confidence logit (binary cross-entropy);
- header_codes (N, 8): the object's code against its RoI (pipeline.geometry.object_code: centre
  offsets over the RoI extents, log size ratios to the reference template, the first anchor
  template's size (the header is single-class, as in the paper), sin and cos of rotation_y).
Decoded with object_code.decode_objects (detached): header_center (N, 3) px, header_size (N, 3)
m (h, w, l), header_rotation_y (N,) rad, header_score (N,) in [0, 1].
"""

from __future__ import annotations

import torch
from torch import nn

from model.config import NetworkConfig
from model.network.device import float32
from model.network.roi import RoISamples, occupancy
from pipeline.config import PipelineConfig
from pipeline.geometry.calibration import Calibration
from pipeline.geometry.object_code import CODE_COLUMNS, YAW_SIN, decode_objects
from pipeline.geometry.uvd import D_AXIS

#: Outputs per RoI: the confidence logit, then the object code.
CONFIDENCE, CODE = 0, slice(1, 1 + CODE_COLUMNS)
HEADER_OUTPUTS = 1 + CODE_COLUMNS
#: Hidden widths as multiples of volume_channels: the fusion guide's convolution, the header's
#: convolutions and its fully connected layer.
GUIDE_WIDTH, BODY_WIDTH, FC_WIDTH = 1, 2, 8
#: The header's convolutions pool the RoI down to this many cells per axis.
POOLED_CELLS = 2
#: Hidden width of the yaw MLP of the RoI shape (two hidden layers).
YAW_HIDDEN = 32
#: roi_shape_features columns; the camera columns roi_camera gives per RoI.
SHAPE_FEATURES = 5
CAMERA_COLUMNS = ("fu", "fv", "cu", "baseline")
#: Extents (px) are clamped to this before logarithms (padded RoIs are never this thin).
MIN_EXTENT_PX = 1e-3


class NormalizationFusion(nn.Module):
    """Instance-normalised features, scaled and shifted per voxel from a 1-channel guide."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.InstanceNorm3d(channels, affine=False)
        self.guide = nn.Sequential(nn.Conv3d(1, hidden, 3, 1, 1), nn.ReLU(inplace=True))
        self.scale = nn.Conv3d(hidden, channels, 3, 1, 1)
        self.shift = nn.Conv3d(hidden, channels, 3, 1, 1)

    def forward(self, features: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        """features (N, c, R, R, R), guide (N, 1, R, R, R) -> (N, c, R, R, R) fused."""
        hidden = self.guide(guide)
        return self.norm(features) * (1 + self.scale(hidden)) + self.shift(hidden)


def _guide(samples: RoISamples, fusion: str, size: int) -> torch.Tensor:
    """-> (N, 1, R, R, R) detached guide of the fusion mode (module docstring)."""
    disparity, boxes = samples.disparity.detach(), samples.boxes
    if fusion == "occupancy":
        return occupancy(disparity, boxes, size)
    d_min, d_max = boxes[:, D_AXIS, None, None], boxes[:, D_AXIS + 3, None, None]
    normalised = (disparity - d_min) / (d_max - d_min)
    return normalised[:, None, None].expand(-1, 1, size, size, size)


def roi_camera(P2: torch.Tensor, P3: torch.Tensor, counts: list[int]) -> torch.Tensor:
    """P2, P3 (B, 3, 4) of a batch, RoIs per image counts (B) -> (N, 4) float32 fu px, fv px,
    cu px, baseline m of each RoI's image (CAMERA_COLUMNS, pipeline.geometry.calibration)."""
    cameras = []
    for p2, p3 in zip(P2.detach().cpu().double().numpy(), P3.detach().cpu().double().numpy(),
                      strict=True):  # fmt: skip
        calib = Calibration.from_projections(p2, p3)
        cameras.append([getattr(calib, name) for name in CAMERA_COLUMNS])
    camera = torch.tensor(cameras, dtype=torch.float32).reshape(-1, len(CAMERA_COLUMNS))
    return camera.repeat_interleave(torch.as_tensor(counts, dtype=torch.int64), dim=0)


def roi_shape_features(boxes: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
    """boxes (N, 6) padded px, camera (N, 4) of roi_camera -> (N, 5) float32: log width and log
    height at the centre's depth (m), log relative depth extent (d_max - d_min) / d, bearing
    tangent (u - cu) / fu and log depth (m)."""
    boxes = boxes.float()
    fu, fv, cu, baseline = camera.float().unbind(1)
    extent = (boxes[:, 3:] - boxes[:, :3]).clamp(min=MIN_EXTENT_PX)
    centre = (boxes[:, :3] + boxes[:, 3:]) / 2
    disparity = centre[:, D_AXIS].clamp(min=MIN_EXTENT_PX)
    depth = fu * baseline / disparity
    return torch.stack(
        [
            torch.log(extent[:, 0] * depth / fu),
            torch.log(extent[:, 1] * depth / fv),
            torch.log(extent[:, D_AXIS] / disparity),
            (centre[:, 0] - cu) / fu,
            torch.log(depth),
        ],
        dim=1,
    )


def _last_in_float32(layers: nn.Sequential, inputs: torch.Tensor) -> torch.Tensor:
    """layers(inputs) with the last layer, whose outputs are the predictions, in float32 also
    under autocast (bf16 keeps 8 significant bits: values rounded by up to 0.4 %)."""
    hidden = layers[:-1](inputs)
    with float32(hidden):
        return layers[-1](hidden.float())


class HeaderNetwork(nn.Module):
    """Fusion, three 3D convolutions (two of stride 2), pooling and two linear layers."""

    def __init__(
        self, config: NetworkConfig, pipeline_config: PipelineConfig, in_channels: int
    ) -> None:
        super().__init__()
        templates = pipeline_config.anchors.templates
        if len({t.object_type for t in templates}) != 1:
            raise ValueError("the header is single-class: anchor templates of one object_type")
        reference = torch.tensor([templates[0].h, templates[0].w, templates[0].l])
        self.register_buffer("reference_size", reference, persistent=False)
        self.fusion, self.size = config.fusion, config.roi_size
        width = config.volume_channels
        self.fuse = (
            NormalizationFusion(in_channels, GUIDE_WIDTH * width) if self.fusion != "none" else None
        )
        body = BODY_WIDTH * width
        relu = nn.ReLU(inplace=True)
        self.body = nn.Sequential(
            nn.Conv3d(in_channels, width, 3, 1, 1), relu,
            nn.Conv3d(width, body, 3, 2, 1), relu,
            nn.Conv3d(body, body, 3, 2, 1), relu,
            nn.AdaptiveAvgPool3d(POOLED_CELLS), nn.Flatten(),
            nn.Linear(body * POOLED_CELLS**3, FC_WIDTH * width), relu,
            nn.Linear(FC_WIDTH * width, HEADER_OUTPUTS),
        )  # fmt: skip
        self.yaw = (
            nn.Sequential(
                nn.Linear(SHAPE_FEATURES, YAW_HIDDEN), nn.ReLU(inplace=True),
                nn.Linear(YAW_HIDDEN, YAW_HIDDEN), nn.ReLU(inplace=True),
                nn.Linear(YAW_HIDDEN, 2),
            )
            if config.yaw_from_roi_shape
            else None
        )  # fmt: skip

    def forward(
        self, samples: RoISamples, boxes: torch.Tensor, camera: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """samples of N RoIs, boxes (N, 6) px, camera (N, 4) of roi_camera -> the predictions
        of the module docstring."""
        # No RoI (N = 0) runs the same layers on an empty batch: every parameter stays on the
        # loss's graph (zero gradients), which DDP needs of every rank.
        features = samples.features
        if self.fuse is not None:
            features = self.fuse(features, _guide(samples, self.fusion, self.size))
        out = _last_in_float32(self.body, features)
        if self.yaw is not None:
            yaw = _last_in_float32(self.yaw, roi_shape_features(boxes.detach(), camera))
            out = torch.cat([out[:, : 1 + YAW_SIN], yaw], dim=1)
        codes, logits = out[:, CODE], out[:, CONFIDENCE]
        centre, size, rotation_y = decode_objects(
            codes.detach(), boxes.detach().float(), self.reference_size
        )
        return {
            "header_logits": logits,
            "header_codes": codes,
            "header_center": centre,
            "header_size": size,
            "header_rotation_y": rotation_y,
            "header_score": logits.detach().sigmoid(),
            "header_reference_size": self.reference_size,
        }
