"""Estimating a spinning LiDAR's laser intrinsics from raw point clouds.

``hough`` finds the lasers by Hough voting in (height, tan inclination) and
drives the estimate; ``klines`` refines each laser's line robustly;
``height_prior`` steadies ill-conditioned lasers with their emitter block's
height curve; ``seeding`` finds the lasers seen only as road rings (no peak) from
the found lasers' height curve; ``shot_grid`` finds shots per revolution and each laser's phase;
``plot`` draws the accumulator. The result is a ``rangekit.sensor.LaserIntrinsics``.
"""
from .hough import HoughConfig, estimate_intrinsics, hough_estimate

__all__ = ["HoughConfig", "estimate_intrinsics", "hough_estimate"]
