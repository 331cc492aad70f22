"""Rotated-box overlaps: bird's-eye-view and 3D IoU of (x, y, z, length, width, height, heading) boxes.

Boxes are rangekit's (:mod:`rangekit.boxes`): centre x, y, z (the box's
middle, not its bottom), extents along the box's own axes, heading = yaw of
the length axis about +z, counter-clockwise from +x, radians; metres. The
BEV overlap of two boxes is the area of the intersection of their rotated
footprints, found by clipping one footprint by the other's four edges
(Sutherland-Hodgman, vectorised over pairs); the 3D overlap multiplies it by
the overlap of the z intervals. Everything is computed in float64.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError

_CHUNK_PAIRS = 1 << 16
"""Pairs clipped at once: bounds the temporary arrays to a few tens of MB."""

_MAX_VERTICES = 8
"""A rectangle clipped by four half-planes has at most 4 + 4 vertices."""

_UNIT_CORNERS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
"""The footprint's corners in units of (length, width), counter-clockwise."""


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) IoU of the boxes' rotated footprints seen from above (z and height ignored).

    ``a`` (N, 7) and ``b`` (M, 7) boxes in the same frame. Boxes of zero
    area overlap nothing (IoU 0). A wrong shape or a non-finite value raises
    an :class:`~rangekit.errors.InputError` naming the argument and the box.
    """
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    inter = bev_intersection(a, b)
    union = (a[:, 3] * a[:, 4])[:, None] + (b[:, 3] * b[:, 4])[None, :] - inter
    return _ratio(inter, union)


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) IoU of the boxes' volumes: BEV intersection times the overlap of their z extents.

    ``a`` (N, 7) and ``b`` (M, 7) boxes in the same frame; z is the box centre.
    """
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    top = np.minimum((a[:, 2] + a[:, 5] / 2)[:, None], (b[:, 2] + b[:, 5] / 2)[None, :])
    bottom = np.maximum((a[:, 2] - a[:, 5] / 2)[:, None], (b[:, 2] - b[:, 5] / 2)[None, :])
    overlap_z = np.clip(top - bottom, 0.0, None)
    inter = bev_intersection(a, b) * overlap_z
    volume_a = a[:, 3] * a[:, 4] * a[:, 5]
    volume_b = b[:, 3] * b[:, 4] * b[:, 5]
    return _ratio(inter, volume_a[:, None] + volume_b[None, :] - inter)


def bev_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) area (m^2) of the intersection of the boxes' rotated footprints.

    Only pairs whose circumscribed circles meet are clipped; the rest are 0.
    """
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    out = np.zeros((len(a), len(b)))
    if not len(a) or not len(b):
        return out
    radius_a = np.hypot(a[:, 3], a[:, 4]) / 2
    radius_b = np.hypot(b[:, 3], b[:, 4]) / 2
    distance = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    rows, cols = np.nonzero(distance <= radius_a[:, None] + radius_b[None, :])
    for start in range(0, len(rows), _CHUNK_PAIRS):
        i, j = rows[start : start + _CHUNK_PAIRS], cols[start : start + _CHUNK_PAIRS]
        out[i, j] = _pair_intersection(a[i], b[j])
    return out


def footprints(boxes: np.ndarray) -> np.ndarray:
    """(K, 4, 2) BEV corners of (K, 7) boxes, counter-clockwise (metres, the boxes' frame)."""
    boxes = _as_boxes(boxes, "boxes")
    local = _UNIT_CORNERS[None] * boxes[:, None, 3:5]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1] + boxes[:, None, 0]
    y = s * local[..., 0] + c * local[..., 1] + boxes[:, None, 1]
    return np.stack([x, y], axis=-1)


def _pair_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) intersection areas of the footprints of box pairs a[p], b[p] (Sutherland-Hodgman).

    The clipped polygon of each pair is ``count`` vertices in fixed slots
    (x and y kept apart, so that gathers stay one-dimensional).
    """
    origin = a[:, None, 0:2]  # clip around a's centre: small coordinates, little rounding
    subject = footprints(a) - origin
    clip = footprints(b) - origin
    pairs = len(a)
    rows = np.arange(pairs)
    x = np.zeros((pairs, _MAX_VERTICES))
    y = np.zeros((pairs, _MAX_VERTICES))
    x[:, :4], y[:, :4] = subject[..., 0], subject[..., 1]
    count = np.full(pairs, 4)
    slot = np.arange(_MAX_VERTICES)
    emitted_x = np.empty((pairs, 2 * _MAX_VERTICES))
    emitted_y = np.empty((pairs, 2 * _MAX_VERTICES))
    keep = np.empty((pairs, 2 * _MAX_VERTICES), dtype=bool)
    flat_start = (rows * 2 * _MAX_VERTICES)[:, None]
    for edge in range(4):
        start, end = clip[:, edge], clip[:, (edge + 1) % 4]
        dx, dy = (end[:, 0] - start[:, 0])[:, None], (end[:, 1] - start[:, 1])[:, None]
        in_use = slot[None] < count[:, None]
        last = np.maximum(count - 1, 0)
        side = dx * (y - start[:, 1:2]) - dy * (x - start[:, 0:1])  # > 0: left of the edge, inside
        previous_side, previous_x, previous_y = (np.roll(v, 1, axis=1) for v in (side, x, y))
        previous_side[:, 0], previous_x[:, 0], previous_y[:, 0] = side[rows, last], x[rows, last], y[rows, last]
        inside = side >= 0
        crosses = in_use & (inside != (previous_side >= 0))
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(crosses, previous_side / (previous_side - side), 0.0)
        # Each input vertex emits (crossing of the edge ending at it, the vertex itself), either optional.
        emitted_x[:, 0::2] = previous_x + t * (x - previous_x)
        emitted_y[:, 0::2] = previous_y + t * (y - previous_y)
        emitted_x[:, 1::2], emitted_y[:, 1::2] = x, y
        keep[:, 0::2], keep[:, 1::2] = crosses, in_use & inside
        order = np.argsort(~keep, axis=1, kind="stable")[:, :_MAX_VERTICES] + flat_start
        x, y = emitted_x.reshape(-1)[order], emitted_y.reshape(-1)[order]
        count = np.minimum(keep.sum(axis=1), _MAX_VERTICES)
    in_use = slot[None] < count[:, None]
    following = np.where(slot[None] + 1 < count[:, None], slot[None] + 1, 0) + (rows * _MAX_VERTICES)[:, None]
    next_x, next_y = x.reshape(-1)[following], y.reshape(-1)[following]
    twice_area = np.where(in_use, x * next_y - y * next_x, 0.0).sum(axis=1)
    return np.where(count >= 3, np.abs(twice_area) / 2, 0.0)


def _ratio(inter: np.ndarray, union: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _as_boxes(boxes: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(boxes, dtype=np.float64)
    if array.ndim == 1 and array.size == 7:
        array = array[None]
    if array.ndim != 2 or array.shape[1] != 7:
        raise InputError(f"{name}: boxes must be (K, 7) x, y, z, length, width, height, heading; got shape {np.shape(boxes)}")
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        first = int(np.argmax(bad))
        raise InputError(f"{name}: {int(bad.sum())} boxes have a non-finite value (first: box {first}: {array[first].tolist()})")
    return array
