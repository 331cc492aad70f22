"""Laser intrinsics from bare point clouds by Hough voting in (height, inclination) space.

A return at horizontal distance d from laser l satisfies
z = h_l + d tan(theta_l) (sensor frame, metres, radians), so each point
(d, z) is a line h = z - d t in the plane of (height h, slope t = tan theta):
every point votes along its line in a bounded, discretised accumulator,
and the lasers are where the lines meet. The estimate then

1. takes the accumulator's local maxima as candidate lasers,
2. alternates giving every point to the candidate of least reconstruction
   error and refitting each candidate by gated least squares on its points
   (a k-lines fit), dropping candidates that explain too few points and
   merging ones that converge on the same line,
3. votes again with the points no laser explains, in case two lasers
   shared one peak, and refits,
4. keeps the lasers the data supports (all of them, or the ``num_lasers``
   best) and fits the shot grid (:mod:`rangekit.shot_grid`).

Nothing depends on the order the points are stored in: they are put in a
canonical (lexicographic) order first, so a shuffled cloud gives the same
bytes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from skimage.feature import peak_local_max

from .errors import ConfigError, EstimationError, InputError
from .sensor import LaserIntrinsics, _RowTable
from .shot_grid import estimate_shot_grid


@dataclass
class HoughConfig:
    """Options of the Hough intrinsics estimator (metres, radians).

    ``height_range`` bounds the laser heights searched and ``height_step``
    / ``tan_step`` are the accumulator's bins (height in m, slope in
    tan(inclination)); ``min_distance`` drops returns nearer than this
    (horizontal, m: the ego vehicle); ``vote_points`` caps how many points
    vote (an even subsample of the canonical order); ``min_laser_points``
    is the least support a laser needs, ``support_fraction`` the least
    support relative to the median laser's.
    """

    height_range: tuple[float, float] = (-0.5, 0.5)
    height_step: float = 0.004
    tan_step: float = 5e-4
    min_distance: float = 1.0
    vote_points: int = 25_000
    max_lasers: int = 256
    min_points: int = 1000
    min_laser_points: int = 20
    support_fraction: float = 0.1
    iterations: int = 5
    estimate_azimuth: bool = True

    def __post_init__(self) -> None:
        lo, hi = self.height_range
        if not lo < hi:
            raise ConfigError(f"HoughConfig.height_range must be (low, high) with low < high, got {self.height_range}")
        for name in ("height_step", "tan_step", "min_distance", "support_fraction"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"HoughConfig.{name} must be positive, got {getattr(self, name)}")
        if (hi - lo) / self.height_step > 2000:
            raise ConfigError("HoughConfig: height_range / height_step exceeds 2000 bins; use a coarser height_step")
        if self.vote_points < 100 or self.max_lasers < 1 or self.iterations < 1:
            raise ConfigError("HoughConfig: vote_points >= 100, max_lasers >= 1 and iterations >= 1 are required")


@dataclass
class HoughAccumulator:
    """Votes (H, T) float32 over heights ``heights`` (m, bin centres) and slopes ``tans`` (tan(inclination))."""

    votes: np.ndarray
    heights: np.ndarray
    tans: np.ndarray
    peaks: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    """(K, 2) (height bin, slope bin) of the candidate peaks."""

    def cell(self, height: np.ndarray, tan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bin indices (clipped) of heights (m) and slopes."""
        hs, ts = self.heights[1] - self.heights[0], self.tans[1] - self.tans[0]
        hi = np.clip(np.rint((np.asarray(height) - self.heights[0]) / hs), 0, len(self.heights) - 1).astype(np.int64)
        ti = np.clip(np.rint((np.asarray(tan) - self.tans[0]) / ts), 0, len(self.tans) - 1).astype(np.int64)
        return hi, ti

    @property
    def nbytes(self) -> int:
        return int(self.votes.nbytes)


@dataclass
class HoughResult:
    """What :func:`hough_estimate` found: the intrinsics and the accumulator they came from."""

    intrinsics: LaserIntrinsics
    accumulator: HoughAccumulator


def estimate_intrinsics(
    clouds: np.ndarray | list[np.ndarray],
    num_lasers: int | None = None,
    config: HoughConfig | None = None,
) -> LaserIntrinsics:
    """Estimate per-laser inclination, height and shot grid from (N, >=3) sensor-frame clouds.

    ``clouds`` is one array or a list of arrays of one sensor (several
    frames vote together). ``num_lasers=None`` detects the laser count.
    Raises :class:`~rangekit.errors.EstimationError` when the points cannot
    support the estimate and :class:`~rangekit.errors.InputError` on
    malformed arrays. See :func:`hough_estimate` for the accumulator too.
    """
    return hough_estimate(clouds, num_lasers, config).intrinsics


def hough_estimate(
    clouds: np.ndarray | list[np.ndarray],
    num_lasers: int | None = None,
    config: HoughConfig | None = None,
) -> HoughResult:
    """:func:`estimate_intrinsics`, also returning the Hough accumulator (for plots and checks)."""
    cfg = config or HoughConfig()
    if num_lasers is not None and not 1 <= int(num_lasers) <= cfg.max_lasers:
        raise ConfigError(f"num_lasers must be between 1 and {cfg.max_lasers}, got {num_lasers}")
    frames = [_prepare(xyz, cfg) for xyz in _gather(clouds)]
    xyz = np.concatenate([f[0] for f in frames])
    d = np.concatenate([f[1] for f in frames])
    frame = np.concatenate([np.full(len(f[1]), i, dtype=np.int64) for i, f in enumerate(frames)])
    z = xyz[:, 2]
    if len(z) < cfg.min_points:
        raise EstimationError(
            f"too few points: {len(z)} returns at least {cfg.min_distance} m from the spin axis, "
            f"the estimate needs {cfg.min_points}"
        )
    _require_volume(xyz)

    # Each frame finds its own lasers (a laser seen only as a ground ring is one tight cluster of points
    # per frame, and a line through rings of two frames would be a ghost); all frames then refine together.
    found = [_frame_lines(f_xyz[:, 2], f_d, cfg) for f_xyz, f_d in frames if len(f_d) >= cfg.min_points]
    if not found:
        raise EstimationError(f"no frame has the {cfg.min_points} points one frame needs")
    if len(found) == 1:
        lines, acc, fit = found[0]
    else:
        stride = max(1, int(math.ceil(len(d) / cfg.vote_points)))
        acc = accumulate(d[::stride], z[::stride], cfg)
        fit = _KLines(d, z, cfg)
        lines = fit.run(np.vstack([f[0] for f in found]), first=False)
    lines = _choose(fit, lines, num_lasers, cfg)
    acc.peaks = np.column_stack(acc.cell(lines[:, 0], lines[:, 1]))
    intrinsics = _finish(xyz, d, z, frame, lines, acc, fit, len(frames), cfg)
    return HoughResult(intrinsics, acc)


def _frame_lines(z: np.ndarray, d: np.ndarray, cfg: HoughConfig) -> tuple[np.ndarray, HoughAccumulator, "_KLines"]:
    """One frame's lasers: greedy Hough extraction on a subsample, refined on all its points."""
    stride = max(1, int(math.ceil(len(d) / cfg.vote_points)))
    acc = accumulate(d[::stride], z[::stride], cfg)
    lines, _ = _extract(d[::stride], z[::stride], acc, cfg)
    lines = _KLines(d[::stride], z[::stride], cfg, exhaustive=True).run(lines)
    fit = _KLines(d, z, cfg)
    return fit.run(lines, first=False), acc, fit


def _prepare(xyz: np.ndarray, cfg: HoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """One frame in canonical (lexicographic) order, without the returns nearer than ``min_distance``."""
    xyz = xyz[np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))]
    d = np.hypot(xyz[:, 0], xyz[:, 1])
    near = d >= cfg.min_distance
    return xyz[near], d[near]


# --------------------------------------------------------------------- input
def _gather(clouds) -> list[np.ndarray]:
    """The xyz (float64) of one or several (N, >=3) clouds, rejecting malformed ones."""
    if isinstance(clouds, np.ndarray) or not isinstance(clouds, (list, tuple)):
        clouds = [clouds]
    if not clouds:
        raise InputError("no point clouds given")
    parts = []
    for i, cloud in enumerate(clouds):
        where = f"cloud {i} of {len(clouds)}: "
        arr = np.asarray(cloud)
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise InputError(where + f"expected an (N, >=3) array of x, y, z, got shape {arr.shape}", record=i)
        if not np.issubdtype(arr.dtype, np.number):
            raise InputError(where + f"expected numbers, got dtype {arr.dtype}", record=i)
        xyz = arr[:, :3].astype(np.float64)
        bad = ~np.isfinite(xyz).all(axis=1)
        if bad.any():
            raise InputError(
                where + f"{int(bad.sum())} of {len(xyz)} points have non-finite coordinates (first at point "
                f"{int(np.argmax(bad))}); drop them before estimating",
                record=i,
            )
        parts.append(xyz)
    return parts


def _require_volume(xyz: np.ndarray) -> None:
    """Refuse clouds that lie in one plane (or on one line): no laser geometry to recover."""
    centred = xyz - xyz.mean(axis=0)
    eig = np.linalg.eigvalsh(centred.T @ centred / len(xyz))
    spread = np.sqrt(np.maximum(eig, 0.0))
    if spread[0] < max(1e-3 * spread[2], 0.005):
        raise EstimationError(
            f"the points lie in one plane (thickness {spread[0] * 1000:.2f} mm against an extent of "
            f"{spread[2]:.1f} m): a spinning LiDAR's scan spans several surfaces; is this a single-surface crop?"
        )


# -------------------------------------------------------------------- voting
def accumulate(d: np.ndarray, z: np.ndarray, config: HoughConfig | None = None) -> HoughAccumulator:
    """Hough votes of points at horizontal distance ``d`` (m) and height ``z`` (m).

    Each point votes once per height bin, at the slope t = (z - h) / d of
    its line. The slope axis spans the points' z / d range widened by the
    height range over the points beyond 3 m. (``hough_estimate`` passes an
    even subsample of at most ``vote_points`` points.)
    """
    cfg = config or HoughConfig()
    lo_h, hi_h = cfg.height_range
    n_h = int(round((hi_h - lo_h) / cfg.height_step))
    heights = lo_h + (np.arange(n_h) + 0.5) * cfg.height_step
    # Slope bounds from the points beyond 3 m (nearer ones would stretch the axis by height / d).
    far = d >= 3.0 if np.count_nonzero(d >= 3.0) >= 100 else np.ones(len(d), bool)
    t_lo = float(np.min((z[far] - hi_h) / d[far])) - 4 * cfg.tan_step
    t_hi = float(np.max((z[far] - lo_h) / d[far])) + 4 * cfg.tan_step
    t_lo, t_hi = max(t_lo, -4.0), min(t_hi, 4.0)
    if not (np.isfinite(t_lo) and np.isfinite(t_hi)) or t_hi <= t_lo:
        raise EstimationError("cannot bound the inclinations: the points' heights over distance are degenerate")
    n_t = int(math.ceil((t_hi - t_lo) / cfg.tan_step))
    tans = t_lo + (np.arange(n_t) + 0.5) * cfg.tan_step
    acc = HoughAccumulator(np.zeros((n_h, n_t), dtype=np.float32), heights, tans)
    _vote(acc, d, z, 1.0, cfg.tan_step)
    return acc


def _vote(acc: HoughAccumulator, d: np.ndarray, z: np.ndarray, weight: float, tan_step: float) -> None:
    """Add ``weight`` to the accumulator along the line h = z - d t of every point, one cell per height bin."""
    n_h, n_t = acc.votes.shape
    offset = (acc.tans[0] - 0.5 * tan_step) / tan_step
    width = n_t + 2  # one spill column each side takes the votes that leave the slope range
    base = np.arange(n_h, dtype=np.intp)[None, :] * width + 1
    chunk = max(1, 2_000_000 // n_h)
    total = np.zeros(n_h * width, dtype=np.int64)
    for start in range(0, len(d), chunk):
        scale = 1.0 / (d[start : start + chunk] * tan_step)
        t_bin = (z[start : start + chunk] * scale - offset)[:, None] - scale[:, None] * acc.heights[None, :]
        t_bin = np.clip(np.floor(t_bin, out=t_bin), -1, n_t, out=t_bin).astype(np.intp)
        total += np.bincount((t_bin + base).reshape(-1), minlength=n_h * width)
    acc.votes += (weight * total.reshape(n_h, width)[:, 1:-1]).astype(np.float32)


def _smoothed(votes: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(votes, (0, 0), sigmaX=1.0, sigmaY=1.0, borderType=cv2.BORDER_CONSTANT)


# ---------------------------------------------------------------- extraction
def _extract(d: np.ndarray, z: np.ndarray, acc: HoughAccumulator, cfg: HoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lasers as (K, 2) (height, slope) lines found greedily in the accumulator, with their peak strengths.

    Round by round, the strongest remaining peaks are taken; each is
    refined on the voting points near its line and, when enough points
    follow it, accepted: its points are claimed and their votes removed,
    so the next round sees the peaks they were hiding (two lasers sharing
    a peak, ridges of a laser seen over a short distance span vanish with
    it). Peaks that attract too few points are suppressed.
    """
    votes = acc.votes.copy()
    work = HoughAccumulator(votes, acc.heights, acc.tans)
    alive = np.ones(len(d), dtype=bool)
    dead = np.zeros(votes.shape, dtype=bool)
    lines, strengths, members = [], [], []
    peaks_seen = []
    for _ in range(4 * cfg.max_lasers):
        smooth = _smoothed(votes)
        smooth[dead] = 0.0
        floor = max(3.0, cfg.support_fraction * float(np.median(strengths))) if strengths else 3.0
        top = float(smooth.max())
        if top < floor or len(lines) >= cfg.max_lasers:
            break
        peaks = peak_local_max(smooth, min_distance=2, threshold_abs=max(floor, 0.5 * top), exclude_border=False, num_peaks=64)
        free = np.flatnonzero(alive)
        d_free, z_free = d[free], z[free]
        claimed = np.zeros(len(free), dtype=bool)
        for hi, ti in peaks:
            need = max(3, cfg.support_fraction * float(np.median(members))) if members else 3
            line, take = _grow(d_free, z_free, ~claimed, acc.heights[hi], acc.tans[ti], cfg)
            if line is None or take.sum() < need:
                dead[max(hi - 1, 0) : hi + 2, max(ti - 1, 0) : ti + 2] = True
                continue
            lines.append(line)
            strengths.append(float(smooth[hi, ti]))
            members.append(int(take.sum()))
            peaks_seen.append((hi, ti))
            claimed |= take
        if claimed.any():
            _vote(work, d_free[claimed], z_free[claimed], -1.0, cfg.tan_step)
            alive[free[claimed]] = False
    acc.peaks = np.array(peaks_seen, dtype=np.int64).reshape(-1, 2)
    if not lines:
        raise EstimationError("no laser found: the Hough accumulator holds no peak that a set of points follows")
    return np.array(lines), np.array(strengths)


def _grow(d, z, alive, h, t, cfg: HoughConfig) -> tuple[np.ndarray | None, np.ndarray]:
    """Refine line (h, t) on the free points near it; returns the line and the points it claims."""
    gate = cfg.height_step + cfg.tan_step * d
    take = alive & (np.abs(z - h - d * t) <= gate)
    line = np.array([h, t])
    for _ in range(3):
        if take.sum() < 3:
            return None, take
        dd, zz = d[take], z[take]
        dm = dd.mean()
        var = float(np.mean((dd - dm) ** 2))
        if var > 1e-8:
            slope = float(np.mean((dd - dm) * (zz - zz.mean())) / var)
            line = np.array([zz.mean() - slope * dm, slope])
        else:
            line = np.array([zz.mean() - line[1] * dm, line[1]])
        if not cfg.height_range[0] <= line[0] <= cfg.height_range[1]:
            return None, take  # drifted off the lasers' heights: a flat surface (the ground), not a laser
        e = z - line[0] - d * line[1]
        sigma = 1.4826 * float(np.median(np.abs(e[take])))
        take = alive & (np.abs(e) <= np.minimum(np.maximum(4.0 * sigma, 1e-3) + 0.25 * cfg.tan_step * d, gate))
    return line, take


# --------------------------------------------------------------- refinement
class _KLines:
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
        self.sigma = (cfg.height_step, cfg.tan_step)

    def assign(self, lines: np.ndarray) -> None:
        """Give each point to its nearest line (least inclination error); lines sorted by slope, descending."""
        if self.exhaustive:
            self._assign_all(lines)
            return
        intr = LaserIntrinsics(np.arctan(lines[:, 1]), lines[:, 0])
        table = _RowTable.build(intr, s_bins=128, q_step=5e-4)
        self.row = table.rows(self.inv_d, self.q, self.z, intr).astype(np.int64)

    def _assign_all(self, lines: np.ndarray) -> None:
        """Nearest line by z residual over all lines, keeping the second-nearest residual too."""
        chunk = max(1, 4_000_000 // len(lines))
        h, t = lines[:, 0].astype(np.float32), lines[:, 1].astype(np.float32)
        d32, z32 = self.d.astype(np.float32), self.z.astype(np.float32)
        for start in range(0, len(self.d), chunk):
            part = slice(start, start + chunk)
            err = np.abs((z32[part, None] - h[None, :]) - d32[part, None] * t[None, :])
            best = np.argmin(err, axis=1)
            self.row[part] = best
            err[np.arange(len(best)), best] = np.inf
            self.second[part] = err.min(axis=1) if len(lines) > 1 else np.inf

    def residual(self, lines: np.ndarray) -> np.ndarray:
        return self.z - lines[self.row, 0] - self.d * lines[self.row, 1]

    def gate(self) -> np.ndarray:
        """Per-point inlier bound on |residual| (m): 4 robust sigmas, growing with distance."""
        sz, sa = self.sigma
        return 4.0 * (sz + sa * self.d) + 5e-4

    def run(self, lines: np.ndarray, first: bool = True) -> np.ndarray:
        """Refine ``lines`` (K, 2) of (height, slope); returns the surviving lines sorted by slope, descending."""
        lines = _sorted(lines)
        for it in range(self.cfg.iterations):
            self.assign(lines)
            e = self.residual(lines)
            gate = self.cfg.height_step + self.cfg.tan_step * self.d if first and it == 0 else self.gate()
            self.inlier = np.abs(e) <= gate
            self._update_sigma(e)
            fit = self.inlier & (self.second > gate) if self.exhaustive else self.inlier
            lines = self._refit(lines, fit)
            if self.exhaustive:
                lines = self._trust_the_core(lines, fit)
            lines = self._prune(self._merge(lines))
        self.assign(lines)
        self.inlier = np.abs(self.residual(lines)) <= self.gate()
        self.support = np.bincount(self.row[self.inlier], minlength=len(lines))
        return lines

    def _update_sigma(self, e: np.ndarray) -> None:
        """Robust noise scales: a constant part (m) from near points and a part growing with distance (rad)."""
        a = np.abs(e[self.inlier])
        dd = self.d[self.inlier]
        near, far = dd < 10.0, dd >= 10.0
        sz = 1.4826 * float(np.median(a[near])) if near.sum() > 50 else self.sigma[0]
        sa = 1.4826 * float(np.median(a[far] / dd[far])) if far.sum() > 50 else self.sigma[1]
        self.sigma = (max(sz, 1e-5), max(sa, 1e-7))

    def _refit(self, lines: np.ndarray, use: np.ndarray) -> np.ndarray:
        """Least-squares (h, t) of every line on its points ``use``; lines with a degenerate fit keep their values."""
        n, sd, sdd, sz, sdz = _moments(self.row[use], self.d[use], self.z[use], len(lines))
        det = n * sdd - sd * sd
        ok = (n >= 3) & (det > 1e-9 * np.maximum(n * n, 1.0))
        new = lines.copy()
        new[ok, 1] = (n[ok] * sdz[ok] - sd[ok] * sz[ok]) / det[ok]
        new[ok, 0] = (sz[ok] - new[ok, 1] * sd[ok]) / n[ok]
        self.support = np.bincount(self.row[self.inlier], minlength=len(lines))
        # A line that drifts out of the height range searched is no laser (e.g. the ground plane itself,
        # z = ground height for every d, which a set of ground rings fits); its support goes.
        lo, hi = self.cfg.height_range
        self.support[(new[:, 0] < lo) | (new[:, 0] > hi)] = 0
        return new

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
        rows, dd = self.row[idx], self.d[idx]
        order = np.lexsort((dd, rows))
        idx, rows, dd = idx[order], rows[order], dd[order]
        key = rows * 1e4 + dd  # distances stay below 1e4 m, so rows never mix
        inside = np.searchsorted(key, key + window, side="right") - np.arange(len(key))
        starts = np.searchsorted(rows, np.arange(len(lines) + 1))
        lines = lines.copy()
        for j in range(len(lines)):
            lo, hi = starts[j], starts[j + 1]
            n = hi - lo
            if n < 20:
                continue
            best = lo + int(np.argmax(inside[lo:hi]))
            core = slice(best, best + int(inside[best]))
            n_core = core.stop - core.start
            if n_core < 0.5 * n or n - n_core < 5:
                continue
            dc, zc = self.d[idx[core]], self.z[idx[core]]
            line = _line_fit(dc, zc)
            if line is None:
                continue
            rms = float(np.sqrt(np.mean((zc - line[0] - dc * line[1]) ** 2)))
            sigma_t = rms / (float(np.std(dc)) * math.sqrt(n_core)) + 1e-5
            if abs(line[1] - lines[j, 1]) > 5.0 * sigma_t:
                lines[j] = line
        return lines

    def _merge(self, lines: np.ndarray) -> np.ndarray:
        """Merge pairs of lines that one line explains within the noise.

        Two candidates can share one laser: each half of its noise band, or
        one its points over a short distance span (a ground ring) and the
        other the rest. Their pooled line (least squares on both point sets,
        refitted once on the pooled points within the gate) then keeps 90%
        of each set within the gate; the pair becomes that line. Two
        distinct lasers fail: the pooled line misses one of them.
        """
        n_l = len(lines)
        if n_l < 2:
            return lines
        idx = np.flatnonzero(self.inlier)
        idx = idx[np.argsort(self.row[idx], kind="stable")]
        rows, dd, zz = self.row[idx], self.d[idx], self.z[idx]
        gate = self.gate()[idx]
        starts = np.searchsorted(rows, np.arange(n_l + 1))
        m = np.stack([np.bincount(rows, weights=w, minlength=n_l) for w in (None, dd, dd * dd, zz, dd * zz, zz * zz)])
        # Cheap screen on moments over every pair: each set's RMS about the pooled line must be near the noise.
        screen = 3.0 * float(np.median(gate))
        i, j = np.triu_indices(n_l, 1)
        line, _ = _pooled_fit(m[:, i] + m[:, j])
        rms = np.maximum(_rms_about(m[:, i], line), _rms_about(m[:, j], line))
        ok = np.flatnonzero((np.minimum(m[0, i], m[0, j]) > 0) & (rms <= screen))
        candidates = [(int(i[k]), int(j[k])) for k in ok[np.argsort(rms[ok], kind="stable")]]
        lines = lines.copy()
        gone = np.zeros(n_l, dtype=bool)
        for a, b in candidates:
            if gone[a] or gone[b]:
                continue
            sa, sb = slice(starts[a], starts[a + 1]), slice(starts[b], starts[b + 1])
            d2, z2, g2 = (np.concatenate([v[sa], v[sb]]) for v in (dd, zz, gate))
            line = _line_fit(d2, z2)
            if line is None:
                continue
            near = np.abs(z2 - line[0] - d2 * line[1]) <= g2
            line = _line_fit(d2[near], z2[near]) if near.sum() >= 3 else None
            if line is None:
                continue
            near = np.abs(z2 - line[0] - d2 * line[1]) <= g2
            n_a = starts[a + 1] - starts[a]
            if near[:n_a].mean() < 0.9 or near[n_a:].mean() < 0.9:
                continue
            keep, drop = (a, b) if n_a >= len(near) - n_a else (b, a)
            lines[keep] = line
            gone[drop] = True
            self.support[keep] += self.support[drop]
        self.support = self.support[~gone]
        return lines[~gone]

    def _prune(self, lines: np.ndarray) -> np.ndarray:
        """Drop lines with too little support; the rest sorted by slope, descending."""
        lines = lines[self.support >= self.cfg.min_laser_points]
        if len(lines) == 0:
            raise EstimationError("no laser explains the points: the Hough peaks found no consistent lines")
        return _sorted(lines)


def _moments(row: np.ndarray, d: np.ndarray, z: np.ndarray, n_lines: int) -> tuple[np.ndarray, ...]:
    """Per-line sums of 1, d, d^2, z and d z over the points of each line."""
    return tuple(np.bincount(row, weights=w, minlength=n_lines) for w in (None, d, d * d, z, d * z))


def _line_fit(d: np.ndarray, z: np.ndarray) -> np.ndarray | None:
    """Least-squares (height, slope) of z = h + d t; None when the distances do not vary."""
    if len(d) < 3:
        return None
    dm = d.mean()
    var = float(np.mean((d - dm) ** 2))
    if var <= 1e-10:
        return None
    slope = float(np.mean((d - dm) * (z - z.mean())) / var)
    return np.array([float(z.mean()) - slope * dm, slope])


def _pooled_fit(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares lines (2, K) of (height, slope) and their RMS residual from moments (6, K): 1, d, d^2, z, dz, z^2."""
    n, sd, sdd, sz, sdz, szz = m
    n_safe = np.maximum(n, 1)
    var_d = sdd - sd * sd / n_safe
    cov = sdz - sd * sz / n_safe
    slope = np.where(var_d > 1e-9 * n_safe, cov / np.where(var_d > 0, var_d, 1.0), 0.0)
    height = (sz - slope * sd) / n_safe
    sse = szz - sz * sz / n_safe - slope * cov
    return np.stack([height, slope]), np.sqrt(np.maximum(sse, 0.0) / n_safe)


def _rms_about(m: np.ndarray, line: np.ndarray) -> np.ndarray:
    """RMS residual about lines (2, K) of the point sets with moments (6, K): 1, d, d^2, z, dz, z^2."""
    n, sd, sdd, sz, sdz, szz = m
    h, t = line
    sse = szz - 2 * h * sz - 2 * t * sdz + h * h * n + 2 * h * t * sd + t * t * sdd
    return np.sqrt(np.maximum(sse, 0.0) / np.maximum(n, 1))


def _sorted(lines: np.ndarray) -> np.ndarray:
    return lines[np.argsort(-lines[:, 1], kind="stable")]


def _choose(fit: _KLines, lines: np.ndarray, num_lasers: int | None, cfg: HoughConfig) -> np.ndarray:
    """The lines the data supports as lasers: all well-supported ones, or the ``num_lasers`` best."""
    support = fit.support
    typical = float(np.median(support))
    strong = support >= max(cfg.min_laser_points, cfg.support_fraction * typical)
    if num_lasers is None:
        chosen = lines[strong]
    else:
        if strong.sum() < num_lasers:
            weakest = np.sort(support)[::-1][num_lasers - 1] if len(support) >= num_lasers else 0
            raise EstimationError(
                f"the data supports only {int(strong.sum())} lasers, not the {num_lasers} requested "
                f"(the weakest line needed explains {int(weakest)} points against a typical {typical:.0f})"
            )
        chosen = lines[np.sort(np.argsort(-support, kind="stable")[:num_lasers])]
    if len(chosen) == len(lines):
        return lines
    chosen = fit.run(chosen, first=False)
    if num_lasers is not None and len(chosen) != num_lasers:
        raise EstimationError(
            f"the {num_lasers} lasers requested do not all survive refinement ({len(chosen)} remain): "
            "the data cannot support that many"
        )
    return chosen


# -------------------------------------------------------------------- result
def _finish(xyz, d, z, frame, lines, acc: HoughAccumulator, fit: _KLines, num_frames: int, cfg: HoughConfig) -> LaserIntrinsics:
    """LaserIntrinsics with diagnostics from the final lines (sorted highest beam first)."""
    n_l = len(lines)
    row, inl = fit.row, fit.inlier
    e = fit.residual(lines)
    rr, dd, ee = row[inl], d[inl], e[inl]
    count = np.bincount(rr, minlength=n_l)
    rms = np.sqrt(np.bincount(rr, weights=ee * ee, minlength=n_l) / np.maximum(count, 1))
    d_min = np.full(n_l, np.inf)
    d_max = np.full(n_l, -np.inf)
    np.minimum.at(d_min, rr, dd)
    np.maximum.at(d_max, rr, dd)
    n, sd, sdd, _, _ = _moments(rr, dd, ee, n_l)
    var_d = np.maximum(sdd / np.maximum(n, 1) - (sd / np.maximum(n, 1)) ** 2, 1e-12)
    sigma_t = rms / np.sqrt(np.maximum(n, 1) * var_d)
    hi, ti = acc.cell(lines[:, 0], lines[:, 1])
    # Peak strength: the strongest smoothed cell within 3 bins of the laser's line (a laser seen over a short
    # distance span leaves a ridge, not a point, and the refined line need not sit on its top).
    smooth = cv2.dilate(_smoothed(acc.votes), np.ones((7, 7), np.uint8))
    peak = smooth[hi, ti]
    flags = _flags(count, rms, peak, d_max - d_min, hi, ti)
    inclination = np.arctan(lines[:, 1])
    diagnostics: dict = {
        "method": "hough",
        "num_points": int(len(z)),
        "num_frames": int(num_frames),
        "inlier_fraction": float(inl.mean()),
        "noise_sigma_mm": float(fit.sigma[0] * 1000),
        "accumulator_shape": list(acc.votes.shape),
        "per_laser": {
            "points": [int(v) for v in count],
            "residual_rms_mm": [float(v * 1000) for v in rms],
            "peak_strength": [float(v) for v in peak],
            "distance_span_m": [[float(a), float(b)] for a, b in zip(d_min, d_max)],
            "inclination_sigma_mrad": [float(v * 1000 * math.cos(i) ** 2) for v, i in zip(sigma_t, inclination)],
            "flags": flags,
        },
        "warnings": [],
    }
    offset = np.zeros(n_l)
    horizontal = np.zeros(n_l)
    steps = 2048
    if cfg.estimate_azimuth:
        azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
        grid = estimate_shot_grid(azimuth[inl], 1.0 / d[inl], row[inl], n_l, frame[inl])
        if grid is None:
            diagnostics["warnings"].append(
                "no regular shot grid explains the azimuths (motion-compensated or resampled cloud?): "
                "azimuth_steps=2048 and zero offsets are placeholders"
            )
        else:
            steps, offset, horizontal = grid.steps, grid.offset, grid.horizontal_offset
            diagnostics["azimuth_steps_score"] = grid.steps_score
            diagnostics["per_laser"]["grid_score"] = [float(v) for v in grid.score]
    return LaserIntrinsics(
        inclination=inclination,
        height=lines[:, 0].copy(),
        azimuth_offset=offset,
        azimuth_steps=steps,
        diagnostics=diagnostics,
        horizontal_offset=horizontal,
    )


def _flags(count, rms, peak, span, hi, ti) -> list[list[str]]:
    """Per-laser low-confidence notes: weak peak, few points, merged peaks, short distance span."""
    med_count, med_rms, med_peak = np.median(count), np.median(rms), np.median(peak)
    flags: list[list[str]] = []
    for i in range(len(count)):
        f = []
        if peak[i] < 0.25 * med_peak:
            f.append("weak-peak")
        if count[i] < 0.25 * med_count:
            f.append("few-points")
        shared = np.count_nonzero((np.abs(hi - hi[i]) <= 1) & (np.abs(ti - ti[i]) <= 1)) > 1
        if shared or rms[i] > 3.0 * med_rms + 1e-4:
            f.append("merged")
        if span[i] < 1.0:
            f.append("short-span")
        flags.append(f)
    return flags
