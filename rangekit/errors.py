"""One exception family for everything rangekit rejects.

Every error is raised where bad data enters and names the file, the record or
line, and the problem, so a user can find and fix it without a traceback dive.
"""
from __future__ import annotations

from pathlib import Path


class RangekitError(Exception):
    """Base class of every error rangekit raises on purpose."""


class InputError(RangekitError, ValueError):
    """Bad input data: a malformed, truncated or inconsistent file or array.

    ``path`` and ``record`` (a line number, record index or frame id) are kept
    as attributes so callers that skip bad inputs can report them.
    """

    def __init__(self, message: str, path: str | Path | None = None, record: int | str | None = None):
        self.path = None if path is None else str(path)
        self.record = record
        where = ""
        if self.path is not None:
            where = self.path
            if record is not None:
                where += f" [{record}]"
            where += ": "
        super().__init__(where + message)
        self.reason = message


class EstimationError(RangekitError):
    """The data cannot support the requested estimate (too few points, a plane, ...)."""


class ConfigError(RangekitError, ValueError):
    """An option or configuration value is invalid."""


class OutputError(RangekitError):
    """The output cannot be written (disk full, read-only, not a folder); the message says what to do."""
