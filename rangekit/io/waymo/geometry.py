"""Range-image pixels to points, with the official Waymo semantics and roundings.

A pixel (row h, column c) of laser L with range r becomes, in L's frame,
``r * (cos(inc) cos(az), cos(inc) sin(az), sin(inc))`` with the row's
inclination ``inc`` and the column's azimuth ``az`` (see
``LaserCalibration``), then goes to the vehicle frame through L's extrinsic.
The TOP lidar's points are further corrected for the vehicle's motion during
the sweep (rolling shutter): each pixel's own vehicle pose takes the point to
the global frame, and the inverse frame pose brings it back to the vehicle
frame of the frame.

The TOP path reproduces TensorFlow's float32 roundings (``f32math``),
because the detour through global coordinates makes the official output
differ from exact arithmetic by millimetres. The other lasers need no such
care: plain float32 arithmetic lands within ~1e-5 m of the official output.
"""
from __future__ import annotations

import numpy as np

from . import f32math
from .f32math import F32, dot3, fma


def laser_frame_points(
    ranges: np.ndarray, rows: np.ndarray, cols: np.ndarray, inclinations: np.ndarray, azimuths: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Laser-frame x, y, z (float32 metres) of pixels (rows, cols) with ``ranges``."""
    sin_inc, cos_inc = f32math.sincos(inclinations)
    sin_az, cos_az = f32math.sincos(azimuths)
    cos_inc_rows = cos_inc[rows]
    x = cos_az[cols] * cos_inc_rows * ranges
    y = sin_az[cols] * cos_inc_rows * ranges
    z = sin_inc[rows] * ranges
    return x, y, z


def to_vehicle_fast(xyz: tuple[np.ndarray, np.ndarray, np.ndarray], extrinsic: np.ndarray) -> np.ndarray:
    """(N, 3) float32 vehicle-frame points from laser-frame x, y, z (plain float32 matmul)."""
    e = extrinsic.astype(F32)
    points = np.stack(xyz, axis=1) @ e[:3, :3].T
    points += e[:3, 3]
    return points


def to_vehicle_exact(xyz: tuple[np.ndarray, np.ndarray, np.ndarray], extrinsic: np.ndarray) -> list[np.ndarray]:
    """Vehicle-frame x, y, z from laser-frame ones, rounded as the official utilities round them."""
    e = extrinsic.astype(F32)
    return [dot3(e[k, 0], e[k, 1], e[k, 2], *xyz) + e[k, 3] for k in range(3)]


def pose_rotations(angles: np.ndarray) -> list[list[np.ndarray]]:
    """Per-pixel rotations R = Rz(yaw) Ry(pitch) Rx(roll) from (N, 3) float32 [roll, pitch, yaw].

    Returns the 3 x 3 entries as lists of (N,) float32 arrays, rounded as
    TensorFlow's batched 3 x 3 matmuls round them (products with the zero
    and one entries are exact, so each entry is one product or one FMA).
    """
    sin, cos = f32math.sincos(np.ascontiguousarray(angles, dtype=F32))
    sr, sp, sy = sin[:, 0], sin[:, 1], sin[:, 2]
    cr, cp, cy = cos[:, 0], cos[:, 1], cos[:, 2]
    sp_sr = sp * sr  # Ry(pitch) @ Rx(roll), entries (0, 1), (0, 2), (2, 1), (2, 2)
    sp_cr = sp * cr
    return [
        [cy * cp, fma(-sy, cr, cy * sp_sr), fma(sy, sr, cy * sp_cr)],
        [sy * cp, fma(cy, cr, sy * sp_sr), fma(cy, -sr, sy * sp_cr)],
        [-sp, cp * sr, cp * cr],
    ]


def motion_compensate(
    vehicle_xyz: list[np.ndarray], pixel_pose: np.ndarray, world_to_vehicle: np.ndarray
) -> np.ndarray:
    """(N, 3) float32 points in the frame's vehicle frame from each pixel's own vehicle frame.

    ``pixel_pose`` (N, 6) float32 [roll, pitch, yaw, x, y, z]: vehicle to
    global at each pixel's firing time; ``world_to_vehicle`` (4, 4) float32,
    the inverse frame pose as ``f32math.inverse`` computes it.
    """
    rotation = pose_rotations(pixel_pose[:, :3])
    world = [dot3(*rotation[k], *vehicle_xyz) + pixel_pose[:, 3 + k] for k in range(3)]
    w = world_to_vehicle
    out = np.empty((len(pixel_pose), 3), dtype=F32)
    for k in range(3):
        out[:, k] = dot3(w[k, 0], w[k, 1], w[k, 2], *world) + w[k, 3]
    return out
