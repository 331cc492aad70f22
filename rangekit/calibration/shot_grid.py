"""The shot grid of a spinning LiDAR, recovered from the azimuths of its points.

Laser l fires ``steps`` shots per revolution at azimuths
offset[l] + k * 2 pi / steps (radians, counter-clockwise from +x). A return
at horizontal distance d from an emitter that sits ``horizontal_offset[l]``
metres to the left of its beam appears, seen from the spin axis, at the
firing azimuth plus asin(horizontal_offset / d). The estimate uses only the
set of points with their laser rows, never their storage order:

* ``steps``: the azimuth gaps between neighbours of one laser (sorted by
  azimuth, at nearly the same distance so the offset shift cancels) are
  whole multiples of 2 pi / steps; ``steps`` is the smallest shot count
  whose grid explains them as well as any other.
* per laser, the horizontal offset and the phase that line its points up
  on that grid best (the length of the mean phasor of steps * firing
  azimuth), first on a coarse grid of offsets, then by least squares. A
  laser whose distances barely vary cannot tell its offset from its phase;
  it takes whichever typical offset (zero, the others' median, or their
  typical size on either side) fits its points best.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..conventions import TWO_PI

_MAX_GAP_SHOTS = 8
_MAX_GAP = 0.25
"""Longest azimuth gap (rad) between neighbours that the shot count is read from."""
_OFFSET_LIMIT = 0.1
"""Largest horizontal offset searched, metres."""
_OFFSET_STEP = 0.002
_POINTS_PER_LASER = 64
_OFFSET_SIGMA_MAX = 0.002
"""A laser whose offset is less certain than this (m) takes the typical value that fits it best."""


@dataclass
class ShotGrid:
    """Shots per revolution, per-laser azimuth offset (rad) and horizontal offset (m), with fit scores.

    ``score`` (per laser) is a mean phasor length and ``steps_score`` the
    mean cosine of steps * gap, both 1 when every point lies exactly on
    the grid.
    """

    steps: int
    offset: np.ndarray
    horizontal_offset: np.ndarray
    score: np.ndarray
    steps_score: float
    pairs: int


def estimate_shot_grid(
    azimuth: np.ndarray, inv_d: np.ndarray, row: np.ndarray, num_lasers: int, frame: np.ndarray | None = None
) -> ShotGrid | None:
    """Fit the shot grid to points with azimuth (rad), 1 / horizontal distance (1/m) and laser ``row``.

    ``frame`` (optional) tells the frames of several sweeps apart: gaps are
    only taken between points of one frame; phases pool all frames.

    Returns None when no regular grid explains the azimuth gaps (too few
    neighbouring points, or a motion-compensated cloud whose shots no longer
    sit on one grid).
    """
    frame = np.zeros(len(row), dtype=np.int64) if frame is None else np.asarray(frame)
    sweep_row = row + num_lasers * frame  # one row per laser and frame
    by_azimuth = np.argsort(azimuth, kind="stable")
    order = _sorted_within(sweep_row, by_azimuth)
    steps, steps_score, pairs = _steps(azimuth[order], inv_d[order], sweep_row[order])
    if steps is None:
        return None
    if frame.any():  # with one frame, the rows of the sweeps are the lasers' rows
        order = _sorted_within(row, by_azimuth)
    a, s, r = azimuth[order], inv_d[order], row[order]
    offset = np.zeros(num_lasers)
    horizontal = np.full(num_lasers, np.nan)
    score = np.zeros(num_lasers)
    starts = np.searchsorted(r, np.arange(num_lasers + 1))
    for laser in range(num_lasers):
        lo, hi = starts[laser], starts[laser + 1]
        if hi - lo >= 8:
            horizontal[laser] = _horizontal_offset(a[lo:hi], s[lo:hi], steps)
    known = np.isfinite(horizontal)
    # Lasers whose own offset is not pinned down take whichever typical value fits their points best:
    # the others' median, zero, or the others' typical size with either sign (emitters often alternate sides).
    typical = [0.0]
    if known.any():
        size = float(np.median(np.abs(horizontal[known])))
        typical += [float(np.median(horizontal[known])), size, -size]
    step = TWO_PI / steps
    for laser in range(num_lasers):
        lo, hi = starts[laser], starts[laser + 1]
        if hi == lo:
            horizontal[laser] = typical[0] if not known[laser] else horizontal[laser]
            continue
        # A laser's own estimate stands unless a typical value fits its points clearly better
        # (its own search can settle on a side lobe).
        options = ([horizontal[laser]] if known[laser] else []) + typical
        phasors = [_phasor(a[lo:hi], s[lo:hi], r, steps) for r in options]
        strength = np.array([abs(p) for p in phasors])
        best = 0 if known[laser] and strength[0] >= strength.max() - 0.01 else int(np.argmax(strength))
        horizontal[laser] = options[best]
        score[laser] = abs(phasors[best])
        offset[laser] = np.mod(np.angle(phasors[best]) / steps + 0.5 * step, step) - 0.5 * step
    return ShotGrid(steps, offset, horizontal, score, steps_score, pairs)


def _sorted_within(group: np.ndarray, by_value: np.ndarray) -> np.ndarray:
    """Indices that sort by integer ``group`` (>= 0), then by value, given ``by_value``, the indices that sort
    by value stably: ``np.lexsort((value, group))``, the group pass on 16-bit keys where they fit (which
    numpy radix-sorts)."""
    keys = group[by_value]
    if len(keys) and int(keys.max()) < 2**15:
        keys = keys.astype(np.int16)
    return by_value[np.argsort(keys, kind="stable")]


def _phasor(a: np.ndarray, s: np.ndarray, horizontal: float, steps: int) -> complex:
    """Mean of exp(i steps * firing azimuth) over one laser's points, for a horizontal offset (m)."""
    return complex(np.exp(1j * steps * (a - np.arcsin(np.clip(horizontal * s, -1.0, 1.0)))).mean())


def _steps(a: np.ndarray, s: np.ndarray, r: np.ndarray) -> tuple[int | None, float, int]:
    """Shots per revolution from the azimuth gaps between neighbours of one laser (points sorted by row ``r``,
    then azimuth ``a``).

    Model: gap = k * step + offset_l * (change of 1/d), k whole shots and
    offset_l the laser's horizontal offset (the asin shift, linearised),
    fitted jointly by least squares. (Keeping only pairs at equal distance
    instead would bias the step: on a slanted wall, the pairs further apart
    also differ more in distance.)
    """
    gap = np.diff(a)
    ds = np.diff(s)
    same = (r[1:] == r[:-1]) & (gap > 1e-6) & (gap < _MAX_GAP) & (np.abs(ds) < 4e-3) & (s[1:] < 0.5)
    gap, ds, laser = gap[same], ds[same], r[1:][same]
    if len(gap) < 50:
        return None, 0.0, len(gap)
    laser = np.cumsum(np.r_[0, laser[1:] != laser[:-1]])  # rows sorted: their ranks among the rows present
    n_l = int(laser.max()) + 1
    step = _smallest_cluster(gap)
    shift = np.zeros(len(gap))
    # Least squares on gaps of whole shots, letting in longer gaps (more shots, finer spacing) as it firms up.
    for it, max_shots in enumerate((_MAX_GAP_SHOTS, _MAX_GAP_SHOTS, 4 * _MAX_GAP_SHOTS, 16 * _MAX_GAP_SHOTS)):
        shots = (gap - shift) / step
        k = np.rint(shots)
        fit = (k >= 1) & (k <= max_shots) & (np.abs(shots - k) < 0.25)
        if fit.sum() < 20:
            return None, 0.0, len(gap)
        g, kk, dd, ll = gap[fit], k[fit], ds[fit], laser[fit]
        if it == 0:  # the first pass only brings the step within reach; offsets come after
            step = float(np.sum(g * kk) / np.sum(kk * kk))
            continue
        # A small ridge keeps lasers whose distances barely change from taking wild offsets.
        s_dd = np.bincount(ll, dd * dd, n_l) + 1e-4 * (step / _OFFSET_LIMIT) ** 2
        s_kd = np.bincount(ll, kk * dd, n_l)
        s_gd = np.bincount(ll, g * dd, n_l)
        step = float((np.sum(g * kk) - np.sum(s_kd * s_gd / s_dd)) / (np.sum(kk * kk) - np.sum(s_kd**2 / s_dd)))
        offset = np.clip((s_gd - step * s_kd) / s_dd, -_OFFSET_LIMIT, _OFFSET_LIMIT)
        shift = offset[laser] * ds
    base = int(round(TWO_PI / step))
    candidates = sorted({base * m // n for m in (1, 2, 3, 4) for n in (1, 2, 3, 4) if base * m % n == 0 and base * m // n >= 8})
    # Gaps are whole multiples of the shot spacing: c * gap should be a multiple of 2 pi (phase 0, not any phase).
    whole = gap - shift
    scores = {c: float(np.cos(c * whole).mean()) for c in candidates}
    best = max(scores.values())
    if best < 0.5:
        return None, best, len(gap)
    steps = min(c for c, v in scores.items() if v >= 0.95 * best)
    return steps, float(scores[steps]), len(gap)


def _smallest_cluster(gap: np.ndarray) -> float:
    """The smallest gap (rad) that a cluster of gaps gathers around: one shot, or the fewest shots seen apart.

    A cluster is at least 0.5% of the gaps (and 10) within 10% of one value, so that a few odd small
    gaps (noise, a doubled return) do not count.
    """
    g = np.sort(gap)
    need = max(10, int(0.005 * len(g)))
    low = g[: max(need, len(g) // 5)]
    count = np.searchsorted(g, 1.1 * low) - np.searchsorted(g, 0.9 * low)
    first = int(np.argmax(count >= need)) if np.any(count >= need) else 0
    v = low[first]
    return float(np.median(g[np.searchsorted(g, 0.9 * v) : np.searchsorted(g, 1.1 * v)]))


def _horizontal_offset(a: np.ndarray, s: np.ndarray, steps: int) -> float:
    """Horizontal offset (m) that puts one laser's points on its shot grid; NaN if not identifiable."""
    # Offsets change the phase by steps * offset * (spread of 1/d). With little spread the offset trades
    # off against the phase (a laser seeing only a ground ring); such lasers take a typical value.
    if steps * _OFFSET_LIMIT * (np.percentile(s, 95) - np.percentile(s, 5)) < 10.0:
        return math.nan
    s_coarse = 1.0 / (steps * _OFFSET_STEP)
    pick = np.flatnonzero(s <= s_coarse)
    if len(pick) < 16:
        pick = np.arange(len(s))
    pick = pick[:: max(1, len(pick) // _POINTS_PER_LASER)]
    grid = np.arange(-_OFFSET_LIMIT, _OFFSET_LIMIT + 1e-12, _OFFSET_STEP)
    phase = steps * (a[pick, None] - grid[None, :] * s[pick, None])
    strength = np.abs(np.exp(1j * phase).mean(axis=0))
    offset = float(grid[int(np.argmax(strength))])
    sigma = math.inf
    # Least squares on the wrapped phase residuals, letting in nearer points as the offset firms up.
    for s_max in (s_coarse, 4 * s_coarse, np.inf):
        use = s <= s_max
        if use.sum() < 16:
            continue
        psi = steps * (a[use] - np.arcsin(np.clip(offset * s[use], -1, 1)))
        phi = np.angle(np.exp(1j * psi).mean())
        res = np.angle(np.exp(1j * (psi - phi)))
        x = s[use] - s[use].mean()
        denom = float(np.sum(x * x))
        if denom <= 0:
            break
        slope = float(np.sum((res - res.mean()) * x) / denom)
        offset += slope / steps
        spread = float(np.std(res - res.mean() - slope * x))
        sigma = spread / math.sqrt(denom) / steps
    return offset if sigma <= _OFFSET_SIGMA_MAX else math.nan
