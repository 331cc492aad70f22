"""SensorSpec: the true geometry and noise of a simulated spinning multi-laser LiDAR.

Sensor frame: x forward, y left, z up, metres. Laser l sits on the spin axis
at (0, 0, ``height[l]``) and fires at ``inclination[l]`` (radians above the
horizontal). Shot k of every laser leaves at the same head angle
k * 2 pi / ``azimuth_steps``; the beam's azimuth is that head angle plus the
laser's ``azimuth_offset[l]``, so shot k fires at

    azimuth = azimuth_offset[l] + k * 2 pi / azimuth_steps

counter-clockwise seen from above (from +x towards +y), the order in which a
KITTI ``.bin`` lists each laser's points. A return at horizontal distance d
therefore satisfies z = height[l] + d * tan(inclination[l]), the model of
:class:`rangekit.sensor.LaserIntrinsics`. Rows are ordered highest beam first.

Optionally a laser's emitter sits ``horizontal_offset[l]`` metres to the left
of its beam (Velodyne's horizontal offset correction; 0 by default): the ray
then starts at horizontal_offset * (-sin a, cos a, 0) + (0, 0, height), and a
return at horizontal distance d is seen asin(horizontal_offset / d) further
counter-clockwise from the spin axis, with z = height + sqrt(d^2 - offset^2) tan(inclination).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..sensor import LaserIntrinsics


@dataclass
class SensorSpec:
    """Per-laser geometry (rad, m) and the measurement model of a simulated sensor.

    ``range_noise`` is the 1-sigma Gaussian error of each range along its ray
    (m); ``angular_noise`` the 1-sigma jitter of each shot's direction (rad);
    returns nearer than ``min_range`` (m) are lost, and a surface of
    reflectance r is seen out to max_range * sqrt(min(1, r / bright_reflectance))
    (the HDL-64E reaches 120 m on cars and foliage, about 50 m on pavement);
    each shot drops out with probability ``dropout``. Coordinates
    are stored to ``quantum`` metres (KITTI: 1 mm; 0 keeps full float32).
    ``horizontal_offset`` (m, per laser, None for zeros) moves each emitter
    to the left of its beam. ``azimuth_jitter`` (rad) moves every shot's
    azimuth by a uniform amount within +-jitter (0: shots on the regular grid),
    as a motion-compensated or resampled cloud has no regular shot grid.
    """

    inclination: np.ndarray
    height: np.ndarray
    azimuth_offset: np.ndarray
    azimuth_steps: int = 4000
    range_noise: float = 0.015
    angular_noise: float = 0.0
    min_range: float = 1.0
    max_range: float = 120.0
    bright_reflectance: float = 0.8
    dropout: float = 0.02
    quantum: float = 0.001
    horizontal_offset: np.ndarray | None = None
    azimuth_jitter: float = 0.0

    def __post_init__(self) -> None:
        self.inclination = np.asarray(self.inclination, dtype=np.float64).reshape(-1)
        self.height = np.asarray(self.height, dtype=np.float64).reshape(-1)
        self.azimuth_offset = np.asarray(self.azimuth_offset, dtype=np.float64).reshape(-1)
        n = len(self.inclination)
        if self.horizontal_offset is None:
            self.horizontal_offset = np.zeros(n)
        self.horizontal_offset = np.asarray(self.horizontal_offset, dtype=np.float64).reshape(-1)
        if n == 0 or not len(self.height) == len(self.azimuth_offset) == len(self.horizontal_offset) == n:
            raise ConfigError(
                "SensorSpec: inclination, height, azimuth_offset and horizontal_offset need one entry per laser "
                "(at least one)"
            )
        if n > 1 and np.any(np.diff(self.inclination) >= 0):
            raise ConfigError("SensorSpec: inclination must strictly decrease (row 0 is the highest beam)")
        if np.any(np.abs(self.inclination) >= math.pi / 2):
            raise ConfigError("SensorSpec: inclinations are radians strictly between -pi/2 and pi/2")
        if int(self.azimuth_steps) < 8:
            raise ConfigError(f"SensorSpec: azimuth_steps must be at least 8, got {self.azimuth_steps}")
        self.azimuth_steps = int(self.azimuth_steps)
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"SensorSpec: dropout is a probability in [0, 1), got {self.dropout}")
        if min(self.range_noise, self.angular_noise, self.quantum, self.azimuth_jitter) < 0:
            raise ConfigError("SensorSpec: range_noise, angular_noise, quantum and azimuth_jitter must be non-negative")
        if not self.bright_reflectance > 0:
            raise ConfigError(f"SensorSpec: bright_reflectance must be positive, got {self.bright_reflectance}")
        if not 0.0 <= self.min_range < self.max_range:
            raise ConfigError(f"SensorSpec: need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")

    @property
    def num_lasers(self) -> int:
        return len(self.inclination)

    @property
    def azimuth_step(self) -> float:
        """Head rotation between consecutive shots, radians."""
        return 2.0 * math.pi / self.azimuth_steps

    def intrinsics(self) -> LaserIntrinsics:
        """The true :class:`~rangekit.sensor.LaserIntrinsics` of this sensor."""
        return LaserIntrinsics(
            inclination=self.inclination.copy(),
            height=self.height.copy(),
            azimuth_offset=self.azimuth_offset.copy(),
            azimuth_steps=self.azimuth_steps,
            horizontal_offset=self.horizontal_offset.copy(),
        )

    @classmethod
    def hdl64e(
        cls, unit: int = 0, azimuth_steps: int = 4000, horizontal_offset: float = 0.0, **measurement
    ) -> "SensorSpec":
        """A Velodyne HDL-64E-like sensor (the KITTI scanner).

        64 lasers in two blocks: the upper 32 from +2.0 to -8.33 deg at about
        1/3 deg spacing, the lower 32 from -8.83 to -24.9 deg at about 1/2 deg,
        each laser scattered by a few hundredths of a degree as a real unit's
        calibration is. Upper-block lasers sit about 0.2 m, lower-block about
        0.1 m above the sensor origin (a few mm scatter); azimuth offsets
        alternate between the head's left and right emitters, within +-4 deg,
        and the emitters sit ``horizontal_offset`` metres left or right of
        their beams (the real unit: about 0.026 m; default 0).
        ``unit`` picks the calibration scatter (deterministic per unit);
        ``measurement`` overrides the noise and range fields.
        """
        rng = np.random.default_rng([64, unit])
        upper = np.linspace(math.radians(2.0), math.radians(-8.33), 32)
        lower = np.linspace(math.radians(-8.83), math.radians(-24.9), 32)
        upper = upper + np.clip(rng.normal(0.0, math.radians(0.03), 32), -math.radians(0.08), math.radians(0.08))
        lower = lower + np.clip(rng.normal(0.0, math.radians(0.05), 32), -math.radians(0.12), math.radians(0.12))
        height = np.concatenate([0.2 + rng.uniform(-0.004, 0.004, 32), 0.1 + rng.uniform(-0.004, 0.004, 32)])
        side = np.where(np.arange(64) % 2 == 0, 1.0, -1.0)
        offset = side * rng.uniform(math.radians(1.0), math.radians(3.5), 64) + rng.normal(0.0, math.radians(0.2), 64)
        offset = np.clip(offset, -math.radians(4.0), math.radians(4.0))
        return cls(
            np.concatenate([upper, lower]), height, offset, azimuth_steps=azimuth_steps,
            horizontal_offset=side * horizontal_offset + 0.0, **measurement,
        )

    @classmethod
    def uniform(
        cls,
        num_lasers: int,
        fov_up: float = math.radians(2.0),
        fov_down: float = math.radians(-24.9),
        azimuth_steps: int = 2048,
        heights: tuple[float, float] = (0.2, 0.1),
        azimuth_spread: float = math.radians(1.0),
        unit: int = 0,
        **measurement,
    ) -> "SensorSpec":
        """Evenly spaced lasers from ``fov_up`` down to ``fov_down`` (radians).

        The upper half of the lasers sits at ``heights[0]``, the lower half at
        ``heights[1]`` (m), each with +-3 mm scatter; azimuth offsets scatter
        uniformly within +-``azimuth_spread`` (rad). ``unit`` seeds the scatter.
        """
        if num_lasers < 1:
            raise ConfigError(f"SensorSpec.uniform: num_lasers must be at least 1, got {num_lasers}")
        if max(abs(fov_up), abs(fov_down)) >= math.pi / 2:
            raise ConfigError(
                f"SensorSpec.uniform: fov_up={fov_up}, fov_down={fov_down} are not radians in (-pi/2, pi/2) "
                "(pass math.radians(degrees))"
            )
        if num_lasers > 1 and fov_up <= fov_down:
            raise ConfigError(f"SensorSpec.uniform: fov_up ({fov_up}) must be above fov_down ({fov_down})")
        rng = np.random.default_rng([num_lasers, unit])
        inclination = np.linspace(fov_up, fov_down, num_lasers)
        upper = np.arange(num_lasers) < (num_lasers + 1) // 2
        height = np.where(upper, heights[0], heights[1]) + rng.uniform(-0.003, 0.003, num_lasers)
        offset = rng.uniform(-azimuth_spread, azimuth_spread, num_lasers)
        return cls(inclination, height, offset, azimuth_steps=azimuth_steps, **measurement)
