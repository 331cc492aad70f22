"""Laser intrinsics of clouds whose points carry their laser ring: only the geometry is fitted.

When an input names each point's laser (nuScenes' ``ring``, the Velodyne and
Ouster drivers' ``ring`` / ``channel``), which points belong to one laser is
known; what is missing is each laser's line and the shot grid. Per ring the
fit is a robust least-squares line z = h + d tan(theta) (sensor frame:
d = hypot(x, y) and z in metres, theta in radians): three passes, each
keeping the points within four robust sigmas (at least ``min_gate`` metres)
of the last pass's line. A ring seen over too short a span of distance
(a laser that sees only a road ring), whose own slope would be less certain
than one through its block's typical height, takes the median height of its
block's well-conditioned neighbours and refits its slope with that height
fixed; :mod:`rangekit.calibration.height_prior` then steadies the
remaining ill-conditioned ones as in the Hough estimator. Rows are the
rings sorted by fitted inclination, highest first, whatever the numbering
(Velodyne's ``ring`` counts bottom-up, Ouster's ``channel`` top-down,
raw laser ids interleave). The shot grid comes from
:mod:`rangekit.calibration.shot_grid`. The diagnostics carry the per-laser
residuals and inclination standard errors that the quality gates check, so a
ring column that does not follow the lasers fails them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, EstimationError, InputError
from ..sensor import LaserIntrinsics
from .height_prior import apply_height_prior
from .shot_grid import estimate_shot_grid

_GRID_POINTS = 400_000
"""Points (an even subsample of the inliers) the shot grid is fitted on."""


@dataclass
class RingFitConfig:
    """Options of the ring fit: ``min_distance`` (m) drops returns nearer the spin axis (the ego vehicle);
    ``min_gate`` (m) is the narrowest inlier band about a ring's line; ``min_span`` (m) the least spread
    (standard deviation) of distance a ring's own height is fitted from; ``min_ring_points`` the fewest
    points a ring needs; ``estimate_azimuth=False`` skips the shot grid; ``height_prior=False`` keeps the
    free least-squares heights."""

    min_distance: float = 1.0
    min_gate: float = 0.005
    min_span: float = 0.05
    min_ring_points: int = 8
    estimate_azimuth: bool = True
    height_prior: bool = True


@dataclass
class RingFit:
    """The intrinsics (rows highest beam first) and ``rings[row]``: the input's ring number of each row."""

    intrinsics: LaserIntrinsics
    rings: np.ndarray


def fit_rings(clouds: list[tuple[np.ndarray, np.ndarray]], num_lasers: int | None = None,
              config: RingFitConfig | None = None) -> RingFit:
    """Fit each ring's line and the shot grid to (points (N, >=3), ring (N,) int) clouds of one sensor.

    ``num_lasers``: the lasers the sensor has (None: as many as the rings
    seen); a different count of rings is an ``EstimationError``.
    """
    cfg = config or RingFitConfig()
    if not clouds:
        raise InputError("no point clouds given")
    xyz, ring, frame = _stack(clouds, cfg)
    numbers, row_of_point = np.unique(ring, return_inverse=True)
    if num_lasers is not None and len(numbers) != num_lasers:
        raise EstimationError(f"the ring column holds {len(numbers)} distinct rings ({_listed(numbers)}), not the "
                              f"{num_lasers} lasers expected")
    d = np.hypot(xyz[:, 0], xyz[:, 1])
    z = xyz[:, 2]
    n_l = len(numbers)
    count = np.bincount(row_of_point, minlength=n_l)
    few = np.flatnonzero(count < cfg.min_ring_points)
    if len(few):
        raise EstimationError(f"ring{'s' if len(few) > 1 else ''} {_listed(numbers[few])}: fewer than "
                              f"{cfg.min_ring_points} points")
    height, slope, inlier, conditioned = _robust_lines(d, z, row_of_point, n_l, cfg)
    order = np.argsort(-slope, kind="stable")  # highest beam first
    rank = np.empty(n_l, dtype=np.int64)
    rank[order] = np.arange(n_l)
    row = rank[row_of_point]
    height, slope, conditioned, numbers = height[order], slope[order], conditioned[order], numbers[order]
    n, sd, sdd, sdz, rms = _sums(d, z, row, inlier, height, slope, n_l)
    prior = None
    if cfg.height_prior:
        prior = apply_height_prior(height, slope, n, sd, sdd, sdz, rms)
        height, slope = prior.height, prior.slope
        n, sd, sdd, sdz, rms = _sums(d, z, row, inlier, height, slope, n_l)
    if np.any(np.diff(slope) >= 0):
        twins = np.flatnonzero(np.diff(slope) >= 0)
        raise EstimationError(f"rings {numbers[twins[0]]} and {numbers[twins[0] + 1]} fit the same inclination: the "
                              "ring column does not tell the lasers apart")
    diagnostics = _diagnostics(d, row, inlier, height, slope, n, sd, sdd, rms, conditioned, numbers, len(clouds))
    if prior is not None:
        diagnostics["height_prior_blocks"] = prior.blocks
        diagnostics["per_laser"]["height_prior_weight"] = [float(v) for v in prior.weight]
        for flags, weight in zip(diagnostics["per_laser"]["flags"], prior.weight):
            if weight >= 0.5:
                flags.append("height-prior")
    steps, offset, horizontal = 2048, np.zeros(n_l), np.zeros(n_l)
    if cfg.estimate_azimuth:
        use = np.flatnonzero(inlier)[:: max(1, int(math.ceil(inlier.sum() / _GRID_POINTS)))]
        azimuth = np.arctan2(xyz[use, 1], xyz[use, 0])
        grid = estimate_shot_grid(azimuth, 1.0 / d[use], row[use], n_l, frame[use])
        if grid is None:
            diagnostics["warnings"].append(
                "no regular shot grid explains the azimuths (motion-compensated or resampled cloud?): "
                "azimuth_steps=2048 and zero offsets are placeholders")
        else:
            steps, offset, horizontal = grid.steps, grid.offset, grid.horizontal_offset
            diagnostics["azimuth_steps_score"] = grid.steps_score
            diagnostics["per_laser"]["grid_score"] = [float(v) for v in grid.score]
    intrinsics = LaserIntrinsics(np.arctan(slope), height, offset, steps, diagnostics, horizontal)
    return RingFit(intrinsics, numbers.astype(np.int64))


def ring_order(clouds: list[tuple[np.ndarray, np.ndarray]], min_distance: float = 1.0) -> np.ndarray:
    """The ring numbers sorted by their points' median apparent inclination atan2(z, d), highest first.

    For intrinsics loaded from a file: which ring is which row when only the
    ring column, not the lines, is fitted.
    """
    xyz, ring, _ = _stack(clouds, RingFitConfig(min_distance=min_distance))
    numbers, index = np.unique(ring, return_inverse=True)
    apparent = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    order = np.lexsort((apparent, index))
    starts = np.searchsorted(index[order], np.arange(len(numbers) + 1))
    median = np.array([np.median(apparent[order[a:b]]) for a, b in zip(starts[:-1], starts[1:])])
    return numbers[np.argsort(-median, kind="stable")].astype(np.int64)


def _stack(clouds, cfg: RingFitConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The clouds' xyz (float64), ring and frame index end to end, without the returns nearer than min_distance.

    A ring with fewer than ``min_ring_points`` returns that far (a low laser that sees only the ego car's roof)
    keeps its near returns (not the "no return" points at the origin): they lie on its cone too, and its
    points need a row.
    """
    if cfg.min_distance <= 0 or cfg.min_gate <= 0 or cfg.min_span <= 0 or cfg.min_ring_points < 3:
        raise ConfigError("RingFitConfig: min_distance, min_gate and min_span must be positive, min_ring_points >= 3")
    parts, rings, frames = [], [], []
    for i, (points, ring) in enumerate(clouds):
        points, ring = np.asarray(points), np.asarray(ring).reshape(-1)
        if points.ndim != 2 or points.shape[1] < 3 or len(ring) != len(points):
            raise InputError(f"cloud {i}: expected (N, >=3) points and (N,) rings, got shapes {points.shape} and "
                             f"{ring.shape}", record=i)
        if not np.isfinite(points[:, :3]).all():
            raise InputError(f"cloud {i}: non-finite coordinates; drop them before fitting", record=i)
        parts.append(points[:, :3].astype(np.float64))
        rings.append(ring.astype(np.int64))
        frames.append(np.full(len(ring), i, dtype=np.int64))
    xyz, ring, frame = np.concatenate(parts), np.concatenate(rings), np.concatenate(frames)
    d = np.hypot(xyz[:, 0], xyz[:, 1])
    far = d >= cfg.min_distance
    if not far.any():
        raise EstimationError(f"no point lies at least {cfg.min_distance} m from the spin axis")
    numbers, index = np.unique(ring, return_inverse=True)
    near_ring = np.bincount(index[far], minlength=len(numbers)) < cfg.min_ring_points
    keep = far | (near_ring[index] & (d > 0))  # d = 0: a "no return" point at the origin (Ouster)
    return xyz[keep], ring[keep], frame[keep]


def _robust_lines(d, z, row, n_l: int, cfg: RingFitConfig):
    """Per ring (height, slope) by three passes of least squares on the points within the ring's gate.

    Returns height, slope, the inlier mask and whether each ring's own height was fitted. A ring whose
    distances spread by less than ``min_span`` (standard deviation), or whose free slope would be less
    certain than one from its block's height, takes the median height of the four fitted rings nearest
    in slope (its emitter block) and refits only its slope.
    """
    inlier = np.ones(len(d), dtype=bool)
    for _ in range(3):
        n = np.maximum(np.bincount(row, weights=inlier, minlength=n_l), 1)
        mean_d = np.bincount(row, weights=d * inlier, minlength=n_l) / n
        mean_z = np.bincount(row, weights=z * inlier, minlength=n_l) / n
        dd, dz = d - mean_d[row], z - mean_z[row]
        var_d = np.bincount(row, weights=dd * dd * inlier, minlength=n_l) / n
        cov = np.bincount(row, weights=dd * dz * inlier, minlength=n_l) / n
        spread = var_d >= cfg.min_span**2
        slope = np.where(spread, cov / np.where(spread, var_d, 1.0), 0.0)
        height = mean_z - slope * mean_d
        conditioned = spread.copy()
        if spread.any() and not spread.all():
            e = z - height[row] - d * slope[row]
            rms = np.sqrt(np.bincount(row, weights=e * e * inlier, minlength=n_l) / n)
            free_sigma = np.where(spread, rms / np.sqrt(n * np.maximum(var_d, 1e-12)), np.inf)
            good = np.flatnonzero(spread)
            ratio = mean_z / np.maximum(mean_d, 1e-9)
            for ring in range(n_l):
                near = good[np.argsort(np.abs(slope[good] - ratio[ring]), kind="stable")[:4]]
                near = near[near != ring] if ring in near and len(near) > 1 else near
                block_height = float(np.median(height[near]))
                block_spread = max(float(np.std(height[near])), 0.001)
                block_sigma = math.sqrt(block_spread**2 + rms[ring] ** 2 / n[ring]) / max(mean_d[ring], 1e-9)
                if block_sigma < free_sigma[ring]:
                    conditioned[ring] = False
                    height[ring] = block_height
                    slope[ring] = (mean_z[ring] - block_height) / max(mean_d[ring], 1e-9)
        elif not spread.any():
            slope = mean_z / np.maximum(mean_d, 1e-9)
            height = np.zeros(n_l)
        e = np.abs(z - height[row] - d * slope[row])
        sigma = 1.4826 * _group_median(e, row, n_l, inlier)
        inlier = e <= np.maximum(4.0 * sigma, cfg.min_gate)[row]
    return height, slope, inlier, conditioned


def _group_median(values: np.ndarray, group: np.ndarray, n_groups: int, use: np.ndarray) -> np.ndarray:
    """Median of the non-negative ``values[use]`` within each group (0 for an empty group)."""
    sel = np.flatnonzero(use)
    if len(sel) == 0:
        return np.zeros(n_groups)
    ceiling = 1e4  # one sort on (group, value): values are metres, far below the ceiling
    order = sel[np.argsort(group[sel] * (2 * ceiling) + np.minimum(values[sel], ceiling), kind="stable")]
    starts = np.searchsorted(group[order], np.arange(n_groups + 1))
    count = np.diff(starts)
    last = len(order) - 1
    lower = values[order[np.minimum(starts[:-1] + (count - 1) // 2, last)]]
    upper = values[order[np.minimum(starts[:-1] + count // 2, last)]]
    return np.where(count > 0, 0.5 * (lower + upper), 0.0)


def _sums(d, z, row, inlier, height, slope, n_l: int):
    """Per row over its inliers: the sums of 1, d, d^2, d z, and the residual RMS (m) of its line."""
    rr, dd, zz = row[inlier], d[inlier], z[inlier]
    n, sd, sdd, sdz = (np.bincount(rr, weights=w, minlength=n_l) for w in (None, dd, dd * dd, dd * zz))
    e = zz - height[rr] - dd * slope[rr]
    rms = np.sqrt(np.bincount(rr, weights=e * e, minlength=n_l) / np.maximum(n, 1))
    return n, sd, sdd, sdz, rms


def _diagnostics(d, row, inlier, height, slope, n, sd, sdd, rms, conditioned, numbers, num_frames: int) -> dict:
    """What the quality gates and reports read: per-laser points, residual RMS, inclination standard error."""
    n_l = len(height)
    var_d = np.maximum(sdd / np.maximum(n, 1) - (sd / np.maximum(n, 1)) ** 2, 1e-12)
    # A ring whose height came from its block: its slope's error is its mean height error over its distance.
    mean_d = np.maximum(sd / np.maximum(n, 1), 1e-9)
    sigma_t = np.where(conditioned, rms / np.sqrt(np.maximum(n, 1) * var_d), rms / (np.sqrt(np.maximum(n, 1)) * mean_d))
    inclination = np.arctan(slope)
    d_min = np.full(n_l, np.inf)
    d_max = np.full(n_l, -np.inf)
    np.minimum.at(d_min, row[inlier], d[inlier])
    np.maximum.at(d_max, row[inlier], d[inlier])
    median_count = float(np.median(n))
    flags = []
    for i in range(n_l):
        f = []
        if n[i] < 0.25 * median_count:
            f.append("few-points")
        if d_max[i] - d_min[i] < 1.0:
            f.append("short-span")
        if not conditioned[i]:
            f.append("block-height")
        flags.append(f)
    return {
        "method": "ring",
        "num_points": int(len(d)),
        "num_frames": int(num_frames),
        "inlier_fraction": float(inlier.mean()),
        "noise_sigma_mm": float(np.median(rms) * 1000),
        "per_laser": {
            "ring": [int(v) for v in numbers],
            "points": [int(v) for v in n],
            "residual_rms_mm": [float(v * 1000) for v in rms],
            "distance_span_m": [[float(a), float(b)] for a, b in zip(d_min, d_max)],
            "inclination_sigma_mrad": [float(v * 1000 * math.cos(i) ** 2) for v, i in zip(sigma_t, inclination)],
            "flags": flags,
        },
        "warnings": [],
    }


def _listed(numbers: np.ndarray, most: int = 12) -> str:
    shown = ", ".join(str(int(v)) for v in numbers[:most])
    return shown + (", ..." if len(numbers) > most else "")
