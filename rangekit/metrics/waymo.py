"""Waymo Open Dataset 3D detection metrics: AP and APH by class and by range, LEVEL_1 and LEVEL_2.

:func:`waymo_detection` follows the official ``detection_metrics`` op with the
default 3D config of ``compute_detection_metrics_main.cc`` (see
docs/metrics.md for every rule and where it comes from): per frame and per
breakdown shard, predictions with score >= each cut-off (0.00, 0.01, ...,
0.99, 1.00) are matched to the shard's ground truth by a maximum-weight
(Hungarian) assignment on quantised 3D IoU, pairs below the class threshold
excluded; counts are summed over frames and turned into AP / APH by
:mod:`rangekit.metrics.waymo_ap`.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from .arrays import box_rows
from .waymo_ap import average_precision, precision_recall
from .waymo_config import LEVELS, RANGE_NAMES, SCORE_CUTOFFS, TYPE_NAMES, Side, cutoffs_passed
from .waymo_match import match_events

def waymo_detection(pred_box, pred_type, pred_score, pred_frame, gt_box, gt_type, gt_frame, gt_difficulty) -> dict[str, dict[str, float]]:
    """AP and APH of 3D detections, keyed by the official breakdown names.

    Flat arrays over all frames, as the official op takes them: boxes (K, 7)
    x, y, z, length, width, height, heading in each frame's vehicle frame
    (m, rad; z is the box centre), types Waymo's (1 vehicle, 2 pedestrian,
    3 sign, 4 cyclist; 0 unknown boxes are in no breakdown), scores in
    [0, 1], frame ids any integers (a frame with no prediction or no box is
    fine), difficulty 1 (LEVEL_1) or 2 (LEVEL_2) (0, unset, counts as
    LEVEL_1 as in the official op). Returns ``{"OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1":
    {"AP": ..., "APH": ...}, ..., "RANGE_TYPE_CYCLIST_[50, +inf)_LEVEL_2": {...}}``;
    a breakdown with no ground truth has AP = APH = 0. Bad arrays raise an
    :class:`~rangekit.errors.InputError` naming the argument and the row.
    """
    pred = _read_side("pred", pred_box, pred_type, pred_frame, pred_score)
    gt = _read_side("gt", gt_box, gt_type, gt_frame, gt_difficulty)
    counts = _Counts(n_shards=4 + 12)
    for shard, gt_rows in _shard_rows(gt).items():
        gt_level = np.maximum(gt.extra[gt_rows], 1)
        for level in LEVELS:
            counts.ground_truth[shard, level - 1] += int((gt_level <= level).sum())
    for shard, pred_rows in _shard_rows(pred).items():
        passed = cutoffs_passed(pred.extra[pred_rows])
        np.add.at(counts.predicted[shard], passed[passed > 0] - 1, 1)
    shard, p, g, start, stop = match_events(pred, gt)
    if len(p):
        counts.add(shard, start, stop, heading_accuracy(pred.box[p, 6], gt.box[g, 6]), np.maximum(gt.extra[g], 1))
    return counts.metrics()


def _read_side(side: str, box, kind, frame, extra) -> Side:
    """Validate one side's arrays; ``extra`` is the score (pred) or the difficulty (gt)."""
    box = box_rows(box, f"{side}_box")
    n = len(box)
    arrays = {"type": np.asarray(kind).reshape(-1), "frame": np.asarray(frame).reshape(-1), "extra": np.asarray(extra).reshape(-1)}
    extra_name = "score" if side == "pred" else "difficulty"
    for name, value in arrays.items():
        label = extra_name if name == "extra" else name
        if len(value) != n:
            raise InputError(f"{side}_{label} has {len(value)} entries, {side}_box has {n} rows")
    if not np.issubdtype(arrays["type"].dtype, np.integer) and n:
        _first_bad(side + "_type", arrays["type"] != np.round(arrays["type"]), "not an integer type")
    kinds = arrays["type"].astype(np.int64)
    _first_bad(side + "_type", (kinds < 0) | (kinds > 4), "type outside 0..4 (0 unknown, 1 vehicle, 2 pedestrian, 3 sign, 4 cyclist)")
    frames = arrays["frame"]
    if n and not np.issubdtype(frames.dtype, np.integer):
        raise InputError(f"{side}_frame must hold integer frame ids, got dtype {frames.dtype}")
    if side == "pred":
        value = arrays["extra"].astype(np.float32)
        _first_bad("pred_score", ~np.isfinite(value), "non-finite score")
    else:
        value = arrays["extra"].astype(np.int64)
        _first_bad("gt_difficulty", (value < 0) | (value > 2), "difficulty outside 1 (LEVEL_1), 2 (LEVEL_2), 0 (unset)")
    return Side(box.astype(np.float32), kinds, frames.astype(np.int64), value)


def _first_bad(name: str, bad: np.ndarray, problem: str) -> None:
    if bad.any():
        first = int(np.argmax(bad))
        raise InputError(f"{int(bad.sum())} rows with a {problem} (first: row {first})", record=name)


def _shard_rows(side: Side) -> dict[int, np.ndarray]:
    """Rows of each breakdown shard: 0..3 object type (type - 1), 4..15 range (4 + 3 (type - 1) + bucket)."""
    out: dict[int, np.ndarray] = {}
    known = side.kind > 0
    type_shard = np.where(known, side.kind - 1, -1)
    range_shard = np.where(known, 4 + 3 * (side.kind - 1) + side.range_bucket, -1)
    for shard_of in (type_shard, range_shard):
        for shard in np.unique(shard_of[known]):
            out[int(shard)] = np.flatnonzero(shard_of == shard)
    return out


class _Counts:
    """Per shard, level and cut-off: predictions, matches, matched boxes per level, summed heading accuracy."""

    def __init__(self, n_shards: int):
        k = len(SCORE_CUTOFFS)
        self.predicted = np.zeros((n_shards, k), dtype=np.int64)  # at index n - 1: predictions passing n cut-offs
        self.matched = np.zeros((n_shards, k + 1), dtype=np.int64)
        self.heading = np.zeros((n_shards, k + 1), dtype=np.float64)
        self.matched_at_level = np.zeros((n_shards, 2, k + 1), dtype=np.int64)
        self.ground_truth = np.zeros((n_shards, 2), dtype=np.int64)

    def add(self, shard: np.ndarray, start: np.ndarray, stop: np.ndarray, heading: np.ndarray, gt_level: np.ndarray) -> None:
        """Matches alive for cut-off indices start <= i < stop."""
        for edge, sign in ((start, 1), (stop, -1)):
            np.add.at(self.matched, (shard, edge), sign)
            np.add.at(self.heading, (shard, edge), sign * heading)
            for level in LEVELS:
                keep = gt_level <= level
                np.add.at(self.matched_at_level, (shard[keep], level - 1, edge[keep]), sign)

    def metrics(self) -> dict[str, dict[str, float]]:
        k = len(SCORE_CUTOFFS)
        predicted = np.cumsum(self.predicted[:, ::-1], axis=1)[:, ::-1]  # a score passing n cut-offs counts in 0..n-1
        tp = np.cumsum(self.matched, axis=1)[:, :k]
        heading = np.cumsum(self.heading, axis=1)[:, :k]
        matched_gt = np.cumsum(self.matched_at_level, axis=2)[:, :, :k]
        out: dict[str, dict[str, float]] = {}
        for shard, name in enumerate(_shard_names()):
            for level in LEVELS:
                fp = predicted[shard] - tp[shard]
                fn = self.ground_truth[shard, level - 1] - matched_gt[shard, level - 1]
                precision, recall = precision_recall(tp[shard], fp, fn)
                precision_h, recall_h = precision_recall(tp[shard], fp, fn, weighted_tp=heading[shard])
                out[f"{name}_LEVEL_{level}"] = {
                    "AP": average_precision(precision, recall),
                    "APH": average_precision(precision_h, recall_h),
                }
        return out


def _shard_names() -> list[str]:
    names = [f"OBJECT_TYPE_{TYPE_NAMES[t]}" for t in (1, 2, 3, 4)]
    names += [f"RANGE_{TYPE_NAMES[t]}_{r}" for t in (1, 2, 3, 4) for r in RANGE_NAMES]
    return names


def heading_accuracy(pred_heading: np.ndarray, gt_heading: np.ndarray) -> np.ndarray:
    """1 - |heading error| / pi, the error wrapped to [0, pi] (float32, as the official ``ComputeHeadingAccuracy``)."""
    two_pi = np.float32(2 * np.pi)
    pd = np.mod(np.asarray(pred_heading, np.float32) + np.float32(np.pi), two_pi) - np.float32(np.pi)
    gt = np.mod(np.asarray(gt_heading, np.float32) + np.float32(np.pi), two_pi) - np.float32(np.pi)
    diff = np.abs(pd - gt)
    diff = np.where(diff > np.pi, two_pi - diff, diff)
    return np.clip(1.0 - diff / np.pi, 0.0, 1.0).astype(np.float32)
