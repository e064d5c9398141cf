"""RoISelect: (u, v, d) boxes sampled from the cost volume onto R x R x R grids, and the estimated
disparity sampled with them (the 2D RoI and its occupancy).

RoI grid: a box (u_min, v_min, d_min, u_max, v_max, d_max) px is split into R cells per axis, in
axis order (d, v, u) as stages.occupancy does; cell r samples at its centre
x_min + (r + 1/2) (x_max - x_min) / R. The volume's voxel (k, j, i) stands for u = s*i + (s-1)/2,
v = s*j + (s-1)/2, d = s_d*k px (pipeline.geometry.anchors), so a sample at (u, v, d) px reads
volume index (i, j, k) = ((u - (s-1)/2) / s, (v - (s-1)/2) / s, d / s_d); outside the volume reads
zero.

Sampling modes (NetworkConfig.sampling):
- trilinear: plain trilinear interpolation;
- deep: bilinear in (u, v) on the 4 integer levels floor(k) - 1 .. floor(k) + 2, combined with
  Keys' cubic convolution weights along d (at an integer k: that level's bilinear sample);
- deep+select: deep, times a detached 0/1 mask that drops the voxels the estimated disparity
  marks as unreliable: the column's estimated disparity lies outside the RoI's d-range, or the
  voxel lies beyond the visible surface (its d is smaller than the estimate by more than one
  volume level, s_d px). Masked voxels pass exactly zero gradient.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812 - PyTorch's own spelling

from model.config import NetworkConfig
from pipeline.config import VolumeGridConfig
from pipeline.geometry.uvd import BOX_COLUMNS, D_AXIS

#: Keys' cubic convolution parameter (a = -0.5: the interpolant reproduces quadratics).
CUBIC_A = -0.5
#: Integer level offsets around floor(k) that cubic convolution reads.
CUBIC_OFFSETS = (-1, 0, 1, 2)


class RoISamples(NamedTuple):
    """The RoIs of a batch, concatenated over images (N RoIs, R cells per axis, (d, v, u));
    float32 (float64 for a float64 volume)."""

    features: torch.Tensor  # (N, c, R, R, R) float32: sampled (with select, masked) volume
    raw: torch.Tensor  # (N, c, R, R, R) float32: the samples before the mask
    mask: torch.Tensor  # (N, 1, R, R, R) float32 0/1 detached (all ones without select)
    disparity: torch.Tensor  # (N, R, R) float32 px detached: estimated disparity, (v, u) cells
    boxes: torch.Tensor  # (N, 6) float32 px: the RoIs, crop coordinates


def cell_centres(boxes: torch.Tensor, size: int) -> torch.Tensor:
    """boxes (N, 6) px -> (N, 3, R) float (u, v, d) px of the cell centres along each axis."""
    fraction = (torch.arange(size, dtype=boxes.dtype, device=boxes.device) + 0.5) / size
    low, high = boxes[:, :3, None], boxes[:, 3:, None]
    return low + fraction * (high - low)


def working_dtype(tensor: torch.Tensor) -> torch.dtype:
    """float32, or float64 for a float64 tensor: coordinates and samples are never computed in
    half precision (bfloat16 would round u to 8 px)."""
    return torch.promote_types(tensor.dtype, torch.float32)


def _normalised(index: torch.Tensor, length: int) -> torch.Tensor:
    """Index coordinates (...) along an axis of `length` -> grid_sample's [-1, 1]
    (align_corners=True: -1 and 1 are the first and last sample)."""
    return 2 * index / max(length - 1, 1) - 1


def _volume_index(centres: torch.Tensor, grid: VolumeGridConfig) -> torch.Tensor:
    """centres (N, 3, R) (u, v, d) px -> (N, 3, R) volume index coordinates (i, j, k)."""
    offset = (grid.stride - 1) / 2
    u, v, d = centres.unbind(1)
    return torch.stack([(u - offset) / grid.stride, (v - offset) / grid.stride,
                        d / grid.disparity_stride], dim=1)  # fmt: skip


def _sample_levels(volume: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """volume (c, D, Hs, Ws) one image, index (N, 3, R) (i, j, k) -> (N, c, R, R, R) trilinear
    samples (zero outside), cells (d, v, u)."""
    depth, rows, cols = volume.shape[1:]
    count, _, size = index.shape
    x = _normalised(index[:, 0], cols)[:, None, None, :].expand(count, size, size, size)
    y = _normalised(index[:, 1], rows)[:, None, :, None].expand(count, size, size, size)
    z = _normalised(index[:, 2], depth)[:, :, None, None].expand(count, size, size, size)
    where = torch.stack([x, y, z], dim=-1).reshape(1, count * size, size, size, 3)
    dtype = working_dtype(volume)
    sampled = F.grid_sample(volume[None].to(dtype), where.to(dtype), mode="bilinear",
                            padding_mode="zeros", align_corners=True)  # fmt: skip
    return sampled[0].view(len(volume), count, size, size, size).transpose(0, 1)


def cubic_weights(fraction: torch.Tensor) -> list[torch.Tensor]:
    """fraction t (...) in [0, 1) of k - floor(k) -> Keys' weights (...) of the levels at offsets
    CUBIC_OFFSETS, which sum to 1 (1 on offset 0 at t = 0)."""
    a = CUBIC_A
    weights = []
    for offset in CUBIC_OFFSETS:
        x = (fraction - offset).abs()
        near = ((a + 2) * x - (a + 3)) * x * x + 1
        far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
        weights.append(torch.where(x <= 1, near, torch.where(x < 2, far, torch.zeros_like(x))))
    return weights


def sample_volume(
    volume: torch.Tensor, boxes: torch.Tensor, size: int, mode: str, grid: VolumeGridConfig
) -> torch.Tensor:
    """volume (c, D, Hs, Ws) one image, boxes (N, 6) px -> (N, c, R, R, R) samples, cells
    (d, v, u): trilinear for "trilinear", deep (cubic along d) otherwise."""
    index = _volume_index(cell_centres(boxes, size), grid)
    if mode == "trilinear":
        return _sample_levels(volume, index)
    level = index[:, 2].floor()
    weights = cubic_weights(index[:, 2] - level)
    out = 0
    for offset, weight in zip(CUBIC_OFFSETS, weights, strict=True):
        at_level = torch.stack([index[:, 0], index[:, 1], level + offset], dim=1)
        out = out + _sample_levels(volume, at_level) * weight[:, None, :, None, None]
    return out


def sample_disparity(disparity: torch.Tensor, boxes: torch.Tensor, size: int) -> torch.Tensor:
    """disparity (H, W) px one image, boxes (N, 6) px -> (N, R, R) px bilinear at the (v, u) cell
    centres (pixel centres at integer coordinates; 0 outside the image)."""
    centres = cell_centres(boxes, size)
    height, width = disparity.shape
    count = len(boxes)
    x = _normalised(centres[:, 0], width)[:, None, :].expand(count, size, size)
    y = _normalised(centres[:, 1], height)[:, :, None].expand(count, size, size)
    where = torch.stack([x, y], dim=-1).reshape(1, count * size, size, 2)
    dtype = working_dtype(disparity)
    sampled = F.grid_sample(disparity[None, None].to(dtype), where.to(dtype), mode="bilinear",
                            padding_mode="zeros", align_corners=True)  # fmt: skip
    return sampled.view(count, size, size)


def select_mask(
    disparity: torch.Tensor, boxes: torch.Tensor, size: int, tolerance: float
) -> torch.Tensor:
    """disparity (N, R, R) px (v, u), boxes (N, 6) px -> (N, 1, R, R, R) float 0/1 (d, v, u):
    1 where the column's disparity lies in [d_min, d_max] and the cell's d >= disparity -
    tolerance px (not beyond the visible surface)."""
    d_min, d_max = boxes[:, D_AXIS, None, None], boxes[:, D_AXIS + 3, None, None]
    inside = (disparity >= d_min) & (disparity <= d_max)  # (N, R, R)
    cell_d = cell_centres(boxes, size)[:, D_AXIS]  # (N, R)
    visible = cell_d[:, :, None, None] >= disparity[:, None] - tolerance  # (N, R, R, R)
    return (inside[:, None] & visible).to(disparity.dtype)[:, None]


def occupancy(disparity: torch.Tensor, boxes: torch.Tensor, size: int) -> torch.Tensor:
    """disparity (N, R, R) px (v, u), boxes (N, 6) px -> (N, 1, R, R, R) float 0/1 (d, v, u):
    cell (a, b, c) is set where column (b, c)'s disparity falls in d-cell a, i.e.
    floor((disparity - d_min) / (d_max - d_min) * R) == a (the d_max face in cell R - 1), as
    stages.occupancy bins LiDAR points."""
    d_min, d_max = boxes[:, D_AXIS, None, None], boxes[:, D_AXIS + 3, None, None]
    inside = (disparity >= d_min) & (disparity <= d_max)
    cell = ((disparity - d_min) / (d_max - d_min) * size).floor().clamp(0, size - 1)
    levels = torch.arange(size, device=disparity.device, dtype=disparity.dtype)
    occupied = (cell[:, None] == levels[None, :, None, None]) & inside[:, None]
    return occupied.to(disparity.dtype)[:, None]


def roi_select(
    volume: torch.Tensor,
    disparity: torch.Tensor,
    rois: list[torch.Tensor],
    config: NetworkConfig,
    grid: VolumeGridConfig,
) -> RoISamples:
    """volume (B, c, D, Hs, Ws), disparity (B, H, W) px detached, rois B x (N_b, 6) px ->
    RoISamples of the N = sum N_b RoIs (sampling mode NetworkConfig.sampling, R = roi_size)."""
    size, mode = config.roi_size, config.sampling
    dtype = working_dtype(volume)
    parts: list[tuple[torch.Tensor, torch.Tensor]] = []
    for b, boxes in enumerate(rois):
        if boxes.ndim != 2 or boxes.shape[1] != BOX_COLUMNS:
            raise ValueError(f"rois[{b}] must be (N, {BOX_COLUMNS}), got {tuple(boxes.shape)}")
        boxes = boxes.detach().to(dtype)
        # Cast once an image (a no-op for a float32 volume): under autocast the bf16 volume's
        # float32 copy is kept for backward, once rather than once a cubic offset.
        parts.append((sample_volume(volume[b].to(dtype), boxes, size, mode, grid),
                      sample_disparity(disparity[b].detach(), boxes, size)))  # fmt: skip
    raw = torch.cat([p[0] for p in parts])
    estimate = torch.cat([p[1] for p in parts])
    boxes = torch.cat([r.detach().to(dtype) for r in rois])
    if mode == "deep+select":
        mask = select_mask(estimate, boxes, size, float(grid.disparity_stride))
    else:
        mask = raw.new_ones(len(raw), 1, size, size, size)
    features = raw * mask if mode == "deep+select" else raw
    return RoISamples(features, raw, mask, estimate, boxes)
