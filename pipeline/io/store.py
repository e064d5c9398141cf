"""Where shards live: a local folder, or an object store named by a URI.

location(text) turns `--out` / `--shards` into a Location: a pathlib.Path for a local path (or a
file:// URI), as before; a StorePath for a URI that pyarrow.fs resolves (s3://bucket/prefix, and
gs://, hdfs://, ... where pyarrow has them). pyarrow.fs.FileSystem.from_uri itself honours the
usual AWS variables, as boto3 and the AWS command line do: AWS_ENDPOINT_URL (an S3-compatible
server), AWS_REGION, AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY (and AWS_SESSION_TOKEN, ~/.aws);
nothing here reads them a second time. (S3FileSystem() built directly ignores AWS_ENDPOINT_URL:
only from_uri is used.)

A StorePath answers the few pathlib calls the readers and writers make (/, name, parent,
is_file, is_dir, read_bytes, read_text, write_bytes, unlink, mkdir), so code that handles a
local folder handles a bucket the same way; what differs is spelled out where it does:
- there is no rename: an object is written whole by one upload (write_bytes, upload) and is
  visible only once that upload completes (a multipart upload left by a killed writer never
  becomes an object). A failed upload's object is removed: a stream that pyarrow closes after an
  error would complete the upload with the bytes sent so far.
- there is no append: the journal is an object a shard (pipeline.io.manifest).
- there is no lock: the run lock is a local file (local_work_dir), so it keeps two runs of one
  machine off one OUT, not runs of two machines.
- shards are staged on local disk (staging_path) and uploaded under their final name.
- a process forked from the one that made a StorePath (a process pool's worker, a DataLoader's)
  talks to the store through a client of its own (filesystem): an inherited client would share
  its pooled connections with the parent's, and two processes on one socket corrupt both.
Every failure of the store is a StoreError: one line naming the object and what went wrong.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import pyarrow as pa
import pyarrow.fs as pafs

#: A URI: a scheme of two or more characters, then "://" (a one-letter scheme would be a drive).
_URI = re.compile(r"^(?P<scheme>[A-Za-z][A-Za-z0-9+.-]+)://")
#: What a URI becomes in a local file name.
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
#: The local folders, under the temporary directory (TMPDIR), of a run on an object store.
WORK_FOLDER = "pipeline-work"
STAGING_FOLDER = "pipeline-staging"


#: This process's copy of a filesystem made in another (forked) one: (pid, id of the original) ->
#: (the original, kept to tell a reused id apart, and the copy).
_CLIENTS: dict[tuple[int, int], tuple[pafs.FileSystem, pafs.FileSystem]] = {}


def _client_of_this_process(fs: pafs.FileSystem, made_in: int) -> pafs.FileSystem:
    """fs itself in the process that made it; in a forked child, a copy made once (a pickle
    round trip: the same settings, a new client with connections of its own)."""
    pid = os.getpid()
    if pid == made_in:
        return fs
    known = _CLIENTS.get((pid, id(fs)))
    if known is None or known[0] is not fs:
        known = (fs, pickle.loads(pickle.dumps(fs)))
        _CLIENTS[pid, id(fs)] = known
    return known[1]


class StoreError(OSError):
    """An object store refused or failed an operation: one line naming the object (uri, also
    OSError's filename) and why (reason). Picklable, so it crosses process pools and Ray."""

    def __init__(self, uri: str, reason: str) -> None:
        super().__init__(f"{uri}: {reason}")
        self.filename = uri
        self.uri, self.reason = uri, reason

    def __str__(self) -> str:
        return f"{self.uri}: {self.reason}"

    def __reduce__(self) -> tuple[type[StoreError], tuple[str, str]]:
        return StoreError, (self.uri, self.reason)


def one_line(error: BaseException) -> str:
    """An exception's message on one line (pyarrow's and the AWS SDK's may span several)."""
    return " ".join(str(error).split())


@contextlib.contextmanager
def _failing_as(uri: str, action: str) -> Iterator[None]:
    """Inside the block, an OSError of the store becomes a StoreError naming uri; a missing
    object stays FileNotFoundError (callers ask "is it there?" that way, as with pathlib)."""
    try:
        yield
    except FileNotFoundError:
        raise
    except (OSError, pa.ArrowException) as error:
        raise StoreError(uri, f"{action} failed ({one_line(error)})") from None


@dataclass(frozen=True)
class StorePath:
    """A file or folder in an object store: the filesystem and the path it takes ("bucket/
    prefix/shards/train/train-00000.parquet"). Equal, hashed and sorted by scheme and path;
    str() is the URI. Picklable (pyarrow filesystems are), so it crosses process pools and
    reaches Ray workers, which open the store with their own credentials."""

    fs: pafs.FileSystem = field(compare=False, repr=False)
    path: str
    scheme: str
    made_in: int = field(default_factory=os.getpid, compare=False, repr=False)  # its pid

    def __reduce__(self) -> tuple[object, tuple[pafs.FileSystem, str, str]]:
        """Unpickled (in a pool's or Ray's worker), it belongs to the process that unpickled it:
        its filesystem is a new client already."""
        return _unpickled_store_path, (self.fs, self.path, self.scheme)

    @property
    def filesystem(self) -> pafs.FileSystem:
        """The filesystem as this process may use it (the module docstring: forked processes)."""
        return _client_of_this_process(self.fs, self.made_in)

    def __str__(self) -> str:
        return f"{self.scheme}://{self.path}"

    def __lt__(self, other: StorePath) -> bool:
        return (self.scheme, self.path) < (other.scheme, other.path)

    def __truediv__(self, name: str) -> StorePath:
        child = f"{self.path.rstrip('/')}/{str(name).strip('/')}"
        return StorePath(self.fs, child, self.scheme, self.made_in)

    @property
    def name(self) -> str:
        return PurePosixPath(self.path).name

    @property
    def stem(self) -> str:
        return PurePosixPath(self.path).stem

    @property
    def parent(self) -> StorePath:
        return StorePath(self.fs, str(PurePosixPath(self.path).parent), self.scheme, self.made_in)

    def relative_to(self, other: StorePath) -> PurePosixPath:
        """The path below `other` (ValueError when it is not below it), as pathlib's."""
        return PurePosixPath(self.path).relative_to(PurePosixPath(other.path))

    def resolve(self) -> StorePath:
        """Itself: a URI is absolute already."""
        return self

    def info(self) -> pafs.FileInfo:
        with _failing_as(str(self), "looking it up"):
            return self.filesystem.get_file_info(self.path)

    def is_file(self) -> bool:
        return self.info().type == pafs.FileType.File

    def is_dir(self) -> bool:
        """Whether objects lie under this prefix (or it is a bucket): an object store's folder."""
        return self.info().type == pafs.FileType.Directory

    def size(self) -> int | None:
        """Bytes of the object, None when there is none."""
        info = self.info()
        return info.size if info.type == pafs.FileType.File else None

    @contextlib.contextmanager
    def reading(self) -> Iterator[pa.NativeFile]:
        """The object's bytes as a stream (read(n)); a failure of the store, StoreError."""
        with (
            _failing_as(str(self), "reading"),
            self.filesystem.open_input_stream(self.path) as stream,
        ):
            yield stream

    def read_bytes(self) -> bytes:
        with self.reading() as stream:
            return stream.read()

    def read_text(self) -> str:
        return self.read_bytes().decode()

    def write_bytes(self, data: bytes) -> None:
        """Put the object whole: visible once the upload completes, never in part."""
        with (
            self._removed_on_failure("writing"),
            self.filesystem.open_output_stream(self.path) as stream,
        ):
            stream.write(data)

    def upload(self, local: Path) -> None:
        """Upload a local file under this name, whole (as write_bytes)."""
        with self._removed_on_failure("uploading"):
            pafs.copy_files(str(local), self.path, source_filesystem=pafs.LocalFileSystem(),
                            destination_filesystem=self.filesystem)  # fmt: skip

    @contextlib.contextmanager
    def _removed_on_failure(self, action: str) -> Iterator[None]:
        """An upload that fails inside the block leaves no object: pyarrow closes a stream on
        an error, which completes the upload with what it had sent. Removing it is best effort,
        and the upload's error is the one raised: a shard's object is listed by no journal yet,
        so no reader or rerun trusts it either way, and a failed run's rerun writes its
        manifest, journal and _SUCCESS objects again."""
        try:
            with _failing_as(str(self), action):
                yield
        except BaseException:
            with contextlib.suppress(OSError, pa.ArrowException):
                self.filesystem.delete_file(self.path)
            raise

    def unlink(self, missing_ok: bool = False) -> None:
        try:
            with _failing_as(str(self), "deleting"):
                self.filesystem.delete_file(self.path)
        except FileNotFoundError:
            if not missing_ok:
                raise

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing: an object store has no folders, only names with slashes."""

    def files(self) -> dict[StorePath, int]:
        """Every object below this prefix, at any depth -> its size in bytes (one listing, a
        request a thousand objects on S3); empty when there is none."""
        return {path: info.size for path, info in self.listing().items()}

    def listing(self) -> dict[StorePath, pafs.FileInfo]:
        """Every object below this prefix, at any depth -> its FileInfo (size, modification
        time), from one listing; empty when there is none."""
        selector = pafs.FileSelector(self.path, recursive=True, allow_not_found=True)
        with _failing_as(str(self), "listing"):
            infos = self.filesystem.get_file_info(selector)
        return {
            StorePath(self.fs, info.path, self.scheme, self.made_in): info
            for info in infos
            if info.type == pafs.FileType.File
        }

    def remove_tree(self) -> None:
        """Delete every object below this prefix."""
        for path in self.files():
            path.unlink(missing_ok=True)


def _unpickled_store_path(fs: pafs.FileSystem, path: str, scheme: str) -> StorePath:
    return StorePath(fs, path, scheme)


#: What `--out` and `--shards` name: a local folder or file, or an object in a store.
Location = Path | StorePath


def is_uri(text: str | Path) -> bool:
    """Whether text names a location by URI (scheme://...), file:// included."""
    return isinstance(text, str) and _URI.match(text) is not None


def location(where: str | Path | StorePath) -> Location:
    """A path or URI as the readers and writers take it: a Path for a local path or a file://
    URI, a StorePath for any other URI pyarrow.fs resolves; StoreError (one line) for a URI it
    cannot. A Path or StorePath is returned as it is."""
    if isinstance(where, Path | StorePath):
        return where
    match = _URI.match(where)
    if match is None:
        return Path(where)
    scheme = match["scheme"].lower()
    try:
        fs, path = pafs.FileSystem.from_uri(where)
    except (OSError, pa.ArrowException) as error:
        reason = f"not a location pyarrow.fs can open ({one_line(error)})"
        raise StoreError(where, reason) from None
    if scheme == "file" or isinstance(fs, pafs.LocalFileSystem):
        return Path(path)
    return StorePath(fs, path.rstrip("/"), scheme)


def file_size(path: Location) -> int | None:
    """Bytes of a file or object, None when there is none (or it is a folder)."""
    if isinstance(path, StorePath):
        return path.size()
    try:
        stat = path.stat()
    except FileNotFoundError:
        return None
    return stat.st_size if path.is_file() else None


def _file_name(uri: str) -> str:
    return _UNSAFE.sub("_", uri)


def local_work_dir(out: StorePath) -> Path:
    """The local folder of what a run on an object store OUT keeps on this machine: the run lock
    and, without DATA, the generated synthetic set (input frames are read from local disk)."""
    return Path(tempfile.gettempdir()) / WORK_FOLDER / _file_name(str(out))


def staging_dir() -> Path:
    """The local folder where shards bound for an object store are written before upload (on
    each machine that writes one: a Ray worker uses its own)."""
    return Path(tempfile.gettempdir()) / STAGING_FOLDER


def staging_path(path: StorePath, prefix: str) -> Path:
    """The local file an object is staged in before its upload: named after its URI and this
    process, dot-prefixed like every temporary (prefix)."""
    return staging_dir() / f"{prefix}{_file_name(str(path))}.tmp-{os.getpid()}"


def staged_files(folder: StorePath, prefix: str) -> list[Path]:
    """The staging files on this machine of objects under folder (left by a killed run)."""
    return sorted(staging_dir().glob(f"{prefix}{_file_name(str(folder))}_*.tmp-*"))
