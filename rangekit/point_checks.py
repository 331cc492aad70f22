"""Which raw point values a LiDAR scan in metres can hold, shared by the readers and the estimator.

A point farther than :data:`MAX_RANGE_M` from the sensor is not a measurement
(no spinning LiDAR reaches 1 km; values like 1e30 are "no return" markers or
corruption): the KITTI reader refuses such points unless told to drop them,
and the intrinsics estimator leaves them out and counts them in its
diagnostics. A payload in which many points hold such values, or nonzero
coordinates below a micrometre, is not float32 coordinates at all: ASCII text
read as float32 gives magnitudes near 1e-19 (spaces), 1e-10 (digits) or
1e20..1e35 (letters), float64 values read as float32 split into tiny low
halves and huge or garbled high halves.
"""
from __future__ import annotations

import numpy as np

MAX_RANGE_M = 1000.0
"""Farthest distance from the sensor (m) a point may lie at; beyond it a point is an outlier."""

MIN_MAGNITUDE_M = 1e-6
"""Smallest nonzero coordinate magnitude (m) a measured point holds (real scans store mm or finer)."""

GARBAGE_FRACTION = 0.05
"""Share of implausible points above which a payload is taken for bytes that are not coordinates."""


def _magnitudes(xyz: np.ndarray) -> np.ndarray:
    """|coordinate| of (N, >=3) points as one C-contiguous array whose columns past z hold 1, neutral for
    every bound here: reductions over it run flat, about 20 times faster than per-column ones."""
    xyz = np.asarray(xyz)
    magnitude = np.abs(xyz if xyz.flags.c_contiguous else np.ascontiguousarray(xyz))
    magnitude[:, 3:] = 1
    return magnitude


def beyond_max_range(xyz: np.ndarray) -> np.ndarray:
    """(N,) bool: finite points of (N, >=3) ``xyz`` farther than ``MAX_RANGE_M`` from the origin (3D)."""
    xyz = np.asarray(xyz)
    with np.errstate(invalid="ignore", over="ignore"):  # NaN compares False: the per-point pass sorts it out
        if _magnitudes(xyz).max(initial=0) <= MAX_RANGE_M / np.sqrt(3.0):  # the common case, without a per-point pass
            return np.zeros(len(xyz), dtype=bool)
        # float64: a float32 1e30 squares without overflow; a float64 1e200 squares to inf, and is far all the same
        squared = np.square(xyz[:, :3], dtype=np.float64).sum(axis=1)
        return np.isfinite(xyz[:, :3]).all(axis=1) & (squared > MAX_RANGE_M**2)


def implausible_fraction(xyz: np.ndarray) -> float:
    """Share of the points of (N, >=3) ``xyz`` with a coordinate no scan in metres holds.

    Implausible: non-finite, beyond ``MAX_RANGE_M`` in magnitude, or nonzero
    below ``MIN_MAGNITUDE_M``. 0.0 for an empty array.
    """
    magnitude = _magnitudes(xyz)
    with np.errstate(invalid="ignore"):  # NaN compares False: implausible
        if magnitude.max(initial=0) <= MAX_RANGE_M and magnitude.min(initial=1, where=magnitude > 0) >= MIN_MAGNITUDE_M:
            return 0.0  # the common case, from flat reductions
        magnitude = magnitude[:, :3]
        plausible = (magnitude <= MAX_RANGE_M) & ((magnitude == 0) | (magnitude >= MIN_MAGNITUDE_M))
    return float(np.mean(~plausible.all(axis=1)))
