"""A deterministic spinning multi-laser LiDAR simulator with exact ground truth.

``SensorSpec`` holds the true per-laser geometry (HDL-64E-like by default),
``Scene`` a street of ground, buildings and labelled boxes, ``simulate`` casts
one revolution into a ``SimScan`` (KITTI-ordered points plus the true laser,
shot and object of every point), and ``write_kitti`` stores scans in KITTI's
object layout. ``python -m rangekit.synth fixtures/kitti`` regenerates the
shipped fixtures.
"""
from __future__ import annotations

from .fixtures import make_fixtures
from .kitti_writer import label_rows, typical_calib, write_kitti
from .scene import Scene
from .simulate import SURFACE_NAMES, SimScan, simulate
from .spec import SensorSpec

__all__ = [
    "SURFACE_NAMES",
    "Scene",
    "SensorSpec",
    "SimScan",
    "label_rows",
    "make_fixtures",
    "simulate",
    "typical_calib",
    "write_kitti",
]
