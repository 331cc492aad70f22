"""Float32 arithmetic that reproduces the official Waymo utilities bit for bit.

The official conversion runs in TensorFlow's float32. For the TOP lidar it
carries each point into the *global* frame (coordinates of tens of
kilometres, where one float32 step is ~4 mm) and back, so its output differs
from exact arithmetic by millimetres; matching it to 1e-4 m means making the
same roundings. What TensorFlow's CPU kernels do, established against
reference output:

* sin / cos: Eigen's packet algorithm for float (octant reduction with a
  four-part pi/2, minimax polynomials on [-pi/4, pi/4]), built without FMA,
  so every multiply and add rounds to float32.
* einsum / matmul with a contraction of 3: a fused multiply-add chain
  ``c = a0*b0; c = fma(a1, b1, c); c = fma(a2, b2, c)`` (oneDNN).
* ``tf.linalg.inv``: Eigen's partial-pivot LU and triangular solves in plain
  float32 (no FMA).

A fused multiply-add of float32 operands is computed in float64, where the
product is exact; the float64 sum rounds once more before the float32
rounding, which differs from a true FMA only at exact float32 ties.
"""
from __future__ import annotations

import functools

import numpy as np

F32 = np.float32
F64 = np.float64

# Eigen's float sin/cos constants (GenericPacketMathFunctions, non-FMA branch).
_TWO_OVER_PI = F32(0.636619746685028076171875)
_ROUND_MAGIC = F32(12582912.0)  # 1.5 * 2**23: adding it rounds to an integer
_PIO2_PARTS = (
    F32(-1.5703125),
    F32(-0.000483989715576171875),
    F32(1.62865035235881805419921875e-07),
    F32(5.5644315544167710640977020375430583953857421875e-11),
)
_COS_POLY = (
    F32(2.4372266125283204019069671630859375e-05),
    F32(-0.00138865201734006404876708984375),
    F32(0.041666619479656219482421875),
    F32(-0.5),
    F32(1.0),
)
_SIN_POLY = (
    F32(-0.0001959234114083702898469196984621021329076029360294342041015625),
    F32(0.0083326873655616851693794799871284340042620897293090820312500000),
    F32(-0.1666666203982298255503735617821803316473960876464843750000000000),
)
_SIGN = np.int32(-(2**31))
_MAGIC_BITS = int(_ROUND_MAGIC.view(np.int32))  # octant bits of a zero quarter-turn count


def sincos(angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin, cos) of float32 radians as TensorFlow's CPU kernels compute them.

    Valid for |angle| < 18838 rad (beyond, Eigen switches to a slower exact
    reduction; range-image angles never get there). Arrays whose angles all
    fall in one quadrant (the usual case for a sweep's pose angles) take a
    shorter path with the same results.
    """
    x = np.asarray(angle, dtype=F32)
    ax = np.abs(x)
    if x.size == 0:
        return x.copy(), x.copy()
    if float(ax.max()) >= 18838.0:
        raise ValueError("sincos: |angle| >= 18838 rad is outside the emulated range")
    shifted = ax * _TWO_OVER_PI
    shifted += _ROUND_MAGIC
    octant = shifted.view(np.int32)  # low mantissa bits hold round(ax * 2/pi)
    lo, hi = int(octant.min()), int(octant.max())
    if hi == lo == _MAGIC_BITS:
        r = ax  # nearest quarter turn is 0: the reduction subtracts nothing
    else:
        quarter_turns = shifted - _ROUND_MAGIC
        r = ax + quarter_turns * _PIO2_PARTS[0]
        for part in _PIO2_PARTS[1:]:
            r += quarter_turns * part
    r2 = r * r
    cos_poly = r2 * _COS_POLY[0]
    cos_poly += _COS_POLY[1]
    for c in _COS_POLY[2:]:
        cos_poly *= r2
        cos_poly += c
    sin_poly = r2 * _SIN_POLY[0]
    sin_poly += _SIN_POLY[1]
    sin_poly *= r2
    sin_poly += _SIN_POLY[2]
    sin_poly *= r2
    sin_poly *= r
    sin_poly += r
    sign_of_x = x.view(np.int32) & _SIGN
    if hi == lo:  # one quadrant: scalar selection and signs
        even = (lo & 1) == 0
        sin, cos = (sin_poly, cos_poly) if even else (cos_poly, sin_poly)
        sin_bits = sin.view(np.int32) ^ sign_of_x
        if (lo >> 1) & 1:
            sin_bits ^= _SIGN
        if ((lo + 1) >> 1) & 1:
            cos = -cos
        return sin_bits.view(F32), cos
    even = (octant & 1) == 0
    sin_sign = ((octant << 30) & _SIGN) ^ sign_of_x
    cos_sign = ((octant + 1) << 30) & _SIGN
    sin = (np.where(even, sin_poly, cos_poly).view(np.int32) ^ sin_sign).view(F32)
    cos = (np.where(even, cos_poly, sin_poly).view(np.int32) ^ cos_sign).view(F32)
    return sin, cos


def fma(a, b, c) -> np.ndarray:
    """float32 ``a * b + c`` with a single rounding (via exact float64 product)."""
    return (np.multiply(a, b, dtype=F64) + c).astype(F32)


def dot3_f64(a0, a1, a2, b0, b1, b2, out: np.ndarray | None = None, work: np.ndarray | None = None) -> np.ndarray:
    """float32 ``a0*b0 + a1*b1 + a2*b2`` rounded as TensorFlow's matmul kernels round it.

    That is an FMA chain ``c = a0*b0; c = fma(a1, b1, c); c = fma(a2, b2, c)``.
    The ``a`` are float32 values (scalars or arrays); ``b0`` is float32,
    ``b1`` and ``b2`` are float32 values held in float64 arrays, so that their
    products are exact. ``out`` (float32) and ``work`` (float64), shaped like
    the result, avoid allocations.
    """
    out = np.multiply(b0, a0, out=out, dtype=F32)
    for a, b in ((a1, b1), (a2, b2)):
        work = np.multiply(b, a, out=work, dtype=F64)
        work += out
        np.copyto(out, work, casting="same_kind")
    return out


@functools.lru_cache(maxsize=1)
def matmul_is_fma_chain() -> bool:
    """Whether ``np.matmul`` of a float32 3 x 3 by a 3 x n matrix rounds like ``dot3_f64``.

    OpenBLAS's sgemm kernels on FMA hardware accumulate the three products
    in one FMA chain, exactly as TensorFlow's kernels do; then the exact
    path can use it (much faster). Checked once, bit for bit, on data with the
    magnitudes of range images and of global coordinates, at several widths.
    """
    rng = np.random.default_rng(20191)
    for n, scale in ((32768, 80.0), (32768, 4e4), (2650 * 12 + 7, 4e4), (2650 * 6, 4e4), (3, 80.0), (1001, 5.0)):
        a = rng.standard_normal((3, 3)).astype(F32)
        b = (rng.standard_normal((3, n)) * scale).astype(F32)
        wide = b.astype(F64)
        expected = np.stack([dot3_f64(a[k, 0], a[k, 1], a[k, 2], b[0], wide[1], wide[2]) for k in range(3)])
        if not np.array_equal(np.matmul(a, b), expected):
            return False
    return True


def inverse(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a small square matrix in float32, rounded like ``tf.linalg.inv`` on CPU.

    Partial-pivot LU (column scaled by division, rank-1 updates), then
    forward and back substitution of the permuted identity; the back
    substitution multiplies by the rounded reciprocal of each pivot.
    """
    lu = np.array(matrix, dtype=F32)
    n = lu.shape[0]
    rhs = np.eye(n, dtype=F32)
    for k in range(n):
        pivot = k + int(np.argmax(np.abs(lu[k:, k])))
        if lu[pivot, k] == 0:
            raise np.linalg.LinAlgError("singular matrix")
        if pivot != k:
            lu[[k, pivot]] = lu[[pivot, k]]
            rhs[[k, pivot]] = rhs[[pivot, k]]
        lu[k + 1 :, k] = lu[k + 1 :, k] / lu[k, k]
        lu[k + 1 :, k + 1 :] = lu[k + 1 :, k + 1 :] - np.multiply.outer(lu[k + 1 :, k], lu[k, k + 1 :])
    for i in range(n):  # unit lower triangle, row by row, each dot product accumulated from zero
        acc = np.zeros(n, dtype=F32)
        for m in range(i):
            acc = acc + lu[i, m] * rhs[m]
        rhs[i] = rhs[i] - acc
    for i in range(n - 1, -1, -1):
        acc = np.zeros(n, dtype=F32)
        for m in range(i + 1, n):
            acc = acc + lu[i, m] * rhs[m]
        rhs[i] = (rhs[i] - acc) * (F32(1.0) / lu[i, i])
    return rhs
