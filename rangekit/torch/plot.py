"""The loss curve of a training run as a PNG (OpenCV drawing; no matplotlib)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import OutputError

CURVES = {"total": (0, 0, 0), "class": (200, 80, 0), "top": (0, 150, 0), "left": (0, 160, 200), "box": (0, 0, 220)}
"""Loss name -> BGR colour."""


def loss_curve_image(history: Sequence[dict[str, float]], size: tuple[int, int] = (900, 520)) -> np.ndarray:
    """(H, W, 3) uint8 BGR picture: each loss per step on a log10 axis, with a legend and axis labels."""
    width, height = size
    left, right, top, bottom = 70, 20, 20, 50
    image = np.full((height, width, 3), 255, np.uint8)
    steps = np.array([h["step"] for h in history], dtype=np.float64)
    values = {name: np.log10(np.maximum([h[name] for h in history], 1e-6)) for name in CURVES}
    low = np.floor(min(v.min() for v in values.values()))
    high = np.ceil(max(v.max() for v in values.values()))
    high = max(high, low + 1)
    span = max(steps.max(), 1.0) if len(steps) else 1.0

    def to_pixel(step: np.ndarray, value: np.ndarray) -> np.ndarray:
        x = left + step / span * (width - left - right)
        y = top + (high - value) / (high - low) * (height - top - bottom)
        return np.stack([x, y], axis=1).round().astype(np.int32)

    cv2.rectangle(image, (left, top), (width - right, height - bottom), (120, 120, 120), 1)
    for decade in np.arange(low, high + 1):
        y = int(to_pixel(np.zeros(1), np.array([decade]))[0, 1])
        cv2.line(image, (left, y), (width - right, y), (225, 225, 225), 1)
        cv2.putText(image, f"1e{int(decade)}", (8, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    for name, colour in CURVES.items():
        cv2.polylines(image, [to_pixel(steps, values[name])], False, colour, 2 if name == "total" else 1, cv2.LINE_AA)
    for k, (name, colour) in enumerate(CURVES.items()):
        cv2.putText(image, name, (width - right - 80, top + 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    cv2.putText(image, f"step (0 .. {int(span)})", (width // 2 - 60, height - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(image, "loss (log scale)", (left + 8, top + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (60, 60, 60), 1, cv2.LINE_AA)
    return image


def save_loss_curve(history: Sequence[dict[str, float]], path: Path) -> None:
    """Write :func:`loss_curve_image` of ``history`` to ``path`` (PNG)."""
    if not cv2.imwrite(str(path), loss_curve_image(history)):
        raise OutputError("could not write the loss curve picture", path)
