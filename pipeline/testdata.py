"""Small KITTI-layout datasets built from real frames, for tests and benchmarks."""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

#: The real KITTI object sample frames the repository carries (provenance in its README).
SAMPLE_KITTI_OBJECT = Path(__file__).resolve().parents[1] / "tests" / "data" / "kitti" / "object"

#: The one real sample frame with both images (and a borrowed label file).
STEREO_SUBSET, STEREO_FRAME = "testing", "000000"
LABEL_SOURCE = ("training", "000002")
_POINTS_DROPPED_PER_FRAME = 97
_VELODYNE_ROW_BYTES = 16


def make_stereo_dataset(kitti_object: Path, root: Path, frames: int) -> Path:
    """A KITTI layout of `frames` training frames copied from the real stereo frame testing/000000
    (labels from training/000002); frame i drops its last 97*i LiDAR points, so no two frames
    are the same. Returns root."""
    source = kitti_object / STEREO_SUBSET
    velodyne = (source / "velodyne" / f"{STEREO_FRAME}.bin").read_bytes()
    subset, label_id = LABEL_SOURCE
    label = (kitti_object / subset / "label_2" / f"{label_id}.txt").read_text()
    folders = {"image_2": ".png", "image_3": ".png", "calib": ".txt"}
    for folder in (*folders, "velodyne", "label_2"):
        (root / "training" / folder).mkdir(parents=True, exist_ok=True)
    for index in range(frames):
        frame_id = f"{index:06d}"
        for folder, suffix in folders.items():
            data = (source / folder / f"{STEREO_FRAME}{suffix}").read_bytes()
            (root / "training" / folder / f"{frame_id}{suffix}").write_bytes(data)
        dropped = _VELODYNE_ROW_BYTES * _POINTS_DROPPED_PER_FRAME * index
        trimmed = velodyne[: max(len(velodyne) - dropped, _VELODYNE_ROW_BYTES)]
        (root / "training" / "velodyne" / f"{frame_id}.bin").write_bytes(trimmed)
        (root / "training" / "label_2" / f"{frame_id}.txt").write_text(label)
    return root


def repeat_frames(source: Path, root: Path, frames: int) -> Path:
    """A KITTI layout of `frames` training frames, frame i being source's training frame
    i mod n (sorted ids), every one of its files (each folder the source has) a hard link, or a
    copy where the two folders cannot share files. For runs longer than the distinct frames at
    hand: nothing in the pipeline keys on a file's content, so a repeat costs what its first
    did. Returns root."""
    folders = sorted(p for p in (source / "training").iterdir() if p.is_dir())
    files = {folder.name: {p.stem: p for p in folder.iterdir()} for folder in folders}
    ids = sorted(files["image_2"])
    for folder in folders:
        (root / "training" / folder.name).mkdir(parents=True, exist_ok=True)
    for index in range(frames):
        frame_id = ids[index % len(ids)]
        for name, by_id in files.items():
            if frame_id in by_id:
                original = by_id[frame_id]
                _link_or_copy(original, root / "training" / name / f"{index:06d}{original.suffix}")
    return root


def _link_or_copy(original: Path, path: Path) -> None:
    try:
        os.link(original, path)
    except OSError as error:
        if error.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK):
            raise
        shutil.copyfile(original, path)
