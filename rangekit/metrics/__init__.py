"""Detection metrics that follow the official tools: Waymo AP / APH and KITTI AP (numpy only).

``waymo_detection`` and ``kitti_detection`` take flat arrays over all frames;
:mod:`rangekit.metrics.predictions` reads them from a shard folder and a
predictions file. docs/metrics.md states every rule and its source.
"""
from .kitti import kitti_detection
from .waymo import waymo_detection

__all__ = ["kitti_detection", "waymo_detection"]
