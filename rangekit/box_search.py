"""Which box holds each pixel's (or point's) point: the box-in-pixel search behind the instance targets.

Same answers as :func:`rangekit.boxes.points_in_boxes` (a point on a face
counts as inside, overlaps go to the lower box index), found by visiting
only the columns a box's azimuth span can reach.
"""
from __future__ import annotations

import math

import numpy as np

from .conventions import CHANNEL_INDEX, TWO_PI, wrap_angle


def pixel_owners(image: np.ndarray, mask: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(H, W) int32 index of the box containing each valid pixel's point, -1 for none.

    ``image`` (8, H, W) channels, ``mask`` (H, W), ``params`` (M, 7). Same
    test as :func:`rangekit.boxes.points_in_boxes` on the pixels' x, y, z,
    but each box only visits the columns whose points' azimuths (atan2(y, x)
    of the x, y channels, whatever frame they are in) can fall in the box's
    azimuth span: O(pixels in those columns), not O(pixels x boxes).
    """
    height, width = mask.shape
    owner = np.full((height, width), -1, dtype=np.int32)
    if len(params) == 0 or not mask.any():
        return owner
    xyz = image[CHANNEL_INDEX["x"] : CHANNEL_INDEX["z"] + 1]
    visits = _box_columns(*_column_arcs(xyz, mask), *_box_spans(params))
    for m in range(len(params) - 1, -1, -1):  # reverse so the lowest index wins
        cols = _as_columns(visits[m])
        if cols is None:
            continue
        sub = xyz[:, :, cols]
        rows, at = np.nonzero(mask[:, cols] & _near(sub, params[m]))
        if rows.size == 0:
            continue
        inside = _inside(sub[:, rows, at], params[m])
        columns = np.arange(width)[cols][at[inside]]
        owner[rows[inside], columns] = m
    return owner


def _box_columns(middle: np.ndarray, half: np.ndarray, span_middle: np.ndarray, span_half: np.ndarray) -> list[np.ndarray]:
    """Per box, the ascending columns whose arc of point azimuths meets the box's azimuth span.

    The test is |wrap(middle - span_middle)| <= half + span_half (radians, as
    ``_column_arcs`` and ``_box_spans`` give them), evaluated only on the
    columns a binary search over the sorted arc middles finds within reach:
    O(boxes x log columns + candidates), not O(boxes x columns).
    """
    valid = np.flatnonzero(half > -np.inf)
    if valid.size == 0:
        return [valid] * len(span_middle)
    wrapped = wrap_angle(middle[valid])  # in [-pi, pi): a span's window wraps at most once each way
    order = np.argsort(wrapped, kind="stable")
    ordered, columns = wrapped[order], valid[order]
    reach = float(half[valid].max())
    visits = []
    for m, (centre, width) in enumerate(zip(wrap_angle(span_middle), span_half)):
        if width + reach + _SEARCH_SLACK >= math.pi:  # the window would meet itself across the wrap
            candidates = valid
        else:
            margin = width + reach + _SEARCH_SLACK
            candidates = np.sort(_in_window(columns, ordered, centre - margin, centre + margin))
        hit = np.abs(wrap_angle(middle[candidates] - span_middle[m])) <= half[candidates] + span_half[m]
        visits.append(candidates[hit])
    return visits


def _in_window(items: np.ndarray, ordered: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The ``items`` whose angle in ``ordered`` (ascending, radians, aligned with ``items``) lies in [lo, hi]
    or in that window shifted a full turn either way (a window that crosses +-pi)."""
    return np.concatenate([
        items[np.searchsorted(ordered, lo + shift) : np.searchsorted(ordered, hi + shift, side="right")]
        for shift in (-TWO_PI, 0.0, TWO_PI)
    ])


_SEARCH_SLACK = 1e-9
"""Radians added to a box's search window: wrapping the middles first may round them by ~1e-16."""


def _near(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """A cheap float32 superset of ``_inside``: within the box's height band and bounding square (+1 mm)."""
    cx, cy, cz, length, width, height, _ = (float(v) for v in box)
    reach = np.float32(math.hypot(length, width) / 2 + 1e-3)
    return (
        (np.abs(xyz[2] - np.float32(cz)) <= np.float32(height / 2 + 1e-3))
        & (np.abs(xyz[0] - np.float32(cx)) <= reach)
        & (np.abs(xyz[1] - np.float32(cy)) <= reach)
    )


def _inside(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Whether points (3, ...) lie in one box, faces included: ``points_in_boxes``'s test, float64."""
    cx, cy, cz, length, width, height, heading = (float(v) for v in box)
    dx = xyz[0].astype(np.float64) - cx
    dy = xyz[1].astype(np.float64) - cy
    c, s = math.cos(heading), math.sin(heading)
    return (
        (np.abs(xyz[2].astype(np.float64) - cz) <= height / 2.0)
        & (np.abs(c * dx + s * dy) <= length / 2.0)
        & (np.abs(-s * dx + c * dy) <= width / 2.0)
    )


_ARC_MARGIN = 1e-5
"""Radians added to every azimuth arc: covers float32 atan2 rounding."""


def _column_arcs(xyz: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(middle, half-width) of the arc of azimuths the valid points of each column cover (radians).

    Empty columns get half-width -inf, so no box ever visits them.
    """
    azimuth = np.arctan2(xyz[1], xyz[0])
    valid = mask.any(axis=0)
    # Reference: the column's first valid point; offsets from it wrap into [-pi, pi].
    ref = azimuth[np.argmax(mask, axis=0), np.arange(mask.shape[1])]
    offset = azimuth - ref[None, :]
    np.subtract(offset, np.float32(TWO_PI), out=offset, where=offset > np.float32(math.pi))
    np.add(offset, np.float32(TWO_PI), out=offset, where=offset < np.float32(-math.pi))
    offset[~mask] = 0.0  # the reference's own offset is 0, so a zero never widens an arc
    low = offset.min(axis=0).astype(np.float64)
    high = offset.max(axis=0).astype(np.float64)
    middle = ref.astype(np.float64) + (low + high) / 2
    half = np.where(valid, (high - low) / 2, -np.inf)
    return middle, half


_FEW_BOXES = 8
"""Up to this many boxes, point_owners scans all points per box instead of sorting them by azimuth."""


def point_owners(xyz: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(K,) int32 box index of each of the points ``xyz`` (3, K), -1 for none; ``points_in_boxes``'s result.

    For sparse sets (extra layers). With many boxes the points are sorted by
    azimuth once and each box tests only those within its azimuth span; with
    a few, each box prefilters all points by its bounding square.
    """
    owner = np.full(xyz.shape[1], -1, dtype=np.int32)
    if len(params) == 0 or xyz.shape[1] == 0:
        return owner
    if len(params) <= _FEW_BOXES:
        for m in range(len(params) - 1, -1, -1):
            near = np.flatnonzero(_near(xyz, params[m]))
            owner[near[_inside(xyz[:, near], params[m])]] = m
        return owner
    azimuth = np.arctan2(xyz[1], xyz[0]).astype(np.float64)
    order = np.argsort(azimuth, kind="stable")
    ordered = azimuth[order]
    span_middle, span_half = _box_spans(params)
    for m in range(len(params) - 1, -1, -1):  # reverse so the lowest index wins
        if span_half[m] >= math.pi:
            candidates = order
        else:
            candidates = _in_window(order, ordered, span_middle[m] - span_half[m], span_middle[m] + span_half[m])
        inside = _inside(xyz[:, candidates], params[m])
        owner[candidates[inside]] = m
    return owner


def _box_spans(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(middle, half-width) of the azimuths (radians) each box covers, plus ``_ARC_MARGIN``.

    A box whose footprint holds the z axis covers every azimuth: half-width 4 (> pi).
    """
    params = np.asarray(params, dtype=np.float64)
    cx, cy, length, width, heading = params[:, 0], params[:, 1], params[:, 3], params[:, 4], params[:, 6]
    c, s = np.cos(heading), np.sin(heading)
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
    along, across = signs[None, :, 0] * (length / 2)[:, None], signs[None, :, 1] * (width / 2)[:, None]
    x = cx[:, None] + c[:, None] * along - s[:, None] * across
    y = cy[:, None] + s[:, None] * along + c[:, None] * across
    centre = np.arctan2(cy, cx)
    delta = wrap_angle(np.arctan2(y, x) - centre[:, None])
    middle = centre + (delta.max(axis=1) + delta.min(axis=1)) / 2
    half = (delta.max(axis=1) - delta.min(axis=1)) / 2 + _ARC_MARGIN
    holds_axis = (np.abs(-c * cx - s * cy) <= length / 2) & (np.abs(s * cx - c * cy) <= width / 2)
    return middle, np.where(holds_axis, 4.0, half)


def _as_columns(cols: np.ndarray) -> slice | np.ndarray | None:
    """A slice for a contiguous run of column indices, the indices otherwise, None for none."""
    if cols.size == 0:
        return None
    if cols[-1] - cols[0] + 1 == cols.size:
        return slice(int(cols[0]), int(cols[-1]) + 1)
    return cols
