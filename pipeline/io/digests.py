"""Content digests of files and bytes (xxh3_128), and the digests of input files as they are read.

Digests detect changed or damaged files; a 128-bit non-cryptographic hash does that at 17 GB/s
where sha256 ran at 1.6 GB/s here (3.4 ms of a real frame's 30).

A shard's inputs hash covers every input file of its frames. While a shard is built its readers
note the digest of each file's bytes as they read them (note_input_bytes, called by
pipeline.io.errors.read_input_bytes inside recording_input_digests), so the hash is of the very
bytes its rows were made from and no file is read a second time for it (0.66 -> 0.2 ms a real
frame). Files no reader read (a frame quarantined early, say) are read for their digest.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path

import xxhash

from pipeline.io.store import Location, StorePath

#: Bytes file_digest reads at a time (256 KiB measured as fast as whole-file reads).
_DIGEST_CHUNK = 1 << 18
_RECORDED: ContextVar[dict[Path, str] | None] = ContextVar("recorded_input_digests", default=None)


def new_digest() -> xxhash.xxh3_128:
    """An empty content digest (xxh3_128; `.update(bytes)`, `.hexdigest()`)."""
    return xxhash.xxh3_128()


def bytes_digest(data: bytes) -> str:
    """The content digest of some bytes, hex (32 digits): file_digest of a file holding them."""
    return xxhash.xxh3_128(data).hexdigest()


def file_digest(path: Location, chunk: int = _DIGEST_CHUNK) -> str:
    """The content digest of a file's bytes, hex (32 digits), read in `chunk`-byte reads into
    one buffer (an object in a store: streamed in `chunk`-byte reads).

    readinto a buffer of _DIGEST_CHUNK bytes: reading fresh 1 MiB bytes objects instead took
    1.0 ms for a 1.6 MB velodyne scan here (each a new large allocation), this 0.18 ms."""
    digest = new_digest()
    if isinstance(path, StorePath):
        with path.reading() as stream:
            while data := stream.read(chunk):
                digest.update(data)
        return digest.hexdigest()
    view = memoryview(bytearray(chunk))
    with open(path, "rb", buffering=0) as handle:
        while count := handle.readinto(view):
            digest.update(view[:count])
    return digest.hexdigest()


@contextmanager
def recording_input_digests() -> Iterator[dict[Path, str]]:
    """Within the block, the digest of every input file read (note_input_bytes), by path."""
    recorded: dict[Path, str] = {}
    token = _RECORDED.set(recorded)
    try:
        yield recorded
    finally:
        _RECORDED.reset(token)


def note_input_bytes(path: str | Path, data: bytes) -> None:
    """Record the digest of an input file's bytes just read, inside recording_input_digests."""
    recorded = _RECORDED.get()
    if recorded is not None:
        recorded[Path(path)] = bytes_digest(data)
