"""Metric-driven anchors on the stereo cost-volume grid, shared by the label stage and the trainer.

The grid (VolumeGridConfig: s = stride, s_d = disparity_stride, D = max_disparity / s_d):
- voxel (k, j, i) stands for u = s*i + (s-1)/2, v = s*j + (s-1)/2, d = s_d*k (px, full-resolution
  left image); the grid is D x Hs x Ws with Hs = ceil(H/s), Ws = ceil(W/s); voxel index
  (k*Hs + j)*Ws + i.
- anchor (t, k, j, i) is template t (AnchorConfig.templates) at voxel (k, j, i); the anchor grid is
  (T, D, Hs, Ws) and the flat anchor index ((t*D + k)*Hs + j)*Ws + i = t*D*Hs*Ws + voxel index.
  AnchorIndex owns that layout (flatten, unflatten, reindex_for_crop); nothing else composes it.
  "Level" means k, the disparity level, everywhere.
- the anchor's centre is (u, v, s_d*k + o_t): the voxel's u and v and its d moved by the
  template's disparity offset o_t = AnchorTemplate.disparity_offset_px, 0 <= o_t < s_d, so
  templates that differ only in o_t place anchors between the levels (a car beyond ~20 m spans
  less than one level in d).

An anchor's box: the template's 3D box (h, w, l m, rotation_y rad) whose centre is
Calibration.uvd_to_rect of the anchor's centre (u, v, d), i.e. KITTI location = centre + (0, h/2,
0); its 8 corners are projected with the frame's own P2 and P3 (uvd.corner_extents) and the
(u, v, d) extent is padded to a d-extent of at least s_d (uvd.pad_disparity). Every box returned
here is padded. Boxes are read from per-(t, k, i) tables built from the projected corners of one
row of anchors (exact for a rectified P2/P3, see _ReachTables), a few gathers an anchor.

Anchors without a box (NaN rows):
- k = 0: d = 0 is infinitely far; these voxels carry no anchors (whatever the template's
  offset) and are never labelled.
- invalid anchors: a corner less than AnchorConfig.min_corner_depth_m in front of the camera
  (rect z), the rule that also puts objects out of the volume. This happens only at large d (near
  the camera; of the default Car templates only those at yaw pi/2 and pi/4, for d > ~155 px). An
  invalid anchor is never positive; stages.rpn_targets ignores it when its centre lies in the
  padded box of an object of its class (or a neutral class), and it is negative otherwise.

Searching near a box (anchors_near, candidate_voxels) never builds the whole grid (millions of
anchors for KITTI): tables of how far anchors reach, exact for a rectified P2/P3 (see
_ReachTables), bound the IoU of every anchor from a product of per-(template, level, column) and
per-(template, level, row) factors, for all the templates searched at once. They take ~20 ms a
template to build and are cached per calibration, image size and configuration (KITTI has a
handful).

Anchors depend on the calibration only through P2 and P3: a crop by (du, dv) px maps P to
A @ P with A = [[1, 0, -du], [0, 1, -dv], [0, 0, 1]] (cu -> cu - du, cv -> cv - dv), and every
projected (u, v) moves by exactly (-du, -dv) with d unchanged, so for offsets that are multiples
of s the cropped grid's anchors are the uncropped ones shifted (tests/test_anchors.py checks this).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from pipeline.config import AnchorConfig, AnchorTemplate, PipelineConfig, VolumeGridConfig
from pipeline.geometry.boxes3d import bottom_centers, box_corners
from pipeline.geometry.calibration import Calibration
from pipeline.geometry.uvd import (
    BOX_COLUMNS,
    check_boxes,
    column_iou,
    corner_extents,
    pad_disparity,
)

#: Relative safety margin taken off the sampled lower bound of an anchor's v-extent.
_EXTENT_MARGIN = 0.01
#: Safety margin added to sampled reaches, px (rounding only: the tables are exact otherwise).
_REACH_MARGIN_PX = 1e-6
#: Relative slack of the candidate search's IoU bound test, for rounding only: the test runs in
#: float32 (under 1e-6 relative error from its casts and five roundings), so 1e-5 keeps every
#: anchor the exact bound keeps, and a few more candidates at most (their exact IoU decides).
_BOUND_SLACK = 1e-5
#: Reach tables kept per calibration, image size and configuration (KITTI has a few calibrations).
_REACH_CACHE_SIZE = 8


@dataclass(frozen=True)
class AnchorIndex:
    """The flat anchor index of a (T, D, Hs, Ws) anchor grid: ((t*D + k)*Hs + j)*Ws + i.

    shape (T, D, Hs, Ws): templates, levels, rows, columns; stride s px: a row or column is s px
    of the full-resolution image. It needs no calibration, so the loader re-indexes stored
    targets with it alone.
    """

    shape: tuple[int, int, int, int]
    stride: int

    @property
    def size(self) -> int:
        """T * D * Hs * Ws, the number of anchor indices (level 0 included)."""
        templates, depth, rows, cols = self.shape
        return templates * depth * rows * cols

    def flatten(
        self, template: np.ndarray, level: np.ndarray, row: np.ndarray, column: np.ndarray
    ) -> np.ndarray:
        """template t, level k, row j, column i (broadcastable int arrays) -> int64 flat indices
        ((t*D + k)*Hs + j)*Ws + i; ValueError for a coordinate off the grid."""
        coords = np.broadcast_arrays(*(np.asarray(x, dtype=np.int64) for x in
                                       (template, level, row, column)))  # fmt: skip
        for name, values, extent in zip("tkji", coords, self.shape, strict=True):
            if values.size and (values.min() < 0 or values.max() >= extent):
                raise ValueError(f"anchor {name} must lie in [0, {extent}) for grid {self.shape}")
        _, depth, rows, cols = self.shape
        t, k, j, i = coords
        return ((t * depth + k) * rows + j) * cols + i

    def unflatten(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """index (n,) int flat anchor indices -> template t, level k, row j, column i, each (n,)
        int64; ValueError for an index off the grid."""
        index = np.asarray(index, dtype=np.int64)
        if index.size and (index.min() < 0 or index.max() >= self.size):
            raise ValueError(f"anchor indices must lie in [0, {self.size}) for grid {self.shape}")
        t, k, j, i = np.unravel_index(index, self.shape)
        return t, k, j, i

    def crop(self, size_px: tuple[int, int]) -> AnchorIndex:
        """The index of a crop (or padding) of size (H, W) px, multiples of the stride."""
        height, width = _cells(size_px, self.stride, "crop size")
        return AnchorIndex((*self.shape[:2], height, width), self.stride)

    def reindex_for_crop(
        self, index: np.ndarray, offset_px: tuple[int, int], size_px: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """index (n,) int flat indices of this grid -> (their indices in the grid of the crop at
        offset (du, dv) px of size (H, W) px (offsets and size multiples of the stride; a crop
        may reach past the grid, as padding does): (n,) int64, and (n,) bool whether each anchor
        lies inside the crop (the index is only meaningful there).

        Voxel (k, j, i) becomes (k, j - dv/s, i - du/s); template and level are unchanged (the
        crop's anchors are this grid's shifted, see the module docstring)."""
        dv, du = _cells(offset_px[::-1], self.stride, "crop offset")
        crop = self.crop(size_px)
        t, k, j, i = self.unflatten(index)
        j, i = j - dv, i - du
        inside = (j >= 0) & (j < crop.shape[2]) & (i >= 0) & (i < crop.shape[3])
        _, depth, rows, cols = crop.shape
        return ((t * depth + k) * rows + j) * cols + i, inside


def _cells(pair_px: tuple[int, int], stride: int, what: str) -> tuple[int, int]:
    """(a, b) px, multiples of stride -> (a/s, b/s) cells; ValueError otherwise."""
    if any(int(x) % stride or int(x) < 0 for x in pair_px):
        raise ValueError(
            f"{what} {tuple(pair_px)} px must be multiples of the stride {stride} >= 0"
        )
    return int(pair_px[0]) // stride, int(pair_px[1]) // stride


class AnchorsNear(NamedTuple):
    """Anchors of some templates near one (u, v, d) box (AnchorGrid.anchors_near)."""

    index: np.ndarray  # (n,) int64 flat anchor indices, sorted (valid anchors only)
    iou: np.ndarray  # (n,) float64 IoU with the box


class _Cells(NamedTuple):
    """Candidate anchors of a search (AnchorGrid._candidates)."""

    index: np.ndarray  # (n,) int64 flat anchor indices, sorted
    table_column: np.ndarray  # (n,) int64 (t*D + k)*Ws + i, their column of the reach tables
    row: np.ndarray  # (n,) int64 j


@dataclass(frozen=True)
class _ReachTables:
    """How far the anchors of each template reach, per level k (row k = 0 unused).

    box_terms (16, T, D, Ws) float64: column_box, v_gain, v_low and v_high stacked (term first,
        so that gathering anchors gives one contiguous row a term).
    column_box (T, D, Ws, 4) float64 (u_min, d_min, u_max, d_max) px: for a rectified P2/P3 an
        anchor's u- and d-extent, and its validity, depend on its column i and level k only (the
        rect y coordinate enters neither u nor d), so one row of voxels gives them for every row;
        NaN where the anchor is invalid.
    row_reach (T, D, Hs, 2) float64 px: upper bounds on v - v_min and v_max - v over a row j; each
        corner's v-offset is monotone in u, so the row's two end columns bound it (inf where one
        of them is invalid).
    row_min_extent (T, D, Hs) float64 px: a lower bound on the v-extent over a row (0: unknown).
    level_d_range (T, D, 2) float64 px: (least d_min, greatest d_max) over a level's columns.
    level_invalid (T, D) bool: whether a level k >= 1 has a column of invalid anchors.
    v_gain, v_low, v_high (T, D, Ws, 4) float64: the v of footprint corner c of anchor (t, k, j, i)
        is v_gain * v_j + v_low (top face) or + v_high (bottom face), exactly: its centre's rect
        x and z, hence every corner's z, depend on (t, k, i) alone, and its y is linear in v_j
        (NaN where the anchor is invalid). An anchor's box is thus (u_min, v_min, d_min, u_max,
        v_max, d_max) with u and d from column_box and v_min / v_max the least top / greatest
        bottom corner v.
    """

    box_terms: np.ndarray
    row_reach: np.ndarray
    row_min_extent: np.ndarray
    level_d_range: np.ndarray
    level_invalid: np.ndarray

    @property
    def column_box(self) -> np.ndarray:
        """(T, D, Ws, 4) (u_min, d_min, u_max, d_max) px, a view of box_terms."""
        return np.moveaxis(self.box_terms[:4], 0, -1)


_REACH_CACHE: dict[tuple, _ReachTables] = {}
_NO_VOXELS = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class AnchorGrid:
    """The anchors of one frame: templates placed at every voxel through that frame's P2 and P3."""

    calib: Calibration
    height: int  # px, full-resolution left image
    width: int  # px
    grid: VolumeGridConfig
    anchors: AnchorConfig

    def __post_init__(self) -> None:
        for template in self.anchors.templates:
            if not 0 <= template.disparity_offset_px < self.grid.disparity_stride:
                raise ValueError(
                    f"template disparity_offset_px {template.disparity_offset_px} must lie in "
                    f"[0, disparity_stride = {self.grid.disparity_stride})"
                )

    @classmethod
    def for_image(
        cls, calib: Calibration, height: int, width: int, config: PipelineConfig
    ) -> AnchorGrid:
        """The anchor grid of an H x W px left image under the pipeline configuration."""
        return cls(calib, height, width, config.grid, config.anchors)

    # ----------------------------------------------------------------- indexing
    @property
    def templates(self) -> tuple[AnchorTemplate, ...]:
        """The T anchor templates, in index order."""
        return self.anchors.templates

    @property
    def voxel_shape(self) -> tuple[int, int, int]:
        """(D, Hs, Ws) voxels."""
        return self.grid.grid_shape(self.height, self.width)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """(T, D, Hs, Ws) anchors."""
        return (len(self.templates), *self.voxel_shape)

    @cached_property
    def index(self) -> AnchorIndex:
        """The flat anchor index of this grid."""
        return AnchorIndex(self.shape, self.grid.stride)

    @property
    def num_voxels(self) -> int:
        """D * Hs * Ws."""
        depth, rows, cols = self.voxel_shape
        return depth * rows * cols

    @property
    def size(self) -> int:
        """T * D * Hs * Ws, the number of anchor indices (k = 0 included)."""
        return self.index.size

    def flatten(
        self, template: np.ndarray, level: np.ndarray, row: np.ndarray, column: np.ndarray
    ) -> np.ndarray:
        """(t, k, j, i) broadcastable int arrays -> int64 flat anchor indices (AnchorIndex)."""
        return self.index.flatten(template, level, row, column)

    def unflatten(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(n,) flat anchor indices -> (t, k, j, i), each (n,) int64 (AnchorIndex)."""
        return self.index.unflatten(index)

    def reindex_for_crop(
        self, index: np.ndarray, offset_px: tuple[int, int], size_px: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices -> those of the crop at offset (du, dv) px of size (H, W) px, and which
        are inside it (AnchorIndex.reindex_for_crop)."""
        return self.index.reindex_for_crop(index, offset_px, size_px)

    def anchor_index(self, template: int | np.ndarray, voxels: np.ndarray) -> np.ndarray:
        """template(s) t (int or (n,)) and voxels (n,) int voxel indices -> (n,) int64 flat
        anchor indices t*D*Hs*Ws + voxel."""
        k, j, i = np.unravel_index(np.asarray(voxels, dtype=np.int64), self.voxel_shape)
        return self.flatten(template, k, j, i)

    @cached_property
    def axis_centres(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """u (Ws,), v (Hs,), d (D,) float64 px: what columns i, rows j and levels k stand for."""
        return self.grid.axis_centres(self.voxel_shape)

    @cached_property
    def _offsets(self) -> np.ndarray:
        """(T,) float64 px: each template's disparity offset o_t."""
        return np.array([t.disparity_offset_px for t in self.templates], dtype=np.float64)

    def anchor_disparities(self, template: int) -> np.ndarray:
        """-> (D,) float64 px: the d of the template's anchor centres per level, s_d*k + o_t
        (level 0 carries no anchors whatever it says)."""
        return self.axis_centres[2] + self._offsets[template]

    def voxel_uvd(self, voxels: np.ndarray) -> np.ndarray:
        """voxels (n,) int voxel indices -> (n, 3) float64 (u px, v px, d px) they stand for."""
        k, j, i = np.unravel_index(np.asarray(voxels, dtype=np.int64), self.voxel_shape)
        u, v, d = self.axis_centres
        return np.stack([u[i], v[j], d[k]], axis=-1)

    def split_index(self, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """anchors (n,) int flat anchor indices -> template (n,) int64 and voxel (n,) int64."""
        template, k, j, i = self.unflatten(np.asarray(anchors, dtype=np.int64).reshape(-1))
        _, rows, cols = self.voxel_shape
        return template, (k * rows + j) * cols + i

    # ----------------------------------------------------------------- boxes
    def voxel_boxes(self, voxels: np.ndarray, templates: Sequence[int] | None = None) -> np.ndarray:
        """voxels (n,) int -> (T', n, 6) float64 padded (u, v, d) boxes px of the given templates
        (all by default) at those voxels; NaN rows for k = 0 and invalid anchors."""
        voxels = np.asarray(voxels, dtype=np.int64).reshape(-1)
        templates = np.arange(len(self.templates)) if templates is None else templates
        templates = np.asarray(templates, dtype=np.int64)
        k, j, i = np.unravel_index(voxels, self.voxel_shape)
        return self._table_boxes(templates[:, None], k[None], j[None], i[None])

    def boxes(self, anchors: np.ndarray) -> np.ndarray:
        """anchors (n,) int flat anchor indices -> (n, 6) float64 padded boxes px (NaN: no box)."""
        return self._table_boxes(*self.unflatten(np.asarray(anchors).reshape(-1)))

    def all_boxes(self, dtype: type = np.float32) -> np.ndarray:
        """-> (T, D, Hs, Ws, 6) padded boxes px of the whole grid (NaN: no box), level by level.

        About 34 MB a template in float32 for a KITTI frame (1.4 million anchors): for tests and
        offline checks, never for a frame's targets.
        """
        templates, depth, rows, cols = self.shape
        out = np.full((*self.shape, BOX_COLUMNS), np.nan, dtype=dtype)
        t, j, i = (a[:, None] for a in np.meshgrid(np.arange(templates), np.arange(rows),
                                                    np.arange(cols), indexing="ij"))  # fmt: skip
        for k in range(1, depth):
            out[:, k] = self._table_boxes(t, k, j, i).reshape(templates, rows, cols, BOX_COLUMNS)
        return out

    def _table_boxes(
        self, template: np.ndarray, level: np.ndarray, row: np.ndarray, column: np.ndarray
    ) -> np.ndarray:
        """Broadcastable int arrays (t, k, j, i) -> (..., 6) float64 padded boxes px from the
        reach tables (_ReachTables: exact); NaN for k = 0 and invalid anchors."""
        _, depth, _, cols = self.shape
        t, k, j, i = np.broadcast_arrays(template, level, row, column)
        return np.stack(self._box_columns((t * depth + k) * cols + i, j), axis=-1)

    def _box_columns(self, table_column: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, ...]:
        """table_column (...) int (t*D + k)*Ws + i and row j (...) int -> the six (...) float64
        columns (u_min, v_min, d_min, u_max, v_max, d_max) px of those anchors' padded boxes."""
        at = self._reach.box_terms.reshape(16, -1)[:, table_column]  # (16, ...)
        v = self.axis_centres[1][row]
        # Least top and greatest bottom corner v (elementwise: faster than reducing an axis of 4).
        top = [at[4 + c] * v + at[8 + c] for c in range(4)]
        bottom = [at[4 + c] * v + at[12 + c] for c in range(4)]
        v_lo = np.minimum(np.minimum(top[0], top[1]), np.minimum(top[2], top[3]))
        v_hi = np.maximum(np.maximum(bottom[0], bottom[1]), np.maximum(bottom[2], bottom[3]))
        return at[0], v_lo, at[1], at[2], v_hi, at[3]

    def _projected_boxes(self, voxels: np.ndarray) -> np.ndarray:
        """voxels (n,) int -> (T, n, 6) float64 padded boxes px of every template, from the 8
        projected corners (what the reach tables are built from); NaN rows for k = 0 and invalid
        anchors."""
        voxels = np.asarray(voxels, dtype=np.int64).reshape(-1)
        boxes = np.full((len(self.templates), len(voxels), BOX_COLUMNS), np.nan)
        uvd = self.voxel_uvd(voxels)
        placed = uvd[:, 2] > 0
        for template in range(len(self.templates)):
            centres = self._centres(template, uvd[placed])
            boxes[template, placed] = self._corner_boxes(self._corners(template, centres))
        return boxes

    def _centres(self, template: int, uvd: np.ndarray) -> np.ndarray:
        """uvd (n, 3) voxel (u, v, d) px, d > 0 -> (n, 3) float64 rect m: the template's anchor
        centres there (d moved by its disparity offset)."""
        return self.calib.uvd_to_rect(uvd + [0.0, 0.0, self._offsets[template]])

    @cached_property
    def _template_offsets(self) -> np.ndarray:
        """(T, 8, 3) float64 m: each template's corners about its bottom centre (boxes3d order)."""
        sizes = [[t.h, t.w, t.l] for t in self.templates]
        yaws = [t.rotation_y for t in self.templates]
        return box_corners(sizes, np.zeros((len(sizes), 3)), yaws)

    def _corners(self, template: int, centres: np.ndarray) -> np.ndarray:
        """centres (n, 3) rect m -> (n, 8, 3) float64 corners rect m of the template there, as a
        corner-major view, which uvd.corner_extents projects without a copy."""
        template_hwl = np.array([[t.h, t.w, t.l] for t in self.templates[template : template + 1]])
        location = bottom_centers(template_hwl, centres)
        offsets = self._template_offsets[template]
        return np.moveaxis(offsets[:, None, :] + location[None, :, :], 0, 1)

    def _corner_boxes(self, corners: np.ndarray) -> np.ndarray:
        """corners (n, 8, 3) rect m -> (n, 6) float64 padded boxes px, NaN where invalid."""
        boxes = corner_extents(self.calib, corners, self.anchors.min_corner_depth_m)
        return pad_disparity(boxes, self.grid.disparity_stride)

    # ----------------------------------------------------------------- search near a box
    @cached_property
    def _reach(self) -> _ReachTables:
        """The reach tables of this grid, computed once per calibration, image size and config."""
        key = (self.calib.P2.tobytes(), self.calib.P3.tobytes(), self.height, self.width,
               self.grid, self.anchors)  # fmt: skip
        if key not in _REACH_CACHE:
            if len(_REACH_CACHE) >= _REACH_CACHE_SIZE:
                del _REACH_CACHE[next(iter(_REACH_CACHE))]
            _REACH_CACHE[key] = self._compute_reach()
        return _REACH_CACHE[key]

    def _compute_reach(self) -> _ReachTables:
        """Exact u/d tables from row 0, v bounds from the two end columns, every level k >= 1, and
        the exact v coefficients of every (t, k, i)."""
        P2 = self.calib.P2
        for name, P in (("P2", P2), ("P3", self.calib.P3)):
            if P[0, 1] != 0 or P[1, 0] != 0 or P[2, 0] != 0 or P[2, 1] != 0 or P[1, 1] <= 0:
                raise ValueError(f"{name} is not of the rectified form the anchor search assumes")
        templates, depth, rows, cols = self.shape
        levels = np.arange(1, depth)
        row_zero = (levels[:, None] * rows) * cols + np.arange(cols)  # (D-1, Ws) voxels
        column = self._projected_boxes(row_zero)
        box_terms = np.full((16, templates, depth, cols), np.nan)
        column_box = np.moveaxis(box_terms[:4], 0, -1)  # views, (T, D, Ws, 4)
        column_box[:, 1:] = column[..., [0, 2, 3, 5]].reshape(templates, depth - 1, cols, 4)
        valid = ~np.isnan(column_box[..., 1])

        # v of a corner at rect (x, y, z): (P11 y + P12 z + P13) / (P22 z + P23); the centre's y
        # solves the same equation for v_j at the centre's z: y = alpha v_j + beta.
        v_gain, v_low, v_high = (np.moveaxis(box_terms[n : n + 4], 0, -1) for n in (4, 8, 12))
        uvd = self.voxel_uvd(row_zero.reshape(-1))
        for t, template in enumerate(self.templates):
            z = self._centres(t, uvd)[:, 2:3]  # (n, 1) m
            alpha = (P2[2, 2] * z + P2[2, 3]) / P2[1, 1]
            beta = -(P2[1, 2] * z + P2[1, 3]) / P2[1, 1]
            corner_z = z + self._template_offsets[t, :4, 2]  # (n, 4) footprint corners
            depth_term = P2[2, 2] * corner_z + P2[2, 3]
            base = P2[1, 1] * (beta + template.h / 2) + P2[1, 2] * corner_z + P2[1, 3]
            coefficients = (
                P2[1, 1] * alpha / depth_term,
                (base - P2[1, 1] * template.h) / depth_term,  # top face, y - h
                base / depth_term,  # bottom face
            )
            for table, values in zip((v_gain, v_low, v_high), coefficients, strict=True):
                table[t, 1:] = np.where(valid[t, 1:, :, None], values.reshape(depth - 1, cols, 4),
                                        np.nan)  # fmt: skip

        ends = np.array([0, cols - 1])
        voxels = (levels[:, None, None] * rows + np.arange(rows)[:, None]) * cols + ends
        ends_boxes = self._projected_boxes(voxels).reshape(templates, depth - 1, rows, 2, 6)
        v = self.axis_centres[1][:, None]
        below, above = v - ends_boxes[..., 1], ends_boxes[..., 4] - v  # (T, D-1, Hs, 2)
        known = ~np.isnan(below).any(axis=-1)
        row_reach = np.zeros((templates, depth, rows, 2))
        row_reach[:, 1:, :, 0] = np.where(known, below.max(axis=-1) + _REACH_MARGIN_PX, np.inf)
        row_reach[:, 1:, :, 1] = np.where(known, above.max(axis=-1) + _REACH_MARGIN_PX, np.inf)
        extent = (ends_boxes[..., 4] - ends_boxes[..., 1]).min(axis=-1) * (1 - _EXTENT_MARGIN)
        row_min_extent = np.zeros((templates, depth, rows))
        row_min_extent[:, 1:] = np.where(known, extent, 0.0)
        level_d_range = np.stack(
            [np.where(valid, column_box[..., 1], np.inf).min(axis=2),
             np.where(valid, column_box[..., 3], -np.inf).max(axis=2)], axis=-1,
        )  # fmt: skip
        level_invalid = ~valid.all(axis=2)
        level_invalid[:, 0] = False
        return _ReachTables(box_terms, row_reach, row_min_extent, level_d_range, level_invalid)

    def valid_columns(self, template: int) -> np.ndarray:
        """-> (D, Ws) bool, whether the template's anchors in level k, column i have a box."""
        return ~np.isnan(self._reach.box_terms[0, template])

    def candidate_voxels(self, box: np.ndarray, template: int, min_iou: float) -> np.ndarray:
        """box (6,) padded px -> (n,) int64 sorted voxel indices, k >= 1: a superset of the voxels
        whose anchor of the template has IoU >= min_iou with box (min_iou = 0: IoU > 0)."""
        _, voxels = self.split_index(self.candidate_anchors(box, [template], min_iou))
        return voxels

    def candidate_anchors(
        self, box: np.ndarray, templates: Sequence[int], min_iou: float
    ) -> np.ndarray:
        """box (6,) padded px -> (n,) int64 sorted flat anchor indices of the given templates
        (sorted, distinct), k >= 1: a superset of those with IoU >= min_iou with box (min_iou =
        0: IoU > 0).

        With I the intersection, A the anchor's and B the box's volume, IoU = I / (A + B - I) <=
        I' / (max(A', I') + B - I') for any I' >= I and A' <= A. The reach tables give I' and A' as
        a product of a (t, k, i) factor (u and d, exact) and a (t, k, j) factor (v, bounds), so
        only a small block of the grid near the box is looked at, and the bound is tight. The
        templates' (t, k) pairs are searched together as one axis.
        """
        return self._candidates(box, templates, min_iou).index

    def _candidates(self, box: np.ndarray, templates: Sequence[int], min_iou: float) -> _Cells:
        """candidate_anchors, with each anchor's reach-table column and row."""
        box = check_boxes(np.reshape(box, (1, BOX_COLUMNS)), "box")[0]
        extent = np.maximum(box[3:] - box[:3], np.finfo(np.float64).tiny)
        box_volume = float(np.prod(extent))
        reach = self._reach
        templates = np.asarray(templates, dtype=np.int64)
        _, depth, rows, cols = self.shape

        def keep(fraction: np.ndarray) -> np.ndarray:
            return fraction >= min_iou if min_iou > 0 else fraction > 0

        # IoU <= I / B = f_ud(t, k, i) * f_v(t, k, j): the covered fractions of the box, d and u
        # exact per column, v bounded per row. Each factor times the other's best bounds it.
        d_range = reach.level_d_range[templates].reshape(-1, 2)  # (T'*D, 2), rows (t, k)
        d_fraction = _overlap(d_range[:, 0], d_range[:, 1], box[2], box[5]) / extent[2]
        tks = np.flatnonzero(keep(d_fraction) & (np.arange(len(d_range)) % depth > 0))
        levels = templates[tks // depth] * depth + tks % depth  # (ntk,) t*D + k
        u_lo, d_lo, u_hi, d_hi = reach.box_terms[:4].reshape(4, -1, cols)[:, levels]  # (ntk, Ws)
        inter_ud = _overlap(u_lo, u_hi, box[0], box[3]) * _overlap(d_lo, d_hi, box[2], box[5])
        area_ud = (u_hi - u_lo) * (d_hi - d_lo)
        v_below, v_above = np.moveaxis(reach.row_reach.reshape(-1, rows, 2)[levels], -1, 0)
        v = self.axis_centres[1]
        inter_v = _overlap(v - v_below, v + v_above, box[1], box[4])  # (ntk, Hs)
        f_ud, f_v = inter_ud / (extent[0] * extent[2]), inter_v / extent[1]
        columns_kept = keep(f_ud * f_v.max(axis=1, initial=0)[:, None])  # (ntk, Ws)
        rows_kept = keep(f_v * f_ud.max(axis=1, initial=0)[:, None])  # (ntk, Hs)
        min_extent = reach.row_min_extent.reshape(-1, rows)[levels]  # (ntk, Hs)
        if min_iou > 0:
            # The block's bound at a column with the best I' and least A' of the rows kept (and
            # at a row with those of the columns kept) bounds it on the whole column (row): it
            # grows with I' and falls with A'. Columns of anchors much larger than the box go.
            best_v = np.where(rows_kept, inter_v, 0).max(axis=1, initial=0)[:, None]
            least_v = np.where(rows_kept, min_extent, np.inf).min(axis=1, initial=np.inf)[:, None]
            best_ud = np.where(columns_kept, inter_ud, 0).max(axis=1, initial=0)[:, None]
            least_ud = np.where(columns_kept, area_ud, np.inf).min(axis=1, initial=np.inf)[:, None]
            columns_kept &= _bound_holds(inter_ud * best_v, area_ud * least_v, box_volume, min_iou)
            rows_kept &= _bound_holds(best_ud * inter_v, least_ud * min_extent, box_volume, min_iou)
        # Only the (t, k) with a column and a row left can hold an anchor.
        live = np.flatnonzero(columns_kept.any(axis=1) & rows_kept.any(axis=1))
        levels, columns_kept, rows_kept = levels[live], columns_kept[live], rows_kept[live]
        inter_ud, area_ud = inter_ud[live], area_ud[live]
        inter_v, min_extent = inter_v[live], min_extent[live]
        i_s, js = np.flatnonzero(columns_kept.any(axis=0)), np.flatnonzero(rows_kept.any(axis=0))
        kept = _bound_reaches(
            inter_ud[:, None, i_s], inter_v[:, js, None], area_ud[:, None, i_s],
            min_extent[:, js, None], box_volume, min_iou,
        )  # fmt: skip
        # A flat search and two divmods: a third of the time of np.nonzero on the 3-D block.
        tk_jj, ii = np.divmod(np.flatnonzero(kept), kept.shape[2])
        tk, jj = np.divmod(tk_jj, kept.shape[1])
        level, row, column = levels[tk], js[jj], i_s[ii]
        index = (level * rows + row) * cols + column
        order = slice(None) if _is_sorted(templates) else np.argsort(index)
        return _Cells(index[order], (level * cols + column)[order], row[order])

    def anchors_near(
        self,
        box: np.ndarray,
        templates: Sequence[int],
        min_iou: float,
        fallbacks: Sequence[float] = (),
    ) -> AnchorsNear:
        """box (6,) padded px -> the anchors of the templates that may reach min_iou with it (a
        superset: candidate_anchors), with their exact IoU.

        fallbacks: fractions of min_iou searched in turn while no anchor found reaches the last
        threshold searched (anchors outside a search at threshold x have IoU < x, so the first
        search to find one at x holds the best anchor); a final 0 takes every anchor that
        overlaps the box at all, so the result then always holds the box's best anchor."""
        threshold = min_iou
        near = self._near(box, templates, threshold)
        for fraction in fallbacks:
            if (near.iou >= threshold).any():
                break
            threshold = fraction * min_iou
            near = self._near(box, templates, threshold)
        return near

    def _near(self, box: np.ndarray, templates: Sequence[int], min_iou: float) -> AnchorsNear:
        """One search of anchors_near: the IoU of each candidate from its box's six columns (the
        values of pairwise_iou with boxes(index); a candidate always has a box)."""
        found = self._candidates(box, templates, min_iou)
        columns = self._box_columns(found.table_column, found.row)
        return AnchorsNear(found.index, column_iou(columns, np.asarray(box, dtype=np.float64)))

    def anchors_inside(self, region: np.ndarray, templates: Sequence[int]) -> np.ndarray:
        """region (6,) px (bounds may be +-inf) -> (n,) int64 sorted flat indices of the anchors
        of the given templates (sorted), k >= 1, whose centre (u, v, s_d*k + o_t) lies in the
        closed region."""
        j, i = self._rows_columns_inside(region)
        out = [_NO_VOXELS]
        for t in templates:
            k = self._levels_inside(region, t)
            out.append(self.flatten(t, k[:, None, None], j[None, :, None], i).reshape(-1))
        return np.concatenate(out)

    def invalid_anchors_inside(self, region: np.ndarray, templates: Sequence[int]) -> np.ndarray:
        """region (6,) px -> (n,) int64 sorted flat indices of the invalid anchors of the given
        templates (sorted) whose centre lies in it (anchors_inside).

        Found from the template's invalid (k, i) columns alone (validity does not depend on the
        row j), never listing the valid anchors of the region (a near object's region holds
        hundreds of thousands)."""
        out = [_NO_VOXELS]
        for t in templates:
            k = self._levels_inside(region, t)
            k = k[self._reach.level_invalid[t, k]]  # most regions: no level with invalid anchors
            if not len(k):
                continue
            j, i = self._rows_columns_inside(region)
            invalid = ~self.valid_columns(t)[k[:, None], i]  # (nk, ni)
            levels = np.flatnonzero(invalid.any(axis=1))
            if not len(levels) or not len(j):
                continue
            block = np.broadcast_to(invalid[levels, None, :], (len(levels), len(j), len(i)))
            at_kj, at_i = np.divmod(np.flatnonzero(block), len(i))
            at_k, at_j = np.divmod(at_kj, len(j))
            out.append(self.flatten(t, k[levels][at_k], j[at_j], i[at_i]))
        return np.concatenate(out)

    def _levels_inside(self, region: np.ndarray, template: int) -> np.ndarray:
        """region (6,) px -> (nk,) int64 sorted levels k >= 1 whose anchor centre d of the
        template, s_d*k + o_t, lies in the region's closed d extent."""
        d = self.anchor_disparities(template)
        return np.flatnonzero((np.arange(len(d)) > 0) & (d >= region[2]) & (d <= region[5]))

    def _rows_columns_inside(self, region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """region (6,) px -> rows j and columns i (each sorted int64) whose anchor centres v and
        u lie in its closed v and u extents (the same for every template)."""
        region = np.asarray(region, dtype=np.float64).reshape(BOX_COLUMNS)
        u, v, _ = self.axis_centres
        j = np.flatnonzero((v >= region[1]) & (v <= region[4]))
        i = np.flatnonzero((u >= region[0]) & (u <= region[3]))
        return j, i


def _bound_reaches(
    inter_ud: np.ndarray,
    inter_v: np.ndarray,
    area_ud: np.ndarray,
    min_extent: np.ndarray,
    box_volume: float,
    min_iou: float,
) -> np.ndarray:
    """The candidate search's bound on a block: I' = inter_ud * inter_v and A' = area_ud *
    min_extent (broadcast to (ntk, nj, ni)) -> (ntk, nj, ni) bool, I' / (max(A', I') + B - I') >=
    min_iou (> 0 for min_iou = 0); False where A' is NaN (invalid anchors).

    Tested by _bound_holds in float32, whose slack keeps rounding from dropping an anchor; it is
    at most I' / B, so it keeps no anchor that the factors ruled out. A bound only: float32
    halves the block's memory traffic. IoU > 0 (min_iou = 0) stays float64, where a product of
    small overlaps must not underflow.
    """
    block = np.float32 if min_iou > 0 else np.float64
    inter = inter_ud.astype(block) * inter_v.astype(block)
    volume = area_ud.astype(block) * min_extent.astype(block)
    if min_iou <= 0:
        return (inter > 0) & ~np.isnan(volume)
    return _bound_holds(inter, volume, box_volume, min_iou)


def _bound_holds(
    inter: np.ndarray, volume: np.ndarray, box_volume: float, min_iou: float
) -> np.ndarray:
    """I' and A' (...) float32 or float64 -> (...) bool, I' / (max(A', I') + B - I') >= min_iou,
    tested as I' (1 + min_iou) >= min_iou (max(A', I') + B) in their dtype (the scalars cast to
    it) with the relative slack of _BOUND_SLACK: it holds wherever the exact bound does, so no
    anchor reaching min_iou is dropped; NaN (invalid anchors) gives False."""
    scalar = inter.dtype.type
    with np.errstate(invalid="ignore"):
        reach = np.maximum(volume, inter) + scalar(box_volume)
        return inter * scalar(1 + min_iou) >= scalar(min_iou * (1 - _BOUND_SLACK)) * reach


def _is_sorted(values: np.ndarray) -> bool:
    """Whether a 1-D array is strictly increasing."""
    return bool(np.all(np.diff(values) > 0))


def _overlap(low: np.ndarray, high: np.ndarray, box_low: float, box_high: float) -> np.ndarray:
    """Intervals [low, high] (...) px and one interval px -> (...) float64 overlap length px, 0
    where none or where the interval is NaN."""
    overlap = np.minimum(high, box_high) - np.maximum(low, box_low)
    return np.where(overlap > 0, overlap, 0.0)
