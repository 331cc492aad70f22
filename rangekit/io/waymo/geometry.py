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

Every function works elementwise on arrays that broadcast: (H, W) grids with
(1, W) column and (H, 1) row factors, or (N,) gathered pixels. Results go to
the float32 ``out`` arrays when given (e.g. channels of the output tensor).
Intermediate arrays come from a per-thread scratch pool: fresh memory costs
a page fault per 4 KiB, which at these sizes is as dear as the arithmetic.
"""
from __future__ import annotations

import threading

import numpy as np

from . import f32math
from .f32math import F32, F64, dot3_f64, fma

Triple = tuple[np.ndarray, np.ndarray, np.ndarray]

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
) -> Triple:
    """Laser-frame x, y, z (float32 metres, scratch arrays) from ranges and the angles' sines and cosines.

    Rounded as the official code rounds: ``(cos_az * cos_inc) * range``.
    """
    shape = np.broadcast_shapes(np.shape(ranges), np.shape(cos_inc), np.shape(cos_az))
    x = np.multiply(cos_az, cos_inc, out=scratch("laser_x", shape, F32))
    x *= ranges
    y = np.multiply(sin_az, cos_inc, out=scratch("laser_y", shape, F32))
    y *= ranges
    z = np.multiply(sin_inc, ranges, out=scratch("laser_z", shape, F32))
    return x, y, z


def _outputs(out: Triple | None, shape: tuple[int, ...], name: str) -> Triple:
    if out is not None:
        return out
    return tuple(scratch(f"{name}_{k}", shape, F32) for k in range(3))  # type: ignore[return-value]


def _widened(values: Triple, name: str) -> list[np.ndarray]:
    """The first array as is, the others as exact float64 copies (scratch): ``dot3_f64``'s ``b``."""
    wide = [values[0]]
    for k, v in enumerate(values[1:], start=1):
        w = scratch(f"{name}_{k}", v.shape, F64)
        np.copyto(w, v)
        wide.append(w)
    return wide


def to_vehicle_fast(xyz: Triple, extrinsic: np.ndarray, out: Triple | None = None) -> Triple:
    """Vehicle-frame x, y, z from laser-frame ones in plain float32 arithmetic."""
    e = extrinsic.astype(F32)
    shape = xyz[0].shape
    out = _outputs(out, shape, "fast")
    term = scratch("fast_term", shape, F32)
    for k in range(3):
        v = np.multiply(xyz[0], e[k, 0], out=out[k])
        v += np.multiply(xyz[1], e[k, 1], out=term)
        v += np.multiply(xyz[2], e[k, 2], out=term)
        v += e[k, 3]
    return out


def to_vehicle_exact(xyz: Triple, extrinsic: np.ndarray, out: Triple | None = None) -> Triple:
    """Vehicle-frame x, y, z from laser-frame ones, rounded as the official utilities round them."""
    e = extrinsic.astype(F32)
    shape = xyz[0].shape
    wide = _widened(xyz, "exact_in")
    out = _outputs(out, shape, "vehicle")
    work = scratch("work", shape, F64)
    for k in range(3):
        v = dot3_f64(e[k, 0], e[k, 1], e[k, 2], *wide, out=out[k], work=work)
        v += e[k, 3]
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


def motion_compensate(
    vehicle_xyz: Triple,
    rotation: list[list[np.ndarray]],
    translation: Triple,
    world_to_vehicle: np.ndarray,
    out: Triple | None = None,
) -> Triple:
    """Points in the frame's vehicle frame from each pixel's own vehicle frame.

    ``rotation`` / ``translation``: each pixel's vehicle-to-global pose
    (broadcasting like the points); ``world_to_vehicle`` (4, 4) float32, the
    inverse frame pose as ``f32math.inverse`` computes it.
    """
    shape = vehicle_xyz[0].shape
    wide = _widened(vehicle_xyz, "motion_in")
    rotation64 = [[row[0], *(np.asarray(entry, dtype=F64) for entry in row[1:])] for row in rotation]
    work = scratch("work", shape, F64)
    world = []
    for k in range(3):
        w = dot3_f64(*rotation64[k], *wide, out=scratch(f"world_{k}", shape, F32), work=work)
        w += translation[k]
        world.append(w)
    world = _widened(tuple(world), "world")
    m = world_to_vehicle
    out = _outputs(out, shape, "compensated")
    for k in range(3):
        v = dot3_f64(m[k, 0], m[k, 1], m[k, 2], *world, out=out[k], work=work)
        v += m[k, 3]
    return out
