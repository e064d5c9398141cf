"""Shared fixtures: the real KITTI sample frames in ../shared/kitti and a small synthetic set."""

from __future__ import annotations

from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_KITTI = PROJECT_ROOT.parent / "shared" / "kitti"
KITTI_OBJECT = SHARED_KITTI / "object"


@pytest.fixture(scope="session")
def kitti_object() -> Path:
    """The real KITTI object sample (training 000000-000002 without image_3, testing 000000)."""
    if not KITTI_OBJECT.is_dir():
        pytest.skip(f"real KITTI frames not found at {KITTI_OBJECT}")
    return KITTI_OBJECT


def make_stereo_dataset(kitti_object: Path, root: Path, frames: int) -> Path:
    """A KITTI layout of `frames` training frames built from the real stereo frame testing/000000
    (labels borrowed from training/000002); each frame drops a different number of LiDAR points
    so that no two frames are the same."""
    source = kitti_object / "testing"
    velodyne = (source / "velodyne" / "000000.bin").read_bytes()
    label = (kitti_object / "training" / "label_2" / "000002.txt").read_text()
    folders = {"image_2": ".png", "image_3": ".png", "calib": ".txt"}
    for folder in (*folders, "velodyne", "label_2"):
        (root / "training" / folder).mkdir(parents=True, exist_ok=True)
    for index in range(frames):
        frame_id = f"{index:06d}"
        for folder, suffix in folders.items():
            data = (source / folder / f"000000{suffix}").read_bytes()
            (root / "training" / folder / f"{frame_id}{suffix}").write_bytes(data)
        trimmed = velodyne[: len(velodyne) - 16 * 97 * index]
        (root / "training" / "velodyne" / f"{frame_id}.bin").write_bytes(trimmed)
        (root / "training" / "label_2" / f"{frame_id}.txt").write_text(label)
    return root


def cropped_png(path: Path, rows: int) -> bytes:
    """The PNG at `path` with its last `rows` rows cut off, re-encoded."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    ok, data = cv2.imencode(".png", image[:-rows])
    assert ok
    return data.tobytes()
