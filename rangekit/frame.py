"""Frame: one sensor sweep as a reader returns it."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .boxes import Boxes


@dataclass
class Frame:
    """One LiDAR sweep with its labels.

    ``points`` (N, C) float32 in the sensor frame (KITTI) or vehicle frame
    (Waymo), columns named by ``point_fields`` (KITTI: x, y, z, intensity;
    metres). ``boxes`` in the same frame. ``calib`` is the dataset's own
    calibration object. ``extras`` holds dataset-specific items (KITTI:
    ``ignore_regions``, the DontCare 2D boxes).
    """

    frame_id: str
    points: np.ndarray
    boxes: Boxes
    calib: Any = None
    point_fields: tuple[str, ...] = ("x", "y", "z", "intensity")
    source: str = ""
    extras: dict[str, Any] = field(default_factory=dict)

    def __repr__(self) -> str:
        return f"Frame({self.frame_id!r}, points={self.points.shape}, {self.boxes!r})"
