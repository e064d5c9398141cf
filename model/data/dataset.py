"""The loader's sampling plan: Parquet shards -> one DDP rank's samples (ShardDataset), the same
plan on every rank and DataLoader worker. Rows are read by data.rows, made into samples (crops,
anchors, header targets) by model.data.samples and batched by model.data.collate.

Work split, every step a function of the shard metadata, TrainConfig and the epoch alone, so each
rank and DataLoader worker computes the same plan without talking to the others:
- units: (shard file, row group); files sorted by path, row groups in file order.
- epoch order (train): the unit list is permuted by a generator seeded with (seed, epoch), and the
  rows inside each unit too; eval keeps the stored order. The epoch's samples are the units' rows
  in that order (a unit stays contiguous, so a worker reads each row group about once).
- ranks: rank r takes samples [r*N, (r+1)*N) of that list, N = total // world_size: every rank
  yields exactly N samples in every epoch (uneven ranks hang DDP), and the total % world_size
  samples left over (< world_size, a different few each training epoch; the last ones in eval,
  so score eval on a single rank to see every frame) are skipped. Row groups
  of different sizes (a shard's last one is shorter) change nothing. A unit at a boundary between
  two ranks is read by both, each taking its own rows; a worker keeps the last row group it read.
- workers: batch b of a rank (samples b*B .. b*B + B - 1, B = TrainConfig.batch_size) is made by
  worker b % num_workers, the order in which the DataLoader collects batches, so a rank's batches
  are the same for any num_workers and every rank yields the same number of batches.
- the epoch reaches the workers through a shared-memory tensor: set_epoch(e) before iterating the
  loader for epoch e, with persistent_workers True (data.collate.make_loader's choice) or False.
- shards: every file has this trainer's schema version, one pipeline configuration and a grid
  matching TrainConfig.network (check_shards).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import torch
from torch.utils.data import IterableDataset, get_worker_info

from model.config import TrainConfig
from model.data.rows import FrameRow, read_row_group
from model.data.samples import PAD_MULTIPLE, SHUFFLE_STREAM, draw_crop_offset, make_sample
from pipeline.config import PipelineConfig
from pipeline.io.shards import read_shard_footers, read_shard_metadata, shard_metadata_of
from pipeline.io.store import Location, location
from schemas.frames import SCHEMA_VERSION


def read_pipeline_config(path: Location) -> PipelineConfig:
    """The pipeline configuration recorded in a shard's metadata; ValueError naming the file
    when it is unreadable."""
    return pipeline_config_of(read_shard_metadata(path), path)


def pipeline_config_of(meta: dict, path: Location) -> PipelineConfig:
    """The pipeline configuration in a shard's parsed metadata; ValueError naming the file."""
    try:
        return PipelineConfig.from_dict(meta["config"])
    except (KeyError, TypeError) as error:
        raise ValueError(f"{path}: unreadable pipeline configuration ({error})") from error


def check_shards(
    footers: Mapping[Location, pq.FileMetaData], config: TrainConfig
) -> PipelineConfig:
    """The pipeline configuration shared by the shards (path -> footer, read_shard_footers);
    ValueError naming the file that has another schema version, another configuration, or a grid
    unlike TrainConfig.network's."""
    network, first, first_hash = config.network, None, None
    for path, footer in footers.items():
        meta = shard_metadata_of(footer, path)
        if meta.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"{path}: schema version {meta.get('schema_version')}, "
                f"this trainer reads {SCHEMA_VERSION}"
            )
        pipeline = pipeline_config_of(meta, path)
        grid, templates = pipeline.grid, len(pipeline.anchors.templates)
        got = (grid.stride, grid.disparity_stride, grid.max_disparity, templates)
        want = (network.stride, network.stride, network.max_disparity, network.num_templates)
        if got != want:
            raise ValueError(
                f"{path}: grid (stride, disparity_stride, max_disparity, templates) = {got}, "
                f"but TrainConfig.network needs {want}"
            )
        if first is None:
            first, first_hash = (path, pipeline), meta["config_hash"]
        elif meta["config_hash"] != first_hash:
            raise ValueError(
                f"{path}: made with another pipeline configuration than {first[0]} "
                f"(config_hash {meta['config_hash'][:12]} vs {first_hash[:12]})"
            )
    if first is None:
        raise ValueError("no shard files given")
    return first[1]


class ShardDataset(IterableDataset):
    """The samples of Parquet shards for one DDP rank, split over DataLoader workers (see the module
    docstring for the plan); yields make_sample dicts."""

    def __init__(
        self,
        shard_files: Sequence[str | Location],
        config: TrainConfig,
        *,
        rank: int = 0,
        world_size: int = 1,
        train: bool = True,
        crop: bool | None = None,
    ) -> None:
        files = sorted(location(f) for f in shard_files)  # local files or objects of a store
        if len(set(files)) != len(files):
            raise ValueError("a shard file is listed twice")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} must lie in [0, world_size = {world_size})")
        self.shard_files = tuple(files)
        self.config = config
        self.rank, self.world_size, self.train = rank, world_size, train
        self.crop = train if crop is None else crop
        footers = read_shard_footers(self.shard_files)
        self.pipeline_config = check_shards(footers, config)
        self.stride = self.pipeline_config.grid.stride
        if config.crop_height % self.stride or config.crop_width % self.stride:
            raise ValueError(
                f"crop {config.crop_height} x {config.crop_width} px is not a "
                f"multiple of the stride {self.stride}"
            )
        self.pad_multiple = math.lcm(PAD_MULTIPLE, self.stride)
        units = []  # (file, row group, rows)
        for f, path in enumerate(self.shard_files):
            metadata = footers[path]
            for g in range(metadata.num_row_groups):
                if metadata.row_group(g).num_rows:
                    units.append((f, g, metadata.row_group(g).num_rows))
        self._units = np.array(units, dtype=np.int64).reshape(-1, 3)
        self.num_samples = int(self._units[:, 2].sum())
        self.samples_per_rank = self.num_samples // world_size
        if not self.samples_per_rank:
            raise ValueError(f"{self.num_samples} frames cannot feed {world_size} ranks")
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's order and crops; reaches workers (persistent or not) through shared
        memory. Call before iterating the loader for that epoch."""
        self._epoch.fill_(epoch)

    @property
    def epoch(self) -> int:
        """The epoch set last (0 at first), as every worker sees it."""
        return int(self._epoch)

    def __len__(self) -> int:
        """Samples this rank yields per epoch, the same on every rank and in every epoch."""
        return self.samples_per_rank

    def epoch_samples(self, epoch: int) -> np.ndarray:
        """(total, 3) int64 (file, row group, row) of every sample of an epoch, in epoch order."""
        units = self._units
        rng = np.random.default_rng([self.config.seed, epoch, SHUFFLE_STREAM])
        if self.train:
            units = units[rng.permutation(len(units))]
        samples = []
        for f, g, n in units:
            rows = rng.permutation(n) if self.train else np.arange(n)
            samples.append(np.stack([np.full(n, f), np.full(n, g), rows], axis=1))
        return np.concatenate(samples).astype(np.int64)

    def rank_samples(self, epoch: int) -> np.ndarray:
        """(N, 3) int64 (file, row group, row): this rank's samples of an epoch, in order."""
        start = self.rank * self.samples_per_rank
        return self.epoch_samples(epoch)[start : start + self.samples_per_rank]

    def units_per_rank(self, epoch: int) -> list[tuple[Location, int]]:
        """The (shard file, row group) units this rank reads in an epoch, in order of first use."""
        units = dict.fromkeys((int(f), int(g)) for f, g, _ in self.rank_samples(epoch))
        return [(self.shard_files[f], g) for f, g in units]

    def sample_size(self, row: FrameRow) -> tuple[int, int]:
        """(H, W) px of a row's sample: the crop, or the image padded to pad_multiple."""
        if self.crop:
            return self.config.crop_height, self.config.crop_width
        m = self.pad_multiple
        return math.ceil(row.height / m) * m, math.ceil(row.width / m) * m

    def crop_offset(self, row: FrameRow, epoch: int, sample: Sequence[int]) -> tuple[int, int]:
        """(du, dv) px of a row's crop, seeded by (seed, epoch, file, row group, row)."""
        if not self.crop:
            return 0, 0
        return draw_crop_offset(row, self.config, self.pipeline_config, epoch, sample)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        epoch = self.epoch
        samples = self.rank_samples(epoch)
        batch = np.arange(len(samples)) // self.config.batch_size
        cached: tuple[tuple[int, int], list[FrameRow]] | None = None
        for sample in samples[batch % workers == worker]:
            f, g, r = (int(x) for x in sample)
            if cached is None or cached[0] != (f, g):
                rows = read_row_group(self.shard_files[f], g, self.config.disparity_target)
                cached = ((f, g), rows)
            row = cached[1][r]
            where = f"{self.shard_files[f]} row group {g}"
            if tuple(row.anchor_grid) != self._grid_shape(row):
                raise ValueError(
                    f"{where}: frame {row.frame_id} has anchor_grid "
                    f"{row.anchor_grid}, expected {self._grid_shape(row)}"
                )
            offset = self.crop_offset(row, epoch, sample)
            yield make_sample(row, self.pipeline_config, offset, self.sample_size(row), where,
                              self.config.disparity_target)  # fmt: skip

    def _grid_shape(self, row: FrameRow) -> tuple[int, int, int, int]:
        """(T, D, Hs, Ws) the configuration gives a row's full image."""
        templates = len(self.pipeline_config.anchors.templates)
        return (templates, *self.pipeline_config.grid.grid_shape(row.height, row.width))
