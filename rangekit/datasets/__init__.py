"""The dataset registry: one adapter per dataset (:class:`~rangekit.datasets.base.DatasetAdapter`).

Adding a dataset is one adapter module beside ``kitti.py`` and ``waymo.py``
and one line in :data:`ADAPTERS` (see ``docs/adding-a-dataset.md``).
:func:`get` finds an adapter by name, :func:`detect` by the files at a path.
"""
from __future__ import annotations

from pathlib import Path

from ..calibration.hough import HoughAccumulator
from ..errors import ConfigError, InputError
from ..sensor import LaserIntrinsics
from . import kitti, point_source, points, rosbag, waymo, waymo_v2
from .base import DatasetAdapter, SampleOptions, estimate_from_scans, frame_stats

# waymo_v2.ADAPTER is the waymo adapter taking v2 split folders too (the same dataset, name and shard bytes)
ADAPTERS: dict[str, DatasetAdapter] = {adapter.name: adapter for adapter in (kitti.ADAPTER, waymo_v2.ADAPTER,
                                                                          points.ADAPTER, rosbag.ADAPTER)}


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


def estimate_laser_model(adapter: DatasetAdapter, paths: list[Path], split: str, frames: int,
                         num_lasers: int | None = None, drop_nonfinite: bool = False,
                         input_options: dict | None = None) -> tuple[LaserIntrinsics, HoughAccumulator | None, Path, int]:
    """``rangekit calibrate``'s estimate from the first ``frames`` scans of a dataset of raw scans.

    Point-cloud datasets go through :func:`rangekit.datasets.point_source.laser_model`
    (rows from a ring column where every frame has one); others through the
    Hough estimator on their reader's scans. Returns the intrinsics, the
    Hough accumulator (None for a ring fit), the dataset's root and the
    number of frames used.
    """
    options = adapter.input_options(input_options)
    if adapter.open_scans is not None:
        ds = adapter.open_scans(paths, options, drop_nonfinite)
        model = point_source.laser_model(ds, len(ds), frames, num_lasers)
        return model.intrinsics, model.accumulator, ds.root, model.used
    ds = adapter.reader(paths[0], split, drop_nonfinite)
    n = min(frames, len(ds))
    result = estimate_from_scans(ds.scan, n, n, num_lasers, where=ds.root)[0]
    return result.intrinsics, result.accumulator, ds.root, n


__all__ = [
    "ADAPTERS",
    "DatasetAdapter",
    "SampleOptions",
    "described",
    "detect",
    "estimate_from_scans",
    "estimate_laser_model",
    "frame_stats",
    "get",
    "kitti",
    "names",
    "points",
    "rosbag",
    "waymo",
    "waymo_v2",
]
