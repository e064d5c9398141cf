"""Surface appearance at ray hits: procedural texture, Lambertian shading and LiDAR reflectance.

Texture coordinates (a, b) are the two in-face coordinates of a hit point, m: rect coordinates
for the ground and structures (fixed to the world), the box frame for objects (fixed to the
object). Shading depends on the face normal only (no view dependence), so a point has the same
colour in the left and the right image.
"""

from __future__ import annotations

import numpy as np

from pipeline.synthetic.scene import Scene
from pipeline.synthetic.texture import band_weight, cell_value, fractal_noise

#: In-face texture axes (a, b) of a box face by its normal axis (0: x faces, 1: y, 2: z).
FACE_AXIS_A = np.array([2, 0, 0])
FACE_AXIS_B = np.array([1, 2, 1])
#: Shift of the texture between the six faces of a box, m, so faces differ.
FACE_TEXTURE_SHIFT_M = 53.0
#: Octaves of the colour mix (two colours per surface) and of the brightness detail: cell m, gain.
MIX_CELLS_M = (6.0, 3.0)
MIX_GAINS = (1.0, 0.5)
MIX_CONTRAST = 3.0
DETAIL_CELLS_M = (2.0, 1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125)
DETAIL_GAINS = (1.0, 0.9, 0.8, 0.75, 0.7, 0.65, 0.6)
DETAIL_CONTRAST = 1.6
#: Facade tiles (windows, panels) on structures: tile size (a, b) m and brightness contrast.
TILE_SIZE_M = (1.6, 1.2)
TILE_CONTRAST = 0.5
#: Direction towards the light, rect (up, to the left, towards the camera), normalised below.
LIGHT_DIRECTION = np.array([-0.35, -1.0, -0.45]) / np.linalg.norm([-0.35, -1.0, -0.45])
AMBIENT = 0.4
DIFFUSE = 0.6
#: Lowest |cos| of the incidence angle used to stretch a footprint on an oblique surface.
MIN_INCIDENCE_COS = 0.03


def _face_frames(
    scene: Scene, surface: int, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """points (K, 3) rect m on one surface -> texture points (K, 3) m, face normal axis (K,)
    int64 (0 x, 1 y, 2 z of the box frame), face index (K,) int64 in 0..5 (2 axis + [positive
    side]) and outward unit normals (K, 3) rect."""
    if surface == scene.ground_id:
        axis = np.ones(len(points), dtype=np.int64)
        normals = np.zeros((len(points), 3))
        normals[:, 1] = -1.0  # the ground faces up (y points down)
        return points, axis, 2 * axis, normals
    boxes = scene.boxes
    local = boxes.to_box_frame(surface, points)
    axis = (np.abs(local) / boxes.half_sizes[surface]).argmax(axis=1)
    rows = np.arange(len(points))
    side = np.sign(local[rows, axis])
    local_normals = np.zeros_like(local)
    local_normals[rows, axis] = side
    normals = boxes.normals_to_rect(surface, local_normals)
    texture_points = points if scene.materials.world_texture[surface] else local
    return texture_points, axis, 2 * axis + (side > 0), normals


def shade_hits(
    scene: Scene,
    surface: np.ndarray,
    points: np.ndarray,
    directions: np.ndarray,
    footprint_m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """surface (M,) int ids (no sky), points (M, 3) rect m, directions (3, M) of the rays,
    footprint (M,) m across the ray at the hit -> rgb (M, 3) float32 in [0, 1] and reflectance
    (M,) float32 in [0, 1]."""
    materials = scene.materials
    rgb = np.empty((len(surface), 3), dtype=np.float32)
    reflectance = np.empty(len(surface), dtype=np.float32)
    order = np.argsort(surface, kind="stable")
    ids, starts = np.unique(surface[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    for sid, start, end in zip(ids, starts, ends, strict=True):
        members = order[start:end]
        texture_points, axis, face, normals = _face_frames(scene, int(sid), points[members])
        rows = np.arange(len(members))
        shift = materials.texture_offset[sid] + FACE_TEXTURE_SHIFT_M * face[:, None]
        a = texture_points[rows, FACE_AXIS_A[axis]] + shift[:, 0]
        b = texture_points[rows, FACE_AXIS_B[axis]] + shift[:, 1]
        rays = directions[:, members]
        incidence = np.abs(np.einsum("ij,ji->i", normals, rays)) / np.sqrt(
            np.einsum("ij,ij->j", rays, rays)
        )
        footprint = (footprint_m[members] / np.maximum(incidence, MIN_INCIDENCE_COS)).astype(
            np.float32
        )
        mix = fractal_noise(a, b, footprint, MIX_CELLS_M, MIX_GAINS)
        mix = np.clip((mix - 0.5) * MIX_CONTRAST + 0.5, 0, 1)[:, None]
        detail = DETAIL_CONTRAST * (
            fractal_noise(a, b, footprint, DETAIL_CELLS_M, DETAIL_GAINS) - 0.5
        )
        if materials.tiled[sid]:
            tiles = cell_value(a / TILE_SIZE_M[0], b / TILE_SIZE_M[1]) - 0.5
            detail += TILE_CONTRAST * band_weight(min(TILE_SIZE_M), footprint) * tiles
        brightness = np.clip(1.0 + detail, 0, None)
        lambert = np.clip(normals @ LIGHT_DIRECTION, 0, None)
        shade = (AMBIENT + DIFFUSE * lambert).astype(np.float32)
        base = materials.colour_a[sid] + mix * (materials.colour_b[sid] - materials.colour_a[sid])
        rgb[members] = np.clip(base * (brightness * shade)[:, None], 0, 1)
        reflectance[members] = np.clip(materials.reflectivity[sid] * brightness, 0, 1)
    return rgb, reflectance
