"""The KITTI raw reader on the real 2011_09_26 calibration files and raw frame in
tests/data/kitti_raw: the object-style matrices, and a LiDAR disparity identical to the one an
object-style calibration file of the same matrices gives."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.config import PipelineConfig
from pipeline.geometry.calibration import CALIBRATION_SHAPES
from pipeline.io.calib import format_calibration, read_calibration
from pipeline.io.errors import InputError
from pipeline.io.kitti import FrameRef, read_frame
from pipeline.io.kitti_raw import discover_raw, read_raw_calibration
from pipeline.io.png import decode_disparity_png
from pipeline.io.refs import KITTI_RAW
from pipeline.io.shards import write_shard
from pipeline.runner import process_frame
from stages import lidar_disparity

SAMPLE = Path(__file__).parent / "data" / "kitti_raw"
DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_0000_sync"
FRAME = "0000000000"
SAMPLE_FRAME = SAMPLE / "frame_2011_09_26_unknown_drive"
#: The real object-style calibration file of the same date (object/testing/000000).
OBJECT_CALIB = (
    Path(__file__).parent / "data" / "kitti" / "object" / "testing" / "calib" / "000000.txt"
)


def build_raw(root: Path) -> Path:
    """The real raw frame in the raw layout (drive number unknown: 0000); returns root."""
    shutil.copytree(SAMPLE / DATE, root / DATE)
    for folder, suffix in (("image_02", ".png"), ("velodyne_points", ".bin")):
        target = root / DATE / DRIVE / folder / "data" / f"{FRAME}{suffix}"
        target.parent.mkdir(parents=True)
        shutil.copyfile(SAMPLE_FRAME / folder / "data" / f"{FRAME}{suffix}", target)
    return root


def build_object(root: Path, calib_text: str) -> FrameRef:
    """The same image and scan in the object layout with the given calib.txt text."""
    files = {
        "image_2/000000.png": SAMPLE_FRAME / "image_02" / "data" / f"{FRAME}.png",
        "velodyne/000000.bin": SAMPLE_FRAME / "velodyne_points" / "data" / f"{FRAME}.bin",
    }
    for relative, source in files.items():
        (root / "testing" / relative).parent.mkdir(parents=True)
        shutil.copyfile(source, root / "testing" / relative)
    (root / "testing" / "calib").mkdir()
    (root / "testing" / "calib" / "000000.txt").write_text(calib_text)
    return FrameRef(root, "testing", "000000", "testing")


@pytest.fixture
def raw_root(tmp_path: Path) -> Path:
    return build_raw(tmp_path / "raw")


def test_raw_calibration_is_the_object_one() -> None:
    calib, size = read_raw_calibration(SAMPLE / DATE)
    expected = read_calibration(OBJECT_CALIB)
    for key in CALIBRATION_SHAPES:
        np.testing.assert_array_equal(getattr(calib, key), getattr(expected, key), err_msg=key)
    assert size == (1242, 375)
    assert calib.baseline == pytest.approx(0.5327, abs=1e-4)
    assert calib.P2[0, 3] == 44.85728 and calib.Tr_velo_to_cam[2, 3] == -0.2717806


def test_discovery_and_frame(raw_root: Path) -> None:
    refs = discover_raw(raw_root)
    assert [(r.frame_id, r.split, r.source) for r in refs] == [
        (f"{DRIVE}_{FRAME}", "raw", f"{DATE}/{DRIVE}/{FRAME}")
    ]
    frame = read_frame(refs[0], allow_missing_right=True)
    assert frame.dataset == KITTI_RAW and frame.has_lidar and not frame.has_labels
    assert (frame.width, frame.height) == (1242, 375) and frame.right_png is None
    assert frame.left_png == (SAMPLE_FRAME / "image_02" / "data" / f"{FRAME}.png").read_bytes()
    assert frame.velodyne.shape == (114278, 4)
    assert frame.disparity_dense_png is None and frame.missing_calibration == ()


@pytest.mark.parametrize("calib_source", ["real object file", "written from the raw files"])
def test_lidar_disparity_identical_to_object_calibration(
    raw_root: Path, tmp_path: Path, calib_source: str
) -> None:
    if calib_source == "real object file":
        text = OBJECT_CALIB.read_text()
    else:
        text = format_calibration(read_raw_calibration(SAMPLE / DATE)[0])
    object_ref = build_object(tmp_path / "object", text)
    raw = read_frame(discover_raw(raw_root)[0], allow_missing_right=True)
    obj = read_frame(object_ref, allow_missing_right=True)
    config = PipelineConfig()
    raw_out = lidar_disparity.run(raw, config, {})
    object_out = lidar_disparity.run(obj, config, {})
    assert raw_out["disparity_png"] == object_out["disparity_png"]
    assert raw_out["num_lidar_pixels"] == object_out["num_lidar_pixels"] == 16293
    disparity = decode_disparity_png(raw_out["disparity_png"])
    assert np.count_nonzero(disparity) == 16293
    raw_row, object_row = process_frame(raw, config), process_frame(obj, config)
    for key in ("disparity_png", "anchor_grid", "P2", "P3", "R0_rect", "Tr_velo_to_cam"):
        np.testing.assert_array_equal(raw_row[key], object_row[key], err_msg=key)


def test_bad_raw_files_are_named(raw_root: Path) -> None:
    ref = discover_raw(raw_root)[0]
    with pytest.raises(InputError, match="right image is missing"):
        read_frame(ref)
    velo = raw_root / DATE / "calib_velo_to_cam.txt"
    original = velo.read_text()
    velo.write_text(original.replace("T:", "X:"))
    with pytest.raises(InputError, match="missing calibration key.*T") as error:
        read_frame(ref, allow_missing_right=True)
    assert error.value.path == str(velo)
    velo.write_text(original.replace("R: 7.533745e-03", "R: 1.533745e-01"))
    with pytest.raises(InputError, match="R is not a rotation"):
        read_frame(ref, allow_missing_right=True)
    velo.write_text(original)
    cam = raw_root / DATE / "calib_cam_to_cam.txt"
    cam.write_text(cam.read_text().replace("S_rect_02: 1.242000e+03", "S_rect_02: 1.241000e+03"))
    with pytest.raises(InputError, match="image is 1242x375, but S_rect_02") as error:
        read_frame(ref, allow_missing_right=True)
    assert error.value.path == str(ref.file("left"))
    with pytest.raises(InputError, match="no raw frames"):
        discover_raw(raw_root / DATE)


def write_rows(frames: list, path: Path) -> list[dict]:
    """Frames -> stages -> one shard -> its rows as pyarrow reads them (no right image here, so
    the trainer, which needs one, is not asked)."""
    config = PipelineConfig()
    write_shard(path, [process_frame(frame, config) for frame in frames], config)
    return pq.read_table(path).to_pylist()


def test_shard_row(raw_root: Path, tmp_path: Path) -> None:
    frame = read_frame(discover_raw(raw_root)[0], allow_missing_right=True)
    rows = write_rows([frame], tmp_path / "shard.parquet")
    (row,) = rows
    assert row["dataset"] == KITTI_RAW and row["source"] == f"{DATE}/{DRIVE}/{FRAME}"
    expected = read_calibration(OBJECT_CALIB)
    for key in CALIBRATION_SHAPES:
        assert row[key] == getattr(expected, key).reshape(-1).tolist(), key
    assert row["disparity_dense_png"] is None and row["num_dense_pixels"] is None
    assert row["num_lidar_pixels"] == 16293 and row["right_png"] is None
