"""The KITTI 3D object layout on disk (finding frames, choosing them by split, reading one), and
`read_frame`, which reads a frame of any layout by its ref's dataset.

    DATA/{training,testing}/{image_2,image_3,velodyne,calib,label_2}/NNNNNN.{png,bin,txt}
    DATA/{training,testing}/disp_occ_0/NNNNNN.png   (optional dense disparity, uint16 of 256 d)
    DATA/ImageSets/{train,val,test}.txt   (optional split lists: one frame id a line)

With split lists, `train` and `val` frames come from training/ and `test` from testing/; without
them every frame found under training/ and testing/ is taken, with split "training" / "testing".
Frames are always listed in sorted order, never in directory-listing order.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.io.calib import read_calibration
from pipeline.io.errors import InputError
from pipeline.io.frame import Frame, frame_from_pair
from pipeline.io.images import read_checked_png, read_stereo_pair
from pipeline.io.kitti_raw import read_raw_frame
from pipeline.io.labels import ObjectLabels, read_labels
from pipeline.io.png import decode_disparity_values
from pipeline.io.refs import KITTI_OBJECT, KITTI_RAW, SCENEFLOW, VKITTI2, FrameRef
from pipeline.io.sceneflow import read_sceneflow_frame
from pipeline.io.velodyne import VELODYNE_ROW_BYTES, read_velodyne
from pipeline.io.vkitti2 import read_vkitti2_frame

__all__ = ["FrameRef", "VELODYNE_ROW_BYTES", "discover_frames", "read_frame", "read_velodyne"]

#: Split list name -> the subset folder its frames live in.
SPLIT_SUBSETS = {"train": "training", "val": "training", "test": "testing"}
SUBSETS = ("training", "testing")
#: Optional dense ground truth of the left image (uint16 PNG of 256 d), as stereo 2015 and the
#: synthetic generator write it.
DENSE_DISPARITY_FOLDER = "disp_occ_0"


def discover_frames(root: str | Path, splits: tuple[str, ...] | None = None) -> list[FrameRef]:
    """All frames of a KITTI object dataset, by split list when there are any, sorted.

    splits: which split lists to take (default: every list present); without split lists the
    subsets found. Raises InputError for a missing root, a split list naming no frames, or a
    layout with no image_2 folder at all.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "dataset folder does not exist")
    lists = root / "ImageSets"
    available = [s for s in SPLIT_SUBSETS if (lists / f"{s}.txt").is_file()]
    if available:
        chosen = splits or tuple(available)
        refs = []
        for split in chosen:
            list_path = lists / f"{split}.txt"
            if split not in SPLIT_SUBSETS or not list_path.is_file():
                raise InputError(list_path, f"no split list {split!r} (have: {available})")
            ids = sorted({line.strip() for line in list_path.read_text().splitlines()} - {""})
            if not ids:
                raise InputError(list_path, "split list names no frames")
            refs += [FrameRef(root, SPLIT_SUBSETS[split], i, split) for i in ids]
        return refs
    refs = []
    for subset in SUBSETS:
        if splits and subset not in splits:
            continue
        image_dir = root / subset / "image_2"
        if image_dir.is_dir():
            ids = sorted(p.stem for p in image_dir.glob("*.png"))
            refs += [FrameRef(root, subset, i, subset) for i in ids]
    if not refs:
        raise InputError(root, "no frames found: expected training/image_2/*.png or ImageSets/")
    return refs


def _dense_disparity(ref: FrameRef, width: int, height: int) -> tuple[bytes | None, int | None]:
    """A frame's optional disp_occ_0 PNG -> (its bytes, valid pixels); (None, None) if absent."""
    path = ref.path(DENSE_DISPARITY_FOLDER, ".png")
    if not path.is_file():
        return None, None
    data, dense_width, dense_height = read_checked_png(path, "dense disparity")
    if (dense_width, dense_height) != (width, height):
        raise InputError(
            path, f"dense disparity is {dense_width}x{dense_height}, image is {width}x{height}"
        )
    return data, int(np.count_nonzero(decode_disparity_values(data, path)))


def read_object_frame(
    ref: FrameRef, allow_missing_right: bool = False, decode_images: bool = False
) -> Frame:
    """Read and validate one KITTI object frame; InputError names the file at fault."""
    pair = read_stereo_pair(
        ref.path("image_2", ".png"), ref.path("image_3", ".png"), allow_missing_right, decode_images
    )
    width, height = pair[2:]
    calib = read_calibration(ref.path("calib", ".txt"))
    velodyne = read_velodyne(ref.path("velodyne", ".bin"))
    label_path = ref.path("label_2", ".txt")
    has_labels = label_path.is_file()
    if not has_labels and ref.subset == "training":
        raise InputError(label_path, "label file is missing for a training frame")
    labels = read_labels(label_path) if has_labels else ObjectLabels.empty()
    dense_png, dense_pixels = _dense_disparity(ref, width, height)
    return frame_from_pair(
        ref,
        pair,
        calib=calib,
        velodyne=velodyne,
        labels=labels,
        has_labels=has_labels,
        dataset=KITTI_OBJECT,
        disparity_dense_png=dense_png,
        num_dense_pixels=dense_pixels,
        num_dense_dropped=None if dense_png is None else 0,
    )


#: Each layout's frame reader: (ref, allow_missing_right, decode_images) -> Frame.
READERS: dict[str, Callable[[FrameRef, bool, bool], Frame]] = {
    KITTI_OBJECT: read_object_frame,
    KITTI_RAW: read_raw_frame,
    SCENEFLOW: read_sceneflow_frame,
    VKITTI2: read_vkitti2_frame,
}


def read_frame(
    ref: FrameRef, allow_missing_right: bool = False, decode_images: bool = False
) -> Frame:
    """Read and validate one frame of any layout (ref.dataset); InputError names the file at
    fault."""
    reader = READERS.get(ref.dataset)
    if reader is None:
        raise ValueError(f"unknown dataset layout {ref.dataset!r}; known: {sorted(READERS)}")
    return reader(ref, allow_missing_right, decode_images)
