"""Laser intrinsics from bare point clouds by Hough voting in (height, inclination) space.

A return at horizontal distance d from laser l satisfies
z = h_l + d tan(theta_l) (sensor frame, metres, radians), so each point
(d, z) is a line h = z - d t in the plane of (height h, slope t = tan theta):
every point votes along its line in a bounded, discretised accumulator,
and the lasers are where the lines meet. Per frame, the estimate

1. votes with an even subsample of the frame's points,
2. extracts lasers greedily: the strongest peaks are refined on the points
   near their line and, when enough points follow, accepted; their votes
   are removed so that the peaks they hid come out (:func:`_extract`),
3. refines the lines by k-lines (:mod:`rangekit.klines`), first on the
   voting points comparing each with every line, then on all points,
4. seeds the lasers that left no peak (road rings) from the found lasers'
   height curve (:mod:`rangekit.calibration.seeding`), then takes a second
   look at the points still unexplained.

Several frames then refine together; the lasers the data support are kept
(all, or the ``num_lasers`` best), the heights of ill-conditioned lasers
shrink toward their emitter block's curve (:mod:`rangekit.height_prior`)
and the shot grid is fitted (:mod:`rangekit.shot_grid`). Nothing depends on the order the points are
stored in: each frame is put in a canonical (lexicographic) order first, so
a shuffled cloud gives the same bytes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import ConfigError, EstimationError, InputError
from ..point_checks import GARBAGE_FRACTION, MAX_RANGE_M, MIN_MAGNITUDE_M, beyond_max_range, implausible_fraction
from .height_prior import HeightPrior, apply_height_prior
from .klines import KLines, centred_moments, moments
from .seeding import height_curve, seed_lasers
from ..sensor import LaserIntrinsics
from .shot_grid import estimate_shot_grid


_SEED_ROUNDS = 3
"""Rounds of seeding lasers from the height curve (each after the refinement of the last round's seeds)."""
_SEED_ITERATIONS = 3
"""k-lines passes after each round of seeds (the lasers already found need only polishing)."""
_JOINT_POINTS = 400_000
"""Points (an even subsample) that several frames refine on together, and that fit the shot grid."""


@dataclass
class HoughConfig:
    """Options of the Hough intrinsics estimator (metres, radians).

    ``height_range`` bounds the laser heights searched and ``height_step``
    / ``tan_step`` are the accumulator's bins (height in m, slope in
    tan(inclination)); ``min_distance`` drops returns nearer than this
    (horizontal, m: the ego vehicle); ``vote_points`` caps how many points
    vote (an even subsample of the canonical order); ``max_lasers`` caps
    the count; ``min_points`` is the fewest points an estimate (and each
    frame) needs, ``min_laser_points`` the least support a laser needs and
    ``support_fraction`` the least relative to the median laser's;
    ``iterations`` is the number of k-lines passes per stage;
    ``estimate_azimuth=False`` skips the shot grid (placeholders 2048 and
    zero offsets); ``height_prior=False`` keeps every laser's free
    least-squares height (no shrinkage toward its block's curve, see
    :mod:`rangekit.height_prior`).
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
    height_prior: bool = True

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
    Points farther than :data:`~rangekit.point_checks.MAX_RANGE_M` (1000 m)
    are outliers: left out, counted in ``diagnostics["points_beyond_max_range"]``
    and a warning. Raises :class:`~rangekit.errors.EstimationError` when the
    points cannot support the estimate and :class:`~rangekit.errors.InputError`
    on malformed arrays (non-finite values, or numbers that are not coordinates
    in metres). See :func:`hough_estimate` for the accumulator too.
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
    gathered, far_points = _gather(clouds)
    frames = [_prepare(xyz, cfg) for xyz in gathered]
    xyz, d, frame = _stack(frames)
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
    notes = []
    if len(found) == 1 and len(frames) > 1:  # the other frames are too small to vote: this one alone estimates
        small = [i for i, f in enumerate(frames) if len(f[1]) < cfg.min_points]
        notes.append(
            f"{'cloud' if len(small) == 1 else 'clouds'} {', '.join(map(str, small))} of {len(frames)}: fewer than "
            f"the {cfg.min_points} points a frame needs (at least min_distance from the spin axis); left out"
        )
        frames = [f for f in frames if len(f[1]) >= cfg.min_points]
        xyz, d, frame = _stack(frames)
        z = xyz[:, 2]
    seeded = np.concatenate([f[3] for f in found])
    if len(found) == 1:
        lines, acc, fit, _ = found[0]
    else:
        stride = max(1, int(math.ceil(len(d) / cfg.vote_points)))
        acc = accumulate(d[::stride], z[::stride], cfg)
        # Refine on an even subsample of all frames, then polish on every point.
        stride = max(1, int(math.ceil(len(d) / _JOINT_POINTS)))
        sub = KLines(d[::stride], z[::stride], cfg)
        sub.curve = next((f[2].curve for f in found if f[2].curve is not None), None)
        lines = sub.run(np.vstack([f[0] for f in found]), first=False)
        fit = KLines(d, z, cfg)
        fit.sigma, fit.curve = sub.sigma, sub.curve
        lines = fit.run(lines, first=False, iterations=2)
    lines = _choose(fit, lines, num_lasers, cfg)
    acc.peaks = np.column_stack(acc.cell(lines[:, 0], lines[:, 1]))
    intrinsics = _finish(xyz, d, z, frame, lines, acc, fit, len(frames), cfg, seeded)
    if far_points:
        intrinsics.diagnostics["points_beyond_max_range"] = far_points
        notes.append(
            f"{far_points} {'point lies' if far_points == 1 else 'points lie'} beyond {MAX_RANGE_M:g} m "
            "(farther than a LiDAR measures): left out"
        )
    intrinsics.diagnostics["warnings"].extend(notes)
    return HoughResult(intrinsics, acc)


def _stack(frames: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frames' xyz and distances end to end, with each point's frame index."""
    xyz = np.concatenate([f[0] for f in frames])
    d = np.concatenate([f[1] for f in frames])
    frame = np.concatenate([np.full(len(f[1]), i, dtype=np.int64) for i, f in enumerate(frames)])
    return xyz, d, frame


def _frame_lines(z: np.ndarray, d: np.ndarray, cfg: HoughConfig) -> tuple[np.ndarray, HoughAccumulator, "KLines", np.ndarray]:
    """One frame's lasers: greedy Hough extraction on a subsample, refined on all its points.

    Also returns the slopes of the lasers seeded from the height curve (:mod:`rangekit.calibration.seeding`)
    that no Hough line had proposed.
    """
    stride = max(1, int(math.ceil(len(d) / cfg.vote_points)))
    acc = accumulate(d[::stride], z[::stride], cfg)
    lines, _ = _extract(d[::stride], z[::stride], acc, cfg)
    lines = KLines(d[::stride], z[::stride], cfg, exhaustive=True).run(lines)
    fit = KLines(d, z, cfg)
    lines = fit.run(lines, first=False)
    # Lasers that see only a road ring leave no peak: seed them from the found lasers' height curve
    # (before the second look, which would otherwise draw ghost lines through their rings).
    curve = height_curve(d, lines, fit)
    proposed = lines[:, 1].copy()
    seeded = []
    for _ in range(_SEED_ROUNDS if curve is not None else 0):
        seeds = seed_lasers(d, z, fit, curve, cfg)
        if not len(seeds):
            break
        fit.curve = curve
        seeded.extend(t for t in seeds[:, 1] if np.min(np.abs(proposed - t)) > 2 * cfg.tan_step)
        lines = fit.run(np.vstack([lines, seeds]), first=False, iterations=_SEED_ITERATIONS)
    # A second look at the points no line explains: two lasers too close for one accumulator peak.
    missed = ~fit.inlier
    if missed.sum() >= max(cfg.min_laser_points, 0.25 * float(np.median(fit.support)), 100):
        second = accumulate(d[missed], z[missed], cfg)
        try:
            extra, _ = _extract(d[missed], z[missed], second, cfg)
        except EstimationError:
            extra = np.zeros((0, 2))
        if len(extra):
            lines = fit.run(np.vstack([lines, extra]), first=False)
    return lines, acc, fit, np.array(seeded)


def _prepare(xyz: np.ndarray, cfg: HoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """One frame in canonical (lexicographic) order, without the returns nearer than ``min_distance``."""
    xyz = xyz[_canonical_order(xyz)]
    d = np.hypot(xyz[:, 0], xyz[:, 1])
    near = d >= cfg.min_distance
    return xyz[near], d[near]


def _canonical_order(xyz: np.ndarray) -> np.ndarray:
    """Indices that sort the points by x, then y, then z, stably: ``np.lexsort((z, y, x))``.

    One stable sort of x + iy (numpy orders complex numbers by real part, then imaginary part), then the
    few runs of equal (x, y) by z.
    """
    xy = np.empty(len(xyz), dtype=np.complex128)
    xy.real, xy.imag = xyz[:, 0], xyz[:, 1]
    order = np.argsort(xy, kind="stable")
    ordered = xy[order]
    same = ordered[1:] == ordered[:-1]
    if same.any():
        run = np.cumsum(np.r_[True, ~same])
        tied = np.flatnonzero(np.r_[same, False] | np.r_[False, same])
        order[tied] = order[tied][np.lexsort((xyz[order[tied], 2], run[tied]))]
    return order


# --------------------------------------------------------------------- input
def _gather(clouds) -> tuple[list[np.ndarray], int]:
    """The xyz (float64) of one or several (N, >=3) clouds, rejecting malformed ones.

    Points beyond ``MAX_RANGE_M`` (1000 m) are outliers: left out, and their
    count returned. A cloud in which more than ``GARBAGE_FRACTION`` of the
    points hold implausible values (:func:`~rangekit.point_checks.implausible_fraction`)
    is refused: its numbers are not coordinates in metres.
    """
    if isinstance(clouds, np.ndarray) or not isinstance(clouds, (list, tuple)):
        clouds = [clouds]
    if not clouds:
        raise InputError("no point clouds given")
    parts = []
    far_points = 0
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
        share = implausible_fraction(xyz)
        if share > GARBAGE_FRACTION:
            raise InputError(
                where + f"{share:.0%} of the {len(xyz)} points hold values no scan in metres has (beyond "
                f"{MAX_RANGE_M:g} m, or nonzero below {MIN_MAGNITUDE_M:g} m): these are not LiDAR coordinates "
                "(bytes of another kind read as float32?)",
                record=i,
            )
        far = beyond_max_range(xyz)
        if far.any():
            far_points += int(far.sum())
            xyz = xyz[~far]
        parts.append(xyz)
    return parts, far_points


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


_FLAT_VOTES = 1_500_000
"""Votes (points x height bins) up to which :func:`_vote` counts them all at once, beyond it row by row."""


def _vote(acc: HoughAccumulator, d: np.ndarray, z: np.ndarray, weight: float, tan_step: float) -> None:
    """Add ``weight`` to the accumulator along the line h = z - d t of every point, one cell per height bin.

    A few points (the votes removed in a round of extraction) are counted at once over the slope bins they
    reach; many are counted height bin by height bin (each row's counts stay in cache, and no points x
    heights array is made).
    """
    n_h, n_t = acc.votes.shape
    offset = (acc.tans[0] - 0.5 * tan_step) / tan_step
    scale = 1.0 / (d * tan_step)
    start = z * scale - offset
    count = _counts_at_once if len(d) * n_h <= _FLAT_VOTES else _counts_by_row
    counts, first = count(start, scale, acc.heights, n_t)
    inside = slice(max(0, -first), min(counts.shape[1], n_t - first))  # the spill bins -1 and n_t stay out
    acc.votes[:, max(first, 0) : min(first + counts.shape[1], n_t)] += (weight * counts[:, inside]).astype(np.float32)


def _counts_at_once(start: np.ndarray, scale: np.ndarray, heights: np.ndarray, n_t: int) -> tuple[np.ndarray, int]:
    """Per height bin (m) and slope bin, how many points' lines cross it, over the slope bins the points
    reach (from the returned first one on; -1 and n_t are the spill bins beyond the slope range).

    A point's slope bin at height h is floor(start - scale h), clipped to -1..n_t (``start`` and
    ``scale`` per point, in slope bins).
    """
    t_bin = start[:, None] - scale[:, None] * heights[None, :]
    t_bin = np.clip(np.floor(t_bin, out=t_bin), -1, n_t, out=t_bin).astype(np.intp)
    if not t_bin.size:
        return np.zeros((len(heights), 0), dtype=np.int64), 0
    first = int(t_bin.min())
    width = int(t_bin.max()) - first + 1
    cell = t_bin + (np.arange(len(heights), dtype=np.intp) * width - first)[None, :]
    return np.bincount(cell.reshape(-1), minlength=len(heights) * width).reshape(len(heights), width), first


def _counts_by_row(start: np.ndarray, scale: np.ndarray, heights: np.ndarray, n_t: int) -> tuple[np.ndarray, int]:
    """:func:`_counts_at_once` over every slope bin (from the spill bin -1), one height bin at a time."""
    total = np.empty((len(heights), n_t + 2), dtype=np.int64)
    t_bin = np.empty(len(start))
    cell = np.empty(len(start), dtype=np.intp)
    for row, height in enumerate(heights):
        np.subtract(start, np.multiply(scale, height, out=t_bin), out=t_bin)
        np.minimum(np.maximum(np.floor(t_bin, out=t_bin), -1, out=t_bin), n_t, out=t_bin)  # clip, without its wrapper
        np.copyto(cell, t_bin, casting="unsafe")
        cell += 1
        total[row] = np.bincount(cell, minlength=n_t + 2)
    return total, -1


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
        peaks = _peaks(smooth, max(floor, 0.5 * top))
        free = np.flatnonzero(alive)
        d_free, z_free = d[free], z[free]
        claimed = np.zeros(len(free), dtype=bool)
        ground = np.zeros(len(free), dtype=bool)
        free_points = _FreePoints(d_free, z_free, cfg)
        need = max(3, cfg.support_fraction * float(np.median(members))) if members else 3
        for hi, ti in peaks:
            line, take = _grow(free_points, claimed, acc.heights[hi], acc.tans[ti], cfg)
            if line is None or len(take) < need:
                dead[max(hi - 1, 0) : hi + 2, max(ti - 1, 0) : ti + 2] = True
                if line is None and len(take) >= max(need, cfg.min_laser_points):
                    ground[take] = True  # a ridge of road points (rings): their votes go, their lasers come from seeding
                continue
            lines.append(line)
            strengths.append(float(smooth[hi, ti]))
            members.append(len(take))
            need = max(3, cfg.support_fraction * float(np.median(members)))
            peaks_seen.append((hi, ti))
            claimed[take] = True
        gone = claimed | ground
        if gone.any():
            _vote(work, d_free[gone], z_free[gone], -1.0, cfg.tan_step)
            alive[free[gone]] = False
    acc.peaks = np.array(peaks_seen, dtype=np.int64).reshape(-1, 2)
    if not lines:
        raise EstimationError("no laser found: the Hough accumulator holds no peak that a set of points follows")
    return np.array(lines), np.array(strengths)


def _peaks(smooth: np.ndarray, threshold: float, most: int = 64) -> list[tuple[int, int]]:
    """The ``most`` strongest local maxima (height bin, slope bin) of ``smooth`` above ``threshold``, strongest first.

    A local maximum is a cell no lower than any within 2 bins (edges repeated); among equally strong ones,
    the first in row-major order comes first, and a maximum next to (within one bin of) one already taken is
    skipped (the peaks of scikit-image's ``peak_local_max`` with ``min_distance=2``).
    """
    top = cv2.dilate(smooth, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_REPLICATE)
    hi, ti = np.nonzero(smooth > threshold)
    strength = smooth[hi, ti]
    is_max = strength == top[hi, ti]
    if len(hi) == smooth.size > 1 and is_max.all():  # every cell a maximum: a flat accumulator has no peak
        return []
    hi, ti = hi[is_max], ti[is_max]
    order = np.argsort(-strength[is_max], kind="stable")
    peaks: list[tuple[int, int]] = []
    blocked: set[tuple[int, int]] = set()
    for cell in zip(hi[order].tolist(), ti[order].tolist()):
        if cell in blocked:
            continue
        peaks.append(cell)
        if len(peaks) == most:
            break
        blocked.update((cell[0] + i, cell[1] + j) for i in (-1, 0, 1) for j in (-1, 0, 1))
    return peaks


_GROW_BAND = 4.0
"""Gates (``height_step + tan_step * d``) around a peak's line within which :func:`_grow` looks for its points."""


class _FreePoints:
    """The points still free in a round of :func:`_extract`: distances ``d`` and heights ``z`` (m), each point's
    gate (m) and ``_GROW_BAND`` gates, and the least and greatest distance (``reach``, m)."""

    def __init__(self, d: np.ndarray, z: np.ndarray, cfg: HoughConfig):
        self.d, self.z = d, z
        self.gate = cfg.height_step + cfg.tan_step * d
        self.band = _GROW_BAND * self.gate
        self.reach = (float(d.min()), float(d.max())) if len(d) else (0.0, 0.0)


def _grow(free: _FreePoints, claimed: np.ndarray, h: float, t: float, cfg: HoughConfig) -> tuple[np.ndarray | None, np.ndarray]:
    """Refine line (h, t) on the ``free`` points near it (those not ``claimed``); returns the line and the
    points it claims (indices into the free points, ascending).

    Only the points within ``_GROW_BAND`` gates of the peak's line are looked at while each refined line
    stays within two gates of it over the points' distances, so that its own gate stays inside the band;
    a line that moves farther looks at every point.
    """
    d, z = free.d, free.z
    idx = np.flatnonzero(np.abs(z - h - d * t) <= free.band)
    idx = idx[~claimed[idx]]
    dn, zn, gate = d[idx], z[idx], free.gate[idx]
    take = np.abs(zn - h - dn * t) <= gate
    line = np.array([h, t])
    for _ in range(3):
        n = np.count_nonzero(take)
        if n < 3:
            return None, idx[take]
        dm, zm, var, cov = centred_moments(dn[take], zn[take])
        if var > 1e-8:
            slope = float(cov / var)
            line = np.array([zm - slope * dm, slope])
        else:
            line = np.array([zm - line[1] * dm, line[1]])
        if not cfg.height_range[0] <= line[0] <= cfg.height_range[1]:
            return None, idx[take]  # drifted off the lasers' heights: a flat surface (the ground), not a laser
        if len(idx) < len(d) and not _stays_near(line, h, t, free.reach, cfg):
            everywhere = np.flatnonzero(~claimed)
            take = np.isin(everywhere, idx[take], assume_unique=True)
            idx, dn, zn, gate = everywhere, d[everywhere], z[everywhere], free.gate[everywhere]
        e = zn - line[0] - dn * line[1]
        sigma = 1.4826 * float(np.median(np.abs(e[take])))
        take = np.abs(e) <= np.minimum(np.maximum(4.0 * sigma, 1e-3) + 0.25 * cfg.tan_step * dn, gate)
    return line, idx[take]


def _stays_near(line: np.ndarray, h: float, t: float, reach: tuple[float, float], cfg: HoughConfig) -> bool:
    """Whether ``line`` (height m, slope) lies within two gates of the line (h, t) at every distance in ``reach`` (m)."""
    return all(abs(line[0] - h + (line[1] - t) * dist) <= (_GROW_BAND - 2.0) * (cfg.height_step + cfg.tan_step * dist)
               for dist in reach)


def _choose(fit: KLines, lines: np.ndarray, num_lasers: int | None, cfg: HoughConfig) -> np.ndarray:
    """The lines the data supports as lasers: all well-supported ones, or the ``num_lasers`` best.

    Well supported: at least ``support_fraction`` of the median line's points and, below half the
    median, fitted no worse than three times the median line's RMS, or no worse in angle (residual over
    distance) than 1.5 times the median line (a line through scattered clutter gathers points spread evenly across
    its gate, not a laser's tight band).
    """
    support = fit.support
    typical = float(np.median(support))
    rr = fit.row[fit.inlier]
    e = fit.residual(lines)[fit.inlier]
    rms = np.sqrt(np.bincount(rr, weights=e * e, minlength=len(lines)) / np.maximum(support, 1))
    # Scatter in angle: a laser seeing only far walls fits loosely in height, as tightly as any in angle.
    angle = e / fit.d[fit.inlier]
    angular_rms = np.sqrt(np.bincount(rr, weights=angle * angle, minlength=len(lines)) / np.maximum(support, 1))
    # A loose fit is only suspect in a weak line: two unresolved lasers on one line fit loosely too.
    plausible = ((rms <= 3.0 * float(np.median(rms)) + 1e-4) | (support >= 0.5 * typical)
                 | (angular_rms <= 1.5 * float(np.median(angular_rms))))
    strong = (support >= max(cfg.min_laser_points, cfg.support_fraction * typical)) & plausible
    if num_lasers is None:
        chosen = lines[strong]
    else:
        if strong.sum() < num_lasers:
            weakest = np.sort(support)[::-1][num_lasers - 1] if len(support) >= num_lasers else 0
            raise EstimationError(
                f"the data supports only {int(strong.sum())} lasers, not the {num_lasers} requested "
                f"(the weakest line needed explains {int(weakest)} points against a typical {typical:.0f})"
            )
        chosen = lines[np.sort(np.argsort(-np.where(strong, support, -1), kind="stable")[:num_lasers])]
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
def _finish(xyz, d, z, frame, lines, acc: HoughAccumulator, fit: KLines, num_frames: int, cfg: HoughConfig,
            seeded: np.ndarray) -> LaserIntrinsics:
    """LaserIntrinsics with diagnostics from the final lines (sorted highest beam first).

    ``seeded``: slopes of the lasers the height curve seeded (no Hough peak proposed them).
    """
    n_l = len(lines)
    source = _prior_sources(lines, fit, seeded, cfg)
    row, inl = fit.row, fit.inlier
    prior = _height_prior(d, z, lines, fit) if cfg.height_prior else None
    if prior is not None:
        lines = np.column_stack([prior.height, prior.slope])
    e = fit.residual(lines)
    rr, dd, ee = row[inl], d[inl], e[inl]
    count = np.bincount(rr, minlength=n_l)
    rms = np.sqrt(np.bincount(rr, weights=ee * ee, minlength=n_l) / np.maximum(count, 1))
    d_min = np.full(n_l, np.inf)
    d_max = np.full(n_l, -np.inf)
    np.minimum.at(d_min, rr, dd)
    np.maximum.at(d_max, rr, dd)
    n, sd, sdd, _, _ = moments(rr, dd, ee, n_l)
    var_d = np.maximum(sdd / np.maximum(n, 1) - (sd / np.maximum(n, 1)) ** 2, 1e-12)
    sigma_t = rms / np.sqrt(np.maximum(n, 1) * var_d)
    held = np.array([src in ("seeded", "height-curve") for src in source])
    if held.any():  # height from the curve: the slope's error is its points' scatter plus the curve's, over distance
        sdd_h = np.maximum(sdd[held], 1e-12)
        sigma_t[held] = np.sqrt(rms[held] ** 2 / sdd_h + (fit.curve.sigma * sd[held] / sdd_h) ** 2)
    hi, ti = acc.cell(lines[:, 0], lines[:, 1])
    # Peak strength: the strongest smoothed cell within 3 bins of the laser's line (a laser seen over a short
    # distance span leaves a ridge, not a point, and the refined line need not sit on its top).
    smooth = cv2.dilate(_smoothed(acc.votes), np.ones((7, 7), np.uint8))
    peak = smooth[hi, ti]
    nearest = np.bincount(row, minlength=n_l)
    unexplained = 1.0 - count / np.maximum(nearest, 1)  # nearest to this laser, yet outside its noise gate
    flags = _flags(count, rms, peak, d_max - d_min, hi, ti, unexplained)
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
            "unexplained_fraction": [float(v) for v in unexplained],
            "residual_rms_mm": [float(v * 1000) for v in rms],
            "peak_strength": [float(v) for v in peak],
            "distance_span_m": [[float(a), float(b)] for a, b in zip(d_min, d_max)],
            "inclination_sigma_mrad": [float(v * 1000 * math.cos(i) ** 2) for v, i in zip(sigma_t, inclination)],
            "flags": flags,
        },
        "warnings": [],
    }
    for f, s in zip(flags, source):
        if s != "none":
            f.append(s)
    if prior is not None:
        diagnostics["height_prior_blocks"] = prior.blocks
        diagnostics["per_laser"]["height_sigma_mm"] = [float(v * 1000) for v in prior.height_sigma]
        diagnostics["per_laser"]["height_prior_weight"] = [float(v) for v in prior.weight]
        for f, w in zip(flags, prior.weight):
            if w >= 0.5:
                f.append("height-prior")
    offset = np.zeros(n_l)
    horizontal = np.zeros(n_l)
    steps = 2048
    if cfg.estimate_azimuth:
        azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
        use = np.flatnonzero(inl)[:: max(1, int(math.ceil(inl.sum() / _JOINT_POINTS)))]
        grid = estimate_shot_grid(azimuth[use], 1.0 / d[use], row[use], n_l, frame[use])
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


def _prior_sources(lines: np.ndarray, fit: KLines, seeded: np.ndarray, cfg: HoughConfig) -> list[str]:
    """Per laser, where its geometry came from besides its own points.

    "seeded": the height curve found it (no Hough peak did) and gave its height; "height-curve": its own
    height was ill-conditioned and the curve held it; "none" otherwise. (They become the lasers' flags.)
    """
    source = ["none"] * len(lines)
    if fit.curve is None:
        return source
    held = fit.held_by_curve(lines)
    for i, (is_held, t) in enumerate(zip(held, lines[:, 1])):
        if len(seeded) and np.min(np.abs(seeded - t)) <= 2 * cfg.tan_step:
            source[i] = "seeded"
        elif is_held:
            source[i] = "height-curve"
    return source


def _height_prior(d: np.ndarray, z: np.ndarray, lines: np.ndarray, fit: KLines) -> HeightPrior:
    """The lines after the per-block height prior (:mod:`rangekit.height_prior`), from each line's inlier points."""
    rr, dd, zz = fit.row[fit.inlier], d[fit.inlier], z[fit.inlier]
    n, sd, sdd, _, sdz = moments(rr, dd, zz, len(lines))
    e = zz - lines[rr, 0] - dd * lines[rr, 1]
    rms = np.sqrt(np.bincount(rr, weights=e * e, minlength=len(lines)) / np.maximum(n, 1))
    return apply_height_prior(lines[:, 0], lines[:, 1], n, sd, sdd, sdz, rms)


def _flags(count, rms, peak, span, hi, ti, unexplained) -> list[list[str]]:
    """Per-laser low-confidence notes: weak peak, few points, merged peaks, short distance span.

    "merged" marks a laser that shares an accumulator cell with another, fits its points 3x worse than
    the median laser, or leaves over 20% of the points nearest to it outside its gate (a second laser
    too close to resolve).
    """
    med_count, med_rms, med_peak = np.median(count), np.median(rms), np.median(peak)
    flags: list[list[str]] = []
    for i in range(len(count)):
        f = []
        if peak[i] < 0.25 * med_peak:
            f.append("weak-peak")
        if count[i] < 0.25 * med_count:
            f.append("few-points")
        shared = np.count_nonzero((np.abs(hi - hi[i]) <= 1) & (np.abs(ti - ti[i]) <= 1)) > 1
        if shared or rms[i] > 3.0 * med_rms + 1e-4 or unexplained[i] > 0.2:
            f.append("merged")
        if span[i] < 1.0:
            f.append("short-span")
        flags.append(f)
    return flags
