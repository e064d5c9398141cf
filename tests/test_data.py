"""The loader (model.data: rows, samples, dataset, collate) on real shards of the
synthetic set: the batch contract, crops that keep the anchors' physical meaning, cut objects, the
rank / worker / epoch split, eval mode and refused shards.

Expected values come from the raw Parquet rows (pyarrow to_pylist) and pipeline.geometry.anchors,
not from the loader's own helpers.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from model.config import FULL, TrainConfig
from model.data.collate import collate, make_loader
from model.data.dataset import ShardDataset, read_pipeline_config
from model.data.rows import read_row_group
from model.data.samples import make_sample
from pipeline.config import PipelineConfig, ShardConfig, VolumeGridConfig
from pipeline.engine import RunOptions, run_pipeline
from pipeline.geometry.anchors import AnchorGrid
from pipeline.geometry.uvd import decode, pad_disparity
from pipeline.io.kitti import discover_frames
from pipeline.io.rows import calibration_from_row
from pipeline.synthetic import generate_synthetic_kitti

FRAMES = 6
STRIDE = 4
#: Shard layouts: one frame a row group, and row groups of 2 with a shorter last one.
EVEN = PipelineConfig(shards=ShardConfig(frames_per_shard=2, row_group_frames=1))
UNEVEN = PipelineConfig(shards=ShardConfig(frames_per_shard=3, row_group_frames=2))
OTHER_GRID = PipelineConfig(shards=EVEN.shards, grid=VolumeGridConfig(max_disparity=96))
CONFIG = dataclasses.replace(FULL, batch_size=2, num_workers=0)
CROP_H, CROP_W = CONFIG.crop_height, CONFIG.crop_width  # 256 x 512 px
#: model/data/batch.py's contract: key -> (shape with B, T, D, H, W, P, O as letters, dtype).
CONTRACT = {
    "left": ("B3HW", torch.float32),
    "right": ("B3HW", torch.float32),
    "disparity": ("BHW", torch.float32),
    "anchor_labels": ("BTDhw", torch.int8),
    "anchor_pos_index": ("BP", torch.int64),
    "anchor_pos_delta": ("BP6", torch.float32),
    "objects_box": ("BO6", torch.float32),
    "objects_center": ("BO3", torch.float32),
    "objects_size": ("BO3", torch.float32),
    "objects_yaw": ("BO", torch.float32),
    "objects_valid": ("BO", torch.bool),
    "P2": ("B34", torch.float64),
    "P3": ("B34", torch.float64),
    "crop_offset": ("B2", torch.int64),
}


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> dict[str, list[Path]]:
    """Shard files of the synthetic set (4 train + 2 val frames) in three layouts."""
    root = tmp_path_factory.mktemp("data_kitti")
    generate_synthetic_kitti(root, num_frames=FRAMES, seed=0, progress=False)
    refs = discover_frames(root)
    out: dict[str, list[Path]] = {}
    for name, config, frames in (
        ("even", EVEN, refs),
        ("uneven", UNEVEN, refs),
        ("other_grid", OTHER_GRID, refs[:1]),
    ):
        folder = tmp_path_factory.mktemp(name)
        run_pipeline(frames, folder, config, RunOptions(workers=1, progress=False))
        out[name] = sorted((folder / "shards").rglob("*.parquet"))
    return out


@pytest.fixture(scope="module")
def raw_rows(shards) -> dict[str, dict]:
    """frame_id -> the raw row as pyarrow gives it."""
    rows = [row for path in shards["even"] for row in pq.read_table(path).to_pylist()]
    return {row["frame_id"]: row for row in rows}


def _full_labels(raw: dict) -> np.ndarray:
    """The dense (T, D, Hs, Ws) int8 labels of a raw row's stored targets."""
    labels = np.zeros(raw["anchor_grid"], dtype=np.int8)
    labels.reshape(-1)[raw["anchor_ignore_index"]] = -1
    labels.reshape(-1)[raw["anchor_pos_index"]] = 1
    labels[:, 0] = -1
    return labels


def _is_target(obj: dict) -> bool:
    return obj["type"] == "Car" and obj["in_volume"] and 0 <= obj["difficulty"] <= 2


def _centre_inside(obj: dict, du: int, dv: int, width: int, height: int) -> bool:
    u, v, _ = obj["uvd_center"]
    return du - 0.5 <= u < du + width - 0.5 and dv - 0.5 <= v < dv + height - 0.5


def test_rows_read_as_stored(shards, raw_rows) -> None:
    for row in read_row_group(shards["uneven"][0], 0):
        raw = raw_rows[row.frame_id]
        assert (row.width, row.height, row.anchor_grid) == (
            raw["width"],
            raw["height"],
            tuple(raw["anchor_grid"]),
        )
        np.testing.assert_array_equal(row.pos_index, raw["anchor_pos_index"])
        np.testing.assert_array_equal(row.pos_object, raw["anchor_pos_object"])
        np.testing.assert_array_equal(row.ignore_index, raw["anchor_ignore_index"])
        np.testing.assert_array_equal(row.P3.reshape(-1), raw["P3"])
        assert row.object_type == tuple(o["type"] for o in raw["objects"])
        np.testing.assert_array_equal(row.uvd_max, [o["uvd_max"] for o in raw["objects"]])
        assert row.left_png == raw["left_png"]


def test_batch_contract(shards) -> None:
    dataset = ShardDataset(shards["even"], CONFIG)
    batch = next(iter(make_loader(dataset, CONFIG)))
    assert set(batch) == {*CONTRACT, "frame_id"}
    sizes = {
        "B": 2,
        "3": 3,
        "H": CROP_H,
        "W": CROP_W,
        "T": len(PipelineConfig().anchors.templates),
        "D": 48,
        "h": 64,
        "w": 128,
        "6": 6,
        "4": 4,
        "2": 2,
        "P": batch["anchor_pos_index"].shape[1],
        "O": batch["objects_valid"].shape[1],
    }
    for key, (shape, dtype) in CONTRACT.items():
        assert batch[key].dtype == dtype, key
        assert tuple(batch[key].shape) == tuple(sizes[c] for c in shape), key
    assert isinstance(batch["frame_id"], list) and len(batch["frame_id"]) == 2
    assert all(isinstance(f, str) for f in batch["frame_id"])
    padding = batch["anchor_pos_index"] == -1
    assert (batch["anchor_pos_index"][~padding] >= 0).all()
    counts = (batch["anchor_labels"] == 1).flatten(1).sum(1)
    assert counts.tolist() == (~padding).sum(1).tolist()
    assert torch.isfinite(batch["left"]).all() and (batch["crop_offset"] % STRIDE == 0).all()


def _check_anchors(sample: dict, raw: dict, pipeline: PipelineConfig) -> None:
    """Each positive of a crop is a stored positive of the same physical anchor (AnchorGrid on
    the full and the cropped calibration), and its deltas decode to one of the crop's targets."""
    du, dv = (int(x) for x in sample["crop_offset"])
    calib = calibration_from_row(raw)
    cropped = dataclasses.replace(calib, P2=sample["P2"], P3=sample["P3"])
    full = AnchorGrid.for_image(calib, raw["height"], raw["width"], pipeline)
    crop = AnchorGrid.for_image(cropped, CROP_H, CROP_W, pipeline)
    _, _, rows, cols = raw["anchor_grid"]
    hs, ws = CROP_H // STRIDE, CROP_W // STRIDE
    index = sample["anchor_pos_index"]
    level, j, i = index // (hs * ws), index // ws % hs, index % ws
    full_index = (level * rows + j + dv // STRIDE) * cols + i + du // STRIDE
    assert np.isin(full_index, raw["anchor_pos_index"]).all()
    shift = np.array([du, dv, 0, du, dv, 0])
    np.testing.assert_allclose(crop.boxes(index), full.boxes(full_index) - shift, atol=1e-6)
    decoded = decode(sample["anchor_pos_delta"], crop.boxes(index))
    distance = np.abs(decoded[:, None] - sample["objects_box"][None]).max(axis=2)
    assert (distance.min(axis=1, initial=np.inf) < 1e-3).all()


def _check_labels_and_objects(sample: dict, raw: dict) -> None:
    """The crop's dense labels are the full image's sliced, with the positives of objects whose
    centre left the crop ignored; its objects are the targets centred inside."""
    du, dv = (int(x) for x in sample["crop_offset"])
    expected = _full_labels(raw)
    pairs = zip(raw["anchor_pos_index"], raw["anchor_pos_object"], strict=True)
    cut = [p for p, o in pairs if not _centre_inside(raw["objects"][o], du, dv, CROP_W, CROP_H)]
    expected.reshape(-1)[cut] = -1
    rows, cols = (
        slice(dv // STRIDE, (dv + CROP_H) // STRIDE),
        slice(du // STRIDE, (du + CROP_W) // STRIDE),
    )
    np.testing.assert_array_equal(sample["anchor_labels"], expected[:, :, rows, cols])
    targets = [
        o for o in raw["objects"] if _is_target(o) and _centre_inside(o, du, dv, CROP_W, CROP_H)
    ]
    assert sample["objects_valid"].tolist() == [True] * len(targets)
    boxes = np.array([o["uvd_min"] + o["uvd_max"] for o in targets]).reshape(-1, 6)
    boxes = pad_disparity(boxes, STRIDE) - [du, dv, 0, du, dv, 0]
    np.testing.assert_allclose(sample["objects_box"], boxes, rtol=1e-6, atol=1e-4)


def test_crops_keep_anchors_labels_and_calibration(shards, raw_rows) -> None:
    pipeline = PipelineConfig.from_dict(EVEN.to_dict())
    dataset = ShardDataset(shards["even"], CONFIG)
    positives = 0
    for epoch in range(2):
        dataset.set_epoch(epoch)
        for sample in dataset:
            raw = raw_rows[sample["frame_id"]]
            du, dv = (int(x) for x in sample["crop_offset"])
            assert 0 <= du <= raw["width"] - CROP_W and 0 <= dv <= raw["height"] - CROP_H
            assert du % STRIDE == 0 and dv % STRIDE == 0
            move = np.array([[1, 0, -du], [0, 1, -dv], [0, 0, 1.0]])
            np.testing.assert_array_equal(sample["P2"], move @ calibration_from_row(raw).P2)
            np.testing.assert_array_equal(sample["P3"], move @ calibration_from_row(raw).P3)
            _check_anchors(sample, raw, pipeline)
            _check_labels_and_objects(sample, raw)
            positives += len(sample["anchor_pos_index"])
    assert positives > 100


def test_cut_object_positives_become_ignored(shards, raw_rows) -> None:
    """A crop whose left edge lies just right of an object's centre: the object's positives inside
    the crop are ignored (-1) and it is no header target; the other objects keep theirs."""
    pipeline = PipelineConfig.from_dict(EVEN.to_dict())
    rows = [r for path in shards["even"] for g in range(2) for r in read_row_group(path, g)]
    cases = 0
    for row in rows:
        raw = raw_rows[row.frame_id]
        _, _, grid_rows, cols = raw["anchor_grid"]
        height = math.ceil(row.height / 16) * 16
        index, owner = np.asarray(raw["anchor_pos_index"]), np.asarray(raw["anchor_pos_object"])
        for n in np.unique(owner):
            obj = raw["objects"][n]
            du = STRIDE * math.ceil((obj["uvd_center"][0] + 0.5) / STRIDE)
            column = index % cols - du // STRIDE
            inside = (column >= 0) & (column < CROP_W // STRIDE)
            if du + CROP_W > row.width or not (inside & (owner == n)).any():
                continue
            sample = make_sample(row, pipeline, (du, 0), (height, CROP_W))
            level, rest = np.divmod(index[inside & (owner == n)], grid_rows * cols)
            labels = sample["anchor_labels"].reshape(-1, height // STRIDE, CROP_W // STRIDE)
            assert (labels[level, rest // cols, rest % cols - du // STRIDE] == -1).all()
            kept = [
                m
                for m, o in enumerate(raw["objects"])
                if _is_target(o) and _centre_inside(o, du, 0, CROP_W, row.height)
            ]
            assert n not in kept and len(sample["objects_valid"]) == len(kept)
            assert len(sample["anchor_pos_index"]) == (inside & np.isin(owner, kept)).sum()
            cases += 1
    assert cases >= 2


def test_ranks_and_workers_split_without_duplicates(shards) -> None:
    """World size 2, two persistent workers each, uneven row groups: disjoint, equal, complete,
    the same order as in-process for an epoch and another order for the next."""
    config = dataclasses.replace(CONFIG, batch_size=1, num_workers=2)
    everything = {
        row["frame_id"]
        for p in shards["uneven"]
        for row in pq.read_table(p, columns=["frame_id"]).to_pylist()
    }
    sizes = [pq.ParquetFile(p).metadata.row_group(0).num_rows for p in shards["uneven"]]
    assert max(sizes) == 2 and pq.ParquetFile(shards["uneven"][0]).num_row_groups == 2
    orders = {}
    for rank in range(2):
        dataset = ShardDataset(shards["uneven"], config, rank=rank, world_size=2)
        loader = make_loader(dataset, config)
        for epoch in range(2):
            dataset.set_epoch(epoch)
            batches = list(loader)
            orders[rank, epoch] = [
                (b["frame_id"][0], *b["crop_offset"][0].tolist()) for b in batches
            ]
            assert len(batches) == len(loader) == len(dataset) == FRAMES // 2
            local = ShardDataset(
                shards["uneven"],
                dataclasses.replace(config, num_workers=0),
                rank=rank,
                world_size=2,
            )
            local.set_epoch(epoch)
            expected = [(s["frame_id"], *s["crop_offset"].tolist()) for s in local]
            assert orders[rank, epoch] == expected  # the epoch reached the persistent workers
    for epoch in range(2):
        ranks = [{f for f, *_ in orders[rank, epoch]} for rank in range(2)]
        assert not ranks[0] & ranks[1] and ranks[0] | ranks[1] == everything
    assert orders[0, 0] + orders[1, 0] != orders[0, 1] + orders[1, 1]


def test_truncation_gives_equal_ranks(shards) -> None:
    """6 frames over 4 ranks: one sample each, the 2 left over skipped, none twice."""
    for train in (True, False):
        datasets = [
            ShardDataset(shards["uneven"], CONFIG, rank=r, world_size=4, train=train)
            for r in range(4)
        ]
        picked = [tuple(s) for d in datasets for s in d.rank_samples(3).tolist()]
        assert [len(d) for d in datasets] == [1] * 4 and len(set(picked)) == 4
    first = ShardDataset(shards["uneven"], CONFIG)
    assert (first.epoch_samples(5) == ShardDataset(shards["uneven"], CONFIG).epoch_samples(5)).all()
    assert {u for e in range(3) for u in first.units_per_rank(e)} == {
        (p, g) for p in shards["uneven"] for g in range(pq.ParquetFile(p).num_row_groups)
    }


def test_eval_gives_full_padded_images_with_all_objects(shards, raw_rows) -> None:
    dataset = ShardDataset(shards["even"], CONFIG, train=False)
    assert not dataset.crop
    samples = list(dataset)
    assert [s["frame_id"] for s in samples] == [
        r["frame_id"] for p in shards["even"] for r in pq.read_table(p).to_pylist()
    ]
    for sample in samples:
        raw = raw_rows[sample["frame_id"]]
        height, width = raw["height"], raw["width"]
        padded = (math.ceil(height / 16) * 16, math.ceil(width / 16) * 16)
        assert sample["left"].shape == (3, *padded) and sample["disparity"].shape == padded
        assert (sample["left"][:, height:] == 0).all()
        assert (sample["right"][:, :, width:] == 0).all()
        assert (sample["disparity"][height:] == 0).all()
        assert sample["crop_offset"].tolist() == [0, 0]
        np.testing.assert_array_equal(sample["P2"].reshape(-1), raw["P2"])
        assert len(sample["objects_valid"]) == sum(_is_target(o) for o in raw["objects"])
        np.testing.assert_array_equal(sample["anchor_pos_delta"], raw["anchor_pos_delta"])
        labels, full = sample["anchor_labels"], _full_labels(raw)
        rows, cols = full.shape[2:]
        np.testing.assert_array_equal(labels[:, :, :rows, :cols], full)
        assert (labels[:, :, rows:] == -1).all() and (labels[:, :, :, cols:] == -1).all()


def test_collate_pads_mixed_sizes(shards) -> None:
    """A crop and a full image in one batch: the crop is padded, its positives re-indexed."""
    pipeline = PipelineConfig.from_dict(EVEN.to_dict())
    row = max(
        (r for p in shards["even"] for r in read_row_group(p, 0)), key=lambda r: len(r.pos_index)
    )
    small = make_sample(row, pipeline, (400, 100), (CROP_H, CROP_W))
    large = make_sample(row, pipeline, (0, 0), (384, 1248))
    batch = collate([small, large])
    assert batch["left"].shape == (2, 3, 384, 1248)
    assert batch["anchor_labels"].shape[-2:] == (384 // STRIDE, 1248 // STRIDE)
    count = len(small["anchor_pos_index"])
    assert count and (batch["anchor_pos_index"][0, count:] == -1).all()
    labels = batch["anchor_labels"][0].reshape(-1)
    assert (labels[batch["anchor_pos_index"][0, :count]] == 1).all()
    assert int((labels == 1).sum()) == count
    hs, ws = CROP_H // STRIDE, CROP_W // STRIDE
    assert (batch["anchor_labels"][0, :, :, hs:] == -1).all()
    assert (batch["anchor_labels"][0, :, :, :, ws:] == -1).all()
    assert (batch["left"][0, :, CROP_H:] == 0).all() and (
        batch["disparity"][0, :, CROP_W:] == 0
    ).all()
    assert batch["objects_valid"].sum(1).tolist() == [
        len(small["objects_valid"]),
        len(large["objects_valid"]),
    ]


def test_image_smaller_than_the_crop_is_padded(shards, raw_rows) -> None:
    config = dataclasses.replace(CONFIG, crop_height=384, crop_width=1280)
    sample = next(iter(ShardDataset(shards["even"], config)))
    raw = raw_rows[sample["frame_id"]]
    assert sample["crop_offset"].tolist() == [0, 0] and sample["left"].shape == (3, 384, 1280)
    assert (sample["left"][:, :, raw["width"] :] == 0).all()
    rows, cols = raw["anchor_grid"][2:]
    assert (sample["anchor_labels"][:, :, :, cols:] == -1).all()
    np.testing.assert_array_equal(sample["anchor_labels"][:, :, :rows, :cols], _full_labels(raw))


def test_refuses_other_grids_and_mixed_configurations(shards) -> None:
    other = shards["other_grid"][0]
    with pytest.raises(ValueError, match=f"{re.escape(str(other))}.*max_disparity"):
        ShardDataset([*shards["even"], other], CONFIG)
    mixed = re.escape(f"{shards['uneven'][0]}: made with another pipeline configuration")
    with pytest.raises(ValueError, match=mixed):
        ShardDataset([shards["even"][0], shards["uneven"][0]], CONFIG)
    small = TrainConfig(network=dataclasses.replace(FULL.network, max_disparity=96))
    assert ShardDataset([other], small).pipeline_config.grid.max_disparity == 96
    with pytest.raises(ValueError, match="frames cannot feed"):
        ShardDataset([other], small, world_size=2)


# ------------------------------------------------------------------ the disparity target
#: Synthetic Scene Flow frames (960 x 540 px, exact PFM disparity, no LiDAR).
SCENEFLOW_FRAMES = 2
#: The mixed object frames: untouched (LiDAR + disp_occ_0), without disp_occ_0, empty scan.
BOTH, NO_DENSE, NO_LIDAR = "000000", "000001", "000002"


@pytest.fixture(scope="module")
def sceneflow_shards(tmp_path_factory) -> list[Path]:
    """Shards of the synthetic Scene Flow layout, as `python -m pipeline run` writes them."""
    from pipeline.cli import main

    out = tmp_path_factory.mktemp("data_sceneflow")
    code = main(["run", "--source", "sceneflow", "--out", str(out), "--workers", "1",
                 "--synthetic-frames", str(SCENEFLOW_FRAMES)])  # fmt: skip
    assert code == 0
    return sorted((out / "shards").rglob("*.parquet"))


@pytest.fixture(scope="module")
def mixed_shards(tmp_path_factory) -> list[Path]:
    """Half-resolution synthetic object frames in one row group: one with LiDAR and dense
    truth, one whose disp_occ_0 is removed (no dense truth), one with an empty scan."""
    root = tmp_path_factory.mktemp("data_mixed")
    generate_synthetic_kitti(root, num_frames=3, seed=0, val_fraction=0.0, progress=False,
                             scale=0.5)  # fmt: skip
    (root / "training" / "disp_occ_0" / f"{NO_DENSE}.png").unlink()
    (root / "training" / "velodyne" / f"{NO_LIDAR}.bin").write_bytes(b"")
    folder = tmp_path_factory.mktemp("mixed")
    config = PipelineConfig(shards=ShardConfig(frames_per_shard=3, row_group_frames=3))
    refs = discover_frames(root, ("train",))
    run_pipeline(refs, folder, config, RunOptions(workers=1, progress=False))
    return sorted((folder / "shards").rglob("*.parquet"))


def _png(data: bytes | None) -> np.ndarray:
    from pipeline.io.png import decode_disparity_png

    assert data is not None
    return decode_disparity_png(data)


def _crop(image: np.ndarray, sample: dict) -> np.ndarray:
    """The region of a full-image map that a sample's disparity covers, padded with 0 as the
    loader pads."""
    du, dv = sample["crop_offset"].tolist()
    height, width = sample["disparity"].shape
    out = np.zeros((height, width), dtype=np.float32)
    region = image[dv : dv + height, du : du + width]
    out[: region.shape[0], : region.shape[1]] = region
    return out


def test_sceneflow_rows_train_on_their_dense_truth(sceneflow_shards) -> None:
    """Scene Flow rows have no LiDAR: "auto" (the default) and "dense" crop the stored PFM
    disparity, "lidar" the all-zero disparity_png."""
    raw = {r["frame_id"]: r for p in sceneflow_shards for r in pq.read_table(p).to_pylist()}
    assert {r["dataset"] for r in raw.values()} == {"sceneflow"} and len(raw) == SCENEFLOW_FRAMES
    assert all(r["num_lidar_pixels"] == 0 and r["disparity_dense_png"] for r in raw.values())
    assert CONFIG.disparity_target == "auto"
    by_target = {}
    for target in ("auto", "dense", "lidar"):
        config = dataclasses.replace(CONFIG, disparity_target=target)
        samples = list(ShardDataset(sceneflow_shards, config))
        assert len(samples) == SCENEFLOW_FRAMES
        by_target[target] = {s["frame_id"]: s for s in samples}
    for frame, sample in by_target["auto"].items():
        dense = _png(raw[frame]["disparity_dense_png"])
        expected = _crop(dense, sample)
        assert sample["disparity"].shape == (CROP_H, CROP_W) and (expected > 0).mean() > 0.5
        np.testing.assert_array_equal(sample["disparity"], expected)
        np.testing.assert_array_equal(by_target["dense"][frame]["disparity"], expected)
        assert not by_target["lidar"][frame]["disparity"].any()
    full = list(ShardDataset(sceneflow_shards, CONFIG, train=False))  # eval: the whole image
    for sample in full:
        dense = _png(raw[sample["frame_id"]]["disparity_dense_png"])
        np.testing.assert_array_equal(sample["disparity"][:540, :960], dense)


def test_object_rows_keep_lidar_unless_the_scan_is_empty(mixed_shards) -> None:
    """kitti-object rows train on LiDAR by default even with disp_occ_0 present; a row with an
    empty scan takes its dense truth; "dense" refuses the row without one; dense PNGs are read
    only for the rows that use them."""
    (path,) = mixed_shards
    raw = {r["frame_id"]: r for r in pq.read_table(path).to_pylist()}
    assert raw[BOTH]["num_lidar_pixels"] > 0 and raw[BOTH]["disparity_dense_png"]
    assert raw[NO_DENSE]["disparity_dense_png"] is None and raw[NO_LIDAR]["num_lidar_pixels"] == 0
    assert pq.ParquetFile(path).num_row_groups == 1
    rows = {r.frame_id: r for r in read_row_group(path, 0)}
    assert {r.dataset for r in rows.values()} == {"kitti-object"}
    assert [rows[f].has_dense for f in (BOTH, NO_DENSE, NO_LIDAR)] == [True, False, True]
    assert rows[BOTH].disparity_dense_png is None  # not its target: never read
    assert rows[NO_LIDAR].disparity_dense_png == raw[NO_LIDAR]["disparity_dense_png"]
    assert all(r.disparity_dense_png is None for r in read_row_group(path, 0, "lidar"))

    def disparity(target: str) -> dict[str, np.ndarray]:
        config = dataclasses.replace(CONFIG, disparity_target=target)
        frames = ShardDataset([path], config, train=False)
        return {s["frame_id"]: s["disparity"] for s in frames}

    auto, lidar = disparity("auto"), disparity("lidar")
    for frame in (BOTH, NO_DENSE):
        expected = _png(raw[frame]["disparity_png"])
        assert expected.any()
        np.testing.assert_array_equal(auto[frame][: len(expected), : expected.shape[1]], expected)
        np.testing.assert_array_equal(lidar[frame], auto[frame])
    dense = _png(raw[NO_LIDAR]["disparity_dense_png"])
    assert dense.any() and not lidar[NO_LIDAR].any()
    np.testing.assert_array_equal(auto[NO_LIDAR][: len(dense), : dense.shape[1]], dense)
    pipeline = read_pipeline_config(path)
    height, width = raw[BOTH]["height"], raw[BOTH]["width"]
    size = (math.ceil(height / 16) * 16, math.ceil(width / 16) * 16)
    with pytest.raises(ValueError, match=f"{NO_DENSE}.*has none"):
        make_sample(rows[NO_DENSE], pipeline, (0, 0), size, "x", "dense")
    with pytest.raises(ValueError, match=f"{BOTH}.*read without it"):
        make_sample(rows[BOTH], pipeline, (0, 0), size, "x", "dense")
    with_dense = {r.frame_id: r for r in read_row_group(path, 0, "dense")}
    sample = make_sample(with_dense[BOTH], pipeline, (0, 0), size, "x", "dense")
    np.testing.assert_array_equal(
        sample["disparity"][:height, :width], _png(raw[BOTH]["disparity_dense_png"])
    )
    with pytest.raises(ValueError, match="disparity_target must be one of"):
        dataclasses.replace(CONFIG, disparity_target="sparse")
