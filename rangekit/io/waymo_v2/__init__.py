"""Waymo Open Dataset v2 (parquet components) without TensorFlow.

``WaymoV2Segment(split_folder, context_name)`` reads one context of a v2
split folder (``training/`` holding ``lidar/``, ``lidar_pose/``,
``lidar_calibration/``, ``lidar_box/``, ``vehicle_pose/``) with pyarrow,
a row group and the needed columns at a time, into the same ``WaymoFrame``
objects as the v1 reader (``rangekit.io.waymo``), array for array.
"""
from __future__ import annotations

from .components import COMPONENTS, Component, ComponentFile
from .segment import WaymoV2Segment, is_split_folder, split_contexts, split_folders

__all__ = ["COMPONENTS", "Component", "ComponentFile", "WaymoV2Segment", "is_split_folder", "split_contexts",
           "split_folders"]
