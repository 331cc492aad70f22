"""Opening files whose names come from data: only plain files inside the folder they belong to."""
from __future__ import annotations

import os
import stat
from pathlib import Path

from ..errors import InputError


def plain_file_inside(folder: str | Path, name: object, where: str | Path, record: int | str | None = None) -> Path:
    """``folder / name``, once it is sure to be a regular file inside ``folder``; else an ``InputError``.

    ``name`` is untrusted text (a shard name from a manifest or a resume
    record): it must be a non-empty relative path that, with symbolic links
    resolved, stays inside ``folder`` and names an existing regular file (no
    device, FIFO or folder). ``where`` and ``record`` name the file (and
    entry) the name was read from, for the error message.
    """
    if not isinstance(name, str) or not name or "\0" in name:
        raise InputError(f"file name {name!r} is not a non-empty string", where, record)
    if os.path.isabs(name):
        raise InputError(f"file name {name!r} is an absolute path; only files inside {folder} may be named", where, record)
    root = os.path.realpath(folder)
    path = os.path.realpath(os.path.join(root, name))
    if os.path.commonpath([root, path]) != root or path == root:
        raise InputError(f"file name {name!r} points outside the folder {folder}", where, record)
    try:
        mode = os.stat(path).st_mode
    except OSError:
        raise InputError(f"file {name!r} named here does not exist in {folder}", where, record) from None
    if not stat.S_ISREG(mode):
        raise InputError(f"{name!r} named here is not a regular file", where, record)
    return Path(folder) / name
