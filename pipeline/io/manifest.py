"""The run's bookkeeping in OUT: the shard manifest, the quarantine list, _SUCCESS and the lock.

- OUT/shards/_journal.jsonl: while a run is under way, one JSON line a finished shard (its
  ShardEntry), appended and fsynced once the shard is durable and in place (ShardJournal): the
  bytes a run writes to record its shards grow linearly with them, and a killed run leaves the
  journal from which a rerun knows what is done. A torn last line (killed mid-append) is ignored.
  An object store has no append: there the journal is an object a shard,
  OUT/shards/_journal/<split>/<shard>.parquet.json, holding the same line, put once the shard's
  upload has completed.
- OUT/shards/_manifest.json: every shard's frames, rows, bytes, content digest, and the hashes of
  the configuration and of the input files that made it, written atomically once, at the end of a
  run, from the earlier manifest and the journal (which is then removed); in sorted order and
  without timestamps, so the same inputs always give the same manifest; one line a shard
  (ManifestWriter). Manifests of earlier runs, written whole after every shard, have the same
  format and are read as they are.
- OUT/quarantine.jsonl: one JSON line a refused frame (frame id, source, file at fault, reason):
  bad data, an InputError.
- OUT/errors.jsonl: one JSON line a frame on which a stage failed with any other exception (a bug,
  not bad data), with the stage and the full traceback; only present when there is one. A shard
  that lost a frame this way is never kept by a rerun, so the fixed code rebuilds it.
- OUT/shards/_selection.json: how the run chose its frames (split lists, frames listed, missing
  on disk, excluded by the overlap filter), written by the command line; the manifest embeds it
  under "selection".
- OUT/shards/_SUCCESS: written last, only when every shard is built and no stage failed.
- OUT/.lock: held (flock) for the whole run; the kernel drops it when the process dies. For an
  OUT in an object store, a local file (pipeline.io.store.local_work_dir): it keeps runs on this
  machine apart, not runs on two machines.

On an object store the order of commits is the same: shards under their final names (each
visible once its upload completes), the journal, the manifest, _SUCCESS last; a rerun trusts no
object that the manifest or journal does not list.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path
from typing import IO, Any

from pipeline.io.digests import file_digest, new_digest
from pipeline.io.kitti import FrameRef
from pipeline.io.shards import (
    TEMPORARY_PREFIX,
    OutputError,
    atomic_write_bytes,
    fsync_directory,
    list_shards,
    output_problem,
)
from pipeline.io.store import Location, StorePath, file_size, local_work_dir, staged_files

MANIFEST_NAME = "_manifest.json"
JOURNAL_NAME = "_journal.jsonl"
#: The journal in an object store: a folder of an object a shard.
JOURNAL_FOLDER = "_journal"
JOURNAL_SUFFIX = ".json"
SUCCESS_NAME = "_SUCCESS"
QUARANTINE_NAME = "quarantine.jsonl"
ERRORS_NAME = "errors.jsonl"
SELECTION_NAME = "_selection.json"
LOCK_NAME = ".lock"
#: 2: content digests are xxh3_128 (were sha256); a manifest of another version is not read, so
#: its shards are rebuilt rather than trusted.
MANIFEST_VERSION = 2


@dataclass(frozen=True)
class QuarantineRecord:
    """A frame that was refused, and why."""

    frame_id: str
    split: str
    source: str  # "training/000123"
    file: str  # the file at fault, relative to the dataset root where possible
    reason: str


@dataclass(frozen=True)
class ErrorRecord:
    """A frame on which a stage raised something other than InputError: a bug, not bad data."""

    frame_id: str
    split: str
    source: str  # "training/000123"
    stage: str  # the stage module that raised ("stages.uvd_boxes"), or read_frame / frame_row
    error: str  # "ZeroDivisionError: division by zero", one line
    traceback: str  # the full traceback, as Python prints it


@dataclass(frozen=True)
class ShardEntry:
    """One shard as recorded in the manifest."""

    path: str  # relative to OUT/shards: "train/train-00000.parquet"
    split: str
    index: int
    frames: tuple[str, ...]  # sources of the frames assigned to it, quarantined ones included
    rows: int
    objects: int
    bytes: int
    xxh3_128: str  # the shard file's content digest, hex (pipeline.io.shards.file_digest)
    config_hash: str
    inputs_hash: str
    quarantined: tuple[QuarantineRecord, ...]
    errors: tuple[ErrorRecord, ...] = ()  # frames lost to a stage's bug (in the JSON only if any)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ShardEntry:
        records = tuple(QuarantineRecord(**r) for r in data["quarantined"])
        errors = tuple(ErrorRecord(**r) for r in data.get("errors", ()))
        frames = tuple(data["frames"])
        return cls(**{**data, "frames": frames, "quarantined": records, "errors": errors})

    def to_json(self) -> dict[str, Any]:
        """The entry as the manifest stores it; "errors" only when there are some, so a run
        without failures writes the same manifest as before errors were recorded."""
        data = asdict(self)
        if not self.errors:
            del data["errors"]
        return data

    @cached_property
    def manifest_line(self) -> str:
        """to_json as one line of JSON, keys sorted: rendered once, however often the manifest
        that lists the entry is rewritten."""
        return json.dumps(self.to_json(), sort_keys=True)


def inputs_hash(frames: Iterable[FrameRef], known: Mapping[Path, str] | None = None) -> str:
    """xxh3_128 hex over the relative names and contents of every input file of these frames.

    Contents, not timestamps: a copied or moved dataset keeps its shards valid. known: digests
    of files already read, by path (pipeline.io.digests.recording_input_digests); the others
    are read here.
    """
    known = known or {}
    digest = new_digest()
    for ref in frames:
        for name, path in ref.input_files():  # every layout names its own files
            digest.update(f"{name}\0".encode())
            if path in known:
                digest.update(known[path].encode())
            elif path.is_file():
                digest.update(file_digest(path).encode())
            else:
                digest.update(b"missing")
    return digest.hexdigest()


def read_manifest(shards_dir: Location) -> dict[str, ShardEntry]:
    """The entries by shard path of the manifest and, over them, of the journal a run left
    (read_journal); empty when there is neither, the manifest is unreadable or of another
    MANIFEST_VERSION."""
    return {**read_compacted_manifest(shards_dir), **read_journal(shards_dir)}


def read_compacted_manifest(shards_dir: Location) -> dict[str, ShardEntry]:
    """The entries of _manifest.json alone, by shard path; empty when there is none, it is
    unreadable or of another MANIFEST_VERSION."""
    path = shards_dir / MANIFEST_NAME
    try:
        data = json.loads(path.read_text())
        if data.get("manifest_version") != MANIFEST_VERSION:
            return {}
        return {e["path"]: ShardEntry.from_json(e) for e in data["shards"]}
    except (FileNotFoundError, json.JSONDecodeError, KeyError, TypeError, AttributeError):
        return {}


def read_journal(shards_dir: Location) -> dict[str, ShardEntry]:
    """The entries of a run's journal by shard path, a later line over an earlier one; empty
    when there is none. A line that does not parse is left out: only the last can be torn (a
    kill in the middle of its append), and its shard is then rebuilt."""
    if isinstance(shards_dir, StorePath):
        lines = _journal_object_lines(shards_dir)
    else:
        try:
            lines = (shards_dir / JOURNAL_NAME).read_text().splitlines()
        except FileNotFoundError:
            return {}
    entries: dict[str, ShardEntry] = {}
    for line in lines:
        try:
            entry = ShardEntry.from_json(json.loads(line))
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError):
            continue
        entries[entry.path] = entry
    return entries


def _journal_object_lines(shards_dir: StorePath) -> list[str]:
    """The lines of an object store's journal objects, in path order (one a shard: no two name
    the same shard)."""
    folder = shards_dir / JOURNAL_FOLDER
    lines = []
    for path in sorted(folder.files()):
        if path.name.endswith(JOURNAL_SUFFIX):
            try:
                lines.extend(path.read_text().splitlines())
            except FileNotFoundError:  # removed by a run compacting it since the listing
                continue
    return lines


class ShardJournal:
    """OUT/shards/_journal.jsonl: an entry a line, appended and fsynced as each shard is done (in
    an object store: an object a shard, _journal/<shard path>.json, put whole).

    `bytes_written` counts what this journal appended (a run's record of its shards costs
    O(shards) bytes; the manifest written once at the end adds as much again).
    """

    def __init__(self, shards_dir: Location) -> None:
        self.shards_dir = shards_dir
        self.path = shards_dir / JOURNAL_NAME
        self.bytes_written = 0
        self._created = False

    def append(self, entry: ShardEntry) -> None:
        """Append the entry's line and make it durable (OutputError when OUT refuses it)."""
        data = (entry.manifest_line + "\n").encode()
        if isinstance(self.shards_dir, StorePath):
            name = f"{entry.path}{JOURNAL_SUFFIX}"
            atomic_write_bytes(self.shards_dir / JOURNAL_FOLDER / name, data)
            self.bytes_written += len(data)
            return
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view) :]
                os.fsync(fd)
            finally:
                os.close(fd)
            if not self._created:  # the journal's own name made durable once
                fsync_directory(self.path.parent)
                self._created = True
        except OSError as error:
            problem = output_problem(error)
            if problem is None:
                raise
            raise OutputError(self.path, problem) from None
        self.bytes_written += len(data)

    def remove(self) -> None:
        """Delete the journal, once a manifest lists all of it."""
        if isinstance(self.shards_dir, StorePath):
            (self.shards_dir / JOURNAL_FOLDER).remove_tree()
            return
        self.path.unlink(missing_ok=True)


class ManifestWriter:
    """Writes OUT/shards/_manifest.json for one run: a JSON object, a line a key and a line a
    shard, the shards sorted by path.

    A run writes it once, at its end (the journal records shards as they finish); the text
    joins lines rendered once (the run's configuration hash and selection here, each entry's
    ShardEntry.manifest_line). `bytes_written` counts what this writer wrote.
    """

    def __init__(self, shards_dir: Location, config_hash: str) -> None:
        self.path = shards_dir / MANIFEST_NAME
        head: dict[str, Any] = {"manifest_version": MANIFEST_VERSION, "config_hash": config_hash}
        selection = shards_dir / SELECTION_NAME
        if selection.is_file():  # written by the command line before the run
            head["selection"] = json.loads(selection.read_text())
        self._head = [
            f" {json.dumps(key)}: {json.dumps(head[key], sort_keys=True)}," for key in sorted(head)
        ]
        self.bytes_written = 0

    def write(self, entries: Iterable[ShardEntry]) -> None:
        """Atomically replace the manifest with one listing `entries`."""
        lines = [e.manifest_line for e in sorted(entries, key=lambda e: e.path)]
        shards = ' "shards": []' if not lines else ' "shards": [\n  ' + ",\n  ".join(lines) + "\n ]"
        data = ("\n".join(["{", *self._head, shards, "}"]) + "\n").encode()
        atomic_write_bytes(self.path, data)
        self.bytes_written += len(data)


def write_quarantine(out_dir: Location, records: Iterable[QuarantineRecord]) -> None:
    """Atomically write OUT/quarantine.jsonl, one record a line, sorted by source."""
    ordered = sorted(records, key=lambda r: (r.split, r.source))
    text = "".join(json.dumps(asdict(r), sort_keys=True) + "\n" for r in ordered)
    atomic_write_bytes(out_dir / QUARANTINE_NAME, text.encode())


def write_errors(out_dir: Location, records: Iterable[ErrorRecord]) -> None:
    """Atomically write OUT/errors.jsonl, one record a line sorted by source; remove it when there
    are none (a rerun after the fix leaves no stale errors behind)."""
    ordered = sorted(records, key=lambda r: (r.split, r.source))
    path = out_dir / ERRORS_NAME
    if not ordered:
        path.unlink(missing_ok=True)
        return
    text = "".join(json.dumps(asdict(r), sort_keys=True) + "\n" for r in ordered)
    atomic_write_bytes(path, text.encode())


def entry_is_current(
    shards_dir: Location,
    entry: ShardEntry | None,
    config_hash: str,
    inputs: str,
    verify: bool = False,
) -> bool:
    """Whether a manifest entry's shard can be kept: same configuration and inputs, no frame lost
    to a stage error (the code may have been fixed since), and the file there with the listed
    size, and with verify its listed content digest too (a read of every byte)."""
    if entry is None or entry.errors:
        return False
    if entry.config_hash != config_hash or entry.inputs_hash != inputs:
        return False
    path = shards_dir / entry.path
    if file_size(path) != entry.bytes:
        return False
    return not verify or file_digest(path) == entry.xxh3_128


def remove_temporaries(shards_dir: Location) -> int:
    """Delete temporaries left by a killed run (dot-prefixed *.tmp-* files; for an object
    store, the staging files of its shards on this machine); returns the count."""
    removed = 0
    found = (
        staged_files(shards_dir, TEMPORARY_PREFIX)
        if isinstance(shards_dir, StorePath)
        else shards_dir.rglob(f"{TEMPORARY_PREFIX}*.tmp-*")
    )
    for path in found:
        path.unlink(missing_ok=True)
        removed += 1
    return removed


def remove_unlisted_shards(shards_dir: Location, entries: Mapping[str, ShardEntry]) -> int:
    """Delete the shard files under shards_dir that `entries` do not list (left from another
    run or configuration, or copied in): no reader or rerun would trust them. Returns the count."""
    removed = 0
    for path in list_shards(shards_dir):
        if path.relative_to(shards_dir).as_posix() not in entries:
            path.unlink(missing_ok=True)
            removed += 1
    return removed


class RunLockError(RuntimeError):
    """Another run holds the output folder."""


class RunLock:
    """An exclusive, non-blocking flock on OUT/.lock for the lifetime of a run (an OUT in an
    object store: on a local file of this machine, local_work_dir)."""

    def __init__(self, out_dir: Location) -> None:
        self.out_dir = out_dir
        local = local_work_dir(out_dir) if isinstance(out_dir, StorePath) else out_dir
        self.path = local / LOCK_NAME
        self._handle: IO[str] | None = None

    def __enter__(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(self.path, "a+")  # noqa: SIM115 - held open for the whole run
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            handle.close()
            where = self.path if isinstance(self.out_dir, Path) else f"{self.out_dir} ({self.path})"
            raise RunLockError(
                f"{where}: another run (pid {holder}) is writing to this output folder; "
                "wait for it to finish or choose another OUT"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        self._handle = handle
        return self

    def __exit__(self, *exc: object) -> None:
        if self._handle is not None:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None
