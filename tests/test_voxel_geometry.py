"""The detector's geometry channels: each voxel's rect height and depth, from the crop's P2, P3."""

from __future__ import annotations

import numpy as np
import torch

from model.network.voxel_geometry import DEPTH_SCALE_M, HEIGHT_SCALE_M, voxel_geometry
from pipeline.config import VolumeGridConfig
from pipeline.io.calib import read_calibration
from pipeline.testdata import SAMPLE_KITTI_OBJECT

GRID = VolumeGridConfig(max_disparity=96)
SHAPE = (GRID.num_disparities, 20, 40)


def _projections(calib, shift_u: float = 0.0, shift_v: float = 0.0) -> tuple[torch.Tensor, ...]:
    move = np.array([[1.0, 0.0, -shift_u], [0.0, 1.0, -shift_v], [0.0, 0.0, 1.0]])
    return tuple(torch.from_numpy(move @ P)[None] for P in (calib.P2, calib.P3))


def test_channels_are_the_voxels_rect_height_and_depth() -> None:
    calib = read_calibration(SAMPLE_KITTI_OBJECT / "training" / "calib" / "000000.txt")
    channels = voxel_geometry(*_projections(calib), SHAPE, GRID)[0].double().numpy()
    assert channels.shape == (2, *SHAPE)
    k, j, i = np.meshgrid(np.arange(1, SHAPE[0]), np.arange(SHAPE[1]), np.arange(SHAPE[2]),
                          indexing="ij")  # fmt: skip
    uvd = np.stack([4 * i + 1.5, 4 * j + 1.5, 4.0 * k], axis=-1)
    exact = calib.uvd_to_rect(uvd)
    height, depth = channels[0, 1:] * HEIGHT_SCALE_M, channels[1, 1:] * DEPTH_SCALE_M
    inside = (np.abs(exact[..., 1]) < 2 * HEIGHT_SCALE_M) & (exact[..., 2] < 2 * DEPTH_SCALE_M)
    assert inside.mean() > 0.3
    # The pinhole inverse without P2's and P3's translations: within 0.5 % (and 2 cm).
    np.testing.assert_allclose(depth[inside], exact[..., 2][inside], rtol=5e-3)
    np.testing.assert_allclose(height[inside], exact[..., 1][inside], rtol=5e-3, atol=0.02)
    # Level 0 (infinitely far) and far-off rows are clipped, not infinite.
    assert np.isfinite(channels).all() and np.abs(channels).max() <= 2.0


def test_a_crop_sees_the_full_images_voxels_moved() -> None:
    calib = read_calibration(SAMPLE_KITTI_OBJECT / "training" / "calib" / "000000.txt")
    full = voxel_geometry(*_projections(calib), SHAPE, GRID)[0]
    crop = voxel_geometry(*_projections(calib, 8.0, 12.0), (SHAPE[0], 10, 20), GRID)[0]
    # Up to the millimetres that moving P2 and P3 changes in their baseline (translations).
    torch.testing.assert_close(crop, full[:, :, 3:13, 2:22], rtol=0, atol=2e-4)
