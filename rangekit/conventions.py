"""Conventions shared by every module of rangekit: frames, channels, image axes.

Frames
    KITTI points and boxes are in the velodyne (sensor) frame: x forward,
    y left, z up, metres. Waymo points and boxes are in the vehicle frame.
    A box is (x, y, z, length, width, height, heading): centre of the box,
    extent along its own x (length), y (width), z (height), heading = yaw of
    its length axis about +z, radians, counter-clockwise from +x.

Range-image axes
    Row 0 is the highest beam (largest inclination); rows go downwards.
    Column 0 is at azimuth +pi (directly behind, seen from the left) and
    azimuth decreases with the column index (clockwise seen from above), so
    straight ahead (azimuth 0) is the centre column W/2. This is Waymo's own
    convention; rangekit uses it for KITTI too. The azimuth of column c's
    centre is ``pi - (c + 0.5) * 2 pi / W``.

Units
    Metres and radians everywhere; float32 for tensors, float64 inside
    estimation.
"""
from __future__ import annotations

import math

import numpy as np

CHANNELS: tuple[str, ...] = (
    "range",
    "intensity",
    "elongation",
    "inclination",
    "azimuth",
    "x",
    "y",
    "z",
)
"""Channel order of every ``RangeImage.tensor`` (C, H, W)."""

CHANNEL_INDEX: dict[str, int] = {name: i for i, name in enumerate(CHANNELS)}

TWO_PI = 2.0 * math.pi


def azimuth_to_column(azimuth, width: int):
    """Fractional column coordinate of an azimuth (radians) in a W-wide sweep.

    Column 0 starts at azimuth +pi; the result lies in [0, width).
    """
    import numpy as np

    u = (math.pi - np.asarray(azimuth, dtype=np.float64)) * (width / TWO_PI)
    return np.mod(u, width)


def column_to_azimuth(column, width: int):
    """Azimuth (radians, in (-pi, pi]) of the centre of column(s) ``column``."""
    import numpy as np

    az = math.pi - (np.asarray(column, dtype=np.float64) + 0.5) * (TWO_PI / width)
    return np.mod(az + math.pi, TWO_PI) - math.pi


def wrap_angle(angle):
    """Angle(s) wrapped into [-pi, pi), radians, computed in float64."""
    return np.mod(np.asarray(angle, dtype=np.float64) + math.pi, TWO_PI) - math.pi
