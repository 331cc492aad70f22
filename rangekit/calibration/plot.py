"""A PNG of the Hough accumulator with the detected lasers marked (OpenCV, no plotting library).

x axis: inclination (degrees, rising to the right); y axis: laser height
(metres, rising upwards). Colour is the square root of the votes. Each laser is a ring
at its refined (height, inclination), numbered by row (row 0 = highest
beam); rings of low-confidence lasers are red.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from .hough import HoughAccumulator
from ..atomic import write_atomic
from ..sensor import LaserIntrinsics

_MARGIN_LEFT, _MARGIN_BOTTOM, _MARGIN_TOP, _MARGIN_RIGHT = 90, 60, 40, 20
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def render_accumulator(acc: HoughAccumulator, intrinsics: LaserIntrinsics, title: str = "") -> np.ndarray:
    """The accumulator picture as a BGR uint8 image."""
    votes = np.sqrt(np.maximum(acc.votes, 0.0))  # square root: the peaks stand out, the lines stay visible
    scale = 255.0 / max(float(votes.max()), 1e-9)
    grey = np.flipud(np.clip(votes * scale, 0, 255).astype(np.uint8))  # heights rise upwards
    incl = np.degrees(np.arctan(acc.tans))
    # Whole-pixel stretch: slope bins 1-2 pixels wide, height bins at least 2 pixels tall.
    sx = 2 if grey.shape[1] < 800 else 1
    sy = max(2, 600 // grey.shape[0])
    width, height = grey.shape[1] * sx, grey.shape[0] * sy
    plot = cv2.applyColorMap(cv2.resize(grey, (width, height), interpolation=cv2.INTER_NEAREST), cv2.COLORMAP_INFERNO)
    canvas = np.full((height + _MARGIN_TOP + _MARGIN_BOTTOM, width + _MARGIN_LEFT + _MARGIN_RIGHT, 3), 255, np.uint8)
    canvas[_MARGIN_TOP : _MARGIN_TOP + height, _MARGIN_LEFT : _MARGIN_LEFT + width] = plot

    def to_pixel(height_m: float, tan: float) -> tuple[int, int]:
        tx = (tan - acc.tans[0]) / (acc.tans[1] - acc.tans[0])
        hy = (height_m - acc.heights[0]) / (acc.heights[1] - acc.heights[0])
        return int(round(_MARGIN_LEFT + (tx + 0.5) * sx)), int(round(_MARGIN_TOP + height - (hy + 0.5) * sy))

    _axes(canvas, acc, incl, to_pixel, width, height)
    flags = intrinsics.diagnostics.get("per_laser", {}).get("flags", [[]] * intrinsics.num_lasers)
    for row, (h, inc) in enumerate(zip(intrinsics.height, intrinsics.inclination)):
        x, y = to_pixel(h, math.tan(inc))
        colour = (60, 60, 255) if flags[row] else (255, 255, 0)
        cv2.circle(canvas, (x, y), 5, colour, 1, cv2.LINE_8)
        if row % 8 == 0 or flags[row]:
            cv2.putText(canvas, str(row), (x - 6, y - 9), _FONT, 0.4, colour, 1, cv2.LINE_AA)
    cv2.putText(canvas, title, (_MARGIN_LEFT, 25), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def _axes(canvas, acc: HoughAccumulator, incl: np.ndarray, to_pixel, width: int, height: int) -> None:
    black = (0, 0, 0)
    x0, y0 = _MARGIN_LEFT, _MARGIN_TOP + height
    cv2.rectangle(canvas, (x0 - 1, _MARGIN_TOP - 1), (x0 + width, y0), black, 1)
    step = _nice_step(incl[-1] - incl[0], 10)
    for deg in np.arange(math.ceil(incl[0] / step) * step, incl[-1], step):
        x, _ = to_pixel(acc.heights[0], math.tan(math.radians(deg)))
        cv2.line(canvas, (x, y0), (x, y0 + 5), black, 1)
        cv2.putText(canvas, f"{deg:g}", (x - 12, y0 + 20), _FONT, 0.4, black, 1, cv2.LINE_AA)
    cv2.putText(canvas, "inclination [deg]", (x0 + width // 2 - 60, y0 + 45), _FONT, 0.5, black, 1, cv2.LINE_AA)
    hstep = _nice_step(acc.heights[-1] - acc.heights[0], 8)
    for h in np.arange(math.ceil(acc.heights[0] / hstep) * hstep, acc.heights[-1], hstep):
        _, y = to_pixel(h, acc.tans[0])
        cv2.line(canvas, (x0 - 5, y), (x0, y), black, 1)
        cv2.putText(canvas, f"{h:+.2f}", (x0 - 55, y + 4), _FONT, 0.4, black, 1, cv2.LINE_AA)
    cv2.putText(canvas, "height [m]", (5, _MARGIN_TOP - 10), _FONT, 0.45, black, 1, cv2.LINE_AA)


def _nice_step(span: float, ticks: int) -> float:
    raw = span / ticks
    magnitude = 10 ** math.floor(math.log10(raw))
    for mult in (1, 2, 5, 10):
        if mult * magnitude >= raw:
            return mult * magnitude
    return 10 * magnitude


def write_accumulator_png(path: str | Path, acc: HoughAccumulator, intrinsics: LaserIntrinsics, title: str = "") -> Path:
    """Render the accumulator with the lasers marked and write it (atomically) as a PNG."""
    ok, data = cv2.imencode(".png", render_accumulator(acc, intrinsics, title), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise RuntimeError("OpenCV could not encode the accumulator PNG")
    path = Path(path)
    write_atomic(path, data.tobytes(), make_parents=True)
    return path
