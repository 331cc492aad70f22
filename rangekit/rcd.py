"""Geometry of the range-conditioned dilation (RCD) receptive field.

Bewley et al. (CoRL 2020) scale a convolution's sampling grid by the angle
that a fixed nominal width subtends at the measured range of the centre
pixel: sigma(r, lambda) = arctan(lambda / r) radians, lambda in metres. Dividing
by the sensor's angular resolution (radians per pixel) in each image direction
turns that angle into a dilation in pixels, so a near pixel samples a wide
patch and a far pixel a narrow one (the paper's Figure 1).

Pixel coordinates here are Rerun's / OpenCV's: (u, v) = (column, row) with
pixel (r, c) covering [c, c + 1) x [r, r + 1), so its centre is (c + 0.5, r + 0.5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError


@dataclass(frozen=True)
class AngularResolution:
    """Radians per pixel along image columns (``horizontal``) and rows (``vertical``)."""

    horizontal: float
    vertical: float

    def __post_init__(self) -> None:
        for name in ("horizontal", "vertical"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"angular resolution {name} must be a positive number of radians per pixel, got {value}")


def horizontal_resolution(full_width: int) -> float:
    """Radians per column of a full 360 degree sweep ``full_width`` columns wide."""
    if full_width <= 0:
        raise ConfigError(f"full_width must be positive, got {full_width}")
    return 2.0 * math.pi / full_width


def vertical_resolution(inclination: np.ndarray) -> float:
    """Mean spacing (radians per row) of per-row beam inclinations, highest row first."""
    inc = np.asarray(inclination, dtype=np.float64).reshape(-1)
    inc = inc[np.isfinite(inc)]
    if len(inc) < 2:
        raise ConfigError("need the inclinations of at least two rows to get a vertical resolution")
    return float(abs(inc[0] - inc[-1]) / (len(inc) - 1))


def row_inclinations(inclination: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H,) median inclination (radians) of each row's valid pixels; NaN for an empty row."""
    inclination = np.asarray(inclination, dtype=np.float64)
    masked = np.where(mask, inclination, np.nan)
    out = np.full(inclination.shape[0], np.nan)
    filled = mask.any(axis=1)
    out[filled] = np.nanmedian(masked[filled], axis=1)
    return out


def vertical_resolution_from_image(inclination: np.ndarray, mask: np.ndarray) -> float:
    """Vertical resolution from an image's inclination channel: (top - bottom) / rows between.

    Uses the first and last rows that hold returns, so empty rows at the edges
    do not bias the spacing.
    """
    per_row = row_inclinations(inclination, mask)
    rows = np.flatnonzero(np.isfinite(per_row))
    if len(rows) < 2:
        raise ConfigError("the range image has returns in fewer than two rows; cannot measure its vertical resolution")
    first, last = rows[0], rows[-1]
    return float(abs(per_row[first] - per_row[last]) / (last - first))


def dilation_angle(range_m, nominal_width: float = 1.0) -> np.ndarray:
    """sigma(r, lambda) = arctan(lambda / r): radians subtended by ``nominal_width`` metres at ``range_m`` metres."""
    if not nominal_width > 0:
        raise ConfigError(f"the RCD nominal width lambda must be positive metres, got {nominal_width}")
    r = np.asarray(range_m, dtype=np.float64)
    if np.any(~(r > 0)):
        raise ConfigError("RCD dilation needs positive ranges (a pixel without a return has none)")
    return np.arctan(nominal_width / r)


def dilation_pixels(range_m, resolution: AngularResolution, nominal_width: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Dilation in pixels, (along columns, along rows), for pixels at ``range_m`` metres."""
    sigma = dilation_angle(range_m, nominal_width)
    return sigma / resolution.horizontal, sigma / resolution.vertical


def kernel_offsets(kernel_size: int = 8) -> np.ndarray:
    """Tap offsets of a ``kernel_size``-wide grid in units of the dilation, centred on 0.

    An even size has no centre tap: 8 taps sit at -3.5 ... +3.5.
    """
    if kernel_size < 1:
        raise ConfigError(f"kernel size must be at least 1, got {kernel_size}")
    return np.arange(kernel_size, dtype=np.float64) - (kernel_size - 1) / 2.0


def receptive_field(
    pixels: np.ndarray,
    range_m: np.ndarray,
    resolution: AngularResolution,
    nominal_width: float = 1.0,
    kernel_size: int = 8,
) -> np.ndarray:
    """(P, k*k, 2) tap positions (u, v) in pixels of the RCD grid around each pixel.

    ``pixels`` (P, 2) integer (row, column); ``range_m`` (P,) their ranges in
    metres. Taps are ordered row-major over the grid (v outer, u inner) and
    are not clipped or wrapped to the image.
    """
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    du, dv = dilation_pixels(np.asarray(range_m).reshape(-1), resolution, nominal_width)
    off = kernel_offsets(kernel_size)
    grid_v, grid_u = np.meshgrid(off, off, indexing="ij")
    u = pixels[:, 1, None] + 0.5 + du[:, None] * grid_u.reshape(1, -1)
    v = pixels[:, 0, None] + 0.5 + dv[:, None] * grid_v.reshape(1, -1)
    return np.stack([u, v], axis=-1)


def default_pixels(range_m: np.ndarray, mask: np.ndarray, count: int = 5) -> np.ndarray:
    """(P, 2) (row, column) of ``count`` pixels with returns, spread across the image and in range.

    Pixel k sits in the centre column of the k-th of ``count`` equal column
    strips, at the row whose range is nearest the ((k + 0.5) / count)
    quantile of all valid ranges, so the picks run from near to far and show
    the receptive field shrinking. Columns without a return are skipped, so
    fewer than ``count`` may come back.
    """
    height, width = mask.shape
    if not mask.any():
        return np.zeros((0, 2), dtype=np.int64)
    targets = np.quantile(range_m[mask], (np.arange(count) + 0.5) / count)
    chosen = []
    for k in range(count):
        col = int((k + 0.5) * width / count)
        rows = np.flatnonzero(mask[:, col])
        if len(rows):
            chosen.append((int(rows[np.argmin(np.abs(range_m[rows, col] - targets[k]))]), col))
    return np.array(chosen, dtype=np.int64).reshape(-1, 2)


def parse_pixels(text: str) -> np.ndarray:
    """Parse ``"ROW,COL;ROW,COL"`` (``;`` or spaces between pixels) into (P, 2) int64."""
    chosen = []
    for item in text.replace(";", " ").split():
        parts = item.split(",")
        try:
            if len(parts) != 2:
                raise ValueError
            chosen.append((int(parts[0]), int(parts[1])))
        except ValueError:
            raise ConfigError(f"RCD pixel {item!r} is not ROW,COL (two integers), e.g. '32,1024;40,512'") from None
    return np.array(chosen, dtype=np.int64).reshape(-1, 2)


def footprint(
    centre_xyz: np.ndarray,
    centre_uv: np.ndarray,
    azimuth: np.ndarray,
    inclination: np.ndarray,
    range_m: np.ndarray,
    taps_uv: np.ndarray,
    resolution: AngularResolution,
) -> np.ndarray:
    """(P, K, 3) 3D positions of the taps: where each sampling ray meets the sphere of the centre's range.

    ``centre_xyz`` (P, 3) the centre pixels' points (metres), ``centre_uv``
    (P, 2) their pixel centres, ``azimuth`` / ``inclination`` (P,) their
    measured angles (radians), ``range_m`` (P,), ``taps_uv`` (P, K, 2) from
    :func:`receptive_field`. A tap ``du`` columns right and ``dv`` rows down
    looks ``du * horizontal`` radians clockwise and ``dv * vertical`` radians
    lower (``rangekit.conventions``); the patch is anchored at the centre
    point, so it sits on the data in any frame (sensor or vehicle).
    """
    du = taps_uv[..., 0] - centre_uv[:, None, 0]
    dv = taps_uv[..., 1] - centre_uv[:, None, 1]
    az = azimuth[:, None] - du * resolution.horizontal
    inc = inclination[:, None] - dv * resolution.vertical

    def ray(a, i):
        return np.stack([np.cos(i) * np.cos(a), np.cos(i) * np.sin(a), np.sin(i)], axis=-1)

    centre_ray = ray(azimuth, inclination)[:, None, :]
    return centre_xyz[:, None, :] + range_m[:, None, None] * (ray(az, inc) - centre_ray)
