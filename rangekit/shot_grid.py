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

from .conventions import TWO_PI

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
    order = np.lexsort((azimuth, row, frame))
    steps, steps_score, pairs = _steps(azimuth[order], inv_d[order], row[order] + (num_lasers * frame[order]))
    if steps is None:
        return None
    order = np.lexsort((azimuth, row))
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


def _phasor(a: np.ndarray, s: np.ndarray, horizontal: float, steps: int) -> complex:
    """Mean of exp(i steps * firing azimuth) over one laser's points, for a horizontal offset (m)."""
    return complex(np.exp(1j * steps * (a - np.arcsin(np.clip(horizontal * s, -1.0, 1.0)))).mean())


def _steps(a: np.ndarray, s: np.ndarray, r: np.ndarray) -> tuple[int | None, float, int]:
    """Shots per revolution from the azimuth gaps of same-laser neighbours at nearly equal distance."""
    gap = np.diff(a)
    same = (r[1:] == r[:-1]) & (gap > 1e-6) & (gap < _MAX_GAP)
    # Nearly equal 1/d keeps the horizontal-offset shift out of the gap (< 2e-5 rad for 10 cm).
    same &= (np.abs(np.diff(s)) < 2e-4) & (s[1:] < 0.25)
    gap = gap[same]
    if len(gap) < 50:
        return None, 0.0, len(gap)
    step = float(np.quantile(gap, 0.02))
    # Least squares on gaps of whole shots, letting in longer gaps (more shots, finer spacing) as it firms up.
    for max_shots in (_MAX_GAP_SHOTS, 4 * _MAX_GAP_SHOTS, 16 * _MAX_GAP_SHOTS):
        k = np.rint(gap / step)
        fit = (k >= 1) & (k <= max_shots) & (np.abs(gap / step - k) < 0.25)
        if fit.sum() < 20:
            return None, 0.0, len(gap)
        step = float(np.sum(gap[fit] * k[fit]) / np.sum(k[fit] ** 2))
    base = int(round(TWO_PI / step))
    candidates = sorted({base * m // n for m in (1, 2, 3, 4) for n in (1, 2, 3, 4) if base * m % n == 0 and base * m // n >= 8})
    # Gaps are whole multiples of the shot spacing: c * gap should be a multiple of 2 pi (phase 0, not any phase).
    scores = {c: float(np.cos(c * gap).mean()) for c in candidates}
    best = max(scores.values())
    if best < 0.5:
        return None, best, len(gap)
    steps = min(c for c, v in scores.items() if v >= 0.95 * best)
    return steps, float(scores[steps]), len(gap)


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
