"""Maximum-weight one-to-one matching of predictions to ground truth (the Waymo matcher's rule).

The official Waymo detection metrics match each frame's predictions to its
ground truth by a Hungarian (Kuhn-Munkres) assignment that maximises the sum
of quantised IoU, round(IoU * 1e6), over pairs whose IoU reaches the class
threshold. Pairs below the threshold weigh 0 and never become matches.

:func:`max_weight_matching` solves that assignment for one small weight
matrix; :func:`components` splits a sparse set of candidate pairs into
independent groups, so the assignment is only solved where predictions
compete for the same ground truth (most groups are one prediction and one box).
"""
from __future__ import annotations

import numpy as np

IOU_QUANTUM = 1_000_000
"""IoU is quantised to integers round(IoU * IOU_QUANTUM) before matching (Waymo's kMaxIoU)."""


def quantised_weight(iou: np.ndarray) -> np.ndarray:
    """Integer matching weights of float IoU values: float32 IoU times 1e6, rounded half away from zero."""
    product = np.asarray(iou, dtype=np.float32) * np.float32(IOU_QUANTUM)
    return np.floor(product.astype(np.float64) + 0.5).astype(np.int64)


def max_weight_matching(weights: np.ndarray) -> np.ndarray:
    """(P,) column matched to each row of a (P, G) non-negative weight matrix, -1 for none.

    The assignment maximises the summed weight (Kuhn-Munkres with row and
    column potentials, O(n^3) for n = max(P, G)); a pair of weight 0 is never
    reported as a match. Among assignments of equal total weight the one found
    first by the shortest-augmenting-path search is returned: rows are added in
    index order and ties between columns go to the lowest column index.
    """
    weights = np.asarray(weights, dtype=np.int64)
    rows, cols = weights.shape
    out = np.full(rows, -1, dtype=np.int64)
    if rows == 0 or cols == 0 or not (weights > 0).any():
        return out
    n = max(rows, cols)
    cost = np.zeros((n + 1, n + 1), dtype=np.int64)  # 1-based; padding rows/columns cost the maximum
    top = int(weights.max())
    cost[1:, 1:] = top
    cost[1 : rows + 1, 1 : cols + 1] = top - weights
    row_potential = np.zeros(n + 1, dtype=np.int64)
    col_potential = np.zeros(n + 1, dtype=np.int64)
    row_of_col = np.zeros(n + 1, dtype=np.int64)  # 0 = unassigned
    big = np.iinfo(np.int64).max // 4
    for row in range(1, n + 1):
        row_of_col[0] = row
        col = 0
        slack = np.full(n + 1, big, dtype=np.int64)
        previous = np.zeros(n + 1, dtype=np.int64)
        used = np.zeros(n + 1, dtype=bool)
        while True:
            used[col] = True
            current_row = row_of_col[col]
            reduced = cost[current_row] - row_potential[current_row] - col_potential
            free = ~used
            better = free & (reduced < slack)
            slack[better] = reduced[better]
            previous[better] = col
            candidates = np.where(free, slack, big)
            candidates[0] = big
            next_col = int(np.argmin(candidates))
            delta = int(candidates[next_col])
            row_potential[row_of_col[used]] += delta
            col_potential[used] -= delta
            slack[free] -= delta
            col = next_col
            if row_of_col[col] == 0:
                break
        while col != 0:  # augment along the alternating path
            back = previous[col]
            row_of_col[col] = row_of_col[back]
            col = back
    for col in range(1, cols + 1):
        row = row_of_col[col] - 1
        if 0 <= row < rows and weights[row, col - 1] > 0:
            out[row] = col - 1
    return out


def components(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Component label of each candidate pair (pred[e], gt[e]): pairs linked through a shared prediction or box share one.

    ``pred`` and ``gt`` are (E,) integer ids of the two ends of each pair;
    labels are 0 .. n_components - 1 in order of each component's first pair.
    """
    pred = np.asarray(pred, dtype=np.int64)
    gt = np.asarray(gt, dtype=np.int64)
    if len(pred) == 0:
        return np.zeros(0, dtype=np.int64)
    _, pred_node = np.unique(pred, return_inverse=True)
    _, gt_node = np.unique(gt, return_inverse=True)
    gt_node = gt_node + pred_node.max() + 1
    parent = np.arange(gt_node.max() + 1)

    def root(node: int) -> int:
        while parent[node] != node:
            parent[node] = parent[parent[node]]
            node = parent[node]
        return node

    for a, b in zip(pred_node.tolist(), gt_node.tolist()):
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(int(a)) for a in pred_node])
    _, first, labels = np.unique(roots, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return order[labels]
