"""Shard files: Parquet of whole frames written atomically, and reading their metadata back.

A shard is written to a dot-prefixed temporary in its own folder, fsynced and renamed into place,
then the folder is fsynced: a crash never leaves a half file under a real name. Row groups hold
exactly `row_group_frames` rows (the last may be shorter); PNG columns are stored as they are,
the float32 box targets plain, the sorted anchor index lists delta-encoded and then zstd'ed, and
everything else zstd'ed (schemas.frames says why). Column statistics (min / max) are kept for
every column but the image bytes, where they answer no query and cost a compare of every image
(0.5 ms a KITTI frame). Parquet sets these per leaf column (parquet_leaf_paths).

A file that OUT cannot take (its device is full, it is read-only, writing is not permitted)
raises OutputError naming the file and what is wrong, and leaves no temporary behind. When the
device fills in the middle of a shard, the writer goes on measuring without storing, so the error
says how large the whole shard is.

The shard's content digest (pipeline.io.digests) is taken from the bytes as they are written.

On an object store (pipeline.io.store) there is no rename: the shard is written the same way to a
local staging file (store.staging_path) and uploaded under its final name by finish_file; the
object is visible only once the upload completes, so the guarantee is the same.

A writer opened with durable=False leaves the finished temporary unsynced and un-renamed and
says so in `pending` (PendingFile); finish_file then makes it durable and renames it, on
another thread or in another process of the same machine. The engine does this so that a
shard's closing fsync, a wait for the device of about 40 ms a 32-frame KITTI shard, overlaps the
next shard's work; a shard is reported only once finish_file has returned.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from pipeline import __version__
from pipeline.config import PipelineConfig
from pipeline.io.digests import new_digest
from pipeline.io.store import (
    Location,
    StoreError,
    StorePath,
    location,
    staging_dir,
    staging_path,
)
from schemas.frames import (
    DELTA_COLUMNS,
    METADATA_KEY,
    PLAIN_COLUMNS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    UNCOMPRESSED_COLUMNS,
)
from schemas.frames import frame_schema as build_frame_schema

TEMPORARY_PREFIX = "."
#: OSError numbers that are a property of OUT, not of the data or the code, and how to say them.
OUTPUT_PROBLEMS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
}
#: The errors above that mean "full": the writer then measures the rest of the file.
_FULL = (errno.ENOSPC, errno.EDQUOT)
_SIZE_UNITS = ((1e9, "GB"), (1e6, "MB"), (1e3, "kB"))


class OutputError(Exception):
    """A file in OUT could not be written because of OUT itself (full, read-only, not writable).

    path: the file; problem: what is wrong, one line. Picklable, so it crosses process pools.
    """

    def __init__(self, path: str | Location, problem: str) -> None:
        super().__init__(str(path), problem)
        self.path = str(path)
        self.problem = problem

    def __str__(self) -> str:
        return f"{self.problem} ({self.path})"


def output_problem(error: BaseException) -> str | None:
    """What an exception says about OUT (OUTPUT_PROBLEMS, or an object store's StoreError), or
    None when it is something else."""
    if isinstance(error, StoreError):
        return error.reason
    return OUTPUT_PROBLEMS.get(error.errno) if isinstance(error, OSError) else None


def free_bytes(folder: Path) -> int:
    """Bytes an unprivileged writer may still use on folder's file system."""
    stats = os.statvfs(folder)
    return stats.f_bavail * stats.f_frsize


def format_size(size: float) -> str:
    """Bytes -> "3.6 MB", "12.0 kB", "512 B" (decimal units)."""
    for scale, unit in _SIZE_UNITS:
        if size >= scale:
            return f"{size / scale:.1f} {unit}"
    return f"{size:.0f} B"


def _full_disk_problem(folder: Path, needed: int) -> str:
    """The one line for a file of `needed` bytes that did not fit in folder (its partial copy
    already removed, so the free space is what the file can have)."""
    return (
        f"no space left on device: it needs {format_size(needed)}, "
        f"{format_size(free_bytes(folder))} are free"
    )


def _as_output_error(
    path: Location, error: OSError, needed: int | None = None
) -> OutputError | None:
    """The OutputError an OSError writing `path` (`needed` bytes, if known) amounts to, or None
    when the error is not about OUT. A full device under an object's path is its staging
    folder's."""
    problem = output_problem(error)
    if problem is None:
        return None
    if needed is not None and error.errno in _FULL:
        folder = path.parent if isinstance(path, Path) else staging_dir()
        problem = _full_disk_problem(folder, needed)
    return OutputError(path, problem)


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


def list_shards(shards: str | Location, splits: Sequence[str] | None = None) -> list[Location]:
    """The shard files (*.parquet) under shards (a folder or an object store's prefix), sorted:
    of the named split folders, or of every folder below it when splits is None. Temporaries of
    a write in progress are left out."""
    root = location(shards)
    if isinstance(root, StorePath):
        return list(store_shard_listing(root, splits))
    candidates = (
        root.rglob("*.parquet")
        if splits is None
        else (path for split in splits for path in (root / split).glob("*.parquet"))
    )
    return sorted(p for p in candidates if not p.name.startswith(TEMPORARY_PREFIX))


def shard_sizes(shards: str | Location, splits: Sequence[str] | None = None) -> dict[Location, int]:
    """list_shards' files -> their sizes in bytes (on an object store, from the one listing
    rather than a request a shard)."""
    root = location(shards)
    if isinstance(root, StorePath):
        return {path: info.size for path, info in store_shard_listing(root, splits).items()}
    return {path: path.stat().st_size for path in list_shards(root, splits)}


def store_shard_listing(
    root: StorePath, splits: Sequence[str] | None = None
) -> dict[Location, pafs.FileInfo]:
    """list_shards' objects under an object store's prefix -> their FileInfo (size, time), from
    one listing: every depth when splits is None, else the objects directly in each split's
    folder (as a glob of the folder)."""
    folders = [root] if splits is None else [root / split for split in splits]
    found: dict[Location, pafs.FileInfo] = {}
    for folder in folders:
        for path, info in folder.listing().items():
            direct = splits is None or len(path.relative_to(folder).parts) == 1
            name = path.name
            if direct and name.endswith(".parquet") and not name.startswith(TEMPORARY_PREFIX):
                found[path] = info
    return dict(sorted(found.items()))


#: Footers read by this process, by (path, size, mtime, inode): the shard-set check on opening
#: (pipeline.io.shard_set) and the readers after it then read each footer once between them. A
#: footer is a function of the file's bytes; a file rewritten since has another key (an object
#: in a store: its size and modification time, inode 0; S3 keeps the time to the second, so an
#: object rewritten within the second at the same size would be missed: no reader reads a set
#: while a run rewrites it, since _SUCCESS is gone until the run ends).
_FOOTERS: dict[tuple[Location, int, int, int], pq.FileMetaData] = {}
#: Footers kept at most (a KITTI shard's is about 30 kB in memory).
_FOOTERS_KEPT = 4096


def read_shard_footer(path: str | Location, info: pafs.FileInfo | None = None) -> pq.FileMetaData:
    """The Parquet footer of one shard file (or object), read once while it is unchanged. info:
    an object's FileInfo from a listing just made, which spares a request for it."""
    path = location(path)
    if isinstance(path, StorePath):
        info = info or path.info()
        if info.type != pafs.FileType.File:
            raise FileNotFoundError(f"{path}: no such object")
        key = (path, info.size, info.mtime_ns or 0, 0)
    else:
        stat = path.stat()
        key = (path, stat.st_size, stat.st_mtime_ns, stat.st_ino)
    footer = _FOOTERS.get(key)
    if footer is None:
        footer = read_parquet_footer(path)
        if len(_FOOTERS) >= _FOOTERS_KEPT:
            _FOOTERS.clear()
        _FOOTERS[key] = footer
    return footer


def forget_footers() -> None:
    """Drop the footers read_shard_footer keeps (a benchmark timing a first read wants this)."""
    _FOOTERS.clear()


def read_shard_footers(files: Sequence[str | Location]) -> dict[Location, pq.FileMetaData]:
    """path -> the Parquet footer of each shard file (read_shard_footer): its row groups and its
    key-value metadata (shard_metadata_of), for readers that then open the file with it."""
    return {location(path): read_shard_footer(path) for path in files}


def read_parquet_footer(path: Location) -> pq.FileMetaData:
    """A Parquet file's footer, read now (pq.read_metadata, in an object store too)."""
    if isinstance(path, StorePath):
        return pq.read_metadata(path.path, filesystem=path.filesystem)
    return pq.read_metadata(path)


def open_shard(path: Location, metadata: pq.FileMetaData | None = None) -> pq.ParquetFile:
    """A shard opened for reading row groups, with its footer when the caller has read it. In
    an object store the column chunks a read asks for are fetched together (pre_buffer), not a
    request a column."""
    if isinstance(path, StorePath):
        return pq.ParquetFile(
            path.path, metadata=metadata, filesystem=path.filesystem, pre_buffer=True
        )
    return pq.ParquetFile(path, metadata=metadata)


def read_shard_columns(path: Location, columns: Sequence[str]) -> pa.Table:
    """Some columns of every row of one shard (pq.read_table, in an object store too)."""
    if isinstance(path, StorePath):
        return pq.read_table(path.path, columns=list(columns), filesystem=path.filesystem)
    return pq.read_table(path, columns=list(columns))


def shard_dataset(files: Sequence[Location]) -> ds.Dataset:
    """A pyarrow dataset of these shard files (of one place: a local folder or one store)."""
    stored = [f for f in files if isinstance(f, StorePath)]
    if not stored:
        return ds.dataset(list(files), format="parquet")
    if len(stored) != len(files):
        raise ValueError("shard files of a local folder and an object store in one set")
    return ds.dataset([f.path for f in stored], format="parquet", filesystem=stored[0].filesystem)


def shard_metadata_of(footer: pq.FileMetaData, path: str | Location) -> dict[str, Any]:
    """The JSON metadata (schema version, pipeline version, config and its hash) in a shard's
    footer; ValueError naming the file when it is not a shard of this pipeline."""
    metadata = footer.metadata or {}
    if METADATA_KEY not in metadata:
        raise ValueError(f"{path}: not a shard of this pipeline (no {METADATA_KEY!r} metadata)")
    return json.loads(metadata[METADATA_KEY])


def read_shard_metadata(path: str | Location) -> dict[str, Any]:
    """The JSON metadata of one shard file (shard_metadata_of its footer)."""
    path = location(path)
    return shard_metadata_of(read_parquet_footer(path), path)


def load_arrow_conversion() -> None:
    """Pay pyarrow's one-time cost of a first conversion now (it imports pandas when installed:
    about 0.5 s), so that workers forked after this call do not each pay it."""
    pa.array([0])


def column_array(values: Sequence[Any], column_type: pa.DataType) -> pa.Array:
    """One column's values, a row each -> its Arrow array of `column_type`.

    A list column of numbers whose values are all numpy arrays ((n,) for list<x>, (n, k) for
    list<fixed_size_list<x, k>>) is built from one concatenated buffer and offsets: the array
    pa.array makes of Python lists, without a Python object an element (the 3D-RPN targets hold
    thousands of indices a frame). Floats are cast by numpy (round to nearest, as Arrow casts a
    Python float), integers by Arrow (an overflow raises). Anything else goes through pa.array.
    """
    item = column_type.value_type if pa.types.is_list(column_type) else None
    fixed = item is not None and pa.types.is_fixed_size_list(item)
    scalar = item.value_type if fixed else item
    numeric = scalar is not None and (pa.types.is_integer(scalar) or pa.types.is_floating(scalar))
    if not (numeric and values and all(isinstance(v, np.ndarray) for v in values)):
        return pa.array(values, type=column_type)
    width = item.list_size if fixed else 1
    flat = np.concatenate([np.reshape(v, -1) for v in values])
    if pa.types.is_floating(scalar):
        flat = flat.astype(scalar.to_pandas_dtype(), copy=False)
    lengths = np.array([v.size // width for v in values], dtype=np.int64)
    offsets = pa.array(np.concatenate([[0], np.cumsum(lengths)]), type=pa.int32())
    children = pa.array(flat, type=scalar)
    if fixed:
        children = pa.FixedSizeListArray.from_arrays(children, type=item)
    return pa.ListArray.from_arrays(offsets, children, type=column_type)


def parquet_leaf_paths(name: str, column_type: pa.DataType) -> list[str]:
    """A top-level column -> the dotted paths of its Parquet leaf columns, as pyarrow writes them
    ("objects.list.element.bbox.list.element"): the keys its per-column options (compression)
    take; a nested column's own name matches none of its leaves."""
    if pa.types.is_struct(column_type):
        return [path for child in column_type
                for path in parquet_leaf_paths(f"{name}.{child.name}", child.type)]  # fmt: skip
    if pa.types.is_list(column_type) or pa.types.is_fixed_size_list(column_type):
        return parquet_leaf_paths(f"{name}.list.element", column_type.value_type)
    return [name]


def fsync_directory(path: Path) -> None:
    """Make a rename inside `path` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temporary_path(path: Location) -> Path:
    """The hidden temporary a file is written to before it is renamed to `path`; for an object,
    its local staging file, uploaded under its name."""
    if isinstance(path, StorePath):
        return staging_path(path, TEMPORARY_PREFIX)
    return path.with_name(f"{TEMPORARY_PREFIX}{path.name}.tmp-{os.getpid()}")


@dataclass(frozen=True)
class PendingFile:
    """A written temporary, neither fsynced nor renamed yet (a shard of a ShardWriter with
    durable=False, or atomic_write_bytes' file): finish_file completes it."""

    temporary: Path
    path: Location
    size: int  # bytes


def finish_file(pending: PendingFile) -> None:
    """fsync a pending file, rename it into place and fsync its folder: how every file under OUT
    becomes durable; OutputError (and the temporary removed) when the device refuses. An object
    store's file is uploaded under its name instead (complete once the upload is), and its
    staging file removed."""
    if isinstance(pending.path, StorePath):
        _upload(pending.temporary, pending.path)
        return
    try:
        fd = os.open(pending.temporary, os.O_RDONLY)  # fsync syncs the file, whoever wrote it
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(pending.temporary, pending.path)
        fsync_directory(pending.path.parent)
    except OSError as error:
        with contextlib.suppress(OSError):
            pending.temporary.unlink(missing_ok=True)
        output_error = _as_output_error(pending.path, error, pending.size)
        if output_error is None:
            raise
        raise output_error from None


def _upload(staged: Path, path: StorePath) -> None:
    """finish_file of an object: the staged file uploaded whole, then removed either way."""
    try:
        path.upload(staged)
    except StoreError as error:
        raise OutputError(path, error.reason) from None
    finally:
        staged.unlink(missing_ok=True)


def atomic_write_bytes(path: Location, data: bytes) -> None:
    """Write `data` to `path` through a hidden temporary and finish_file; OutputError (and no
    temporary left) when OUT cannot take it. An object is put whole in one upload."""
    if isinstance(path, StorePath):
        try:
            path.write_bytes(data)
        except StoreError as error:
            raise OutputError(path, error.reason) from None
        return
    tmp = temporary_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(data)
    except OSError as error:
        with contextlib.suppress(OSError):  # a read-only folder refuses even this
            tmp.unlink(missing_ok=True)
        output_error = _as_output_error(path, error, len(data))
        if output_error is None:
            raise
        raise output_error from None
    finish_file(PendingFile(tmp, path, len(data)))


class _MeasuringFile:
    """The binary file pyarrow writes a shard to: every byte goes to `path` until the device is
    full (ENOSPC, EDQUOT); from then on bytes are only counted, so the finished writer knows the
    size the whole shard needed. Other errors propagate. `digest` is the content digest of every
    byte written (file_digest of the finished file)."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        self.size = 0  # bytes written to this file, stored or not
        self.digest = new_digest()
        self.full = False
        self.closed = False

    def write(self, data: bytes) -> int:
        """Write all of data (or count it, once the device is full) -> its length."""
        view = memoryview(data).cast("B")
        length = len(view)
        self.size += length
        self.digest.update(view)
        while view and not self.full:
            with self._full_device_noted():
                view = view[os.write(self._fd, view) :]
        return length

    def tell(self) -> int:
        """Bytes written so far (pyarrow asks for offsets)."""
        return self.size

    def flush(self) -> None:
        """Nothing is buffered here."""

    def start_write_back(self) -> None:
        """Ask the kernel to start writing the bytes so far to the device, without waiting:
        the closing fsync then waits for the last row group only, not the whole shard (a 4-row-
        group KITTI shard's fsync wait measured 47 -> 12 ms). POSIX_FADV_DONTNEED starts that
        write-back on Linux (and drops the written pages from the cache once clean, which a
        several-hundred-GB run wants anyway); where the call is missing it is skipped."""
        if hasattr(os, "posix_fadvise") and not self.full:
            os.posix_fadvise(self._fd, 0, 0, os.POSIX_FADV_DONTNEED)

    @contextlib.contextmanager
    def _full_device_noted(self) -> Iterator[None]:
        """A full device (ENOSPC, EDQUOT) inside the block sets `full`; other errors propagate."""
        try:
            yield
        except OSError as error:
            if error.errno not in _FULL:
                raise
            self.full = True

    def close(self) -> None:
        """Close the file; closing twice is harmless."""
        if not self.closed:
            self.closed = True
            os.close(self._fd)


class ShardWriter:
    """Stream frame rows into one shard file, a row group at a time, and rename it into place.

    Memory holds at most one row group of rows. Leaving the `with` block on an exception deletes
    the temporary and leaves no file under the real name. A full device raises OutputError on
    leaving the block, with the size the whole shard needed; a read-only or unwritable folder
    raises it at once. A finished shard is made durable and renamed by finish_file on leaving
    the block, or with durable=False left as `pending` (the module docstring) for a later one.
    """

    def __init__(self, path: Location, config: PipelineConfig, durable: bool = True) -> None:
        self.path = path
        self.rows_written = 0
        self.durable = durable
        self.pending: PendingFile | None = None  # set on closing when not durable
        self._schema = frame_schema(config)
        self._row_group_frames = config.shards.row_group_frames
        self._buffer: list[dict[str, Any]] = []
        self._tmp = temporary_path(path)
        fields = zip(self._schema.names, self._schema, strict=True)
        leaves = {name: parquet_leaf_paths(name, field.type) for name, field in fields}
        stored_as_is = (*UNCOMPRESSED_COLUMNS, *PLAIN_COLUMNS)
        compression = {path: ("NONE" if name in stored_as_is else "ZSTD")
                       for name, paths in leaves.items() for path in paths}  # fmt: skip
        levels = {n: config.shards.zstd_level for n, c in compression.items() if c == "ZSTD"}
        with_statistics = [path for name, paths in leaves.items() for path in paths
                           if name not in UNCOMPRESSED_COLUMNS]  # fmt: skip
        encodings = {path: "DELTA_BINARY_PACKED" for name in DELTA_COLUMNS for path in leaves[name]}
        try:
            self._tmp.parent.mkdir(parents=True, exist_ok=True)  # the shard's folder, or staging
            self._file = _MeasuringFile(self._tmp)
        except OSError as error:
            output_error = _as_output_error(path, error)
            if output_error is None:
                raise
            raise output_error from None
        self._writer = pq.ParquetWriter(
            self._file,
            self._schema,
            compression=compression,
            compression_level=levels,
            use_dictionary=False,
            write_statistics=with_statistics,
            column_encoding=encodings,
        )

    @property
    def size(self) -> int:
        """Bytes of the shard written so far (the finished file's size, once closed)."""
        return self._file.size

    @property
    def digest(self) -> str:
        """The content digest of the bytes written so far: the finished shard's file_digest once
        the block has ended without an error."""
        return self._file.digest.hexdigest()

    def __enter__(self) -> ShardWriter:
        return self

    def add(self, row: dict[str, Any]) -> None:
        """Queue one frame row; a full row group is written at once."""
        self._buffer.append(row)
        if len(self._buffer) == self._row_group_frames:
            self._flush()

    def _flush(self) -> None:
        if self._buffer:
            columns = [
                column_array([row.get(name) for row in self._buffer], field.type)
                for name, field in zip(self._schema.names, self._schema, strict=True)
            ]
            table = pa.Table.from_arrays(columns, schema=self._schema)
            self._writer.write_table(table, row_group_size=self._row_group_frames)
            self._file.start_write_back()
            self.rows_written += len(self._buffer)
            self._buffer = []

    def __exit__(self, exc_type: object, *exc: object) -> None:
        try:
            if exc_type is None:
                try:
                    self._flush()
                    self._writer.close()
                except BaseException:
                    # A writer left open would write to the closed file when collected.
                    self._close_quietly()
                    raise
                self._file.close()
                if not self._file.full:
                    self.pending = PendingFile(self._tmp, self.path, self._file.size)
            else:
                self._close_quietly()
        except OSError as error:
            output_error = _as_output_error(self.path, error)
            if output_error is None:
                raise
            raise output_error from None
        finally:
            self._file.close()
            if self.pending is None:
                self._tmp.unlink(missing_ok=True)
        if exc_type is None and self._file.full:
            raise OutputError(self.path, _full_disk_problem(self._tmp.parent, self._file.size))
        if self.durable and self.pending is not None:
            pending, self.pending = self.pending, None
            finish_file(pending)

    def _close_quietly(self) -> None:
        """Close after an exception in the block: that exception is the one to report."""
        with contextlib.suppress(Exception):
            self._writer.close()


def write_shard(path: Location, rows: Sequence[dict[str, Any]], config: PipelineConfig) -> int:
    """Write frame rows to the shard file `path` atomically; returns its size in bytes."""
    with ShardWriter(path, config) as writer:
        for row in rows:
            writer.add(row)
    return writer.size
