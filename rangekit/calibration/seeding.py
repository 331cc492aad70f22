"""Lasers the Hough peaks miss, seeded from the found lasers' height curve and an inclination histogram.

A laser that sees only a flat road sees it in a ring a few centimetres wide
in distance: all its points share one (distance d, height z), so their lines
h = z - d t coincide and the accumulator holds a ridge, not a peak. The
heights of the lasers that *were* found, though, follow a smooth curve h(t) in
the slope t = tan(inclination) (all at one height on most Velodyne and Hesai
heads; per emitter block on the HDL-64E). Given that curve, every point has
one slope, the t solving z = h(t) + d t; the points no found laser explains
pile up at their own laser's slope, and each pile (a peak of the histogram
of those slopes) is a laser at (h(t), t). Distances d (horizontal) and heights
z in metres, sensor frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .height_prior import BLOCK_JUMP

if TYPE_CHECKING:
    from .hough import HoughConfig
    from .klines import KLines

WELL_CONDITIONED = 3.0
"""A laser's height serves the curve when its standard error is at most this many times the lower quartile laser's."""
_CURVE_SIGMA_FLOOR = 1e-4
"""Least height error (m) credited to the curve."""
_SMOOTH_KNOTS = 5
"""Knots (nearest in slope) whose straight line gives each knot's height on a one-block curve."""
_EDGE_KNOTS = 4
"""Knots at each end of the curve whose straight line extends it beyond them."""
_BIN = 0.5
"""Histogram bin, in accumulator slope bins (``tan_step``)."""
_SUPPRESS = 3
"""Histogram bins on either side of a peak within which no other peak is taken."""
_CLUSTER = 2
"""Histogram bins on either side of a peak whose points give its slope."""


@dataclass
class HeightCurve:
    """Laser height (m) as a function of slope t = tan(inclination), through the well-conditioned lasers.

    Between the knots (slope ascending) it interpolates linearly; beyond
    them it follows the straight line fitted to the ``_EDGE_KNOTS`` knots
    nearest that end (the heights of one head change steadily with the angle).
    ``measured`` are the knots' own fitted heights; ``smoothed``: ``height`` holds
    each knot's local line through its neighbours instead (one block).
    """

    slope: np.ndarray
    height: np.ndarray
    measured: np.ndarray
    smoothed: bool = False

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        h = np.interp(t, self.slope, self.height)
        for end, outside in ((slice(None, _EDGE_KNOTS), t < self.slope[0]), (slice(-_EDGE_KNOTS, None), t > self.slope[-1])):
            if np.any(outside):
                ts, hs = self.slope[end], self.height[end]
                rise = float(np.polyfit(ts, hs, 1)[0]) if len(ts) >= 2 and np.ptp(ts) > 0 else 0.0
                edge = 0 if end.start is None else -1
                h = np.where(outside, self.height[edge] + rise * (t - self.slope[edge]), h)
        return h

    @property
    def sigma(self) -> float:
        """Typical error (m) of the curve's height for a laser: the measured knots' scatter about the line
        through their neighbours.

        Each interior knot is compared with the linear interpolation of the
        knots either side (a robust sigma of those residuals, over sqrt(1.5)
        for the neighbours' own errors); at least 0.1 mm.
        """
        if len(self.slope) < 3:
            return _CURVE_SIGMA_FLOOR
        t0, t1, t2 = self.slope[:-2], self.slope[1:-1], self.slope[2:]
        h0, h1, h2 = self.measured[:-2], self.measured[1:-1], self.measured[2:]
        between = h0 + (h2 - h0) * (t1 - t0) / np.maximum(t2 - t0, 1e-12)
        scatter = 1.4826 * float(np.median(np.abs(h1 - between))) / np.sqrt(1.5)
        if self.smoothed:
            scatter /= np.sqrt(min(_SMOOTH_KNOTS, len(self.slope)))  # each height averages that many knots
        return max(scatter, _CURVE_SIGMA_FLOOR)

    def slopes(self, d: np.ndarray, z: np.ndarray, rounds: int = 3) -> np.ndarray:
        """Each point's slope t with z = h(t) + d t (fixed-point iteration from z / d)."""
        t = z / d
        for _ in range(rounds):
            t = (z - self(t)) / d
        return t


def height_conditioning(n: np.ndarray, sd: np.ndarray, sdd: np.ndarray) -> np.ndarray:
    """Per line, its least-squares height's standard error per metre of noise (inf where the fit is degenerate).

    ``n``, ``sd``, ``sdd``: each line's sums of 1, d and d^2 over its points.
    """
    det = n * sdd - sd * sd
    ok = (n >= 3) & (det > 1e-9 * np.maximum(n * n, 1.0))
    out = np.full(len(n), np.inf)
    out[ok] = np.sqrt(sdd[ok] / det[ok])
    return out


def ill_conditioned(n: np.ndarray, sd: np.ndarray, sdd: np.ndarray) -> np.ndarray:
    """Lines whose height is over ``WELL_CONDITIONED`` times less certain than the lower quartile line's.

    The quartile, not the median: on an open road most lasers see only rings, and the median line is one.
    """
    cond = height_conditioning(n, sd, sdd)
    finite = np.isfinite(cond)
    if not finite.any():
        return np.ones(len(n), dtype=bool)
    return cond > WELL_CONDITIONED * float(np.percentile(cond[finite], 25))


def height_curve(d: np.ndarray, lines: np.ndarray, fit: KLines) -> HeightCurve | None:
    """The curve through the lasers of ``fit`` whose heights are well conditioned; None with fewer than two."""
    rr, dd = fit.row[fit.inlier], d[fit.inlier]
    n, sd, sdd = (np.bincount(rr, weights=w, minlength=len(lines)) for w in (None, dd, dd * dd))
    well = ~ill_conditioned(n, sd, sdd) & (n >= 3)
    if well.sum() < 2:
        return None
    order = np.argsort(lines[well, 1], kind="stable")
    slope, measured = lines[well, 1][order], lines[well, 0][order]
    # One block: each knot's height is the line through its nearest knots (averaging their errors).
    if np.ptp(measured) <= BLOCK_JUMP:
        return HeightCurve(slope, _local_lines(slope, measured), measured, smoothed=True)
    return HeightCurve(slope, measured, measured)


def _local_lines(t: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Each height replaced by the least-squares line through the ``_SMOOTH_KNOTS`` knots nearest in slope."""
    k = min(_SMOOTH_KNOTS, len(t))
    out = np.empty(len(t))
    for i in range(len(t)):
        near = np.argsort(np.abs(t - t[i]), kind="stable")[:k]
        if np.ptp(t[near]) > 0:
            rise, base = np.polyfit(t[near], h[near], 1)
            out[i] = base + rise * t[i]
        else:
            out[i] = float(np.mean(h[near]))
    return out


def seed_lasers(d: np.ndarray, z: np.ndarray, fit: KLines, curve: HeightCurve, cfg: HoughConfig) -> np.ndarray:
    """(K, 2) (height, slope) lines for the piles of unexplained points along the height curve; (0, 2) if none.

    A pile needs the support a laser needs (``min_laser_points`` and
    ``support_fraction`` of the median found laser's points); scattered
    clutter spreads over the whole histogram and makes none.
    """
    none = np.zeros((0, 2))
    missed = ~fit.inlier
    if len(fit.support) == 0 or not missed.any():
        return none
    need = max(cfg.min_laser_points, cfg.support_fraction * float(np.median(fit.support)))
    if missed.sum() < need:
        return none
    t = curve.slopes(d[missed], z[missed])
    step = _BIN * cfg.tan_step
    lo = float(t.min())
    index = np.floor((t - lo) / step).astype(np.int64)
    counts = np.bincount(index).astype(np.float64)
    smooth = np.convolve(np.pad(counts, 1), [0.25, 0.5, 0.25], mode="valid")  # one value per bin, even for 1 or 2
    taken = np.zeros(len(counts), dtype=bool)
    seeds = []
    for peak in np.argsort(-smooth, kind="stable"):
        if smooth[peak] < 0.5 * need:
            break
        if taken[peak]:
            continue
        window = slice(max(peak - _CLUSTER, 0), peak + _CLUSTER + 1)
        if counts[window].sum() < need:
            taken[max(peak - _SUPPRESS, 0) : peak + _SUPPRESS + 1] = True
            continue
        members = (index >= window.start) & (index < window.stop)
        slope = float(np.median(t[members]))
        seeds.append((float(curve(slope)), slope))
        taken[max(peak - _SUPPRESS, 0) : peak + _SUPPRESS + 1] = True
    return np.array(seeds).reshape(-1, 2) if seeds else none
