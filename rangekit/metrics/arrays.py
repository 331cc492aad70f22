"""Checks of the flat box arrays the metrics take."""
from __future__ import annotations

import numpy as np

from ..errors import InputError


def box_rows(box, name: str) -> np.ndarray:
    """``box`` as (K, 7) float64 x, y, z, length, width, height, heading (m, rad).

    An ``InputError`` naming ``name`` for another shape, a non-finite value or
    a negative size; size 0 (a flat decoded box) is allowed: it overlaps nothing.
    """
    box = np.asarray(box, dtype=np.float64)
    if box.size == 0:
        box = box.reshape(0, 7)
    if box.ndim != 2 or box.shape[1] != 7:
        raise InputError(f"{name} must be (K, 7) x, y, z, length, width, height, heading; got shape {box.shape}")
    bad = ~np.isfinite(box).all(axis=1) | (box[:, 3:6] < 0).any(axis=1)
    if bad.any():
        raise InputError(f"{int(bad.sum())} boxes with a non-finite value or negative size (first: row {int(np.argmax(bad))})",
                         record=name)
    return box
