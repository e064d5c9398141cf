"""Shard rows for the model: one Parquet row group -> FrameRow, the columns a sample needs, and
for prediction FrameTruth, what scoring it needs besides (one read of the row group serves both).

- disparity target (TrainConfig.disparity_target, uses_dense_truth): "auto" takes the dense
  ground truth disparity_dense_png for rows that have one and no LiDAR (a layout without LiDAR,
  NO_LIDAR_DATASETS: Scene Flow, Virtual KITTI 2; or an empty LiDAR map), the sparse LiDAR
  disparity_png otherwise (KITTI object and raw, the synthetic object set with its exact
  disp_occ_0 included); "lidar" always disparity_png; "dense" always disparity_dense_png (a row
  without one is refused). The choice reads only the small dataset, num_lidar_pixels and
  num_dense_pixels columns; a row group's dense PNGs are read only when a row of it uses them.
- labels and calibration (FrameTruth) are decoded as pipeline.io.rows stores them
  (labels_from_objects, calibration_from_row).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from model.config import DISPARITY_TARGETS
from pipeline.geometry.calibration import CALIBRATION_SHAPES, Calibration
from pipeline.io.labels import ObjectLabels
from pipeline.io.refs import SCENEFLOW, VKITTI2
from pipeline.io.rows import calibration_from_row, labels_from_objects
from pipeline.io.shard_set import row_group_error
from pipeline.io.shards import open_shard
from pipeline.io.store import Location

#: Columns read, and the object fields and list columns with the width of their vector items.
_PLAIN_COLUMNS = ("frame_id", "width", "height", "left_png", "right_png", "disparity_png")
_OBJECT_FIELDS = {"difficulty": None, "in_volume": None, "uvd_min": 3, "uvd_max": 3,
                  "uvd_center": 3, "dimensions": 3, "rotation_y": None}  # fmt: skip
_LIST_COLUMNS = {"anchor_pos_index": None, "anchor_pos_object": None, "anchor_pos_delta": 6,
                 "anchor_ignore_index": None}  # fmt: skip
#: Small columns that choose a row's disparity target (num_dense_pixels is null exactly where
#: disparity_dense_png is), and the dense PNG column, read only when a row of the group uses it.
_TARGET_COLUMNS = ("dataset", "num_lidar_pixels", "num_dense_pixels")
DENSE_COLUMN = "disparity_dense_png"
_COLUMNS = (*_PLAIN_COLUMNS, "P2", "P3", "anchor_grid", "objects", *_LIST_COLUMNS,
            *_TARGET_COLUMNS)  # fmt: skip
#: Read besides for FrameTruth: the calibration matrices not in _COLUMNS, and the dense PNGs.
_TRUTH_COLUMNS = (*(key for key in CALIBRATION_SHAPES if key not in _COLUMNS), DENSE_COLUMN)
#: Layouts without LiDAR (the `dataset` column): their disparity_png is all zero.
NO_LIDAR_DATASETS = (SCENEFLOW, VKITTI2)


@dataclass(frozen=True, eq=False)
class FrameRow:
    """The columns of one shard row that a sample needs (N objects, P positives, I ignored)."""

    frame_id: str
    width: int  # W px of the full image
    height: int  # H px
    left_png: bytes
    right_png: bytes | None
    disparity_png: bytes  # sparse LiDAR disparity, uint16 PNG (256 d px, 0 = none)
    dataset: str  # the layout the row was read from (schemas.frames DATASET_NAMES)
    num_lidar_pixels: int  # pixels of disparity_png holding a measurement
    has_dense: bool  # the shard row holds a dense ground truth disparity_dense_png
    # The dense ground truth (uint16 PNG, 256 d px, 0 = invalid) where the row has one and
    # read_row_group's disparity_target uses it; None otherwise (not read).
    disparity_dense_png: bytes | None
    P2: np.ndarray  # (3, 4) float64, rect -> image 2
    P3: np.ndarray  # (3, 4) float64, rect -> image 3
    anchor_grid: tuple[int, int, int, int]  # (T, D, Hs, Ws) of the full image
    pos_index: np.ndarray  # (P,) int64 flat anchor index, full grid
    pos_object: np.ndarray  # (P,) int64 index into the objects
    pos_delta: np.ndarray  # (P, 6) float32 uvd.encode deltas
    ignore_index: np.ndarray  # (I,) int64 flat anchor index, full grid
    object_type: tuple[str, ...]  # (N,) KITTI class
    difficulty: np.ndarray  # (N,) int8, -1 none
    in_volume: np.ndarray  # (N,) bool
    uvd_min: np.ndarray  # (N, 3) float64 (u px, v px, d px) full image, unpadded
    uvd_max: np.ndarray  # (N, 3) float64
    uvd_center: np.ndarray  # (N, 3) float64
    dimensions: np.ndarray  # (N, 3) float64 (h, w, l) m
    rotation_y: np.ndarray  # (N,) float64 rad


@dataclass(frozen=True, eq=False)
class FrameTruth:
    """What predicting and scoring a shard row needs besides its FrameRow."""

    labels: ObjectLabels  # the row's label_2 objects, every one as stored
    calib: Calibration  # the complete calibration (null matrices as calibration_from_row fills)
    dense_png: bytes | None  # the stored dense ground truth, whatever the disparity target


def _numpy(array: pa.Array, width: int | None = None) -> np.ndarray:
    """A numeric array, or a fixed-size list array of `width` values, -> numpy (n[, width])."""
    if width is None:
        return array.to_numpy(zero_copy_only=False)
    return pc.list_flatten(array).to_numpy(zero_copy_only=False).reshape(-1, width)


def _split_list(column: pa.ChunkedArray, width: int | None = None) -> tuple[Any, np.ndarray]:
    """A list column of n rows -> (its values, numpy unless a struct, and (n + 1,) int64 row
    offsets into them)."""
    array = column.combine_chunks()
    lengths = pc.fill_null(pc.list_value_length(array), 0).to_numpy()
    values = pc.list_flatten(array)
    if not pa.types.is_struct(values.type):
        values = _numpy(values, width)
    return values, np.concatenate([[0], np.cumsum(lengths)])


def uses_dense_truth(dataset: str, num_lidar_pixels: int, has_dense: bool, target: str) -> bool:
    """Whether a row's disparity target is its dense ground truth, for a TrainConfig
    disparity_target (the module docstring's rule): "dense" always, "lidar" never, "auto" when
    the row has dense truth and no LiDAR (its layout has none, or its LiDAR map is empty)."""
    if target not in DISPARITY_TARGETS:
        raise ValueError(f"disparity_target {target!r} is not one of {DISPARITY_TARGETS}")
    if target == "auto":
        return has_dense and (dataset in NO_LIDAR_DATASETS or num_lidar_pixels == 0)
    return target == "dense"


def read_row_group(
    path: Location, row_group: int, disparity_target: str = "auto"
) -> list[FrameRow]:
    """One row group of a shard (a local file or an object of a store) -> its rows, in stored
    order; the dense ground truth is read for the rows whose target (uses_dense_truth with
    disparity_target) it is."""
    with row_group_error(path, row_group):  # a damaged one named with its shard
        parquet = open_shard(path)
        table = parquet.read_row_group(row_group, columns=list(_COLUMNS))

    def dense() -> list[bytes | None]:
        with row_group_error(path, row_group):
            return parquet.read_row_group(row_group, columns=[DENSE_COLUMN]).column(0).to_pylist()

    return _frame_rows(table, disparity_target, dense)


def read_row_group_with_truth(
    parquet: pq.ParquetFile, row_group: int, disparity_target: str = "auto"
) -> list[tuple[FrameRow, FrameTruth]]:
    """One row group of an open shard, read once -> (FrameRow as read_row_group gives it,
    FrameTruth) of every row, in stored order."""
    columns = [*_COLUMNS, *_TRUTH_COLUMNS]
    table = parquet.read_row_group(row_group, columns=columns)
    stored = table.column(DENSE_COLUMN).to_pylist()
    rows = _frame_rows(table, disparity_target, lambda: stored)
    objects = table.column("objects").to_pylist()
    matrices = {key: table.column(key).to_pylist() for key in CALIBRATION_SHAPES}
    truths = [
        FrameTruth(
            labels=labels_from_objects(objects[r]),
            calib=calibration_from_row({key: values[r] for key, values in matrices.items()}),
            dense_png=stored[r],
        )
        for r in range(table.num_rows)
    ]
    return list(zip(rows, truths, strict=True))


def read_frames(
    footers: Mapping[Location, pq.FileMetaData],
) -> Iterator[tuple[FrameRow, FrameTruth]]:
    """(FrameRow, FrameTruth) of every frame of the shards (path -> footer, as
    pipeline.io.shards.read_shard_footers gives them), in their order: no footer read again, each
    row group read once (disparity_target "auto")."""
    for path, footer in footers.items():
        parquet = open_shard(path, footer)
        for group in range(footer.num_row_groups):
            with row_group_error(path, group):  # a damaged one named with its shard
                frames = read_row_group_with_truth(parquet, group)
            yield from frames


def _frame_rows(
    table: pa.Table, disparity_target: str, dense: Callable[[], list[bytes | None]]
) -> list[FrameRow]:
    """A row group's table of _COLUMNS -> its FrameRows; dense() gives the group's stored
    disparity_dense_png, called only when a row's target (uses_dense_truth) is one."""
    plain = {name: table.column(name).to_pylist() for name in _PLAIN_COLUMNS}
    datasets = table.column("dataset").to_pylist()
    lidar_pixels = table.column("num_lidar_pixels").to_pylist()
    has_dense = [count is not None for count in table.column("num_dense_pixels").to_pylist()]
    dense_rows = [uses_dense_truth(datasets[r], lidar_pixels[r], has_dense[r], disparity_target)
                  for r in range(table.num_rows)]  # fmt: skip
    wanted: list[bytes | None] = [None] * table.num_rows
    if any(dense_rows):
        wanted = [png if use else None for png, use in zip(dense(), dense_rows, strict=True)]
    fixed = {name: _numpy(table.column(name).combine_chunks(), width)
             for name, width in (("P2", 12), ("P3", 12), ("anchor_grid", 4))}  # fmt: skip
    lists = {name: _split_list(table.column(name), w) for name, w in _LIST_COLUMNS.items()}
    objects, object_offsets = _split_list(table.column("objects"))
    types = pc.struct_field(objects, "type").to_pylist()
    fields = {name: _numpy(pc.struct_field(objects, name), width)
              for name, width in _OBJECT_FIELDS.items()}  # fmt: skip

    def part(name: str, r: int) -> np.ndarray:
        values, offsets = lists[name]
        return values[offsets[r] : offsets[r + 1]]

    rows = []
    for r in range(table.num_rows):
        n = slice(object_offsets[r], object_offsets[r + 1])
        rows.append(
            FrameRow(
                **{name: plain[name][r] for name in _PLAIN_COLUMNS},
                dataset=datasets[r],
                num_lidar_pixels=int(lidar_pixels[r]),
                has_dense=has_dense[r],
                disparity_dense_png=wanted[r],
                P2=fixed["P2"][r].reshape(3, 4),
                P3=fixed["P3"][r].reshape(3, 4),
                anchor_grid=tuple(int(x) for x in fixed["anchor_grid"][r]),
                pos_index=part("anchor_pos_index", r).astype(np.int64),
                pos_object=part("anchor_pos_object", r).astype(np.int64),
                pos_delta=part("anchor_pos_delta", r),
                ignore_index=part("anchor_ignore_index", r).astype(np.int64),
                object_type=tuple(types[n]),
                **{name: values[n] for name, values in fields.items()},
            )
        )
    return rows
