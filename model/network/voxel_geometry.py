"""Where each voxel of the cost volume is in 3D: the detector's geometry channels.

The 3D-RPN and the header are convolutions, equivariant to shifts in (u, v, d): from V alone they
cannot tell how high above the road or how far away a voxel is, and every random training crop
moves the image. Yet that is what tells a car from a wall or a pole: a box about 1.5 m high
standing on the ground, at a depth that sets its size in voxels. NetworkConfig.voxel_geometry
gives the detector, next to V, each voxel's rect height y and depth z from the crop's own P2 and
P3 (Calibration.uvd_to_rect at the principal point's column, the same point for every crop of
a frame, broadcast over the columns: P2's and P3's small translations make them vary along u by
well under 0.5 %).

Voxel (k, j, i) is the point of VolumeGridConfig.axis_centres; level k = 0 (d = 0, infinitely
far, no anchors) takes d = MIN_DISPARITY_PX instead. Channels: y / HEIGHT_SCALE_M and
z / DEPTH_SCALE_M, each clipped to [-CHANNEL_CLIP, CHANNEL_CLIP].
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.config import VolumeGridConfig
from pipeline.geometry.calibration import Calibration

#: Geometry channels added to the detector's input.
GEOMETRY_CHANNELS = 2
#: Scales of rect y (down, camera at 0, KITTI's road at about +1.65 m) and z, m: cars then span
#: about [0, 0.8] in height and [0, 1.5] in depth.
HEIGHT_SCALE_M = 2.0
DEPTH_SCALE_M = 40.0
CHANNEL_CLIP = 2.0
#: Disparity standing for level 0, px.
MIN_DISPARITY_PX = 0.5


def voxel_height_depth(
    calib: Calibration, shape: tuple[int, int, int], grid: VolumeGridConfig
) -> tuple[np.ndarray, np.ndarray]:
    """shape (D, Hs, Ws) of a crop's volume -> rect y and z (D, Hs, 1) float64 m of its voxels
    (module docstring), exact (Calibration.uvd_to_rect) at the principal point's column, to
    broadcast over the columns."""
    _, v, d = grid.axis_centres(shape)
    d = np.maximum(d, MIN_DISPARITY_PX)
    uvd = np.stack(np.broadcast_arrays(calib.cu, v[None, :], d[:, None]), axis=-1)
    rect = calib.uvd_to_rect(uvd)  # (D, Hs, 3)
    return rect[..., 1:2], rect[..., 2:3]


def voxel_geometry(
    P2: torch.Tensor, P3: torch.Tensor, shape: tuple[int, int, int], grid: VolumeGridConfig
) -> torch.Tensor:
    """P2, P3 (B, 3, 4) crop projections, shape (D, Hs, Ws) -> (B, GEOMETRY_CHANNELS, D, Hs, Ws)
    float32 channels of the module docstring."""
    channels = []
    for p2, p3 in zip(P2.detach().cpu().double().numpy(), P3.detach().cpu().double().numpy(),
                      strict=True):  # fmt: skip
        y, z = voxel_height_depth(Calibration.from_projections(p2, p3), shape, grid)
        scaled = [np.broadcast_to(c, shape) for c in (y / HEIGHT_SCALE_M, z / DEPTH_SCALE_M)]
        channels.append(np.clip(np.stack(scaled), -CHANNEL_CLIP, CHANNEL_CLIP))
    return torch.from_numpy(np.stack(channels)).float()
