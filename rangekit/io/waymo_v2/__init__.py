"""Waymo Open Dataset v2 (parquet components) without TensorFlow.

``WaymoV2Segment(split_folder, context_name)`` reads one context of a v2
split folder (``training/`` holding ``lidar/``, ``lidar_pose/``,
``lidar_calibration/``, ``lidar_box/``, ``vehicle_pose/``) with pyarrow,
a row group and the needed columns at a time, into the same ``WaymoFrame``
objects as the v1 reader (``rangekit.io.waymo``), array for array;
``WaymoV2Split(split_folder)`` numbers the frames of all its contexts.
The path helpers (``layout``) load without pyarrow; the readers import it
when first named.
"""
from __future__ import annotations

import importlib
from typing import Any

from .layout import COMPONENT_FOLDERS, is_split_folder, split_contexts, split_folders

_LAZY = {"WaymoV2Segment": "segment", "WaymoV2Split": "split", "ComponentFile": "components"}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)


__all__ = ["COMPONENT_FOLDERS", "ComponentFile", "WaymoV2Segment", "WaymoV2Split", "is_split_folder",
           "split_contexts", "split_folders"]
