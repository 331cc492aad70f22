"""The dataset registry: one adapter per dataset (:class:`~rangekit.datasets.base.DatasetAdapter`).

Adding a dataset is one adapter module beside ``kitti.py`` and ``waymo.py``
and one line in :data:`ADAPTERS` (see ``docs/adding-a-dataset.md``).
:func:`get` finds an adapter by name, :func:`detect` by the files at a path.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, InputError
from . import kitti, waymo, waymo_v2
from .base import DatasetAdapter, SampleOptions, estimate_from_scans, frame_stats

# waymo_v2.ADAPTER is the waymo adapter taking v2 split folders too (the same dataset, name and shard bytes)
ADAPTERS: dict[str, DatasetAdapter] = {adapter.name: adapter for adapter in (kitti.ADAPTER, waymo_v2.ADAPTER)}


def names() -> list[str]:
    """The registered datasets' names, sorted."""
    return sorted(ADAPTERS)


def get(name: str) -> DatasetAdapter:
    """The adapter of dataset ``name``; a ``ConfigError`` listing the known names otherwise."""
    try:
        return ADAPTERS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown dataset {name!r} (known: {', '.join(names())})") from None


def described() -> str:
    """Every dataset's description, for error messages and help texts."""
    return ", ".join(adapter.description for adapter in ADAPTERS.values())


def detect(path: str | Path) -> DatasetAdapter:
    """The adapter whose dataset ``path`` holds; an ``InputError`` saying what to pass otherwise."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"no such file or folder; pass {described()}", path)
    for adapter in ADAPTERS.values():
        if adapter.detect(path):
            return adapter
    raise InputError(f"not a dataset rangekit reads; pass {described()}", path)


__all__ = [
    "ADAPTERS",
    "DatasetAdapter",
    "SampleOptions",
    "described",
    "detect",
    "estimate_from_scans",
    "frame_stats",
    "get",
    "kitti",
    "names",
    "waymo",
    "waymo_v2",
]
