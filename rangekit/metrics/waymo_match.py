"""Matching for the Waymo metrics: which prediction matches which box, for which band of score cut-offs.

Per frame, type and breakdown shard, the official matcher assigns the
predictions at or above each cut-off to the shard's boxes by maximum total
quantised IoU (:mod:`rangekit.metrics.matching`). Raising the cut-off only
removes predictions, so the assignment changes only where a prediction drops
out; :func:`match_events` solves it once per band of cut-offs with the same
surviving predictions, and only for groups of pairs that compete.
"""
from __future__ import annotations

import numpy as np

from ..box_iou import iou_3d
from .matching import components, max_weight_matching, quantised_weight
from .pairs import same_group_overlaps
from .waymo_config import IOU_THRESHOLDS, Side, cutoffs_passed

MIN_BOX_DIM = 1e-2
"""The official 3D IoU is 0 when any extent of either box is at most 1 cm."""
MAX_BOX_DIM = 1e6
"""... or at least 1,000 km (``kMaxBoxDim`` of the official iou.cc)."""


def match_events(pred: Side, gt: Side):
    """(shard, pred row, gt row, start, stop): each match holds for cut-off indices start <= i < stop.

    Shards: 0..3 object type (type - 1); 4..15 range (4 + 3 (type - 1) + bucket),
    where a pair counts only if prediction and box fall in the same bucket.
    """
    frame_rank = np.unique(np.r_[pred.frame, gt.frame], return_inverse=True)[1].reshape(-1)  # any int64 ids, no overflow
    pred_group, gt_group = frame_rank[: len(pred.frame)] * 8 + pred.kind, frame_rank[len(pred.frame):] * 8 + gt.kind
    p, g, iou = same_group_overlaps(pred.box, gt.box, pred_group, gt_group, iou_3d)
    iou = iou.astype(np.float32)
    sizes = (pred.box[p, 3:6], gt.box[g, 3:6])
    degenerate = np.logical_or.reduce([((s <= MIN_BOX_DIM) | (s >= MAX_BOX_DIM)).any(axis=1) for s in sizes])
    threshold = np.array([0.0, *(IOU_THRESHOLDS[t] for t in (1, 2, 3, 4))], dtype=np.float32)[pred.kind[p]]
    keep = (iou >= threshold) & ~degenerate & (pred.kind[p] > 0)
    p, g, weight = p[keep], g[keep], quantised_weight(iou[keep])
    passed = cutoffs_passed(pred.extra[p])
    type_shard = pred.kind[p] - 1
    range_shard = 4 + 3 * type_shard + pred.range_bucket[p]
    same_bucket = pred.range_bucket[p] == gt.range_bucket[g]
    shared = _shares_an_end(p, g)
    events = []
    # A pair that shares neither end with another pair is matched whenever its prediction survives.
    for shard, keep in ((type_shard, ~shared), (range_shard, ~shared & same_bucket)):
        rows = np.flatnonzero(keep)
        events.append((shard[rows], p[rows], g[rows], np.zeros(len(rows), np.int64), passed[rows]))
    for shard, keep in ((type_shard, shared), (range_shard, shared & same_bucket)):
        rows = np.flatnonzero(keep)
        events.extend(_competing(shard[rows], p[rows], g[rows], weight[rows], passed[rows]))
    if not events:
        return tuple(np.zeros(0, np.int64) for _ in range(5))
    return tuple(np.concatenate([np.asarray(e[k], dtype=np.int64) for e in events]) for k in range(5))


def _shares_an_end(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """True for pairs whose prediction or box is in another pair too."""
    _, p_inverse, p_count = np.unique(p, return_inverse=True, return_counts=True)
    _, g_inverse, g_count = np.unique(g, return_inverse=True, return_counts=True)
    return (p_count[p_inverse] > 1) | (g_count[g_inverse] > 1)


def _competing(shard, p, g, weight, passed) -> list[tuple]:
    """Events of pairs that compete (one shard family: each prediction and box is in one shard of it).

    A box whose predictions reach no other box is a star: at each cut-off its best surviving
    prediction matches. A prediction whose boxes are reached by no other prediction matches its
    best box. Other groups are solved by the assignment, per band of cut-offs.
    """
    if not len(p):
        return []
    pred_degree = _degree(p)
    gt_degree = _degree(g)
    gt_star = _group_max(g, pred_degree) == 1
    pred_star = ~gt_star & (_group_max(p, gt_degree) == 1)
    out = [_box_stars(shard[gt_star], p[gt_star], g[gt_star], weight[gt_star], passed[gt_star]),
           _prediction_stars(shard[pred_star], p[pred_star], g[pred_star], weight[pred_star], passed[pred_star])]
    rest = ~gt_star & ~pred_star
    if rest.any():
        rp, rg, rw, rn, rs = p[rest], g[rest], weight[rest], passed[rest], shard[rest]
        labels = components(rp, rg)
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(labels.max() + 2))
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            part = order[lo:hi]
            rows, cols, start, stop = _match_group(rp[part], rg[part], rw[part], rn[part])
            out.append((np.full(len(rows), rs[part[0]]), rows, cols, start, stop))
    return out


def _degree(ids: np.ndarray) -> np.ndarray:
    """Per pair, how many pairs share its id."""
    _, inverse, count = np.unique(ids, return_inverse=True, return_counts=True)
    return count[inverse]


def _group_max(ids: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per pair, the largest value over the pairs sharing its id."""
    _, inverse = np.unique(ids, return_inverse=True)
    best = np.zeros(inverse.max() + 1, dtype=values.dtype)
    np.maximum.at(best, inverse, values)
    return best[inverse]


def _box_stars(shard, p, g, weight, passed) -> tuple:
    """One box, several predictions: the best prediction surviving each cut-off matches it.

    In the order of cut-offs passed (most first), a prediction takes over from the previous best
    only with a strictly larger weight, or an equal weight and a lower row (the official Hungarian
    gives a tie to the first prediction), and holds until the next one that does survives.
    """
    if not len(p):
        return shard, p, g, passed, passed
    order = np.lexsort((p, -weight, -passed, g))
    p, g, weight, passed, shard = p[order], g[order], weight[order], passed[order], shard[order]
    new_box = np.r_[True, g[1:] != g[:-1]]
    _, box_index = np.unique(g, return_inverse=True)
    preference = np.empty(len(p), dtype=np.int64)  # larger weight first, then lower row
    preference[np.lexsort((-p, weight))] = np.arange(len(p))
    key = box_index * len(p) + preference
    running = np.maximum.accumulate(key)
    record = new_box | (key > np.r_[-1, running[:-1]])
    rows = np.flatnonzero(record)
    following = np.r_[rows[1:], len(p)]
    same_box = following < len(p)
    same_box[same_box] = g[following[same_box]] == g[rows[same_box]]
    start = np.where(same_box, passed[np.minimum(following, len(p) - 1)], 0)
    return shard[rows], p[rows], g[rows], start, passed[rows]


def _prediction_stars(shard, p, g, weight, passed) -> tuple:
    """One prediction, several boxes it alone reaches: its best box, for as long as it survives."""
    order = np.lexsort((g, -weight, p))
    p, g, shard, passed = p[order], g[order], shard[order], passed[order]
    first = np.r_[True, p[1:] != p[:-1]][: len(p)]
    return shard[first], p[first], g[first], np.zeros(int(first.sum()), np.int64), passed[first]


def _match_group(p, g, weight, passed):
    """(pred rows, gt rows, start, stop) of one group: the assignment for each band of cut-offs with the same predictions.

    A group here has at least two predictions and two boxes: :func:`_competing` takes every group of one box
    (a box star) or one prediction (a prediction star) out before.
    """
    preds, p_index = np.unique(p, return_inverse=True)
    gts, g_index = np.unique(g, return_inverse=True)
    matrix = np.zeros((len(preds), len(gts)), dtype=np.int64)
    matrix[p_index, g_index] = weight
    pred_passed = np.zeros(len(preds), dtype=np.int64)
    pred_passed[p_index] = passed
    levels = np.unique(pred_passed)[::-1]  # numbers of cut-offs passed, high to low
    rows, cols, start, stop = [], [], [], []
    for i, top in enumerate(levels):
        if top == 0:
            break
        bottom = levels[i + 1] if i + 1 < len(levels) else 0
        alive = np.flatnonzero(pred_passed >= top)
        match = max_weight_matching(matrix[alive])
        hit = match >= 0
        rows.append(preds[alive[hit]])
        cols.append(gts[match[hit]])
        start.append(np.full(int(hit.sum()), bottom))
        stop.append(np.full(int(hit.sum()), top))
    if not rows:
        return (np.zeros(0, np.int64),) * 4
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(start), np.concatenate(stop)
