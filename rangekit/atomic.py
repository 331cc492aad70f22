"""One way to write a file so that readers see the old bytes or the new, never a part.

The bytes go to ``<name>.partial`` beside the target, are flushed to disk
(fsync) and renamed over it; a failure removes the partial file.
"""
from __future__ import annotations

import os
from pathlib import Path

PARTIAL_SUFFIX = ".partial"
"""Suffix of a file being written (a killed writer's leftovers end in it)."""


def partial_path(path: Path) -> Path:
    """Where ``path`` is written before it is renamed into place."""
    return path.with_name(path.name + PARTIAL_SUFFIX)


def write_atomic(path: str | Path, data: bytes | str, make_parents: bool = False) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically; ``make_parents`` creates missing folders."""
    path = Path(path)
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    partial = partial_path(path)
    try:
        with open(partial, "wb") as handle:
            handle.write(data.encode() if isinstance(data, str) else data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return path
