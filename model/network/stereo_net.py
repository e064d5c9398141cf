"""The stereo object matching network: PSMNet's stereo part plus the cost-volume 3D detector.

Data flow (B images of H x W px, H and W multiples of 16; s = 4 the volume stride; C the feature
channels; D = max_disparity / s levels; Hs = H / s, Ws = W / s):

1. FeatureExtraction (PSMNet's residual CNN with spatial pyramid pooling), shared by left and
   right: (B, 3, H, W) -> (B, C, Hs, Ws).
2. concatenation_volume: V_init (B, 2C, D, Hs, Ws), level k pairs left column i with right
   column i - k, zero where i < k.
3. CostRegularization: stacked 3D hourglasses give V (B, volume_channels, D, Hs, Ws) and, after
   each hourglass, an aggregated cost (B, 1, D, Hs, Ws) (each the previous one plus a residual, as
   in PSMNet); DisparityRegression upsamples each to (max_disparity, H, W), softmax over d and
   soft-argmin: disparity (B, H, W) px.
4. Detection (network.rpn, network.roi, network.header) on V or on the last aggregated cost, with
   each voxel's rect height and depth beside it where network.voxel_geometry is set
   (model.network.voxel_geometry).

Grid convention (pipeline.geometry.anchors, pipeline.config.VolumeGridConfig): voxel (k, j, i)
stands for u = s*i + (s-1)/2, v = s*j + (s-1)/2, d = s*k px in the full-resolution left (crop)
image. The upsampling honours it: bilinear with half-pixel centres in (v, u), and level k at
exactly d = s*k along d (linear between levels, the last level held for d > s*(D-1)).

Why H and W must be multiples of 16: the features are at stride 4 and each hourglass halves the
volume twice more, so Hs, Ws (and D) must be multiples of 4.
"""

from __future__ import annotations

from contextlib import nullcontext
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 - PyTorch's own spelling
from torch import nn

from model.config import NetworkConfig
from model.network.device import float32
from model.network.header import HeaderNetwork, roi_camera
from model.network.roi import roi_select
from model.network.roi_sampling import sample_rois
from model.network.rpn import RPNHead, crop_anchor_grids, propose
from model.network.voxel_geometry import GEOMETRY_CHANNELS, voxel_geometry
from pipeline.config import PipelineConfig

#: Spatial stride of the feature extractor (two stride-2 stages) and so of the volume.
FEATURE_STRIDE = 4
#: Each hourglass halves the volume this many times.
HOURGLASS_DOWNSAMPLINGS = 2
#: Input height and width must be multiples of this, px.
INPUT_MULTIPLE = FEATURE_STRIDE * 2**HOURGLASS_DOWNSAMPLINGS
#: PSMNet's feature widths as multiples of its 32 output channels: (first convs and layer1,
#: layer2, layer3 and layer4, SPP branches, the last conv's hidden width).
FIRST_WIDTH, LAYER2_WIDTH, DEEP_WIDTH, BRANCH_WIDTH, LAST_WIDTH = 1, 2, 4, 1, 4
#: PSMNet's residual blocks per layer (layer1..layer4) and layer4's dilation.
LAYER_BLOCKS = (3, 16, 3, 3)
LAYER4_DILATION = 2
#: The stereo network's modules (PSMNet's part), which freeze_stereo holds fixed.
STEREO_MODULES = ("features", "regularization", "regression")
#: PSMNet's spatial pyramid pooling windows at quarter resolution, px of the feature map. On small
#: inputs a window is clipped to the map's height and to 1 / SPP_MIN_COLUMNS of its width, so that
#: a pooled map keeps SPP_MIN_COLUMNS cells and batch norm has more than one value per channel
#: even at batch 1 (PSMNet's own sizes are unchanged from 512 px wide inputs on).
SPP_WINDOWS = (64, 32, 16, 8)
SPP_MIN_COLUMNS = 2


def _conv_bn(
    cin: int, cout: int, kernel: int = 3, stride: int = 1, dilation: int = 1
) -> nn.Sequential:
    """A 2D convolution without bias (padding keeps the size at stride 1) and batch norm."""
    pad = dilation * (kernel // 2)
    conv = nn.Conv2d(cin, cout, kernel, stride, pad, dilation=dilation, bias=False)
    return nn.Sequential(conv, nn.BatchNorm2d(cout))


def _conv_bn_3d(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """A 3x3x3 convolution without bias and batch norm."""
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm3d(cout))


def _deconv_bn_3d(cin: int, cout: int) -> nn.Sequential:
    """A 3x3x3 transposed convolution doubling D, H and W, without bias, and batch norm."""
    deconv = nn.ConvTranspose3d(cin, cout, 3, 2, 1, output_padding=1, bias=False)
    return nn.Sequential(deconv, nn.BatchNorm3d(cout))


class BasicBlock(nn.Module):
    """PSMNet's residual block (no ReLU after the sum)."""

    def __init__(self, cin: int, cout: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(_conv_bn(cin, cout, 3, stride, dilation), nn.ReLU(inplace=True))
        self.conv2 = _conv_bn(cout, cout, 3, 1, dilation)
        self.downsample = (
            _conv_bn(cin, cout, 1, stride) if stride != 1 or cin != cout else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, cin, h, w) -> (B, cout, h / stride, w / stride)."""
        return self.conv2(self.conv1(x)) + self.downsample(x)


def _layer(cin: int, cout: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
    """`blocks` residual blocks, the first one changing width and stride."""
    layers = [BasicBlock(cin, cout, stride, dilation)]
    layers += [BasicBlock(cout, cout, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class FeatureExtraction(nn.Module):
    """PSMNet's feature extractor, every width a multiple of the output channels C (PSMNet: 32)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        first, mid, deep = FIRST_WIDTH * channels, LAYER2_WIDTH * channels, DEEP_WIDTH * channels
        branch = BRANCH_WIDTH * channels
        relu = nn.ReLU(inplace=True)
        self.firstconv = nn.Sequential(
            _conv_bn(3, first, 3, 2), relu, _conv_bn(first, first), relu,
            _conv_bn(first, first), relu,
        )  # fmt: skip
        self.layer1 = _layer(first, first, LAYER_BLOCKS[0], 1, 1)
        self.layer2 = _layer(first, mid, LAYER_BLOCKS[1], 2, 1)
        self.layer3 = _layer(mid, deep, LAYER_BLOCKS[2], 1, 1)
        self.layer4 = _layer(deep, deep, LAYER_BLOCKS[3], 1, LAYER4_DILATION)
        self.branches = nn.ModuleList(
            nn.Sequential(_conv_bn(deep, branch, 1), nn.ReLU(inplace=True)) for _ in SPP_WINDOWS
        )
        fused = mid + deep + branch * len(SPP_WINDOWS)
        self.lastconv = nn.Sequential(
            _conv_bn(fused, LAST_WIDTH * channels), nn.ReLU(inplace=True),
            nn.Conv2d(LAST_WIDTH * channels, channels, 1, bias=False),
        )  # fmt: skip

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """image (B, 3, H, W) normalised RGB -> (B, C, H/4, W/4) float32 features."""
        raw = self.layer2(self.layer1(self.firstconv(image)))
        skip = self.layer4(self.layer3(raw))
        size = skip.shape[-2:]
        pyramid = []
        for window, branch in zip(SPP_WINDOWS, self.branches, strict=True):
            kernel = (min(window, size[0]), min(window, size[1] // SPP_MIN_COLUMNS))
            pooled = branch(F.avg_pool2d(skip, kernel, kernel))
            pyramid.append(F.interpolate(pooled, size, mode="bilinear", align_corners=False))
        return self.lastconv(torch.cat([raw, skip, *pyramid[::-1]], dim=1))


def concatenation_volume(left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    """left, right (B, C, Hs, Ws) -> V_init (B, 2C, D, Hs, Ws): level k holds left column i and
    right column i - k, zeros (both halves) where i < k."""
    batch, channels, rows, cols = left.shape
    volume = left.new_zeros(batch, 2 * channels, levels, rows, cols)
    for k in range(min(levels, cols)):
        volume[:, :channels, k, :, k:] = left[:, :, :, k:]
        volume[:, channels:, k, :, k:] = right[:, :, :, : cols - k]
    return volume


class Hourglass(nn.Module):
    """PSMNet's 3D hourglass (encoder-decoder with the previous hourglass's skips)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        wide = 2 * channels
        self.conv1 = nn.Sequential(_conv_bn_3d(channels, wide, 2), nn.ReLU(inplace=True))
        self.conv2 = _conv_bn_3d(wide, wide)
        self.conv3 = nn.Sequential(_conv_bn_3d(wide, wide, 2), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(_conv_bn_3d(wide, wide), nn.ReLU(inplace=True))
        self.conv5 = _deconv_bn_3d(wide, wide)
        self.conv6 = _deconv_bn_3d(wide, channels)

    def forward(
        self, x: torch.Tensor, presqu: torch.Tensor | None, postsqu: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x (B, c, D, Hs, Ws) -> out (B, c, D, Hs, Ws) and the skips pre, post (B, 2c, D/2,
        Hs/2, Ws/2) the next hourglass takes."""
        pre = self.conv2(self.conv1(x))
        pre = F.relu(pre + postsqu if postsqu is not None else pre)
        out = self.conv4(self.conv3(pre))
        post = F.relu(self.conv5(out) + (presqu if presqu is not None else pre))
        return self.conv6(post), pre, post


class CostRegularization(nn.Module):
    """PSMNet's stacked hourglasses: V_init -> V and one aggregated cost per hourglass."""

    def __init__(self, feature_channels: int, channels: int, hourglasses: int) -> None:
        super().__init__()
        relu = nn.ReLU(inplace=True)
        self.dres0 = nn.Sequential(
            _conv_bn_3d(2 * feature_channels, channels), relu, _conv_bn_3d(channels, channels), relu
        )
        self.dres1 = nn.Sequential(
            _conv_bn_3d(channels, channels), relu, _conv_bn_3d(channels, channels)
        )
        self.hourglasses = nn.ModuleList(Hourglass(channels) for _ in range(hourglasses))
        self.classifiers = nn.ModuleList(
            nn.Sequential(
                _conv_bn_3d(channels, channels), nn.ReLU(inplace=True),
                nn.Conv3d(channels, 1, 3, 1, 1, bias=False),
            )
            for _ in range(hourglasses)
        )  # fmt: skip

    def forward(self, volume: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """V_init (B, 2C, D, Hs, Ws) -> V (B, c, D, Hs, Ws) and the aggregated costs, one
        (B, 1, D, Hs, Ws) per hourglass (logits over d)."""
        cost0 = self.dres0(volume)
        cost0 = self.dres1(cost0) + cost0
        out, pre1, post = cost0, None, None
        costs: list[torch.Tensor] = []
        for n, (hourglass, classifier) in enumerate(
            zip(self.hourglasses, self.classifiers, strict=True)
        ):
            out, pre, post = hourglass(out, pre1, post)
            pre1 = pre if n == 0 else pre1  # PSMNet feeds the first hourglass's pre to all
            out = out + cost0
            cost = classifier(out).float()  # the running sum in float32 also under autocast
            costs.append(cost + costs[-1] if costs else cost)
        return out, costs


class DisparityRegression(nn.Module):
    """Aggregated cost -> full-resolution disparity by upsampling, softmax and soft-argmin."""

    def __init__(self, levels: int, max_disparity: int, stride: int) -> None:
        super().__init__()
        # (max_disparity, D): linear interpolation putting level k at d = stride * k px.
        position = torch.arange(max_disparity, dtype=torch.float64) / stride
        low = position.floor().long().clamp(max=levels - 1)
        high = (low + 1).clamp(max=levels - 1)
        fraction = (position - low).clamp(max=1.0)
        weights = torch.zeros(max_disparity, levels, dtype=torch.float64)
        rows = torch.arange(max_disparity)
        weights.index_put_((rows, low), 1 - fraction, accumulate=True)
        weights.index_put_((rows, high), fraction, accumulate=True)
        self.register_buffer("level_weights", weights.float(), persistent=False)
        self.register_buffer(
            "disparities", torch.arange(max_disparity, dtype=torch.float32), persistent=False
        )

    def forward(self, cost: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """cost (B, 1, D, Hs, Ws) -> disparity (B, H, W) float32 px, the expectation of d under
        softmax over max_disparity levels d = 0, 1, ... px (in float32, also under autocast: a
        bfloat16 disparity would be off by up to 0.5 px at 128 px)."""
        with float32(cost):
            upsampled = torch.einsum("bkhw,dk->bdhw", cost[:, 0].float(), self.level_weights)
            upsampled = F.interpolate(
                upsampled, (height, width), mode="bilinear", align_corners=False
            )
            probability = F.softmax(upsampled, dim=1)
            return torch.einsum("bdhw,d->bhw", probability, self.disparities)


def _check_configs(config: NetworkConfig, pipeline_config: PipelineConfig) -> None:
    """ValueError naming a network setting the shards' grid or anchors contradict."""
    grid = pipeline_config.grid
    if config.stride != FEATURE_STRIDE:
        raise ValueError(f"network.stride must be {FEATURE_STRIDE}, got {config.stride}")
    expected = {"stride": grid.stride, "max_disparity": grid.max_disparity,
                "num_templates": len(pipeline_config.anchors.templates)}  # fmt: skip
    for name, value in expected.items():
        if getattr(config, name) != value:
            raise ValueError(f"network.{name} is {getattr(config, name)}, the shards have {value}")
    if grid.disparity_stride != grid.stride:
        raise ValueError("the volume needs grid.disparity_stride == grid.stride")
    multiple = 2**HOURGLASS_DOWNSAMPLINGS
    if config.num_disparities % multiple:
        raise ValueError(f"network.max_disparity must be a multiple of {config.stride * multiple}")


class StereoObjectMatchingNet(nn.Module):
    """PSMNet with the cost-volume 3D-RPN and header; every part switchable by NetworkConfig."""

    def __init__(self, config: NetworkConfig, pipeline_config: PipelineConfig) -> None:
        super().__init__()
        _check_configs(config, pipeline_config)
        self.config, self.pipeline_config = config, pipeline_config
        self.features = FeatureExtraction(config.feature_channels)
        self.regularization = CostRegularization(
            config.feature_channels, config.volume_channels, config.hourglasses
        )
        self.regression = DisparityRegression(
            config.num_disparities, config.max_disparity, config.stride
        )
        detect_channels = config.volume_channels if config.detect_on == "volume" else 1
        detect_channels += GEOMETRY_CHANNELS if config.voxel_geometry else 0
        self.rpn = (
            RPNHead(
                detect_channels,
                config.rpn_channels or config.volume_channels,
                config.num_templates,
                config.rpn_layers,
            )
            if config.detection != "none"
            else None
        )
        self.header = (
            HeaderNetwork(config, pipeline_config, detect_channels)
            if config.detection == "rpn+header"
            else None
        )
        self.stereo_frozen = False
        self.stereo_running_statistics = False
        self._init_weights()

    def freeze_stereo(self) -> None:
        """Hold the stereo network fixed (TrainConfig.freeze_stereo): no gradients, and batch
        norm in eval mode whatever train() says, so that the detector heads learn on the very
        features (running statistics, not batch ones) they will see at test time."""
        self.stereo_frozen = True
        for name in STEREO_MODULES:
            getattr(self, name).requires_grad_(False)
        self.train(self.training)

    def keep_stereo_running_statistics(self) -> None:
        """Batch norm of the stereo network normalises with its running statistics, and keeps
        them, while its weights still train (TrainConfig.batch_norm "running"): the joint stage
        then changes the features the detector heads were warmed up on only through the weights,
        not through the statistics of a batch of two crops."""
        self.stereo_running_statistics = True
        self.train(self.training)

    def train(self, mode: bool = True) -> StereoObjectMatchingNet:
        """nn.Module.train, keeping a frozen stereo network in eval mode, and the batch norms of
        a stereo network on running statistics in eval mode."""
        super().train(mode)
        if self.stereo_frozen:
            for name in STEREO_MODULES:
                getattr(self, name).eval()
        elif self.stereo_running_statistics:
            for name in STEREO_MODULES:
                for module in getattr(self, name).modules():
                    if isinstance(module, nn.modules.batchnorm._BatchNorm):
                        module.eval()
        return self

    def _init_weights(self) -> None:
        """PSMNet's initialisation: He-normal (fan out) convolutions, unit batch norms."""
        for module in self.modules():
            if isinstance(module, nn.Conv2d | nn.Conv3d | nn.ConvTranspose3d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d | nn.BatchNorm3d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
        if self.rpn is not None:
            self.rpn.reset_parameters()

    def forward(
        self,
        batch: dict[str, Any],
        rois: list[torch.Tensor] | None = None,
        roi_disparity: torch.Tensor | None = None,
    ) -> dict[str, Any]:
        """The batch of model/data/batch.py (eval needs only left, right, P2, P3) -> outputs.

        The oracles of evaluation.diagnose replace, in eval: rois, B (N_b, 6) padded px boxes fed
        to the header instead of the proposals; roi_disparity (B, H, W) px, the disparity
        RoISelect and the fusion read instead of the estimate. Outputs:

        - disparity (B, H, W) float32 px: the last hourglass's estimate;
        - disparities (training only): list of (B, H, W) float32 px, one per hourglass;
        - with detection: detection_source, what the detector read (stereo());
        - with detection: rpn_logits (B, T, D, Hs, Ws) float32 and rpn_deltas
          (B, T, D, Hs, Ws, 6) float32 (uvd.encode deltas; flat anchor index
          ((t*D + k)*Hs + j)*Ws + i = reshape(B, -1) / reshape(B, -1, 6)), proposals and
          proposal_scores (lists of B (K_b, 6) float32 px padded boxes and (K_b,) logits,
          detached);
        - with the header: rois (list of B (N_b, 6) float32 px: the proposals; in training the
          RoIs network.roi_sampling samples, with roi_assigned, B (N_b,) int64 rows of the valid
          objects or -1) and the HeaderNetwork outputs over their concatenation.
        """
        outputs = self.stereo(batch)
        return self.detect(batch, outputs, rois, roi_disparity) if self.rpn is not None else outputs

    def stereo(self, batch: dict[str, Any]) -> dict[str, Any]:
        """The stereo network alone (forward's first part): the disparity outputs of forward,
        and, where detection is on, "detection_source": what the detector reads, V
        (B, volume_channels, D, Hs, Ws) or the last aggregated cost (B, 1, D, Hs, Ws)."""
        left, right = batch["left"], batch["right"]
        if left.ndim != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(
                f"left and right must be (B, 3, H, W) alike, got {tuple(left.shape)} "
                f"and {tuple(right.shape)}"
            )
        height, width = left.shape[-2:]
        if height % INPUT_MULTIPLE or width % INPUT_MULTIPLE:
            raise ValueError(f"H and W must be multiples of {INPUT_MULTIPLE}, got {height, width}")
        with torch.no_grad() if self.stereo_frozen else nullcontext():
            volume_init = concatenation_volume(
                self.features(left), self.features(right), self.config.num_disparities
            )
            volume, costs = self.regularization(volume_init)
            kept = costs if self.training and not self.stereo_frozen else costs[-1:]
            disparities = [self.regression(cost, height, width) for cost in kept]
        outputs: dict[str, Any] = {"disparity": disparities[-1]}
        if self.training:
            outputs["disparities"] = disparities
        if self.rpn is not None:
            outputs["detection_source"] = volume if self.config.detect_on == "volume" else costs[-1]
        return outputs

    def detect(
        self,
        batch: dict[str, Any],
        stereo: dict[str, Any],
        rois: list[torch.Tensor] | None = None,
        roi_disparity: torch.Tensor | None = None,
    ) -> dict[str, Any]:
        """The detector on the outputs of stereo() (forward's second part, the same arguments):
        stereo's outputs with the detection outputs added (a new dict; stereo's is not changed),
        so that one stereo pass can feed several detector passes (evaluation.diagnose's oracles)."""
        if self.rpn is None:
            raise ValueError("network.detection is none: there is no detector to run")
        outputs = dict(stereo)
        source = outputs["detection_source"]
        height, width = batch["left"].shape[-2:]
        # The projections on the host, copied there once for the three users below.
        P2, P3 = torch.stack([batch["P2"], batch["P3"]]).detach().cpu()
        if self.config.voxel_geometry:
            geometry = voxel_geometry(P2, P3, tuple(source.shape[2:]), self.pipeline_config.grid)
            source = torch.cat([source, geometry.to(source)], dim=1)
        logits, deltas = self.rpn(source)
        grids = crop_anchor_grids(P2, P3, height, width, self.pipeline_config)
        proposals, scores = propose(logits, deltas, grids, self.config, training=self.training)
        outputs.update(rpn_logits=logits, rpn_deltas=deltas, proposals=proposals,
                       proposal_scores=scores)  # fmt: skip
        if self.header is None:
            return outputs
        if rois is None:
            rois = proposals
        if self.training:
            min_extent = float(self.pipeline_config.grid.disparity_stride)
            sampled = sample_rois(proposals, batch, self.config, min_extent)
            rois = [s.boxes for s in sampled]
            outputs["roi_assigned"] = [s.assigned for s in sampled]
        guide = outputs["disparity"] if roi_disparity is None else roi_disparity
        samples = roi_select(source, guide.detach(), rois, self.config,
                             self.pipeline_config.grid)  # fmt: skip
        if len(samples.mask):  # the share of RoI voxels whose gradient reaches the volume
            outputs["roi_kept_share"] = samples.mask.detach().mean()
        outputs["rois"] = rois
        camera = roi_camera(P2, P3, [len(r) for r in rois])
        outputs.update(self.header(samples, torch.cat(rois), camera.to(source.device)))
        return outputs
