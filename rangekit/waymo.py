"""The Waymo reader under its short name: ``from rangekit.waymo import WaymoSegment``.

The same objects as :mod:`rangekit.io.waymo`, where they are defined.
"""
from __future__ import annotations

from .io.waymo import (
    FrameRecord,
    LABEL_TYPES,
    LASER_IDS,
    LASER_NAMES,
    LaserCalibration,
    POINT_FIELDS,
    RETURNS,
    TFRecordFile,
    WaymoDataset,
    WaymoFrame,
    WaymoSegment,
    build_range_image,
    frame_boxes,
    masked_crc32c,
    parse_frame,
    segment_paths,
)

__all__ = [
    "FrameRecord",
    "LABEL_TYPES",
    "LASER_IDS",
    "LASER_NAMES",
    "LaserCalibration",
    "POINT_FIELDS",
    "RETURNS",
    "TFRecordFile",
    "WaymoDataset",
    "WaymoFrame",
    "WaymoSegment",
    "build_range_image",
    "frame_boxes",
    "masked_crc32c",
    "parse_frame",
    "segment_paths",
]
