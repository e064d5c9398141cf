"""Procedural textures: 2D value noise on a hashed lattice, summed over octaves, band-limited.

A texture is a deterministic function of a surface point's two in-surface coordinates (a, b) in
metres, so a scene point looks the same from every camera: left and right images form a true
stereo pair. Each octave fades from full weight where its cell spans two sample footprints (the
width a pixel or a LiDAR beam covers on the surface) to none where it spans one, which keeps the
images free of aliasing that would differ between the two views.
"""

from __future__ import annotations

from functools import cache

import numpy as np

#: Side of the square lattice of random values, cells (a power of two: indices wrap with a mask).
LATTICE_SIZE = 256
_LATTICE_MASK = LATTICE_SIZE - 1
#: Seed of the lattice: the same texture function for every frame and every seed.
LATTICE_SEED = 20_110_926
#: Offset between octaves in lattice cells, so octaves are uncorrelated.
OCTAVE_SHIFT_CELLS = (37.0, 91.0)
#: An octave has full weight where its cell spans this many footprints or more ...
FULL_WEIGHT_FOOTPRINTS = 2.0
#: ... and none where it spans this many or fewer (value noise changes at most once per cell:
#: one sample per cell is its Nyquist limit).
ZERO_WEIGHT_FOOTPRINTS = 1.0


_ROW = LATTICE_SIZE + 1  # row length of the padded lattice


@cache
def lattice() -> np.ndarray:
    """((LATTICE_SIZE + 1) ** 2,) float32 in [0, 1): the flattened random lattice, padded with a
    copy of its first row and column so the four cells around any wrapped index are in range."""
    rng = np.random.default_rng(LATTICE_SEED)
    table = rng.random((LATTICE_SIZE, LATTICE_SIZE), dtype=np.float32)
    return np.pad(table, ((0, 1), (0, 1)), mode="wrap").ravel()


def _lattice_index(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a, b (N,) float64 in cells -> flat indices (N,) int64 of cell (floor a, floor b) in the
    padded lattice, and the fractional parts (N,) float32 of a and b."""
    fa, fb = np.floor(a), np.floor(b)
    index = (fa.astype(np.int64) & _LATTICE_MASK) * _ROW + (fb.astype(np.int64) & _LATTICE_MASK)
    return index, (a - fa).astype(np.float32), (b - fb).astype(np.float32)


def value_noise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a, b (N,) float64 in cells -> (N,) float32 in [0, 1]: smooth (C1) bilinear value noise."""
    table = lattice()
    index, sa, sb = _lattice_index(a, b)
    sa = sa * sa * (3 - 2 * sa)
    sb = sb * sb * (3 - 2 * sb)
    v00 = table[index]
    v01 = table[index + 1]
    v10 = table[index + _ROW]
    v11 = table[index + (_ROW + 1)]
    near = v00 + sa * (v10 - v00)
    far = v01 + sa * (v11 - v01)
    return near + sb * (far - near)


def cell_value(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a, b (N,) float64 in cells -> (N,) float32 in [0, 1): one random value per whole cell."""
    return lattice()[_lattice_index(a, b)[0]]


def band_weight(cell_m: float, footprint_m: np.ndarray) -> np.ndarray:
    """footprint (N,) float32 m -> (N,) float32 in [0, 1], the weight of an octave of cell_m m."""
    cells_per_footprint = cell_m / np.maximum(footprint_m, np.float32(1e-6))
    span = FULL_WEIGHT_FOOTPRINTS - ZERO_WEIGHT_FOOTPRINTS
    return np.clip((cells_per_footprint - ZERO_WEIGHT_FOOTPRINTS) / span, 0, 1).astype(np.float32)


def fractal_noise(
    a: np.ndarray,
    b: np.ndarray,
    footprint_m: np.ndarray,
    cells_m: tuple[float, ...],
    gains: tuple[float, ...],
) -> np.ndarray:
    """a, b (N,) float64 m, footprint (N,) float32 m -> (N,) float32 in [0, 1], mean 0.5.

    The gain-weighted sum of value-noise octaves of the given cell sizes; an octave whose cell is
    too small for the footprint is replaced by its mean, 0.5, so the mean brightness is kept.
    """
    total = np.zeros(len(a), dtype=np.float32)
    for octave, (cell, gain) in enumerate(zip(cells_m, gains, strict=True)):
        weight = band_weight(cell, footprint_m)
        live = np.flatnonzero(weight > 0)
        if live.size == 0:
            continue
        shift_a = octave * OCTAVE_SHIFT_CELLS[0]
        shift_b = octave * OCTAVE_SHIFT_CELLS[1]
        noise = value_noise(a[live] / cell + shift_a, b[live] / cell + shift_b)
        total[live] += np.float32(gain) * weight[live] * (noise - np.float32(0.5))
    return np.float32(0.5) + total / np.float32(sum(gains))
