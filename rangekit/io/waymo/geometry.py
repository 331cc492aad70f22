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

Points travel as stacked float32 (3, n) arrays (x, y, z rows), so that a
fixed 3 x 3 transform is one ``np.matmul``; on the exact path only when
``f32math.matmul_is_fma_chain()`` has checked that it rounds like TensorFlow.
Intermediate arrays come from a per-thread scratch pool: fresh memory costs
page faults, which at these sizes are as dear as the arithmetic.
"""
from __future__ import annotations

import threading

import numpy as np

from . import f32math
from .f32math import F32, F64, dot3_f64, fma

_local = threading.local()


def scratch(name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
    """A reusable work array of this thread (contents undefined); never hand one out."""
    pool = getattr(_local, "pool", None)
    if pool is None:
        pool = _local.pool = {}
    key = (name, np.dtype(dtype).str)
    array = pool.get(key)
    if array is None or array.shape != shape:
        array = pool[key] = np.empty(shape, dtype=dtype)
    return array


def laser_frame_points(
    ranges: np.ndarray, sin_inc: np.ndarray, cos_inc: np.ndarray, sin_az: np.ndarray, cos_az: np.ndarray
) -> np.ndarray:
    """Laser-frame float32 x, y, z (metres, a (3, ...) scratch array) of pixels.

    ``ranges`` and the angles' sines and cosines broadcast to the pixels'
    shape, e.g. (h, W) with (h, 1) rows and (1, W) columns. Rounded as the
    official code rounds: ``(cos_az * cos_inc) * range``.
    """
    shape = np.broadcast_shapes(np.shape(ranges), np.shape(cos_inc), np.shape(cos_az))
    xyz = scratch("laser_xyz", (3, *shape), F32)
    x, y, z = xyz
    np.multiply(cos_az, cos_inc, out=x)
    x *= ranges
    np.multiply(sin_az, cos_inc, out=y)
    y *= ranges
    np.multiply(sin_inc, ranges, out=z)
    return xyz


def transform(points: np.ndarray, matrix: np.ndarray, out: np.ndarray, exact: bool) -> np.ndarray:
    """``out`` = ``matrix[:3, :3] @ points + matrix[:3, 3]`` for (3, ...) float32 points.

    ``exact``: each row rounded as TensorFlow rounds it (FMA chain, then the
    translation), by ``np.matmul`` where it is verified to do so, else
    ``f32math.dot3_f64``.
    """
    m = np.asarray(matrix, dtype=F32)
    if not exact or f32math.matmul_is_fma_chain():
        np.matmul(m[:3, :3], points.reshape(3, -1), out=out.reshape(3, -1))
    else:
        wide = [points[0], points[1].astype(F64), points[2].astype(F64)]
        work = scratch("transform_work", points.shape[1:], F64)
        for k in range(3):
            dot3_f64(m[k, 0], m[k, 1], m[k, 2], *wide, out=out[k], work=work)
    for k in range(3):
        out[k] += m[k, 3]
    return out


def pose_rotations(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> list[list[np.ndarray]]:
    """Rotations R = Rz(yaw) Ry(pitch) Rx(roll) from float32 angles (radians), entry by entry.

    Rounded as TensorFlow's batched 3 x 3 matmuls round them: products with
    the matrices' zero and one entries are exact, so each entry is one
    product or one fused multiply-add.
    """
    angles = np.stack([roll, pitch, yaw]).astype(F32, copy=False)
    sin, cos = f32math.sincos(angles)
    sr, sp, sy = sin
    cr, cp, cy = cos
    sp_sr = sp * sr  # entries of Ry(pitch) @ Rx(roll)
    sp_cr = sp * cr
    return [
        [cy * cp, fma(-sy, cr, cy * sp_sr), fma(sy, sr, cy * sp_cr)],
        [sy * cp, fma(cy, cr, sy * sp_sr), fma(cy, -sr, sy * sp_cr)],
        [-sp, cp * sr, cp * cr],
    ]


def widen_rotation(rotation: list[list[np.ndarray]]) -> list[list[np.ndarray]]:
    """Rotation entries as ``dot3_f64`` takes them: column 0 float32, columns 1 and 2 float64 (exact)."""
    return [[row[0], row[1].astype(F64), row[2].astype(F64)] for row in rotation]


def motion_compensate(
    vehicle: np.ndarray,
    rotation: list[list[np.ndarray]],
    translation: tuple[np.ndarray, np.ndarray, np.ndarray],
    world_to_vehicle: np.ndarray,
    out: np.ndarray,
) -> np.ndarray:
    """``out``: points in the frame's vehicle frame from (3, ...) points in each pixel's own.

    ``rotation`` entries (as ``widen_rotation`` gives them) and
    ``translation`` rows: each pixel's vehicle-to-global pose, broadcasting
    like one row of the points;
    ``world_to_vehicle`` (4, 4) float32, the inverse frame pose as
    ``f32math.inverse`` computes it. Exact: rounded as the official
    utilities round.
    """
    shape = vehicle.shape[1:]
    wide = [vehicle[0], vehicle[1].astype(F64), vehicle[2].astype(F64)]
    work = scratch("motion_work", shape, F64)
    world = scratch("world", (3, *shape), F32)
    for k in range(3):
        dot3_f64(*rotation[k], *wide, out=world[k], work=work)
        world[k] += translation[k]
    return transform(world, world_to_vehicle, out, exact=True)
