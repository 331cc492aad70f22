"""Waymo Open Dataset perception segments without TensorFlow.

``WaymoSegment(path)`` reads a ``.tfrecord`` segment: ``len(seg)``,
``seg[i]`` -> ``WaymoFrame`` with ``range_images[(laser, return)]``
(``RangeImage``, x, y, z in the vehicle frame), ``boxes``, ``pose`` and
``calibrations``. ``open_segment(path, context_name=None)`` opens either a
``.tfrecord`` or one context of a WOD v2 split folder (``rangekit.io.waymo_v2``,
the same frames). The geometry follows the official
``frame_utils.convert_range_image_to_point_cloud`` exactly, roundings
included. ``WaymoDataset`` spans a folder or list of segments.
"""
from __future__ import annotations

from .dataset import WaymoDataset, segment_paths
from .frame import LABEL_TYPES, LASER_IDS, LASER_NAMES, FrameRecord, LaserCalibration, parse_frame
from .images import build_range_image
from .opening import open_segment
from .segment import POINT_FIELDS, RETURNS, WaymoFrame, WaymoSegment, frame_boxes
from .tfrecord import TFRecordFile, masked_crc32c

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
    "open_segment",
    "parse_frame",
    "segment_paths",
]
