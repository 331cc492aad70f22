"""Where a WOD v2 split folder keeps its files (paths only: nothing here reads parquet).

``<split>/<component>/<context_name>.parquet``: a split folder
(``training/``, ``validation/``, ...) holds one folder per component and in
each one file per context (segment).
"""
from __future__ import annotations

from pathlib import Path

from ...errors import InputError

COMPONENT_FOLDERS = ("lidar", "lidar_pose", "lidar_calibration", "lidar_box", "vehicle_pose")
"""The components rangekit reads (``lidar_pose`` only for the TOP lidar's per-pixel poses)."""
EXPECTED = ", ".join(name + "/" for name in COMPONENT_FOLDERS)


def is_split_folder(path: str | Path) -> bool:
    """A folder holding a ``lidar/`` component folder: a v2 split folder (``training/``, ``validation/``, ...)."""
    path = Path(path)
    return path.is_dir() and (path / "lidar").is_dir()


def split_folders(root: str | Path) -> list[Path]:
    """The split folders directly inside ``root`` (a v2 download's top folder), sorted by name."""
    root = Path(root)
    return sorted(p for p in root.iterdir() if is_split_folder(p)) if root.is_dir() else []


def component_path(folder: str | Path, component: str, context_name: str) -> Path:
    """The file of ``component`` for context ``context_name`` in split folder ``folder``."""
    return Path(folder) / component / f"{context_name}.parquet"


def split_contexts(folder: str | Path) -> list[str]:
    """The context names of a v2 split folder (its ``lidar/*.parquet`` files), sorted; an ``InputError`` for a
    folder that is none (naming the split folders inside it, if it holds them)."""
    folder = Path(folder)
    if not is_split_folder(folder):
        splits = split_folders(folder)
        hint = (f"it holds the split folders {', '.join(p.name for p in splits)}: pass one of them" if splits
                else f"pass a .tfrecord segment, or a v2 split folder holding {EXPECTED}")
        raise InputError(f"not a Waymo v2 split folder: no lidar/ folder ({hint})", folder)
    contexts = sorted(p.name.removesuffix(".parquet") for p in (folder / "lidar").iterdir()
                      if p.name.endswith(".parquet"))
    if not contexts:
        raise InputError("lidar/ holds no <context_name>.parquet files", folder)
    return contexts
