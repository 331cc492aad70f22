"""Overlaps of every prediction-box pair that share a frame and a class, many frames per IoU call.

The IoU functions of :mod:`rangekit.box_iou` take two box lists and return
their full matrix. Calling them once per frame costs more in overhead than
in clipping, so groups (one frame and class each) are laid side by side along
x, far enough apart that no two groups' boxes can meet, and a chunk of groups
goes through one call. IoU does not change under translation, so the values
are those of the boxes where they are; only pairs of the same group are kept.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

MAX_CHUNK_ENTRIES = 1 << 16
"""Largest (predictions x boxes) matrix one IoU call builds. A chunk of g groups builds g^2 blocks
to use g of them, so small chunks waste less while large ones pay less per-call overhead; 2^16
was the fastest on 1,000 frames of 50 predictions and 30 boxes (bench/bench_metrics.py)."""


def same_group_overlaps(
    a: np.ndarray, b: np.ndarray, a_group: np.ndarray, b_group: np.ndarray,
    overlap: Callable[[np.ndarray, np.ndarray], np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows of a, rows of b, overlap) of every pair with a_group == b_group and a positive overlap.

    ``a`` (N, 7) and ``b`` (M, 7) boxes, ``a_group`` (N,) and ``b_group``
    (M,) integer group keys; ``overlap(x, y)`` returns the (len(x), len(y))
    matrix (e.g. :func:`rangekit.box_iou.iou_3d`). Pairs come ordered by
    group, then row of a, then row of b.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    groups = np.intersect1d(a_group, b_group)
    if not len(groups):
        return empty
    a_order, b_order = np.argsort(a_group, kind="stable"), np.argsort(b_group, kind="stable")
    a_sorted, b_sorted = np.asarray(a_group)[a_order], np.asarray(b_group)[b_order]
    a_lo, a_hi = np.searchsorted(a_sorted, groups), np.searchsorted(a_sorted, groups, "right")
    b_lo, b_hi = np.searchsorted(b_sorted, groups), np.searchsorted(b_sorted, groups, "right")
    reach = max(_reach(a), _reach(b))
    step = 4.0 * reach + 10.0  # metres between neighbouring groups' origins
    out_a, out_b, out_v = [], [], []
    start = 0
    while start < len(groups):
        stop, rows, cols = start, 0, 0
        while stop < len(groups):
            rows_next, cols_next = rows + a_hi[stop] - a_lo[stop], cols + b_hi[stop] - b_lo[stop]
            if stop > start and rows_next * cols_next > MAX_CHUNK_ENTRIES:
                break
            rows, cols, stop = rows_next, cols_next, stop + 1
        a_rows = np.concatenate([a_order[a_lo[k]:a_hi[k]] for k in range(start, stop)])
        b_rows = np.concatenate([b_order[b_lo[k]:b_hi[k]] for k in range(start, stop)])
        a_slot = np.repeat(np.arange(stop - start), a_hi[start:stop] - a_lo[start:stop])
        b_slot = np.repeat(np.arange(stop - start), b_hi[start:stop] - b_lo[start:stop])
        a_boxes, b_boxes = a[a_rows].copy(), b[b_rows].copy()
        a_boxes[:, 0] += a_slot * step
        b_boxes[:, 0] += b_slot * step
        values = overlap(a_boxes, b_boxes)
        i, j = np.nonzero((values > 0) & (a_slot[:, None] == b_slot[None, :]))
        out_a.append(a_rows[i])
        out_b.append(b_rows[j])
        out_v.append(values[i, j])
        start = stop
    return np.concatenate(out_a), np.concatenate(out_b), np.concatenate(out_v)


def _reach(boxes: np.ndarray) -> float:
    """Largest distance (m) from the origin that any part of any box reaches in x or y."""
    if not len(boxes):
        return 0.0
    return float((np.abs(boxes[:, :2]).max(axis=1) + np.hypot(boxes[:, 3], boxes[:, 4]) / 2).max())
