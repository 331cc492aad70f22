"""A per-block height prior for lasers whose own (height, slope) fit is ill-conditioned.

A laser that sees only a road ring sees it over a short span of distance
d: its free fit z = h + d t pins h and t only along the correlated
direction dh = -d dt, so its height (and with it its inclination) can be
off by a millimetre. The lasers of one emitter block, though, sit on a
smooth curve in (tan inclination, height): an emitter at radial distance
R from the spin axis fires along z = z_e + (d - R) tan(theta), so
h = z_e - R tan(theta), linear per block (KITTI's HDL-64E shows a slight
curvature besides, 0.5 mm across a block, hence a quadratic). The curve,
fitted robustly on the block's well-conditioned lasers, predicts each
ill-conditioned laser's height; the prediction and the free fit combine
by inverse-variance weighting, and the slope is refitted with the height
fixed there. A block whose curve explains under 90% of the variance of
its heights (a spread of random heights) gets no prior.
Heights in metres, slopes as tan(inclination), sensor frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BLOCK_JUMP = 0.02
"""Height step (m) between lasers adjacent in inclination that separates two emitter blocks."""
MIN_FITTED = 8
"""Fewest well-conditioned lasers a block needs for its curve (quadratic in tan inclination)."""
MIN_EXPLAINED = 0.9
"""Least share of the variance of a block's fitted heights its curve must explain to serve as a prior."""
WELL_CONDITIONED = 3.0
"""A laser is well-conditioned when its height's standard error is at most this many times the median laser's."""


@dataclass
class HeightPrior:
    """Heights (m) and slopes after the prior, the prior's weight per laser (0: none) and the blocks' curves."""

    height: np.ndarray
    slope: np.ndarray
    weight: np.ndarray
    height_sigma: np.ndarray
    """Standard error (m) of each laser's free least-squares height."""
    blocks: list[dict] = field(default_factory=list)


def apply_height_prior(
    height: np.ndarray, slope: np.ndarray, n: np.ndarray, sd: np.ndarray, sdd: np.ndarray, sdz: np.ndarray, rms: np.ndarray
) -> HeightPrior:
    """Shrink ill-conditioned lasers' free heights toward their block's curve.

    ``height``, ``slope``: the free least-squares lines; ``n``, ``sd``,
    ``sdd``, ``sdz``: per-laser sums of 1, d, d^2, d z over its inlier points
    (m); ``rms``: its residual RMS (m).
    """
    n_l = len(height)
    det = n * sdd - sd * sd
    sigma_h = np.where(det > 0, rms * np.sqrt(sdd / np.where(det > 0, det, 1.0)), np.inf)
    out = HeightPrior(height.copy(), slope.copy(), np.zeros(n_l), sigma_h)
    finite = np.isfinite(sigma_h)
    if finite.sum() < MIN_FITTED:
        return out
    well = finite & (sigma_h <= WELL_CONDITIONED * float(np.median(sigma_h[finite])))
    order = np.argsort(-slope, kind="stable")
    cuts = np.flatnonzero(np.abs(np.diff(height[order])) > BLOCK_JUMP) + 1
    for block in np.split(order, cuts):
        fitted = block[well[block]]
        if len(fitted) < MIN_FITTED:
            continue
        curve = _robust_quadratic(slope[fitted], height[fitted])
        if curve is None:
            continue
        coef, kept, s2, cov = curve
        explained = 1.0 - s2 / max(float(np.var(height[fitted], ddof=1)), 1e-12)
        out.blocks.append(
            {
                "lasers": [int(block.min()), int(block.max())],
                "fitted": int(kept),
                "rms_mm": float(np.sqrt(s2) * 1000),
                "explained": float(explained),
                "used": bool(explained >= MIN_EXPLAINED),
                "coefficients": [float(c) for c in coef],
            }
        )
        ill = block[~well[block] & finite[block] & (sdd[block] > 0)]
        if explained < MIN_EXPLAINED or len(ill) == 0:
            continue  # heights scattered about no curve (or nothing to help): no prior
        x = np.vander(slope[ill], 3, increasing=True)
        predicted = x @ coef
        prior_var = s2 + np.einsum("ij,jk,ik->i", x, cov, x)
        w = sigma_h[ill] ** 2 / (sigma_h[ill] ** 2 + prior_var)
        h = (1.0 - w) * height[ill] + w * predicted
        out.height[ill] = h
        out.slope[ill] = (sdz[ill] - h * sd[ill]) / sdd[ill]
        out.weight[ill] = w
    return out


def _robust_quadratic(x: np.ndarray, y: np.ndarray):
    """y = c0 + c1 x + c2 x^2 by least squares, twice dropping points beyond 3 robust sigmas.

    Returns (coefficients, points kept, residual variance, coefficients' covariance), or None when
    too few points remain.
    """
    keep = np.ones(len(x), dtype=bool)
    for _ in range(3):
        a = np.vander(x[keep], 3, increasing=True)
        coef = np.linalg.lstsq(a, y[keep], rcond=None)[0]
        r = y - np.vander(x, 3, increasing=True) @ coef
        scale = 1.4826 * float(np.median(np.abs(r[keep])))
        new = np.abs(r) <= 3.0 * scale + 1e-6
        if new.sum() < MIN_FITTED or np.array_equal(new, keep):
            break
        keep = new
    a = np.vander(x[keep], 3, increasing=True)
    coef = np.linalg.lstsq(a, y[keep], rcond=None)[0]
    r = y[keep] - a @ coef
    dof = int(keep.sum()) - 3
    if dof < 1:
        return None
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.pinv(a.T @ a)
    return coef, int(keep.sum()), s2, cov
