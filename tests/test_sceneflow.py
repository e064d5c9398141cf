"""The Scene Flow reader on the real FlyingThings3D pair in tests/data/sceneflow: the PFM read
exactly (byte order, bottom-up rows), the documented cameras, unrepresentable disparities counted,
and the layouts of the three subsets."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from model.data.rows import read_row_group
from model.data.samples import make_sample
from pipeline.cli import main
from pipeline.config import PipelineConfig
from pipeline.io.dense import encode_dense_disparity
from pipeline.io.errors import InputError
from pipeline.io.kitti import read_frame
from pipeline.io.pfm import encode_pfm, parse_pfm, read_pfm
from pipeline.io.png import decode_disparity_png
from pipeline.io.refs import SCENEFLOW
from pipeline.io.rows import calibration_from_row
from pipeline.io.sceneflow import (
    FOCAL_15MM_PX,
    FOCAL_35MM_PX,
    PRINCIPAL_POINT_PX,
    discover_sceneflow,
)
from pipeline.io.shards import write_shard
from pipeline.runner import process_frame

SAMPLE = Path(__file__).parent / "data" / "sceneflow"
LEFT_PFM = SAMPLE / "disparity" / "left" / "0.pfm"
#: One place of each subset (relative to its pass folder), as the archives unpack.
SUBSET_PLACES = {
    "FlyingThings3D": "TRAIN/A/0000",
    "Driving": "15mm_focallength/scene_forwards/fast",
    "Monkaa": "a_rain_of_stones_x2",
}
FRAME = "0006"


def build_layout(root: Path, places: dict[str, str] = SUBSET_PLACES) -> Path:
    """The real pair copied into the Scene Flow layout of each subset; returns root."""
    for subset, place in places.items():
        for side in ("left", "right"):
            path = root / subset / "frames_cleanpass" / place / side / f"{FRAME}.png"
            path.parent.mkdir(parents=True)
            shutil.copyfile(SAMPLE / side / "0.png", path)
        path = root / subset / "disparity" / place / "left" / f"{FRAME}.pfm"
        path.parent.mkdir(parents=True)
        shutil.copyfile(LEFT_PFM, path)
    return root


def warp_error(left: np.ndarray, right: np.ndarray, disparity: np.ndarray) -> float:
    """Mean absolute grey difference between the left image and the right image sampled at
    u - d (bilinear), over pixels whose match lies in the right image."""
    height, width = disparity.shape
    u = (np.arange(width, dtype=np.float32)[None, :] - disparity).astype(np.float32)
    v = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
    warped = cv2.remap(right, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = u >= 0
    return float(np.abs(warped - left)[inside].mean())


def test_real_pfm_header_and_values() -> None:
    disparity = read_pfm(LEFT_PFM)
    assert disparity.shape == (540, 960) and disparity.dtype == np.float32
    assert np.isfinite(disparity).all()
    assert 1.1 < disparity.min() < 1.2 and 75.8 < disparity.max() < 76.0


def test_rows_are_flipped_bottom_up() -> None:
    """The right image warped by the left disparity matches the left image only with the PFM's
    rows flipped (bottom-up storage): 5.7 grey levels against 19.5 unflipped."""
    disparity = read_pfm(LEFT_PFM)
    left, right = (
        cv2.imread(str(SAMPLE / side / "0.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        for side in ("left", "right")
    )
    flipped = warp_error(left, right, disparity)
    unflipped = warp_error(left, right, disparity[::-1])
    assert flipped < 6.5
    assert unflipped > 3 * flipped


def test_pfm_round_trip_both_byte_orders() -> None:
    data = LEFT_PFM.read_bytes()
    disparity = parse_pfm(data, LEFT_PFM)
    little = encode_pfm(disparity)
    assert little[-disparity.nbytes :] == data[-disparity.nbytes :]  # samples byte for byte
    big = encode_pfm(disparity, little_endian=False)
    assert big.split(b"\n")[2] == b"1.0"
    assert big[-disparity.nbytes :] != little[-disparity.nbytes :]
    np.testing.assert_array_equal(parse_pfm(big), disparity)
    colour = np.random.default_rng(0).normal(size=(3, 5, 3)).astype(np.float32)
    np.testing.assert_array_equal(parse_pfm(encode_pfm(colour)), colour)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d[:-4], "truncated"),
        (lambda d: d + b"\0\0\0\0", "longer than its header"),
        (lambda d: b"P6" + d[2:], "not a PFM file"),
        (lambda d: d.replace(b"-1.0", b"0.00", 1), "no byte order"),
        (lambda d: d.replace(b"960 540", b"960 0  ", 1), "empty image"),
    ],
)
def test_bad_pfm_names_the_file(tmp_path: Path, mutate, message: str) -> None:
    path = tmp_path / "bad.pfm"
    path.write_bytes(mutate(LEFT_PFM.read_bytes()))
    with pytest.raises(InputError, match=message) as error:
        read_pfm(path)
    assert error.value.path == str(path)


def test_unrepresentable_disparities_are_dropped_and_counted() -> None:
    disparity = np.full((4, 5), 10.0, dtype=np.float32)
    disparity[0, :4] = [np.inf, np.nan, 256.0, 300.0]  # not storable
    disparity[1, :3] = [-1.0, 0.001, 255.999]  # negative, rounds to 0, rounds past 65535
    disparity[2, :2] = [255.99, 1.0 / 256]  # the largest and smallest storable values
    dense = encode_dense_disparity(disparity)
    assert dense.counts == (20 - 7, 7)
    stored = decode_disparity_png(dense.png)
    assert (stored[0, :4] == 0).all() and (stored[1, :3] == 0).all()
    assert stored[2, 0] == pytest.approx(255.99, abs=1 / 512) and stored[2, 1] == 1 / 256


def test_discovery_ids_splits_and_cameras(tmp_path: Path) -> None:
    places = {**SUBSET_PLACES, "FlyingThings3D": "TEST/C/0149"}
    refs = discover_sceneflow(build_layout(tmp_path, places))
    ids = [ref.frame_id for ref in refs]
    assert ids == [
        "driving_clean_15mm_focallength_scene_forwards_fast_0006",
        "flyingthings3d_clean_TEST_C_0149_0006",
        "monkaa_clean_a_rain_of_stones_x2_0006",
    ]
    assert [ref.split for ref in refs] == ["train", "test", "train"]
    assert discover_sceneflow(tmp_path, ("test",)) == [refs[1]]
    frames = [read_frame(ref) for ref in refs]
    assert [f.calib.fu for f in frames] == [FOCAL_15MM_PX, FOCAL_35MM_PX, FOCAL_35MM_PX]
    for frame in frames:
        assert (frame.calib.cu, frame.calib.cv) == PRINCIPAL_POINT_PX
        assert frame.calib.fv == frame.calib.fu and frame.calib.baseline == 1.0
        assert frame.dataset == SCENEFLOW and not frame.has_lidar and not frame.has_labels
        assert frame.velodyne.shape == (0, 4) and len(frame.labels) == 0
        assert set(frame.missing_calibration) == {"P0", "P1", "Tr_velo_to_cam", "Tr_imu_to_velo"}


def test_stored_disparity_matches_the_pfm_to_half_a_level(tmp_path: Path) -> None:
    ref = discover_sceneflow(build_layout(tmp_path, {"FlyingThings3D": "TRAIN/A/0000"}))[0]
    frame = read_frame(ref)
    assert frame.left_png == (SAMPLE / "left" / "0.png").read_bytes()
    assert frame.right_png == (SAMPLE / "right" / "0.png").read_bytes()
    stored = decode_disparity_png(frame.disparity_dense_png)
    error = np.abs(stored - read_pfm(LEFT_PFM))
    assert error.max() <= 0.5 / 256 + 1e-6
    assert (frame.num_dense_pixels, frame.num_dense_dropped) == (960 * 540, 0)


def test_missing_and_mismatched_files_are_named(tmp_path: Path) -> None:
    root = build_layout(tmp_path, {"Monkaa": "scene"})
    ref = discover_sceneflow(root)[0]
    disparity = ref.file("disparity")
    disparity.write_bytes(encode_pfm(np.ones((540, 959), dtype=np.float32)))
    with pytest.raises(InputError, match="expected one channel of 540 x 960") as error:
        read_frame(ref)
    assert error.value.path == str(disparity)
    ref.file("right").unlink()
    with pytest.raises(InputError, match="right image is missing"):
        read_frame(ref)
    with pytest.raises(InputError, match="no Scene Flow subset"):
        discover_sceneflow(root / "Monkaa")


def shard_round_trip(frames: list, path: Path) -> tuple[list[dict], list]:
    """Frames -> stages -> one shard at path -> (its rows as pyarrow reads them, the trainer's
    samples of each row's top-left crop), so a test sees what every reader gets."""
    config = PipelineConfig()
    write_shard(path, [process_frame(frame, config) for frame in frames], config)
    rows = pq.read_table(path).to_pylist()
    samples = []
    for group in range(pq.ParquetFile(path).num_row_groups):
        for row in read_row_group(path, group):
            size = (row.height // 8 * 4, row.width // 8 * 4)
            samples.append(make_sample(row, config, (0, 0), size, str(path)))
    return rows, samples


def test_shard_row_nulls_and_dense_truth(tmp_path: Path) -> None:
    ref = discover_sceneflow(build_layout(tmp_path / "data", {"Monkaa": "scene"}))[0]
    frame = read_frame(ref)
    (row,), (sample,) = shard_round_trip([frame], tmp_path / "shard.parquet")
    assert row["dataset"] == SCENEFLOW and row["frame_id"] == ref.frame_id
    assert all(row[key] is None for key in ("P0", "P1", "Tr_velo_to_cam", "Tr_imu_to_velo"))
    assert row["disparity_dense_png"] == frame.disparity_dense_png
    assert (row["num_dense_pixels"], row["num_dense_dropped"]) == (960 * 540, 0)
    assert row["num_lidar_pixels"] == 0 and not decode_disparity_png(row["disparity_png"]).any()
    assert row["objects"] == [] and row["anchor_pos_index"] == []  # every anchor negative
    assert tuple(row["anchor_grid"][1:]) == PipelineConfig().grid.grid_shape(540, 960)
    calib = calibration_from_row(row)
    assert (calib.fu, calib.baseline) == (FOCAL_35MM_PX, 1.0)
    np.testing.assert_array_equal(calib.Tr_velo_to_cam, np.eye(3, 4))
    assert sample["left"].shape == (3, 268, 480)
    # No LiDAR: the trainer's target is the dense truth (TrainConfig.disparity_target "auto").
    dense = decode_disparity_png(row["disparity_dense_png"])
    np.testing.assert_array_equal(sample["disparity"], dense[:268, :480])


def test_cli_on_the_synthetic_layout(tmp_path: Path, capsys) -> None:
    """`run --source sceneflow` without --data: the synthetic Scene Flow layout, end to end."""
    code = main(["run", "--source", "sceneflow", "--out", str(tmp_path), "--synthetic-frames", "3",
                 "--workers", "1"])  # fmt: skip
    assert code == 0
    assert "dense truth  3 frames" in capsys.readouterr().out
    data = tmp_path / "synthetic_sceneflow"
    refs = {ref.frame_id: ref for ref in discover_sceneflow(data)}
    files = sorted((tmp_path / "shards").rglob("*.parquet"))
    rows = [row for path in files for row in pq.read_table(path).to_pylist()]
    assert sorted(row["frame_id"] for row in rows) == sorted(refs)
    for row in rows:
        truth = read_pfm(refs[row["frame_id"]].file("disparity"))  # exact, float32
        stored = decode_disparity_png(row["disparity_dense_png"])
        storable = (truth >= 0.5 / 256) & (truth <= 65535 / 256)  # pipeline.io.png
        assert np.abs(stored - truth)[storable].max() <= 0.5 / 256 + 1e-6
        assert (stored[~storable] == 0).all()
        assert row["num_dense_dropped"] == int((~storable).sum())
        assert row["fu"] == (FOCAL_15MM_PX if "15mm" in row["frame_id"] else FOCAL_35MM_PX)
        ref = refs[row["frame_id"]]
        left, right = (
            cv2.imread(str(ref.file(side)), cv2.IMREAD_GRAYSCALE).astype(np.float32)
            for side in ("left", "right")
        )
        assert warp_error(left, right, truth) < 3.0  # the rendered pair agrees with its PFM
