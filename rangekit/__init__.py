"""rangekit: range-image LiDAR datasets for range-view 3D detectors.

The package face is lazy: ``import rangekit`` loads only the version and the
exceptions; every other name below (and each submodule) is imported when
first used, so ``rangekit.ShardDataset`` costs only the shard reader.
Conversion lives in the subpackage ``rangekit.convert``
(``rangekit.convert.convert(config, out)``).
"""
from __future__ import annotations

import importlib
from typing import Any

from ._version import __version__
from .errors import ConfigError, EstimationError, InputError, RangekitError

_WHERE = {
    "Boxes": "boxes",
    "CHANNELS": "conventions",
    "ClassMap": "targets",
    "ConvertConfig": "convert",
    "Frame": "frame",
    "HoughConfig": "calibration",
    "LaserIntrinsics": "sensor",
    "RangeImage": "range_image",
    "ShardDataset": "shards",
    "assemble": "assembly",
    "build_sample": "targets",
    "estimate_intrinsics": "calibration",
    "points_in_boxes": "boxes",
}
"""Each public name of the face -> the module (under ``rangekit``) that defines it."""
_MODULES = ("augment", "conventions", "convert", "datasets", "kitti", "synth", "targets", "waymo")
"""Submodules the face names (``rangekit.kitti``, ...), imported on first use."""


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    elif name in _MODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # found once: later uses are plain attribute reads
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE) | set(_MODULES))


__all__ = [
    "Boxes",
    "CHANNELS",
    "ClassMap",
    "ConfigError",
    "ConvertConfig",
    "EstimationError",
    "Frame",
    "HoughConfig",
    "InputError",
    "LaserIntrinsics",
    "RangeImage",
    "RangekitError",
    "ShardDataset",
    "assemble",
    "augment",
    "build_sample",
    "conventions",
    "convert",
    "datasets",
    "estimate_intrinsics",
    "kitti",
    "points_in_boxes",
    "synth",
    "targets",
    "waymo",
]
