"""Errors raised on bad input: each names the file (and line) at fault and says what is wrong."""

from __future__ import annotations

from pathlib import Path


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
