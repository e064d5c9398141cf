"""Errors raised on bad input: each names the file (and line) at fault and says what is wrong."""

from __future__ import annotations

from pathlib import Path

from pipeline.io.digests import note_input_bytes


class InputError(ValueError):
    """A dataset file that cannot be used: missing, truncated, undecodable or malformed.

    path: the file at fault; reason: a plain sentence; line: 1-based line number, if any.
    """

    def __init__(self, path: str | Path, reason: str, line: int | None = None) -> None:
        self.path = str(path)
        self.reason = reason
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {reason}")


def read_input_bytes(path: str | Path, what: str) -> bytes:
    """The bytes of a dataset file; InputError "<what> is missing" when it is not there. Every
    reader reads its files through here."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(path, f"{what} is missing") from None
    note_input_bytes(path, data)  # for the shard's inputs hash (pipeline.io.digests)
    return data


def read_input_text(path: str | Path, what: str) -> str:
    """The text of a dataset file; InputError when it is missing or not text."""
    try:
        return read_input_bytes(path, what).decode()
    except UnicodeDecodeError:
        raise InputError(path, f"{what} is not text") from None
