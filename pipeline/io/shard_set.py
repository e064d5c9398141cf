"""Opening a shard set to read it: the one door every reader of shards goes through.

open_shard_set(OUT/shards, splits) checks, before a row is read, that the folder is the finished
output of one run and that what is on disk is what that run wrote:
- OUT/shards/_SUCCESS is there (written last, so its absence means the run did not finish, or
  is still running);
- OUT/shards/_manifest.json is there, readable and of this MANIFEST_VERSION;
- every shard the manifest lists in the splits is there with the size it lists (a truncated or
  rewritten file is refused), and no shard file is there that it does not list (left from
  another run or configuration, or copied in);
- every listed shard of the set was made with one configuration, and its footer says so: the
  footer's schema version is the reader's, its configuration hash the manifest's.
Anything else ends with ShardSetError: one line naming the shard and what is wrong, and how to
repair it. The check reads the manifest and each footer (which the readers need anyway), never
the shards' bytes: a full digest check of every byte is `python -m pipeline verify OUT`
(verify_shards), which reads at the speed of the disk.

A row group that turns out unreadable in the middle of reading (bytes altered after the check)
is named with its shard by row_group_error.

`shards` may be a URI (s3://bucket/prefix/shards, pipeline.io.store): the same checks, with the
sizes of every shard from one listing of the prefix; a store that fails (no such bucket, access
denied, unreachable) is a ShardSetError too, naming the object.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from pipeline.io.digests import file_digest
from pipeline.io.manifest import MANIFEST_NAME, MANIFEST_VERSION, SUCCESS_NAME, ShardEntry
from pipeline.io.shards import (
    read_parquet_footer,
    read_shard_footer,
    shard_metadata_of,
    shard_sizes,
    store_shard_listing,
)
from pipeline.io.store import Location, StoreError, StorePath, location
from schemas.frames import SCHEMA_VERSION

#: How every damage below is repaired: a rerun with the same options rebuilds what is wrong.
REPAIR = "rebuild it with `make stages` (python -m pipeline run) and the options that made it"
#: Bytes verify_shards reads at a time: large reads keep the disk, not the calls, the limit.
VERIFY_CHUNK = 8 << 20
#: What pyarrow raises on a damaged Parquet file (ArrowInvalid, ArrowIOError is an OSError).
PARQUET_ERRORS = (pa.ArrowException, OSError)
#: What torch's DataLoader puts in the message of a worker's exception raised again.
WORKER_TRACEBACK = "Original Traceback"


class ShardSetError(Exception):
    """A shard set that cannot be trusted: one line naming the shard and what is wrong.

    torch's DataLoader raises a worker's exception again in the main process as
    type(message-with-the-worker's-traceback); the line is then the traceback's last one, so a
    CLI still prints one line.
    """

    def __init__(self, message: str) -> None:
        super().__init__(_own_line(message))


def _own_line(message: str) -> str:
    """The message itself, or for a re-raised worker traceback its last line without the
    exception's name."""
    if WORKER_TRACEBACK not in message:
        return message
    lines = [line for line in message.splitlines() if line.strip()]
    last = lines[-1]
    prefix = f"{ShardSetError.__name__}: "
    return last.split(prefix, 1)[1] if prefix in last else last


@dataclass(frozen=True)
class ShardSet:
    """A checked shard set: its files (sorted) with their footers and manifest entries."""

    root: Location  # OUT/shards, a folder or an object store's prefix
    footers: dict[Location, pq.FileMetaData]  # path -> its Parquet footer, in sorted path order
    entries: dict[Location, ShardEntry]  # path -> its manifest entry
    config_hash: str

    @property
    def files(self) -> list[Location]:
        return list(self.footers)


def _one_line(error: BaseException) -> str:
    """An exception's message on one line (pyarrow's span several)."""
    return " ".join(str(error).split())


def _fail(path: Location | str, problem: str) -> ShardSetError:
    return ShardSetError(f"{path}: {problem}; {REPAIR}")


def _manifest_entries(root: Location) -> dict[str, ShardEntry]:
    """The compacted manifest's entries by relative path; ShardSetError when it is missing,
    unreadable or of another version."""
    path = root / MANIFEST_NAME
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise _fail(path, "missing, so nothing says which shards are good") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise _fail(path, f"unreadable ({error})") from None
    if not isinstance(data, dict) or data.get("manifest_version") != MANIFEST_VERSION:
        version = data.get("manifest_version") if isinstance(data, dict) else None
        raise _fail(path, f"manifest version {version}, this reader reads {MANIFEST_VERSION}")
    try:
        return {e["path"]: ShardEntry.from_json(e) for e in data["shards"]}
    except (KeyError, TypeError, AttributeError) as error:
        raise _fail(path, f"an entry without {error}") from None


def _listed(root: Location, splits: Sequence[str] | None) -> dict[Location, ShardEntry]:
    """The manifest's entries of the splits (all when None) by absolute path, after the
    _SUCCESS and manifest checks."""
    if not root.is_dir():
        raise ShardSetError(f"{root}: no such shard folder (OUT/shards of a pipeline run)")
    if not (root / SUCCESS_NAME).is_file():
        raise _fail(
            root,
            f"no {SUCCESS_NAME}: the run that wrote these shards did not finish (or is running)",
        )
    entries = _manifest_entries(root)
    return {
        root / rel: entry
        for rel, entry in sorted(entries.items())
        if splits is None or entry.split in splits
    }


def open_shard_set(
    shards: str | Location,
    splits: Sequence[str] | None = None,
    schema_version: int = SCHEMA_VERSION,
) -> ShardSet:
    """The checked shard set of the named splits under shards (OUT/shards, a folder or a URI),
    every split when None (the module docstring lists the checks); ShardSetError at the first
    thing wrong. A split with no shard gives no files (the caller says whether that is an
    error)."""
    try:
        return _open_shard_set(location(shards), splits, schema_version)
    except StoreError as error:
        raise ShardSetError(str(error)) from None


def _open_shard_set(root: Location, splits: Sequence[str] | None, schema_version: int) -> ShardSet:
    listed = _listed(root, splits)
    # An object store's listing also gives what reading each footer would ask it for again.
    infos = store_shard_listing(root, splits) if isinstance(root, StorePath) else {}
    stored = isinstance(root, StorePath)
    on_disk = {p: i.size for p, i in infos.items()} if stored else shard_sizes(root, splits)
    for path in on_disk:
        if path not in listed:
            raise _fail(path, f"not listed in {MANIFEST_NAME} (left from another run or copied in)")
    footers: dict[Location, pq.FileMetaData] = {}
    first: tuple[Location, str] | None = None
    for path, entry in listed.items():
        size = on_disk.get(path)
        if size is None:
            raise _fail(path, f"missing ({MANIFEST_NAME} lists it)")
        if size != entry.bytes:
            raise _fail(path, _size_problem(path, size, entry))
        if first is None:
            first = (path, entry.config_hash)
        elif entry.config_hash != first[1]:
            raise _fail(path, f"made with another pipeline configuration than {first[0].name}")
        footers[path] = _checked_footer(path, entry, schema_version, infos.get(path))
    return ShardSet(root, footers, listed, first[1] if first else "")


def _size_problem(path: Location, size: int, entry: ShardEntry) -> str:
    """What a shard of another size than listed is: another configuration's, when its footer
    reads and says so; otherwise truncated or altered."""
    try:
        other = shard_metadata_of(read_parquet_footer(path), path).get("config_hash")
    except (*PARQUET_ERRORS, ValueError):
        other = entry.config_hash  # no footer to go by: the size is all there is
    if other != entry.config_hash:
        return f"made with another pipeline configuration than {MANIFEST_NAME} lists"
    return f"{size} bytes, {MANIFEST_NAME} lists {entry.bytes} (truncated or altered)"


def _checked_footer(
    path: Location, entry: ShardEntry, schema_version: int, info: pafs.FileInfo | None = None
) -> pq.FileMetaData:
    """The shard's footer, its schema version and configuration hash checked against the
    reader's and the manifest's (info: an object's, from the listing)."""
    try:
        footer = read_shard_footer(path, info)  # the readers' own read of it, done once
        meta = shard_metadata_of(footer, path)
    except (*PARQUET_ERRORS, ValueError) as error:
        raise _fail(path, f"unreadable Parquet footer ({_one_line(error)})") from None
    if meta.get("schema_version") != schema_version:
        raise _fail(
            path, f"schema version {meta.get('schema_version')}, this reader reads {schema_version}"
        )
    if meta.get("config_hash") != entry.config_hash:
        raise _fail(path, f"made with another pipeline configuration than {MANIFEST_NAME} lists")
    return footer


def shard_files(shards: str | Location, splits: Sequence[str] | None = None) -> list[Location]:
    """The files of open_shard_set(shards, splits), checked."""
    return open_shard_set(shards, splits).files


@contextmanager
def row_group_error(path: Location, row_group: int) -> Iterator[None]:
    """Inside the block, a damaged row group's pyarrow error becomes a ShardSetError naming the
    shard and the row group."""
    try:
        yield
    except PARQUET_ERRORS as error:
        raise ShardSetError(
            f"{path}: row group {row_group} is unreadable ({_one_line(error)}); check every "
            f"shard with `python -m pipeline verify OUT`, then {REPAIR}"
        ) from None


@dataclass(frozen=True)
class VerifyReport:
    """What verify_shards found: shards and bytes read, and a line for each bad shard."""

    shards: int
    bytes: int
    problems: tuple[str, ...]


def verify_shards(
    shards: str | Location, on_shard: Callable[[int], None] | None = None, chunk: int = VERIFY_CHUNK
) -> VerifyReport:
    """open_shard_set of every split, then every listed shard's content digest against the
    manifest's, reading each file in `chunk`-byte reads; on_shard(bytes) after each. A set that
    fails open_shard_set raises ShardSetError, and so does a store that fails a read; digest
    mismatches are all listed."""
    shard_set = open_shard_set(shards)
    problems, total = [], 0
    for path, entry in shard_set.entries.items():
        try:
            digest = file_digest(path, chunk)
        except StoreError as error:
            raise ShardSetError(str(error)) from None
        if digest != entry.xxh3_128:
            problems.append(
                f"{path}: content digest {digest}, {MANIFEST_NAME} lists {entry.xxh3_128} "
                f"(bytes altered); {REPAIR} and --verify"
            )
        total += entry.bytes
        if on_shard is not None:
            on_shard(entry.bytes)
    return VerifyReport(len(shard_set.entries), total, tuple(problems))
