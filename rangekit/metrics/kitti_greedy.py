"""The KITTI devkit's per-frame assignment (``computeStatistics``), run for all frames and score thresholds at once.

The devkit walks each frame's ground truth in label order; each box takes one
still-unassigned candidate detection (overlap above the class minimum). That
walk is sequential within a frame but independent between frames, so step k
handles the k-th box (among those with candidates) of every frame together,
and every score threshold together, as (thresholds, pairs) arrays.
"""
from __future__ import annotations

import numpy as np


def greedy_assign(gt: np.ndarray, det: np.ndarray, frame_rank: np.ndarray, priority: np.ndarray, n_det: int) -> np.ndarray:
    """(T, G) detection chosen for each candidate box and threshold, -1 for none.

    ``gt``, ``det`` (E,) the candidate pairs, sorted by box, then detection
    index; ``frame_rank`` (E,) the box's position among its frame's boxes
    with candidates (the walk order); ``priority`` (T, E) > 0 where the pair
    is usable at threshold t, larger = preferred, ties to the lowest
    detection index; 0 = unusable. A detection taken by an earlier box is
    unusable for the later ones. Returns the choice per threshold for the
    boxes in ``np.unique(gt)`` order.
    """
    boxes, box_of_pair = np.unique(gt, return_inverse=True)
    n_thresholds = priority.shape[0]
    chosen = np.full((n_thresholds, len(boxes)), -1, dtype=np.int64)
    taken = np.zeros((n_thresholds, n_det), dtype=bool)
    rank_order = np.argsort(frame_rank, kind="stable")
    bounds = np.searchsorted(frame_rank[rank_order], np.arange(frame_rank.max() + 2 if len(frame_rank) else 1))
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        pairs = np.sort(rank_order[lo:hi])  # by box, then detection
        if not len(pairs):
            continue
        pair_det = det[pairs]
        usable = np.where(taken[:, pair_det], 0.0, priority[:, pairs])
        segment_box = box_of_pair[pairs]
        starts = np.flatnonzero(np.r_[True, segment_box[1:] != segment_box[:-1]])
        best = np.maximum.reduceat(usable, starts, axis=1)
        segment = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(pairs)]))
        is_best = (usable == best[:, segment]) & (usable > 0)
        position = np.where(is_best, np.arange(len(pairs))[None, :], len(pairs))
        first = np.minimum.reduceat(position, starts, axis=1)  # (T, boxes at this step)
        found = first < len(pairs)
        pick = pair_det[np.minimum(first, len(pairs) - 1)]
        rows, cols = np.nonzero(found)
        taken[rows, pick[rows, cols]] = True
        chosen[:, segment_box[starts]] = np.where(found, pick, -1)
    return chosen
