"""End to end on the real frames: shards readable with pyarrow, pandas and DuckDB, and exact."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.cli import main
from pipeline.config import PipelineConfig, ShardConfig
from pipeline.engine import RunOptions, run_pipeline
from pipeline.io.kitti import discover_frames, read_frame
from pipeline.io.labels import read_labels
from pipeline.io.manifest import QUARANTINE_NAME
from pipeline.io.shards import column_array, read_shard_metadata
from pipeline.runner import process_frame
from schemas.frames import (
    DELTA_COLUMNS,
    DESCRIPTION_KEY,
    FRAME_COLUMNS,
    OBJECT_FIELDS,
    PLAIN_COLUMNS,
    SCHEMA_VERSION,
    UNCOMPRESSED_COLUMNS,
    frame_schema,
)
from schemas.markdown import MARKDOWN_PATH, render_markdown


@pytest.fixture(scope="module")
def real_shards(kitti_object: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("real_shards")
    config = PipelineConfig(allow_missing_right=True, shards=ShardConfig(2, 1))
    options = RunOptions(workers=1, progress=False)
    summary = run_pipeline(discover_frames(kitti_object), out, config, options)
    assert (summary.frames_done, summary.shards_built, summary.frames_quarantined) == (4, 3, 0)
    return out


def _rows(out: Path) -> dict[str, dict]:
    table = pq.ParquetDataset(sorted((out / "shards").rglob("*.parquet"))).read()
    return {row["source"]: row for row in table.to_pylist()}


def test_schema_matches_and_is_described(real_shards: Path) -> None:
    files = sorted((real_shards / "shards").rglob("*.parquet"))
    assert [f.relative_to(real_shards / "shards").as_posix() for f in files] == [
        "testing/testing-00000.parquet",
        "training/training-00000.parquet",
        "training/training-00001.parquet",
    ]
    for path in files:
        schema = pq.read_schema(path)
        assert schema.equals(frame_schema(), check_metadata=False)
        for column in FRAME_COLUMNS:
            assert (
                schema.field(column.name).metadata[DESCRIPTION_KEY] == column.description.encode()
            )
        meta = read_shard_metadata(path)
        assert meta["schema_version"] == SCHEMA_VERSION
        config = PipelineConfig(allow_missing_right=True, shards=ShardConfig(2, 1))
        assert meta["config_hash"] == config.config_hash(SCHEMA_VERSION)
        assert meta["config"]["shards"]["frames_per_shard"] == 2
        # Fixed-size row groups: one frame each here.
        parquet = pq.ParquetFile(path)
        sizes = [parquet.metadata.row_group(i).num_rows for i in range(parquet.num_row_groups)]
        assert all(size == 1 for size in sizes)
    assert not [p for p in (real_shards / "shards").rglob(".*")]  # no temporaries left


def test_every_leaf_column_is_stored_as_the_schema_says(synthetic_shards: Path) -> None:
    """Parquet takes compression, encodings and statistics per leaf column ("a.list.element"),
    which a nested column's own name never matches: each leaf of each column is checked, and the
    sorted anchor indices read back as written (delta-encoded)."""
    shard = sorted(synthetic_shards.rglob("*.parquet"))[0]
    group = pq.ParquetFile(shard).metadata.row_group(0)
    leaves = {group.column(i).path_in_schema: group.column(i) for i in range(group.num_columns)}
    names = [column.name for column in FRAME_COLUMNS]
    assert {path.split(".")[0] for path in leaves} == set(names)
    for path, leaf in leaves.items():
        name = path.split(".")[0]
        plain = name in UNCOMPRESSED_COLUMNS or name in PLAIN_COLUMNS
        assert leaf.compression == ("UNCOMPRESSED" if plain else "ZSTD"), path
        assert leaf.is_stats_set == (name not in UNCOMPRESSED_COLUMNS), path
        assert ("DELTA_BINARY_PACKED" in leaf.encodings) == (name in DELTA_COLUMNS), path
    assert sum(".list." in path for path in leaves) > 20  # nested leaves were looked at
    ignored = pq.read_table(shard, columns=["anchor_ignore_index"])["anchor_ignore_index"]
    index = np.concatenate([np.asarray(v, dtype=np.int64) for v in ignored.to_pylist()])
    assert len(index) > 1000 and (np.diff(index) > 0).sum() == len(index) - len(ignored)
    query = (
        f"select sum(len(anchor_ignore_index)), sum(list_sum(anchor_ignore_index)) from '{shard}'"
    )
    assert duckdb.sql(query).fetchall() == [(len(index), int(index.sum()))]  # DuckDB reads them


def test_markdown_is_in_sync() -> None:
    assert MARKDOWN_PATH.read_text() == render_markdown()
    for column in (*FRAME_COLUMNS, *OBJECT_FIELDS):
        assert len(column.description) > 10


def test_bytes_calibration_and_labels_round_trip(kitti_object: Path, real_shards: Path) -> None:
    rows = _rows(real_shards)
    assert set(rows) == {"training/000000", "training/000001", "training/000002", "testing/000000"}
    for source, row in rows.items():
        subset, frame_id = source.split("/")
        folder = kitti_object / subset
        assert row["left_png"] == (folder / "image_2" / f"{frame_id}.png").read_bytes()
        right = folder / "image_3" / f"{frame_id}.png"
        assert row["right_png"] == (right.read_bytes() if right.exists() else None)
        text = (folder / "calib" / f"{frame_id}.txt").read_text()
        p2 = [float(x) for x in text.splitlines()[2].split()[1:]]
        assert row["P2"] == p2
        assert row["baseline"] == pytest.approx((p2[3] - row["P3"][3]) / p2[0])
        assert (row["fu"], row["cu"], row["cv"]) == (p2[0], p2[2], p2[6])
        if subset == "testing":
            assert row["objects"] == []
            continue
        labels = read_labels(folder / "label_2" / f"{frame_id}.txt")
        lines = (folder / "label_2" / f"{frame_id}.txt").read_text().split("\n")
        assert len(row["objects"]) == len(labels)
        for n, obj in enumerate(row["objects"]):
            fields = lines[n].split()
            assert obj["type"] == fields[0]
            written = [float(x) for x in fields[1:15]]
            stored = [obj["truncated"], obj["occluded"], obj["alpha"], *obj["bbox"],
                      *obj["dimensions"], *obj["location"], obj["rotation_y"]]  # fmt: skip
            assert stored == written
        assert [o["difficulty"] for o in row["objects"]] == labels.difficulty().tolist()


def test_disparity_and_point_counts(real_shards: Path) -> None:
    row = _rows(real_shards)["training/000002"]
    assert (row["width"], row["height"]) == (1242, 375)
    assert 15_000 < row["num_lidar_pixels"] <= row["num_lidar_in_image"] < 25_000
    # The two objects of 000002 are near and well scanned.
    counts = [o["num_lidar_points"] for o in row["objects"]]
    assert all(c > 50 for c in counts)
    assert _rows(real_shards)["training/000000"]["width"] == 1224


def test_pandas_and_duckdb_read_shards(real_shards: Path) -> None:
    pattern = str(real_shards / "shards" / "*" / "*.parquet")
    cars = duckdb.sql(
        f"SELECT frame_id, o.type, o.location[3] AS depth FROM read_parquet('{pattern}'), "
        "UNNEST(objects) AS t(o) WHERE o.type = 'Car' ORDER BY depth"
    ).fetchall()
    assert [c[1] for c in cars] == ["Car"] * len(cars) and len(cars) >= 1
    frame = pq.read_table(next((real_shards / "shards" / "training").glob("*.parquet"))).to_pandas()
    assert np.isfinite(frame["baseline"]).all()


def test_missing_right_image_is_refused_by_default(kitti_object: Path, tmp_path: Path) -> None:
    refs = discover_frames(kitti_object, ("training",))
    summary = run_pipeline(refs, tmp_path, PipelineConfig(), RunOptions(workers=1))
    assert (summary.frames_done, summary.frames_quarantined) == (0, 3)
    records = [json.loads(line) for line in (tmp_path / QUARANTINE_NAME).read_text().splitlines()]
    assert [r["file"] for r in records] == [f"training/image_3/00000{i}.png" for i in range(3)]
    assert {r["reason"] for r in records} == {"right image is missing"}


def test_cli_reports_bad_input_plainly(kitti_object: Path, tmp_path: Path, capsys) -> None:
    assert main(["run", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 2
    message = capsys.readouterr().err
    assert f"{tmp_path / 'nowhere'}: dataset folder does not exist" in message
    assert "Traceback" not in message
    # Quarantined frames make the exit status non-zero unless --keep-going is given.
    args = ["run", "--data", str(kitti_object), "--out", str(tmp_path / "out"), "--workers", "1"]
    assert main(args) == 3
    assert "quarantined" in capsys.readouterr().out
    assert main([*args, "--keep-going"]) == 0


def test_split_lists_choose_frames(kitti_object: Path, tmp_path: Path) -> None:
    data = tmp_path / "kitti"
    shutil.copytree(kitti_object, data)
    (data / "ImageSets").mkdir()
    (data / "ImageSets" / "train.txt").write_text("000002\n000000\n")
    (data / "ImageSets" / "val.txt").write_text("000001\n")
    refs = discover_frames(data)
    assert [(r.split, r.frame_id) for r in refs] == [
        ("train", "000000"), ("train", "000002"), ("val", "000001")
    ]  # fmt: skip
    out = tmp_path / "out"
    assert main(["run", "--data", str(data), "--out", str(out), "--allow-missing-right"]) == 0
    assert sorted(p.name for p in (out / "shards").rglob("*.parquet")) == [
        "train-00000.parquet", "val-00000.parquet"
    ]  # fmt: skip
    meta = read_shard_metadata(out / "shards" / "val" / "val-00000.parquet")
    assert json.dumps(meta["config"]).count("allow_missing_right") == 1


def _parquet_bytes(array: pa.Array) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table({"column": array}), sink)
    return sink.getvalue().to_pybytes()


def test_column_arrays_equal_arrow_conversion_of_python_lists(synthetic_kitti: Path) -> None:
    """The writer's column-wise conversion of numpy arrays builds exactly the arrays Arrow makes
    of the same rows as Python lists (floats cast alike, empty lists, fixed-size items), and an
    integer that does not fit the column raises rather than wrapping."""
    config = PipelineConfig()
    rows = [
        process_frame(read_frame(ref, config.allow_missing_right, config.decode_images), config)
        for ref in discover_frames(synthetic_kitti)
    ]
    schema = frame_schema()
    as_lists = [
        {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in r.items()} for r in rows
    ]
    arrays = [k for k, v in rows[0].items() if isinstance(v, np.ndarray)]
    assert {"anchor_pos_index", "anchor_pos_box", "anchor_ignore_index"} <= set(arrays)
    for name in schema.names:
        field = schema.field(name)
        expected = pa.array([r.get(name) for r in as_lists], type=field.type)
        got = column_array([r.get(name) for r in rows], field.type)
        assert _parquet_bytes(got) == _parquet_bytes(expected), name  # equals() fails on NaN
    empty = [np.zeros((0, 6), np.float64), np.arange(12.0).reshape(2, 6) / 3]
    box_type = schema.field("anchor_pos_box").type
    expected = pa.array([e.tolist() for e in empty], type=box_type)
    assert column_array(empty, box_type).equals(expected)
    with pytest.raises(pa.ArrowInvalid):
        column_array([np.array([2**40])], pa.list_(pa.int32()))
