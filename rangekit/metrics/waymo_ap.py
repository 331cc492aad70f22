"""The Waymo PR-curve and AP rule (``ComputeMeanAveragePrecision`` of the official metrics), in float32.

Given TP / FP / FN counts at each score cut-off, precision is TP / (TP + FP)
(0 with no prediction), recall TP / (TP + FN) (0 with no ground truth), and
a point of recall 0 gets precision 1. The curve is the precision envelope
(the best precision at any recall at least as high), sampled at least every
``recall_delta`` (0.05) of recall, and its area is taken by the trapezoid
rule; the fake (recall 0, precision 1) point is lowered to the precision of
its neighbour first. All arithmetic is float32, as in the official code.
"""
from __future__ import annotations

import numpy as np

RECALL_DELTA = np.float32(0.05)
"""Waymo ``desired_recall_delta``: the largest recall gap the AP integration leaves unsampled."""

_RECALL_EPSILON = np.float32(1e-6)


def precision_recall(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, weighted_tp: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(precision, recall) float32 per cut-off; ``weighted_tp`` (summed heading accuracy) gives APH's precision."""
    tp = np.asarray(tp, dtype=np.int64)
    fp = np.asarray(fp, dtype=np.int64)
    fn = np.asarray(fn, dtype=np.int64)
    numerator = tp.astype(np.float32) if weighted_tp is None else np.asarray(weighted_tp, dtype=np.float32)
    predicted = tp + fp
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(predicted > 0, numerator / np.maximum(predicted, 1).astype(np.float32), np.float32(0))
        recall = np.where(tp + fn > 0, tp.astype(np.float32) / np.maximum(tp + fn, 1).astype(np.float32), np.float32(0))
    precision = np.where(recall == 0, np.float32(1), precision).astype(np.float32)
    return precision, recall.astype(np.float32)


def average_precision(precision: np.ndarray, recall: np.ndarray, recall_delta: np.float32 = RECALL_DELTA) -> float:
    """Area under the sampled precision envelope, as the official ``ComputeMeanAveragePrecision``."""
    best_at_recall: dict[np.float32, np.float32] = {np.float32(0): np.float32(1)}
    for p, r in zip(np.asarray(precision, np.float32), np.asarray(recall, np.float32)):
        best_at_recall[r] = max(best_at_recall.get(r, np.float32(0)), p)
    points: list[tuple[np.float32, np.float32]] = []  # (precision, recall), recall descending
    recalls = sorted(best_at_recall, reverse=True)
    last_recall = recalls[-1]  # the smallest recall, as the official loop starts
    envelope = np.float32(0)
    for r in recalls:
        while np.float32(last_recall - r) > np.float32(recall_delta + _RECALL_EPSILON):
            last_recall = np.float32(last_recall - recall_delta)
            points.append((envelope, last_recall))
        envelope = max(best_at_recall[r], envelope)
        points.append((envelope, r))
        last_recall = r
    if len(points) >= 2:
        points[-1] = (points[-2][0], points[-1][1])
    area = np.float32(0)
    for (p0, r0), (p1, r1) in zip(points[:-1], points[1:]):
        area = np.float32(area + np.float32(0.5) * np.float32(r0 - r1) * np.float32(p0 + p1))
    return float(area)
