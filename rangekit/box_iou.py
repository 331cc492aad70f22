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
    """(P,) intersection areas of the footprints of box pairs a[p], b[p] (Sutherland-Hodgman)."""
    origin = a[:, None, 0:2]  # clip around a's centre: small coordinates, little rounding
    subject = footprints(a) - origin
    clip = footprints(b) - origin
    pairs = len(a)
    polygon = np.zeros((pairs, _MAX_VERTICES, 2))
    polygon[:, :4] = subject
    count = np.full(pairs, 4)
    slot = np.arange(_MAX_VERTICES)
    for edge in range(4):
        start, end = clip[:, edge], clip[:, (edge + 1) % 4]
        direction = end - start
        in_use = slot[None] < count[:, None]
        previous_slot = np.where(slot[None] == 0, count[:, None] - 1, slot[None] - 1)
        current = polygon
        previous = np.take_along_axis(polygon, previous_slot[..., None], axis=1)
        side_current = _cross(direction[:, None], current - start[:, None])
        side_previous = _cross(direction[:, None], previous - start[:, None])
        inside_current = side_current >= 0
        inside_previous = side_previous >= 0
        crosses = in_use & (inside_current != inside_previous)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(crosses, side_previous / (side_previous - side_current), 0.0)
        crossing = previous + t[..., None] * (current - previous)
        # Each input vertex emits (crossing of the edge ending at it, the vertex itself), either optional.
        emitted = np.stack([crossing, current], axis=2).reshape(pairs, 2 * _MAX_VERTICES, 2)
        keep = np.stack([crosses, in_use & inside_current], axis=2).reshape(pairs, 2 * _MAX_VERTICES)
        order = np.argsort(~keep, axis=1, kind="stable")[:, :_MAX_VERTICES]
        polygon = np.take_along_axis(emitted, order[..., None], axis=1)
        count = np.minimum(keep.sum(axis=1), _MAX_VERTICES)
    following = np.where(slot[None] + 1 < count[:, None], slot[None] + 1, 0)
    nxt = np.take_along_axis(polygon, following[..., None], axis=1)
    twice_area = np.where(slot[None] < count[:, None], _cross(polygon, nxt), 0.0).sum(axis=1)
    return np.where(count >= 3, np.abs(twice_area) / 2, 0.0)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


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
