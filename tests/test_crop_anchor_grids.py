"""Crops read their anchor boxes from grids shared by their calibration (model.network.rpn).

A crop's boxes must be those of the crop's own AnchorGrid (the same NaN, the same float32 values),
crops of one calibration must share a few grids, and a crop's boxes must not depend on which
crops came before it (the cache is an optimisation, never a state the training sees).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.network import rpn
from pipeline.config import PipelineConfig
from pipeline.geometry.anchors import AnchorGrid
from pipeline.geometry.calibration import Calibration
from pipeline.io.calib import read_calibration

CROP = (256, 512)  # the full preset's (H, W) px
IMAGE = (375, 1242)  # KITTI's (H, W) px of the 2011_09_26 calibration
STRIDE = PipelineConfig().grid.stride
ANCHORS_PROBED = 20_000


def _crop_projections(calib, offset: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    du, dv = offset
    move = np.array([[1.0, 0.0, -du], [0.0, 1.0, -dv], [0.0, 0.0, 1.0]])
    return move @ calib.P2, move @ calib.P3


def _crop_grid(calib, offset: tuple[int, int]) -> rpn.CropAnchorGrid:
    P2, P3 = _crop_projections(calib, offset)
    (grid,) = rpn.crop_anchor_grids(torch.from_numpy(P2[None]), torch.from_numpy(P3[None]),
                                    *CROP, PipelineConfig())  # fmt: skip
    return grid


def _offsets(count: int, seed: int) -> list[tuple[int, int]]:
    """Random crop offsets (du, dv) px, multiples of the stride, keeping the crop inside."""
    rng = np.random.default_rng(seed)
    columns = (IMAGE[1] - CROP[1]) // STRIDE + 1
    rows = (IMAGE[0] - CROP[0]) // STRIDE + 1
    corners = [(0, 0), (STRIDE * (columns - 1), STRIDE * (rows - 1))]
    drawn = [(STRIDE * int(rng.integers(columns)), STRIDE * int(rng.integers(rows)))
             for _ in range(count - len(corners))]  # fmt: skip
    return corners + drawn


@pytest.fixture()
def calib(kitti_object: Path):
    rpn._SHARED_GRIDS.clear()
    yield read_calibration(kitti_object / "testing" / "calib" / "000000.txt")
    rpn._SHARED_GRIDS.clear()


def test_crop_boxes_are_those_of_the_crops_own_grid(calib) -> None:
    rng = np.random.default_rng(1)
    for offset in _offsets(4, seed=2):
        grid = _crop_grid(calib, offset)
        own = AnchorGrid.for_image(Calibration.from_projections(*_crop_projections(calib, offset)),
                                   *CROP, PipelineConfig())  # fmt: skip
        assert grid.shape == own.shape
        anchors = rng.integers(0, int(np.prod(own.shape)), ANCHORS_PROBED)
        got, expected = grid.boxes(anchors), own.boxes(anchors)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
        assert 0.05 < np.isnan(expected[:, 0]).mean() < 0.5  # k = 0 and invalid anchors
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(got.astype(np.float32), expected.astype(np.float32))


def test_crops_of_one_calibration_share_a_few_grids(calib) -> None:
    grids = [_crop_grid(calib, offset) for offset in _offsets(30, seed=3)]
    shared = {id(grid.shared) for grid in grids}
    # cu of the crops spans the image width less the crop's (730 px): three 512 px blocks.
    assert 2 <= len(shared) <= 3
    assert len(rpn._SHARED_GRIDS) == len(shared)


def test_a_crops_boxes_do_not_depend_on_the_crops_before_it(calib) -> None:
    anchors = np.random.default_rng(4).integers(0, 6 * 48 * 64 * 128, ANCHORS_PROBED)
    first, second = (25 * STRIDE, 0), (90 * STRIDE, 5 * STRIDE)  # cu 509.6 and 249.6 px
    grids = [_crop_grid(calib, o) for o in (first, second)]
    assert grids[0].shared is grids[1].shared  # the grid the first crop made serves the second
    before = [grid.boxes(anchors) for grid in grids]
    rpn._SHARED_GRIDS.clear()
    after = [_crop_grid(calib, o).boxes(anchors) for o in (second, first)][::-1]
    for a, b in zip(before, after, strict=True):
        assert a.tobytes() == b.tobytes()
