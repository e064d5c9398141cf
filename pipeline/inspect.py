"""`python -m pipeline inspect`: pictures of one frame, drawn from its shard row alone.

- `<frame>_disparity.png`: the left image with the sparse LiDAR disparity drawn over it in colour;
- `<frame>_boxes.png`: the projected 3D boxes with their class (green: in the cost volume);
- `<frame>_bev.png`: a bird's-eye view of the LiDAR pixels (back-projected from the stored
  disparity through P2/P3) and the boxes' footprints, rect x against z;
- `<frame>_occupancy.png`: the d-slices of one object's occupancy RoI beside its 2D disparity RoI.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.dataset as ds

from pipeline.drawing import draw_box_edges, frame_birds_eye_axes, plot_footprint
from pipeline.geometry.boxes3d import box_corners
from pipeline.io.labels import DONT_CARE
from pipeline.io.png import decode_disparity_png, decode_png
from pipeline.io.rows import calibration_from_row
from pipeline.io.shard_set import shard_files
from pipeline.io.shards import shard_dataset
from pipeline.io.store import Location
from schemas.occupancy import unpack_occupancy

IN_VOLUME_BGR = (60, 220, 60)
OUT_OF_VOLUME_BGR = (60, 160, 255)
DONT_CARE_BGR = (160, 160, 160)
POINT_RADIUS_PX = 1


def load_row(shards: Location, frame_id: str, split: str | None = None) -> dict[str, Any]:
    """The shard row of one frame; ValueError when it is not there or is ambiguous."""
    dataset = shard_dataset(shard_files(shards))
    condition = ds.field("frame_id") == frame_id
    if split is not None:
        condition &= ds.field("split") == split
    rows = dataset.to_table(filter=condition).to_pylist()
    if not rows:
        raise ValueError(f"frame {frame_id!r} is in no shard under {shards}")
    if len(rows) > 1:
        splits = sorted(r["split"] for r in rows)
        raise ValueError(f"frame {frame_id!r} is in several splits {splits}: give --split")
    return rows[0]


def disparity_overlay(left_bgr: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """left (H, W, 3) uint8 BGR, disparity (H, W) px 0 = none -> (H, W, 3) uint8 BGR, coloured
    points (near red, far blue) over a dimmed image."""
    valid = disparity > 0
    scale = 255.0 / max(float(disparity.max()), 1.0)
    colours = cv2.applyColorMap(np.clip(disparity * scale, 0, 255).astype(np.uint8), 2)
    kernel = np.ones((2 * POINT_RADIUS_PX + 1,) * 2, np.uint8)
    grown = cv2.dilate(valid.astype(np.uint8), kernel).astype(bool)
    coloured = cv2.dilate(colours, kernel)
    out = (left_bgr * 0.55).astype(np.uint8)
    out[grown] = coloured[grown]
    return out


def _corners(obj: dict[str, Any]) -> np.ndarray:
    """A shard object's 3D box -> (8, 3) corners in rect m (pipeline.geometry.boxes3d order)."""
    return box_corners(obj["dimensions"], obj["location"], obj["rotation_y"])[0]


def draw_boxes(image: np.ndarray, row: dict[str, Any]) -> np.ndarray:
    """Project every labelled 3D box with P2 and draw it with its class; DontCare as 2D boxes."""
    calib = calibration_from_row(row)
    out = image.copy()
    for obj in row["objects"]:
        if obj["type"] == DONT_CARE:
            x1, y1, x2, y2 = (int(round(v)) for v in obj["bbox"])
            cv2.rectangle(out, (x1, y1), (x2, y2), DONT_CARE_BGR, 1)
            continue
        colour = IN_VOLUME_BGR if obj.get("in_volume") else OUT_OF_VOLUME_BGR
        text = f"{obj['type']} {obj['location'][2]:.0f}m"
        draw_box_edges(out, _corners(obj), calib, colour, text)
    return out


def birds_eye(row: dict[str, Any], disparity: np.ndarray, path: Path) -> None:
    """Bird's-eye PNG: LiDAR pixels back-projected to rect (x, z) and the boxes' footprints."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    calib = calibration_from_row(row)
    v, u = np.nonzero(disparity)
    rect = calib.uvd_to_rect(np.stack([u, v, disparity[v, u]], axis=1).astype(np.float64))
    figure, axes = plt.subplots(figsize=(6, 7))
    axes.scatter(rect[:, 0], rect[:, 2], s=0.3, c=rect[:, 1], cmap="viridis_r", linewidths=0)
    for obj in row["objects"]:
        if obj["type"] == DONT_CARE:
            continue
        colour = "tab:green" if obj.get("in_volume") else "tab:orange"
        plot_footprint(axes, _corners(obj), colour, obj["type"])
    frame_birds_eye_axes(
        axes, f"{row['split']}/{row['frame_id']}: LiDAR pixels and boxes from above"
    )
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def occupancy_picture(row: dict[str, Any], resolution: int, index: int, path: Path) -> None:
    """The R d-slices of object `index`'s occupancy RoI and its R x R disparity RoI, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obj = row["objects"][index]
    cells = unpack_occupancy(obj["occupancy"], resolution)
    roi = np.asarray(obj["disparity_roi"], dtype=np.float32).reshape(resolution, resolution)
    columns = int(np.ceil(np.sqrt(resolution + 1)))
    rows = int(np.ceil((resolution + 1) / columns))
    figure, grid = plt.subplots(rows, columns, figsize=(1.6 * columns, 1.6 * rows))
    grid = np.atleast_1d(grid).ravel()
    low, high = obj["uvd_min"][2], obj["uvd_max"][2]
    for k in range(resolution):
        grid[k].imshow(cells[k], cmap="Greys", vmin=0, vmax=1, interpolation="nearest")
        d = low + (k + 0.5) * (high - low) / resolution
        grid[k].set_title(f"d={d:.1f}px", fontsize=6)
    grid[resolution].imshow(np.ma.masked_equal(roi, 0), cmap="turbo", interpolation="nearest")
    grid[resolution].set_title("2D RoI, mean d", fontsize=6)
    for axes in grid:
        axes.set_xticks([])
        axes.set_yticks([])
    figure.suptitle(
        f"{row['frame_id']} object {index} ({obj['type']}, z={obj['location'][2]:.1f} m): "
        f"occupancy (d, v, u), {obj['occupancy_points']} LiDAR pixels",
        fontsize=8,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def densest_object(row: dict[str, Any]) -> int | None:
    """The index of the in-volume object with the most LiDAR pixels in its occupancy RoI, if any."""
    candidates = [
        (obj.get("occupancy_points") or 0, n)
        for n, obj in enumerate(row["objects"])
        if obj.get("occupancy") is not None
    ]
    return max(candidates)[1] if candidates else None


def write_inspection(
    shards: Location,
    frame_id: str,
    out_dir: Path,
    split: str | None = None,
    object_index: int | None = None,
    resolution: int | None = None,
) -> list[Path]:
    """Write the module docstring's pictures of one frame into out_dir; returns their paths."""
    row = load_row(shards, frame_id, split)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = out_dir / f"{row['split']}_{frame_id}"
    left = decode_png(row["left_png"], f"{row['source']} left_png", cv2.IMREAD_COLOR)
    disparity = decode_disparity_png(row["disparity_png"], f"{row['source']} disparity_png")
    written = []
    for suffix, image in (
        ("disparity", disparity_overlay(left, disparity)),
        ("boxes", draw_boxes(left, row)),
    ):
        path = Path(f"{stem}_{suffix}.png")
        cv2.imwrite(str(path), image)
        written.append(path)
    bev = Path(f"{stem}_bev.png")
    birds_eye(row, disparity, bev)
    written.append(bev)
    index = densest_object(row) if object_index is None else object_index
    if index is not None and row["objects"][index].get("occupancy") is not None:
        size = resolution or round(len(row["objects"][index]["disparity_roi"]) ** 0.5)
        path = Path(f"{stem}_occupancy.png")
        occupancy_picture(row, size, index, path)
        written.append(path)
    return written
