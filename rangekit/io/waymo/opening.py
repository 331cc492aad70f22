"""``open_segment``: a WOD segment in either form, v1 ``.tfrecord`` or one context of a v2 split folder."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from ...errors import ConfigError, InputError
from .segment import WaymoSegment


def open_segment(path: str | Path, context_name: str | None = None, **options: Any):
    """The segment at ``path``: a ``WaymoSegment`` for a v1 ``.tfrecord`` file, a ``WaymoV2Segment`` for a folder.

    A folder is a v2 split folder (``training/`` holding ``lidar/``,
    ``lidar_box/``, ...); ``context_name`` picks one of its contexts and may
    be left out when it holds exactly one (else the ``InputError`` lists
    them). Both give the same ``WaymoFrame``s for the same data.
    ``options`` (``skip_bad``, ``lasers``, ``returns``, ``workers``) go to
    the segment class.
    """
    path = Path(path)
    if path.is_dir():
        from ..waymo_v2 import WaymoV2Segment  # pyarrow loads only for v2 input

        return WaymoV2Segment(path, context_name, **options)
    if not path.exists():
        raise InputError("no such file or folder; pass a WOD .tfrecord segment or a v2 split folder", path)
    if context_name is not None:
        raise ConfigError(f"context_name is for v2 split folders; {path} is a .tfrecord segment (one context)")
    return WaymoSegment(path, **options)
