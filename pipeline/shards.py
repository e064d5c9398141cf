"""Shard files: Parquet of whole frames written atomically, and reading their metadata back.

A shard is written to a dot-prefixed temporary in its own folder, fsynced and renamed into place,
then the folder is fsynced: a crash never leaves a half file under a real name. Row groups hold
exactly `row_group_frames` rows (the last may be shorter); PNG columns are stored as they are and
everything else with zstd.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import __version__
from pipeline.config import PipelineConfig
from schemas.frames import METADATA_KEY, SCHEMA_NAME, SCHEMA_VERSION, UNCOMPRESSED_COLUMNS
from schemas.frames import frame_schema as build_frame_schema

TEMPORARY_PREFIX = "."


def shard_metadata(config: PipelineConfig) -> dict[bytes, bytes]:
    """Schema-level metadata: versions, the configuration and its hash, as JSON."""
    payload = {
        "schema": SCHEMA_NAME,
        "schema_version": SCHEMA_VERSION,
        "pipeline_version": __version__,
        "config_hash": config.config_hash(SCHEMA_VERSION),
        "config": config.to_dict(),
    }
    return {METADATA_KEY: json.dumps(payload, sort_keys=True).encode()}


def frame_schema(config: PipelineConfig) -> pa.Schema:
    """The frame table's schema carrying this configuration's metadata."""
    return build_frame_schema(shard_metadata(config))


def read_shard_metadata(path: str | Path) -> dict[str, Any]:
    """The JSON metadata of a shard (schema version, pipeline version, config and its hash)."""
    metadata = pq.read_schema(path).metadata or {}
    if METADATA_KEY not in metadata:
        raise ValueError(f"{path}: not a shard of this pipeline (no {METADATA_KEY!r} metadata)")
    return json.loads(metadata[METADATA_KEY])


def fsync_directory(path: Path) -> None:
    """Make a rename inside `path` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temporary_path(path: Path) -> Path:
    """The hidden temporary a file is written to before it is renamed to `path`."""
    return path.with_name(f"{TEMPORARY_PREFIX}{path.name}.tmp-{os.getpid()}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a hidden temporary and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    fsync_directory(path.parent)


def write_shard(path: Path, rows: Sequence[dict[str, Any]], config: PipelineConfig) -> int:
    """Write frame rows to the shard file `path` atomically; returns its size in bytes."""
    schema = frame_schema(config)
    table = pa.Table.from_pylist(list(rows), schema=schema)
    compression = {
        name: ("NONE" if name in UNCOMPRESSED_COLUMNS else "ZSTD") for name in schema.names
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        with pq.ParquetWriter(
            tmp,
            schema,
            compression=compression,
            compression_level={
                name: config.shards.zstd_level
                for name, codec in compression.items()
                if codec == "ZSTD"
            },
            use_dictionary=False,
        ) as writer:
            writer.write_table(table, row_group_size=config.shards.row_group_frames)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_directory(path.parent)
    return path.stat().st_size
