"""The KITTI reader under its short name: ``from rangekit.kitti import KittiDataset``.

The same objects as :mod:`rangekit.io.kitti`, where they are defined.
"""
from __future__ import annotations

from .io.kitti import (
    DIFFICULTY_NAMES,
    KITTI_CLASSES,
    MIN_SCAN_POINTS,
    KittiCalib,
    KittiDataset,
    kitti_difficulty,
    read_calib,
    read_labels,
    read_velodyne,
)

__all__ = [
    "DIFFICULTY_NAMES",
    "KITTI_CLASSES",
    "KittiCalib",
    "KittiDataset",
    "MIN_SCAN_POINTS",
    "kitti_difficulty",
    "read_calib",
    "read_labels",
    "read_velodyne",
]
