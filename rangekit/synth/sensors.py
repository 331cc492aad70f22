"""Simulator specs of common spinning LiDARs, from their makers' published per-laser calibrations.

Facts only (angles in degrees, offsets in millimetres, in each maker's laser order):

* Velodyne HDL-32E, VLP-32C and VLS-128: ``vert_correction`` (inclination) and
  ``rot_correction`` (azimuth offset) of ros-drivers/velodyne,
  ``velodyne_pointcloud/params/32db.yaml``, ``VeloView-VLP-32C.yaml`` and
  ``VLS128.yaml``. Those files give every laser a zero vertical and horizontal
  offset, so all lasers sit at one height.
* Velodyne VLP-16: the inclinations of ``VLP16db.yaml``, with the per-laser
  vertical offsets of the VLP-16 user manual (11.2 mm for the -15 degree laser
  down to -11.2 mm for the +15 degree one).
* Hesai Pandar64: the default elevation and azimuth-offset table of Hesai's
  driver for the Pandar64 (channels 1-64). Hesai publishes no per-channel
  vertical offsets: all channels sit at one height (an approximation).

Shots per revolution are the makers' horizontal resolutions: 0.2 degrees at
10 Hz (1800 shots) for the VLP-16, VLP-32C, VLS-128 and Pandar64, and about
1080 shots at 20 Hz for the HDL-32E (nuScenes' rate). Sensor frame: x forward,
y left, z up, metres.
"""
from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from .spec import SensorSpec

_HDL32E_INCLINATION = (
    "-30.670 -9.330 -29.330 -8.000 -28.000 -6.670 -26.670 -5.330 -25.330 -4.000 -24.000 -2.670 -22.670 -1.330 "
    "-21.330 0.000 -20.000 1.330 -18.670 2.670 -17.330 4.000 -16.000 5.330 -14.670 6.670 -13.330 8.000 -12.000 "
    "9.330 -10.670 10.670"
)
_VLP16_INCLINATION = "-15 1 -13 3 -11 5 -9 7 -7 9 -5 11 -3 13 -1 15"
_VLP16_VERTICAL_MM = "11.2 -0.7 9.7 -2.2 8.1 -3.7 6.6 -5.1 5.1 -6.6 3.7 -8.1 2.2 -9.7 0.7 -11.2"
_VLP32C_INCLINATION = (
    "-25.000 -1.000 -1.667 -15.639 -11.310 0.000 -0.667 -8.843 -7.254 0.333 -0.333 -6.148 -5.333 1.333 0.667 "
    "-4.000 -4.667 1.667 1.000 -3.667 -3.333 3.333 2.333 -2.667 -3.000 7.000 4.667 -2.333 -2.000 15.000 10.333 "
    "-1.333"
)
_VLP32C_AZIMUTH = (
    "-1.4 4.2 -1.4 1.4 -1.4 1.4 -4.2 1.4 -1.4 4.2 -1.4 1.4 -4.2 1.4 -4.2 1.4 -1.4 4.2 -1.4 4.2 -4.2 1.4 -1.4 1.4 "
    "-1.4 1.4 -1.4 4.2 -4.2 1.4 -1.4 1.4"
)
_VLS128_INCLINATION = (
    "-11.742 -1.990 3.400 -5.290 -0.780 4.610 -4.080 1.310 -6.500 -1.110 4.280 -4.410 0.100 6.480 -3.200 2.190 "
    "-3.860 1.530 -9.244 -1.770 2.740 -5.950 -0.560 4.830 -2.980 2.410 -6.280 -0.890 3.620 -5.070 0.320 7.580 "
    "-0.340 5.180 -3.640 1.750 -25.000 -2.430 2.960 -5.730 0.540 9.700 -2.760 2.630 -7.650 -1.550 3.840 -4.850 "
    "3.180 -5.510 -0.120 5.730 -4.300 1.090 -16.042 -2.210 4.060 -4.630 0.760 15.000 -3.420 1.970 -6.850 -1.330 "
    "-5.620 -0.230 5.430 -3.530 0.980 -19.582 -2.320 3.070 -4.740 0.650 11.750 -2.650 1.860 -7.150 -1.440 3.950 "
    "-2.100 3.290 -5.400 -0.010 4.500 -4.190 1.200 -13.565 -1.220 4.170 -4.520 0.870 6.080 -3.310 2.080 -6.650 "
    "1.420 -10.346 -1.880 3.510 -6.060 -0.670 4.720 -3.970 2.300 -6.390 -1.000 4.390 -5.180 0.210 6.980 -3.090 "
    "4.980 -3.750 1.640 -8.352 -2.540 2.850 -5.840 -0.450 8.430 -2.870 2.520 -6.170 -1.660 3.730 -4.960 0.430"
)
_VLS128_AZIMUTH = " ".join(["-6.354 -4.548 -2.732 -0.911 0.911 2.732 4.548 6.354"] * 16)
"""The VLS-128 fires eight lasers per group, each group at the same eight azimuth offsets."""
_PANDAR64_INCLINATION = (
    "14.882 11.032 8.059 5.057 3.040 2.028 1.860 1.688 1.522 1.351 1.184 1.013 0.846 0.675 0.508 0.337 0.169 0.000 "
    "-0.169 -0.337 -0.508 -0.675 -0.845 -1.013 -1.184 -1.351 -1.522 -1.688 -1.860 -2.028 -2.198 -2.365 -2.536 "
    "-2.700 -2.873 -3.040 -3.210 -3.375 -3.548 -3.712 -3.884 -4.050 -4.221 -4.385 -4.558 -4.720 -4.892 -5.057 "
    "-5.229 -5.391 -5.565 -5.726 -5.898 -6.061 -7.063 -8.059 -9.060 -9.885 -11.032 -12.006 -12.974 -13.930 "
    "-18.889 -24.897"
)
_PANDAR64_AZIMUTH = (
    "-1.042 -1.042 -1.042 -1.042 -1.042 -1.042 1.042 3.125 5.208 -5.208 -3.125 -1.042 1.042 3.125 5.208 -5.208 "
    "-3.125 -1.042 1.042 3.125 5.208 -5.208 -3.125 -1.042 1.042 3.125 5.208 -5.208 -3.125 -1.042 1.042 3.125 "
    "5.208 -5.208 -3.125 -1.042 1.042 3.125 5.208 -5.208 -3.125 -1.042 1.042 3.125 5.208 -5.208 -3.125 -1.042 "
    "1.042 3.125 5.208 -5.208 -3.125 -1.042 -1.042 -1.042 -1.042 -1.042 -1.042 -1.042 -1.042 -1.042 -1.042 -1.042"
)

SENSORS: dict[str, tuple[str, str | None, str | None, int]] = {
    "vlp-16": (_VLP16_INCLINATION, None, _VLP16_VERTICAL_MM, 1800),
    "hdl-32e": (_HDL32E_INCLINATION, None, None, 1080),
    "vlp-32c": (_VLP32C_INCLINATION, _VLP32C_AZIMUTH, None, 1800),
    "vls-128": (_VLS128_INCLINATION, _VLS128_AZIMUTH, None, 1800),
    "pandar64": (_PANDAR64_INCLINATION, _PANDAR64_AZIMUTH, None, 1800),
}
"""Per sensor: inclinations (deg), azimuth offsets (deg; None: zero), vertical offsets (mm; None: zero), shots per revolution."""


def _values(text: str | None, count: int) -> np.ndarray:
    """The numbers of a space-separated table row; zeros (``count``) for None."""
    return np.zeros(count) if text is None else np.array([float(v) for v in text.split()])


def sensor_spec(name: str, **measurement) -> SensorSpec:
    """The :class:`SensorSpec` of the named sensor (a key of :data:`SENSORS`), rows highest beam first.

    ``measurement`` overrides the noise, range and shot-count fields of the spec
    (e.g. ``azimuth_jitter`` for a cloud without a regular shot grid).
    """
    if name not in SENSORS:
        raise ConfigError(f"unknown simulated sensor {name!r}; known: {', '.join(SENSORS)}")
    inclination_text, azimuth_text, vertical_text, steps = SENSORS[name]
    inclination = np.radians(np.array([float(v) for v in inclination_text.split()]))
    count = len(inclination)
    azimuth = np.radians(_values(azimuth_text, count))
    height = _values(vertical_text, count) / 1000.0
    order = np.argsort(-inclination, kind="stable")
    measurement.setdefault("azimuth_steps", steps)
    # Velodyne and Hesai store 2-4 mm range quanta; the simulator keeps KITTI's 1 mm grid for the coordinates.
    return SensorSpec(inclination[order], height[order], azimuth[order], **measurement)


NUSCENES_MOUNT_HEIGHT = 1.84
"""Height (m) of nuScenes' roof-mounted HDL-32E above the road."""
