"""k-lines: refine a set of lines z = h + d t (laser height h, slope t = tan inclination) on points (d, z).

Alternately give every point to its nearest line and refit each line by
least squares on the points within the noise gate; drop lines that explain
too few points and merge lines that one line explains within the noise.
Distances d (horizontal, from the spin axis) and heights z in metres,
sensor frame. Used by :mod:`rangekit.hough` once the accumulator has
proposed the lines.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..errors import EstimationError
from ..sensor import LaserIntrinsics, RowTable
from .seeding import HeightCurve, height_conditioning, ill_conditioned

if TYPE_CHECKING:
    from .hough import HoughConfig


class KLines:
    """Alternating assignment / gated least-squares refit of lines z = h + d t to points (d, z).

    ``exhaustive`` compares every point with every line, so that points
    within the gate of two lines can be left out of both fits: such a point
    cannot tell the lines apart, and a ghost line through a laser's compact
    ground ring and a few points of another laser would otherwise hold on
    to both. Without it, a lookup table finds each point's nearest line
    (fast, for all points once the lines are right).
    """

    def __init__(self, d: np.ndarray, z: np.ndarray, cfg: HoughConfig, exhaustive: bool = False):
        self.d, self.z, self.cfg, self.exhaustive = d, z, cfg, exhaustive
        with np.errstate(divide="ignore"):
            self.inv_d = 1.0 / d
        self.q = z * self.inv_d
        self.row = np.zeros(len(d), dtype=np.int64)
        self.inlier = np.zeros(len(d), dtype=bool)
        self.second = np.full(len(d), np.inf)
        self.support = np.zeros(0, dtype=np.int64)
        self.n_lines = 0
        self.sigma = (cfg.height_step, cfg.tan_step)
        self.curve: HeightCurve | None = None
        """When set, lines whose own height is ill-conditioned take it from this curve and fit only their slope."""

    def assign(self, lines: np.ndarray) -> None:
        """Give each point to its nearest line (least inclination error); lines sorted by slope, descending."""
        self.n_lines = len(lines)
        if self.exhaustive:
            self._assign_all(lines)
            return
        intr = LaserIntrinsics(np.arctan(lines[:, 1]), lines[:, 0])
        table = RowTable.build(intr, s_bins=128, q_step=5e-4)
        self.row = table.rows(self.inv_d, self.q, self.z, intr).astype(np.int64)

    def _assign_all(self, lines: np.ndarray) -> None:
        """Nearest line by z residual over all lines, keeping the second-nearest residual too."""
        chunk = max(1, 4_000_000 // len(lines))
        h, t = lines[:, 0].astype(np.float32), lines[:, 1].astype(np.float32)
        d32, z32 = self.d.astype(np.float32), self.z.astype(np.float32)
        err_rows = np.empty((min(chunk, len(d32)), len(lines)), dtype=np.float32)
        rise_rows = np.empty_like(err_rows)
        for start in range(0, len(self.d), chunk):
            part = slice(start, start + chunk)
            err, rise = err_rows[: len(d32[part])], rise_rows[: len(d32[part])]  # (z - h) - d t, in place
            np.subtract(z32[part, None], h[None, :], out=err)
            np.abs(np.subtract(err, np.multiply(d32[part, None], t[None, :], out=rise), out=err), out=err)
            best = np.argmin(err, axis=1)
            self.row[part] = best
            err[np.arange(len(best)), best] = np.inf
            self.second[part] = err.min(axis=1) if len(lines) > 1 else np.inf

    def residual(self, lines: np.ndarray) -> np.ndarray:
        return self.z - lines[self.row, 0] - self.d * lines[self.row, 1]

    def gate(self, d: np.ndarray | None = None) -> np.ndarray:
        """Per-point inlier bound on |residual| (m): 4 robust sigmas, growing with distance ``d`` (m; default:
        every point's)."""
        sz, sa = self.sigma
        return 4.0 * (sz + sa * (self.d if d is None else d)) + 5e-4

    def run(self, lines: np.ndarray, first: bool = True, iterations: int | None = None) -> np.ndarray:
        """Refine ``lines`` (K, 2) of (height, slope); returns the surviving lines sorted by slope, descending.

        ``first``: the lines come straight from the accumulator (the first gate is its bin size);
        ``iterations`` defaults to the config's. A pass that leaves the lines, the noise scales and the
        supports exactly as they were ends the passes early: every later one would repeat it.
        """
        lines = sort_by_slope(lines)
        self.support = np.zeros(0, dtype=np.int64)
        for it in range(self.cfg.iterations if iterations is None else iterations):
            before = (lines, self.sigma, self.support)
            self.assign(lines)
            e = self.residual(lines)
            gate = self.cfg.height_step + self.cfg.tan_step * self.d if first and it == 0 else self.gate()
            self.inlier = np.abs(e) <= gate
            self._update_sigma(e)
            fit = self.inlier & (self.second > gate) if self.exhaustive else self.inlier
            sums = moments(self.row[fit], self.d[fit], self.z[fit], len(lines))
            lines = self._refit(lines, fit, sums)
            if it < 2 and self.curve is None:  # the check moves a tilted line at once; later iterations only polish
                lines = self._trust_the_core(lines, self.inlier)
            inlier_sums = sums if fit is self.inlier else self._inlier_moments(len(lines))
            lines = self._prune(self._merge(lines, inlier_sums))
            # From the third pass (with a height curve, the second), every pass does the same steps.
            steady = not (first and it == 0) and (it >= 2 or self.curve is not None)
            if steady and _same_state(before, (lines, self.sigma, self.support)):
                break  # this pass's rows and inliers are already those of its lines
        else:
            self.assign(lines)
            self.inlier = np.abs(self.residual(lines)) <= self.gate()
        self.support = np.bincount(self.row[self.inlier], minlength=len(lines))
        return lines

    def _update_sigma(self, e: np.ndarray) -> None:
        """Robust noise scales: a constant part (m) from near points and a part growing with distance (rad).

        Measured on the better-supported half of the lines, so that lines through clutter, whose points
        fill their whole gate, cannot widen everyone's gate.
        """
        use = self.inlier
        if len(self.support) == self.n_lines and self.support.max() > 0:
            use = use & (self.support >= np.median(self.support))[self.row]
        a = np.abs(e[use])
        dd = self.d[use]
        near, far = dd < 10.0, dd >= 10.0
        sz = 1.4826 * float(np.median(a[near])) if near.sum() > 50 else self.sigma[0]
        sa = 1.4826 * float(np.median(a[far] / dd[far])) if far.sum() > 50 else self.sigma[1]
        self.sigma = (max(sz, 1e-5), max(sa, 1e-7))

    def _refit(self, lines: np.ndarray, use: np.ndarray, sums: tuple[np.ndarray, ...]) -> np.ndarray:
        """Least-squares (h, t) of every line on its points ``use`` (their :func:`moments`: ``sums``); lines with
        a degenerate fit keep their values.

        With a height curve, each line's height is the inverse-variance mean of its own least-squares
        height and the curve's, and its slope is refitted with the height held there.
        """
        n, sd, sdd, sz, sdz = sums
        new = _free_fit(lines, *sums)
        if self.curve is not None:
            weight = self._curve_weight(new, use, sums)
            on = np.flatnonzero((weight > 0) & (sdd > 0))
            w, t = weight[on], new[on, 1]
            for _ in range(3):  # the curve's height moves little with the slope: a few fixed-point steps
                h = (1.0 - w) * new[on, 0] + w * self.curve(t)
                t = (sdz[on] - h * sd[on]) / sdd[on]
            new[on] = np.column_stack([(1.0 - w) * new[on, 0] + w * self.curve(t), t])
        self.support = np.bincount(self.row[self.inlier], minlength=len(lines))
        # A line that drifts out of the height range searched is no laser (e.g. the ground plane itself,
        # z = ground height for every d, which a set of ground rings fits); its support goes.
        lo, hi = self.cfg.height_range
        self.support[(new[:, 0] < lo) | (new[:, 0] > hi)] = 0
        return new

    def _curve_weight(self, free: np.ndarray, use: np.ndarray, sums: tuple[np.ndarray, ...]) -> np.ndarray:
        """Per line, the curve's weight in its height: sigma_free^2 / (sigma_free^2 + sigma_curve^2).

        sigma_free is the standard error of the line's own least-squares height (``free``, on its
        points ``use``); well-conditioned lines (those the curve is made of) get none, and a line
        whose own height leaves the height range searched (a line drawn along the road through
        several rings) takes the curve's whole.
        """
        n, sd, sdd = sums[:3]
        rows, d = self.row[use], self.d[use]
        e = self.z[use] - free[rows, 0] - d * free[rows, 1]
        rms = np.sqrt(np.bincount(rows, weights=e * e, minlength=len(free)) / np.maximum(n, 1))
        sigma_free = np.maximum(rms, 1e-6) * height_conditioning(n, sd, sdd)
        weight = np.where(np.isfinite(sigma_free), sigma_free**2 / (sigma_free**2 + self.curve.sigma**2), 1.0)
        weight[~ill_conditioned(n, sd, sdd)] = 0.0  # the lasers the curve is made of keep their own heights
        lo, hi = self.cfg.height_range
        weight[(free[:, 0] < lo) | (free[:, 0] > hi)] = 1.0
        return weight

    def held_by_curve(self, lines: np.ndarray) -> np.ndarray:
        """Which of the final ``lines`` (after :meth:`run`) owe over half their height to the curve; all False
        without a curve."""
        if self.curve is None:
            return np.zeros(len(lines), dtype=bool)
        use = self.inlier
        sums = moments(self.row[use], self.d[use], self.z[use], len(lines))
        return self._curve_weight(_free_fit(lines, *sums), use, sums) >= 0.5

    def _trust_the_core(self, lines: np.ndarray, use: np.ndarray, window: float = 0.2) -> np.ndarray:
        """Refit on its core the line whose core (most points within ``window`` m of distance) disagrees with the rest.

        A laser that sees mostly a flat road has its points packed at one
        distance, spread only along the beam; a few points of another laser
        farther away can then tilt its least-squares line (and that laser's
        line take this one's stray points: a swapped pair). The core alone
        fixes the slope to within its own uncertainty; when the full fit
        lies beyond five such sigmas, the core wins and the rest goes back
        to the other lines at the next assignment.
        """
        idx = np.flatnonzero(use)
        if len(idx) == 0:
            return lines
        key = self.row[idx] * 1e4 + self.d[idx]  # distances stay below 1e4 m, so rows never mix
        order = np.argsort(key)
        idx, key = idx[order], key[order]
        rows = self.row[idx]
        inside = np.searchsorted(key, key + window, side="right") - np.arange(len(key))
        starts = np.searchsorted(rows, np.arange(len(lines) + 1))
        counts = np.diff(starts)
        present = np.flatnonzero(counts > 0)
        n_core = np.zeros(len(lines), dtype=np.int64)
        n_core[present] = np.maximum.reduceat(inside, starts[present])
        lines = lines.copy()
        # Only lines with a dense core and a few points beyond it are looked at.
        for j in np.flatnonzero((counts >= 20) & (n_core >= 0.5 * counts) & (counts - n_core >= 5)):
            lo, hi = starts[j], starts[j + 1]
            best = lo + int(np.argmax(inside[lo:hi]))
            core = slice(best, best + int(inside[best]))
            dc, zc = self.d[idx[core]], self.z[idx[core]]
            line = fit_line(dc, zc)
            if line is None:
                continue
            rms = float(np.sqrt(np.mean((zc - line[0] - dc * line[1]) ** 2)))
            sigma_t = rms / (float(np.std(dc)) * math.sqrt(len(dc))) + 1e-5
            if abs(line[1] - lines[j, 1]) > 5.0 * sigma_t:
                lines[j] = line
        return lines

    def _inlier_moments(self, n_lines: int) -> tuple[np.ndarray, ...]:
        """:func:`moments` of every line's inliers."""
        use = self.inlier
        return moments(self.row[use], self.d[use], self.z[use], n_lines)

    def _merge(self, lines: np.ndarray, sums: tuple[np.ndarray, ...]) -> np.ndarray:
        """Merge pairs of lines that one line explains within the noise.

        Two candidates can share one laser: each half of its noise band, or
        one its points over a short distance span (a ground ring) and the
        other the rest. Their pooled line (least squares on both point sets,
        refitted once on the pooled points within the gate) then keeps 90%
        of each set within the gate; the pair becomes that line. Two
        distinct lasers fail: the pooled line misses one of them. ``sums``: the :func:`moments` of every
        line's inliers.
        """
        n_l = len(lines)
        if n_l < 2:
            return lines
        z_in = self.z[self.inlier]
        m = np.stack([*sums, np.bincount(self.row[self.inlier], weights=z_in * z_in, minlength=n_l)])
        # Cheap screen on moments over every pair: each set's RMS about the pooled line must be near the noise.
        screen = 3.0 * float(np.median(self.gate(self.d[self.inlier])))
        i, j = np.triu_indices(n_l, 1)
        line, _ = pooled_fit(m[:, i] + m[:, j])
        rms = np.maximum(rms_about(m[:, i], line), rms_about(m[:, j], line))
        lo_h, hi_h = self.cfg.height_range
        # Two road rings share a line along the road itself (at the road's height), no laser's.
        along_road = (line[0] < lo_h) | (line[0] > hi_h)
        ok = np.flatnonzero((np.minimum(m[0, i], m[0, j]) > 0) & (rms <= screen) & ~along_road)
        if len(ok) == 0:
            return lines
        candidates = [(int(i[k]), int(j[k])) for k in ok[np.argsort(rms[ok], kind="stable")]]
        points = self._points_by_line(n_l)
        lines = lines.copy()
        gone = np.zeros(n_l, dtype=bool)
        for a, b in candidates:
            if gone[a] or gone[b]:
                continue
            line = _merged_line(points[a], points[b], self.cfg.height_range)
            if line is None:
                continue
            keep, drop = (a, b) if len(points[a][0]) >= len(points[b][0]) else (b, a)
            lines[keep] = line
            gone[drop] = True
            self.support[keep] += self.support[drop]
        self.support = self.support[~gone]
        return lines[~gone]

    def _points_by_line(self, n_lines: int) -> list[tuple[np.ndarray, ...]]:
        """Every line's inliers: distances, heights and gates (m), each in point order."""
        idx = np.flatnonzero(self.inlier)
        rows = self.row[idx]
        order = np.argsort(rows.astype(np.int16 if n_lines < 2**15 else np.int64), kind="stable")
        idx, rows = idx[order], rows[order]
        dd, zz = self.d[idx], self.z[idx]
        gate = self.gate(dd)
        starts = np.searchsorted(rows, np.arange(n_lines + 1))
        return [(dd[lo:hi], zz[lo:hi], gate[lo:hi]) for lo, hi in zip(starts[:-1], starts[1:])]

    def _prune(self, lines: np.ndarray) -> np.ndarray:
        """Drop lines with too little support; the rest sorted by slope, descending."""
        keep = self.support >= self.cfg.min_laser_points
        if not keep.any():
            raise EstimationError("no laser explains the points: the Hough peaks found no consistent lines")
        lines, support = lines[keep], self.support[keep]
        order = np.argsort(-lines[:, 1], kind="stable")
        self.support = support[order]  # stays aligned with the lines until the next assignment
        return lines[order]


def _same_state(a: tuple, b: tuple) -> bool:
    """Whether two (lines, noise scales, supports) states of :meth:`KLines.run` are equal to the bit."""
    return a[1] == b[1] and np.array_equal(a[0], b[0]) and np.array_equal(a[2], b[2])


def _merged_line(first: tuple[np.ndarray, ...], second: tuple[np.ndarray, ...],
                 height_range: tuple[float, float]) -> np.ndarray | None:
    """The line (height m, slope) that explains two lines' points within their gates; None if none does.

    ``first``, ``second``: each line's distances, heights and gates (m). Their pooled least-squares line,
    refitted once on the pooled points within the gate, must lie in ``height_range`` and keep 90% of each
    line's points within the gate (the smaller set is checked first: it fails more cheaply).
    """
    d, z, gate = (np.concatenate(pair) for pair in zip(first, second))
    line = fit_line(d, z)
    if line is None:
        return None
    near = np.abs(z - line[0] - d * line[1]) <= gate
    line = fit_line(d[near], z[near]) if np.count_nonzero(near) >= 3 else None
    if line is None or not height_range[0] <= line[0] <= height_range[1]:
        return None
    for d_set, z_set, gate_set in sorted((first, second), key=lambda part: len(part[0])):
        if np.count_nonzero(np.abs(z_set - line[0] - d_set * line[1]) <= gate_set) / len(d_set) < 0.9:
            return None
    return line


def _free_fit(lines: np.ndarray, n, sd, sdd, sz, sdz) -> np.ndarray:
    """Least-squares (h, t) per line from its sums of 1, d, d^2, z, d z; degenerate lines keep ``lines``' values."""
    det = n * sdd - sd * sd
    ok = (n >= 3) & (det > 1e-9 * np.maximum(n * n, 1.0))
    new = lines.copy()
    new[ok, 1] = (n[ok] * sdz[ok] - sd[ok] * sz[ok]) / det[ok]
    new[ok, 0] = (sz[ok] - new[ok, 1] * sd[ok]) / n[ok]
    return new


def moments(row: np.ndarray, d: np.ndarray, z: np.ndarray, n_lines: int) -> tuple[np.ndarray, ...]:
    """Per-line sums of 1, d, d^2, z and d z over the points of each line."""
    return tuple(np.bincount(row, weights=w, minlength=n_lines) for w in (None, d, d * d, z, d * z))


def centred_moments(d: np.ndarray, z: np.ndarray) -> tuple[float, float, float, float]:
    """Means of distances ``d`` and heights ``z`` (m), the variance of d and the covariance of d and z (m^2).

    Means are sums (``np.add.reduce``, what ``sum`` calls) over the count: the same bits as ``np.mean``,
    without its per-call overhead (this runs for every candidate pair of :meth:`KLines._merge` and every
    refinement of a Hough peak).
    """
    n = len(d)
    dm = np.add.reduce(d) / n
    dc = d - dm
    zm = np.add.reduce(z) / n
    return dm, zm, float(np.add.reduce(dc * dc) / n), np.add.reduce(dc * (z - zm)) / n


def fit_line(d: np.ndarray, z: np.ndarray) -> np.ndarray | None:
    """Least-squares (height, slope) of z = h + d t; None when the distances do not vary."""
    if len(d) < 3:
        return None
    dm, zm, var, cov = centred_moments(d, z)
    if var <= 1e-10:
        return None
    slope = float(cov / var)
    return np.array([float(zm) - slope * dm, slope])


def pooled_fit(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares lines (2, K) of (height, slope) and their RMS residual from moments (6, K): 1, d, d^2, z, dz, z^2."""
    n, sd, sdd, sz, sdz, szz = m
    n_safe = np.maximum(n, 1)
    var_d = sdd - sd * sd / n_safe
    cov = sdz - sd * sz / n_safe
    slope = np.where(var_d > 1e-9 * n_safe, cov / np.where(var_d > 0, var_d, 1.0), 0.0)
    height = (sz - slope * sd) / n_safe
    sse = szz - sz * sz / n_safe - slope * cov
    return np.stack([height, slope]), np.sqrt(np.maximum(sse, 0.0) / n_safe)


def rms_about(m: np.ndarray, line: np.ndarray) -> np.ndarray:
    """RMS residual about lines (2, K) of the point sets with moments (6, K): 1, d, d^2, z, dz, z^2."""
    n, sd, sdd, sz, sdz, szz = m
    h, t = line
    sse = szz - 2 * h * sz - 2 * t * sdz + h * h * n + 2 * h * t * sd + t * t * sdd
    return np.sqrt(np.maximum(sse, 0.0) / np.maximum(n, 1))


def sort_by_slope(lines: np.ndarray) -> np.ndarray:
    return lines[np.argsort(-lines[:, 1], kind="stable")]
