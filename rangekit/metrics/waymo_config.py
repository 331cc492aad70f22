"""The official default 3D detection config's settings, and the validated inputs they apply to.

From ``GetConfig()`` of waymo-open-dataset's ``compute_detection_metrics_main.cc``
(docs/metrics.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TYPE_NAMES: dict[int, str] = {1: "TYPE_VEHICLE", 2: "TYPE_PEDESTRIAN", 3: "TYPE_SIGN", 4: "TYPE_CYCLIST"}
"""Waymo label types (label.proto); 0 (TYPE_UNKNOWN) is in no breakdown."""

IOU_THRESHOLDS: dict[int, float] = {1: 0.7, 2: 0.5, 3: 0.5, 4: 0.5}
"""The default 3D detection config's IoU thresholds per type (vehicle 0.7; pedestrian, sign, cyclist 0.5)."""

SCORE_CUTOFFS = np.array([i * 0.01 for i in range(100)] + [1.0], dtype=np.float32)
"""The default config's score cut-offs: 0.00, 0.01, ..., 0.99 and 1.0 (float32, as the config stores them)."""

RANGE_NAMES: tuple[str, ...] = ("[0, 30)", "[30, 50)", "[50, +inf)")
RANGE_EDGES = (np.float32(30.0), np.float32(50.0))
"""Range buckets by the distance of the box centre from the origin, sqrt(x^2 + y^2 + z^2) (m)."""

LEVELS: tuple[int, ...] = (1, 2)


@dataclass
class Side:
    """One side (predictions or ground truth) as validated flat arrays."""

    box: np.ndarray  # (K, 7) float32 as the official op reads it
    kind: np.ndarray  # (K,) Waymo type
    frame: np.ndarray  # (K,) int64 frame id
    extra: np.ndarray  # (K,) score (float32) or difficulty level (int)

    @property
    def range_bucket(self) -> np.ndarray:
        centre = self.box[:, :3].astype(np.float64)
        distance = np.sqrt((centre**2).sum(axis=1))
        return np.digitize(distance, np.asarray(RANGE_EDGES, dtype=np.float64))


def cutoffs_passed(scores: np.ndarray) -> np.ndarray:
    """Number of cut-offs each score passes (score >= cut-off, float32), i.e. the cut-off indices 0 .. n - 1 it is in."""
    return np.searchsorted(SCORE_CUTOFFS, np.asarray(scores, dtype=np.float32), side="right")
