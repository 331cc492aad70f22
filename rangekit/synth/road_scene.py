"""A street that shows the estimator's hard cases: open road around the car, and the car's own body.

Built on :meth:`Scene.random`: everything within ``clear_radius`` of the spin
axis is removed, so the lower lasers see only the flat road, each in a ring a
few centimetres wide in distance (one (distance, height) for all its points:
no peak in the Hough accumulator). A roof-mounted sensor also sees its own
vehicle: a cabin roof ``roof_gap`` below the sensor, which the lowest lasers hit
0.6-0.9 m from the axis in most directions, and the bonnet and boot below it,
which some lasers hit 1-2.5 m away. Sensor frame: x forward, y left, z up, metres.
"""
from __future__ import annotations

import math

import numpy as np

from ..boxes import Boxes
from .scene import Scene
from .sensors import SENSORS, sensor_spec
from .simulate import SimScan, simulate

EGO_ROOF = (0.7, 0.5, 0.55)
"""Half length, half width (m) and depth of the cabin roof box below the sensor."""
EGO_BODY = (2.3, 0.95)
"""Half length and half width (m) of the body below the cabin (bonnet and boot)."""


def ego_road_scene(seed: int = 0, mount_height: float = 1.84, clear_radius: float = 30.0, ego_body: bool = True,
                   roof_gap: float = 0.35) -> Scene:
    """A :meth:`Scene.random` street seen from ``mount_height`` m, open within ``clear_radius`` m, with the ego car.

    ``ego_body=False`` leaves the car out (the open road alone).
    """
    base = Scene.random(seed, ground_z=-mount_height)
    keep_s = _beyond(base.structures, clear_radius)
    keep_o = _beyond(base.objects.params, clear_radius)
    structures, albedo = base.structures[keep_s], base.structure_albedo[keep_s]
    if ego_body:
        roof_top = -roof_gap
        length, width, depth = EGO_ROOF
        body_top = roof_top - depth
        body_length, body_width = EGO_BODY
        car = np.array([
            [0.0, 0.0, roof_top - depth / 2.0, 2 * length, 2 * width, depth, 0.0],
            [0.0, 0.0, (body_top - mount_height) / 2.0, 2 * body_length, 2 * body_width, body_top + mount_height, 0.0],
        ])
        structures = np.vstack([structures, car])
        albedo = np.r_[albedo, 0.5, 0.5]
    objects = base.objects
    return Scene(
        structures=structures,
        structure_albedo=albedo,
        objects=Boxes(objects.params[keep_o], objects.class_names[keep_o], objects.difficulty[keep_o]),
        object_albedo=base.object_albedo[keep_o],
        ground_z=base.ground_z,
        ground_albedo=base.ground_albedo,
        marking_y=base.marking_y,
        marking_albedo=base.marking_albedo,
    )


def _beyond(params: np.ndarray, radius: float) -> np.ndarray:
    """Which boxes lie wholly beyond ``radius`` (m) from the spin axis (footprint circle test)."""
    reach = np.hypot(params[:, 3], params[:, 4]) / 2.0
    return np.hypot(params[:, 0], params[:, 1]) - reach > radius


HARD_RANGE_NOISE = 0.02
"""Range noise (m, 1 sigma) of the hard sweeps: the Velodyne datasheets' +-2 cm accuracy."""
HARD_ANGULAR_NOISE = 2e-4
"""Jitter (rad, 1 sigma) of each shot's direction in the hard sweeps: spreads a road ring across its beam too."""


def hard_sweep(sensor: str, seed: int = 0) -> SimScan:
    """One sweep of a named sensor (:data:`~rangekit.synth.sensors.SENSORS`) with every hard case at once.

    The open road of :func:`ego_road_scene` with the ego car, shots jittered
    by up to half a shot (no regular shot grid), returns from 0.3 m on (the
    car's roof), ``HARD_RANGE_NOISE`` and ``HARD_ANGULAR_NOISE``.
    """
    steps = SENSORS[sensor][3] if sensor in SENSORS else 1
    spec = sensor_spec(sensor, azimuth_jitter=math.pi / steps, min_range=0.3, range_noise=HARD_RANGE_NOISE,
                       angular_noise=HARD_ANGULAR_NOISE)
    return simulate(spec, ego_road_scene(seed), seed=seed)
