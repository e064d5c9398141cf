"""The 3D-RPN on the cost volume and its proposals, in (u, v, d) with pipeline.geometry.anchors'
anchors.

Per voxel (k, j, i) and template t the head predicts an objectness logit and the 6 deltas of
pipeline.geometry.uvd.encode, on the same (T, D, Hs, Ws) grid as the batch's anchor_labels.
Proposals, per image (Faster R-CNN): the pre_nms_proposals best-scoring anchors (probability at
least proposal_min_score) among those with a box (k >= 1, with a box),
decoded with pipeline.geometry.uvd.decode against AnchorGrid.boxes, padded to a d-extent of at
least the disparity stride (pipeline.geometry.uvd.pad_disparity), greedy axis-aligned 3D NMS at
nms_iou (pipeline.geometry.uvd.pairwise_iou), the best `proposals` kept; at prediction the
test_ counts (NetworkConfig.proposal_counts), as Faster R-CNN keeps other counts at test time.
Proposals carry no gradient.

The anchor grid of a crop comes from the crop's P2 and P3 alone (pipeline.geometry.anchors), so the
calibration built here is Calibration.from_projections (placeholders for the other matrices,
none of them used). Crops of one
calibration read their boxes from a shared, cached grid (CropAnchorGrid): a crop's own box tables
cost about 60 ms to build, and every random crop has another P2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from model.config import NetworkConfig
from model.network.device import float32
from pipeline.config import PipelineConfig, VolumeGridConfig
from pipeline.geometry.anchors import AnchorGrid, AnchorIndex
from pipeline.geometry.calibration import Calibration
from pipeline.geometry.uvd import BOX_COLUMNS, decode, pad_disparity, pairwise_iou

#: Standard deviation of the initial output convolutions (Faster R-CNN's RPN).
OUTPUT_INIT_STD = 0.01
#: Initial objectness probability of every anchor (RetinaNet's prior): with a loss over all
#: anchors, millions of negatives at p = 0.5 would swamp the first steps.
OBJECTNESS_PRIOR = 0.01
#: Predicted log-extent deltas are clamped to this before decoding (detectron2's
#: log(1000 / 16)), so one wild prediction cannot overflow exp.
MAX_LOG_DELTA = math.log(1000.0 / 16)
#: Crops share anchor grids (CropAnchorGrid): (v, u) px by which a shared grid is larger than
#: the crop. At the full preset's 256 x 512 px crops a shared grid is 512 x 1024 px (about 10 MB
#: of box tables, built once in under a second), and the crops of one KITTI calibration (1242 x
#: 375 px images) fall into three of them.
SHARED_GRID_BLOCK_PX = (256, 512)
#: Shared grids kept, least recently used dropped first: KITTI's five calibrations need 15.
SHARED_GRID_CACHE_SIZE = 24
#: Decimals a shared grid's P2 and P3 are rounded to (1e-9 px at most): crops of one calibration
#: then give identical bytes however their offsets rounded (boxes agree to about 1e-11 px).
SHARED_GRID_DECIMALS = 9
_SHARED_GRIDS: dict[tuple, AnchorGrid] = {}


class RPNHead(nn.Module):
    """3D convolutions and ReLUs (the first 3x3x3, each further one dilated twice as much as the
    last, so that a voxel sees a car-sized neighbourhood), then 1x1x1 objectness and delta
    convolutions per template."""

    def __init__(self, in_channels: int, hidden: int, templates: int, layers: int = 1) -> None:
        super().__init__()
        self.templates = templates
        convs: list[nn.Module] = []
        for layer in range(layers):
            dilation = 2**layer
            convs += [nn.Conv3d(in_channels if layer == 0 else hidden, hidden, 3, 1, dilation,
                                dilation=dilation), nn.ReLU(inplace=True)]  # fmt: skip
        self.conv = nn.Sequential(*convs)
        self.objectness = nn.Conv3d(hidden, templates, 1)
        self.deltas = nn.Conv3d(hidden, templates * BOX_COLUMNS, 1)

    def reset_parameters(self) -> None:
        """Small normal output weights (Faster R-CNN), zero delta biases and objectness biases
        at the prior OBJECTNESS_PRIOR (RetinaNet)."""
        for conv in (self.objectness, self.deltas):
            nn.init.normal_(conv.weight, std=OUTPUT_INIT_STD)
            nn.init.zeros_(conv.bias)
        nn.init.constant_(
            self.objectness.bias, -math.log((1 - OBJECTNESS_PRIOR) / OBJECTNESS_PRIOR)
        )

    def forward(self, volume: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """volume (B, c, D, Hs, Ws) -> logits (B, T, D, Hs, Ws) float32 and deltas
        (B, T, D, Hs, Ws, 6) float32 (du, dv, dd, lu, lv, ld) of pipeline.geometry.uvd.encode."""
        hidden = self.conv(volume)
        batch, _, depth, rows, cols = volume.shape
        # The output convolutions in float32 also under autocast: a bf16 delta is rounded by up
        # to 0.4 %, a bf16 logit near the prior's -4.6 by up to 0.016.
        with float32(hidden):
            hidden = hidden.float()
            deltas = self.deltas(hidden).view(batch, self.templates, BOX_COLUMNS, depth, rows, cols)
            return self.objectness(hidden), deltas.permute(0, 1, 3, 4, 5, 2)


@dataclass(frozen=True, eq=False)
class CropAnchorGrid:
    """The anchors of one crop, read from a grid shared by the crops of its calibration.

    Anchors move with the image: moving P2 and P3 by (e_u, e_v) px (whole strides) moves every
    anchor box by the same, so the box at voxel (k, j, i) of the crop is the shared grid's box at
    (k, j + e_v / s, i + e_u / s) less (e_u, e_v). The shared grid builds its box tables once
    (pipeline.geometry.anchors); a crop's own would be built for every crop, since every crop
    offset gives another P2. shape, grid and boxes are AnchorGrid's, of the crop.
    """

    shared: AnchorGrid
    offset_px: tuple[int, int]  # (e_u, e_v): the crop's top-left pixel in the shared grid
    shape: tuple[int, int, int, int]  # (T, D, H / s, W / s) of the crop

    @property
    def grid(self) -> VolumeGridConfig:
        """The volume grid's configuration (strides, disparity range), AnchorGrid.grid."""
        return self.shared.grid

    def boxes(self, anchors: np.ndarray) -> np.ndarray:
        """anchors (n,) int flat anchor indices of the crop -> (n, 6) float64 padded (u, v, d)
        boxes px of the crop (NaN: no box), AnchorGrid.boxes of the crop's own grid."""
        stride = self.shared.grid.stride
        template, level, row, column = AnchorIndex(self.shape, stride).unflatten(
            np.asarray(anchors).reshape(-1)
        )
        e_u, e_v = self.offset_px
        shared = self.shared.flatten(template, level, row + e_v // stride, column + e_u // stride)
        return self.shared.boxes(shared) - np.array([e_u, e_v, 0.0, e_u, e_v, 0.0])


def _moved(P: np.ndarray, e_u: int, e_v: int) -> np.ndarray:
    """P (3, 4) -> the projection of the same cameras onto the image moved by (e_u, e_v) px,
    rounded to SHARED_GRID_DECIMALS so that every crop of a calibration gives the same bytes."""
    move = np.array([[1.0, 0.0, e_u], [0.0, 1.0, e_v], [0.0, 0.0, 1.0]])
    return np.round(move @ P, SHARED_GRID_DECIMALS)


def _shared_grid(
    P2: np.ndarray, P3: np.ndarray, height: int, width: int, config: PipelineConfig
) -> CropAnchorGrid:
    """The CropAnchorGrid of a crop's P2, P3 (3, 4) float64 and size H x W px.

    The crop's principal point (cu, cv) is moved by whole strides to the next multiple of
    SHARED_GRID_BLOCK_PX (each axis), the same point for every crop of a calibration whose cu
    (cv) lies in one block; the shared grid spans the crop plus a block each way.
    """
    stride = config.grid.stride
    block_v, block_u = SHARED_GRID_BLOCK_PX
    base_u, base_v = (stride * math.floor(P2[a, 2] / stride) for a in (0, 1))
    e_u = block_u * math.ceil(base_u / block_u) - base_u
    e_v = block_v * math.ceil(base_v / block_v) - base_v
    P2_shared, P3_shared = _moved(P2, e_u, e_v), _moved(P3, e_u, e_v)
    size = (height + block_v, width + block_u)
    key = (P2_shared.tobytes(), P3_shared.tobytes(), size, config.grid, config.anchors)
    shared = _SHARED_GRIDS.pop(key, None)
    if shared is None:
        if len(_SHARED_GRIDS) >= SHARED_GRID_CACHE_SIZE:
            del _SHARED_GRIDS[next(iter(_SHARED_GRIDS))]  # the least recently used
        shared = AnchorGrid.for_image(
            Calibration.from_projections(P2_shared, P3_shared), *size, config
        )
    _SHARED_GRIDS[key] = shared
    shape = (len(config.anchors.templates), *config.grid.grid_shape(height, width))
    return CropAnchorGrid(shared, (e_u, e_v), shape)


def crop_anchor_grids(
    P2: torch.Tensor, P3: torch.Tensor, height: int, width: int, config: PipelineConfig
) -> list[CropAnchorGrid]:
    """P2, P3 (B, 3, 4) float64 crop projections -> B anchor grids of H x W px crops, each read
    from a grid cached by its calibration and crop offset block (CropAnchorGrid)."""
    P2, P3 = P2.detach().cpu().numpy(), P3.detach().cpu().numpy()
    return [_shared_grid(np.asarray(p2, np.float64), np.asarray(p3, np.float64), height, width,
                         config) for p2, p3 in zip(P2, P3, strict=True)]  # fmt: skip


#: Rows of the suppression matrix computed at once on a GPU (nms_by_matrix): a block of 512 x
#: 8,000 boxes (the test-time pre-NMS count of the tiny preset) is about 50 MB a float array.
NMS_BLOCK_ROWS = 512


def nms(boxes: torch.Tensor, threshold: float, keep: int) -> torch.Tensor:
    """boxes (n, 6) padded px, sorted best first -> (m,) int64 indices of at most `keep` boxes:
    greedy, dropping each box whose IoU with a kept one exceeds threshold. On the CPU each kept
    box is compared with the boxes still alive only, so the cost is O(n * keep), not O(n^2); on
    a GPU, nms_by_matrix (the same boxes kept)."""
    if boxes.device.type != "cpu":
        return nms_by_matrix(boxes, threshold, keep)
    array = boxes.detach().float().cpu().numpy()
    alive = np.ones(len(array), dtype=bool)
    kept: list[int] = []
    while len(kept) < keep:
        remaining = np.flatnonzero(alive)
        if not len(remaining):
            break
        best, rest = remaining[0], remaining[1:]
        kept.append(int(best))
        alive[best] = False
        if len(rest):
            iou = pairwise_iou(array[best : best + 1], array[rest])[0]
            alive[rest[iou > threshold]] = False
    return torch.as_tensor(kept, dtype=torch.int64, device=boxes.device)


def nms_by_matrix(boxes: torch.Tensor, threshold: float, keep: int) -> torch.Tensor:
    """nms for boxes on a GPU: which box suppresses which (IoU > threshold, an (n, n) bool
    matrix) computed there in blocks of NMS_BLOCK_ROWS rows and copied to the host once, then the
    greedy pass over it on the host; rather than a host round trip for every kept box."""
    boxes = boxes.detach().float()
    suppresses = torch.cat(
        [pairwise_iou(boxes[start : start + NMS_BLOCK_ROWS], boxes) > threshold
         for start in range(0, len(boxes), NMS_BLOCK_ROWS)]
    ).cpu().numpy() if len(boxes) else np.zeros((0, 0), dtype=bool)  # fmt: skip
    alive = np.ones(len(boxes), dtype=bool)
    kept: list[int] = []
    while len(kept) < keep and alive.any():
        best = int(alive.argmax())  # the best box still alive (boxes are sorted best first)
        kept.append(best)
        alive &= ~suppresses[best]
        alive[best] = False
    return torch.as_tensor(kept, dtype=torch.int64, device=boxes.device)


@torch.no_grad()
def propose(
    logits: torch.Tensor,
    deltas: torch.Tensor,
    grids: list[CropAnchorGrid] | list[AnchorGrid],
    config: NetworkConfig,
    *,
    training: bool,
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """logits (B, T, D, Hs, Ws), deltas (B, T, D, Hs, Ws, 6) -> per image proposals (K, 6)
    float32 padded (u, v, d) px boxes of the crop and their logits (K,), best first (float32 also
    under autocast: bfloat16 would round u to 8 px). `training` picks the proposal counts
    (NetworkConfig.proposal_counts) and has no default: prediction that forgot it would have
    kept the training step's."""
    logits, deltas = logits.float(), deltas.float()
    pre_nms, kept_count = config.proposal_counts(training)
    boxes_out, scores_out = [], []
    for b, grid in enumerate(grids):
        if tuple(logits.shape[1:]) != grid.shape:
            raise ValueError(
                f"rpn_logits grid {tuple(logits.shape[1:])} != anchor grid {grid.shape}"
            )
        # Level k = 0 carries no anchors; invalid anchors (a corner too near the camera, only at
        # large d) decode to NaN and are dropped after the top-k, which needs no reach tables.
        scores = logits[b].clone()
        scores[:, 0] = -math.inf
        scores = scores.reshape(-1)
        count = min(pre_nms, scores.numel() - grid.shape[2] * grid.shape[3])
        top_scores, top = scores.topk(count)
        above = top_scores.sigmoid() >= config.proposal_min_score
        top_scores, top = top_scores[above], top[above]
        anchors = torch.as_tensor(grid.boxes(top.cpu().numpy()), dtype=torch.float32,
                                  device=deltas.device)  # fmt: skip
        has_box = ~torch.isnan(anchors).any(dim=1)
        top_scores, top, anchors = top_scores[has_box], top[has_box], anchors[has_box]
        chosen = deltas[b].reshape(-1, BOX_COLUMNS)[top]
        chosen = torch.cat([chosen[:, :3], chosen[:, 3:].clamp(max=MAX_LOG_DELTA)], dim=1)
        boxes = pad_disparity(decode(chosen, anchors), grid.grid.disparity_stride)
        kept = nms(boxes, config.nms_iou, kept_count)
        boxes_out.append(boxes[kept])
        scores_out.append(top_scores[kept])
    return boxes_out, scores_out
