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

from dataclasses import dataclass

import numpy as np

from ..box_iou import iou_3d
from ..errors import InputError
from .matching import components, max_weight_matching, quantised_weight
from .waymo_ap import average_precision, precision_recall

TYPE_NAMES: dict[int, str] = {1: "TYPE_VEHICLE", 2: "TYPE_PEDESTRIAN", 3: "TYPE_SIGN", 4: "TYPE_CYCLIST"}
"""Waymo label types (label.proto); 0 (TYPE_UNKNOWN) is in no breakdown."""

IOU_THRESHOLDS: dict[int, float] = {1: 0.7, 2: 0.5, 3: 0.5, 4: 0.5}
"""The default 3D detection config's IoU thresholds per type (vehicle 0.7; pedestrian, sign, cyclist 0.5)."""

SCORE_CUTOFFS = np.array([i * 0.01 for i in range(100)] + [1.0], dtype=np.float32)
"""The default config's score cut-offs: 0.00, 0.01, ..., 0.99 and 1.0 (float32, as the config stores them)."""

RANGE_NAMES: tuple[str, ...] = ("[0, 30)", "[30, 50)", "[50, +inf)")
RANGE_EDGES = (np.float32(30.0), np.float32(50.0))
"""Range buckets by the distance of the box centre from the origin, sqrt(x^2 + y^2 + z^2) (m)."""

LEVELS: tuple[int, ...] = (1, 2)

_MIN_BOX_DIM = 1e-2
"""The official 3D IoU is 0 when any extent of either box is at most 1 cm."""


@dataclass
class _Boxes:
    """One side (predictions or ground truth) as validated flat arrays."""

    box: np.ndarray  # (K, 7) float32 as the official op reads it
    kind: np.ndarray  # (K,) Waymo type
    frame: np.ndarray  # (K,) int64 frame id
    extra: np.ndarray  # (K,) score (float32) or difficulty level (int)

    @property
    def range_bucket(self) -> np.ndarray:
        centre = self.box[:, :3].astype(np.float64)
        distance = np.sqrt((centre**2).sum(axis=1))
        return np.digitize(distance, np.asarray(RANGE_EDGES, dtype=np.float64))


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
        passed = _cutoffs_passed(pred.extra[pred_rows])
        np.add.at(counts.predicted[shard], passed[passed > 0] - 1, 1)
    _match_all(pred, gt, counts)
    return counts.metrics()


def _read_side(side: str, box, kind, frame, extra) -> _Boxes:
    """Validate one side's arrays; ``extra`` is the score (pred) or the difficulty (gt)."""
    box = np.asarray(box, dtype=np.float64)
    if box.size == 0:
        box = box.reshape(0, 7)
    if box.ndim != 2 or box.shape[1] != 7:
        raise InputError(f"{side}_box must be (K, 7) x, y, z, length, width, height, heading; got shape {box.shape}")
    n = len(box)
    arrays = {"type": np.asarray(kind).reshape(-1), "frame": np.asarray(frame).reshape(-1), "extra": np.asarray(extra).reshape(-1)}
    extra_name = "score" if side == "pred" else "difficulty"
    for name, value in arrays.items():
        label = extra_name if name == "extra" else name
        if len(value) != n:
            raise InputError(f"{side}_{label} has {len(value)} entries, {side}_box has {n} rows")
    _first_bad(side + "_box", ~np.isfinite(box).all(axis=1) | ~(box[:, 3:6] > 0).all(axis=1),
               "non-finite value or non-positive size")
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
    return _Boxes(box.astype(np.float32), kinds, frames.astype(np.int64), value)


def _first_bad(name: str, bad: np.ndarray, problem: str) -> None:
    if bad.any():
        first = int(np.argmax(bad))
        raise InputError(f"{int(bad.sum())} rows with a {problem} (first: row {first})", record=name)


def _cutoffs_passed(scores: np.ndarray) -> np.ndarray:
    """Number of cut-offs each score passes (score >= cut-off, float32), i.e. the cut-off indices 0 .. n - 1 it is in."""
    return np.searchsorted(SCORE_CUTOFFS, np.asarray(scores, dtype=np.float32), side="right")


def _shard_rows(side: _Boxes) -> dict[int, np.ndarray]:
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
        self.predicted = np.zeros((n_shards, k), dtype=np.int64)  # difference form until metrics()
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


def _match_all(pred: _Boxes, gt: _Boxes, counts: _Counts) -> None:
    """Match every frame and type; record each match with the cut-off indices it holds for."""
    edges = _candidate_pairs(pred, gt)
    if edges is None:
        return
    p, g, weight = edges
    passed = _cutoffs_passed(pred.extra[p])
    type_shard = pred.kind[p] - 1
    range_shard = 4 + 3 * type_shard + pred.range_bucket[p]
    same_bucket = pred.range_bucket[p] == gt.range_bucket[g]
    shared = _shares_an_end(p, g)
    # Pairs that share neither end with another pair match alone, in every shard holding both ends.
    alone = ~shared
    for shard, keep in ((type_shard, alone), (range_shard, alone & same_bucket)):
        rows = np.flatnonzero(keep)
        _record(counts, shard[rows], p[rows], g[rows], pred, gt, np.zeros(len(rows), np.int64), passed[rows])
    for shard_of, keep in ((type_shard, shared), (range_shard, shared & same_bucket)):
        rows = np.flatnonzero(keep)
        if len(rows):
            _match_groups(counts, pred, gt, shard_of[rows], p[rows], g[rows], weight[rows], passed[rows])


def _candidate_pairs(pred: _Boxes, gt: _Boxes):
    """(pred row, gt row, quantised weight) of every same-frame, same-type pair whose 3D IoU reaches the threshold."""
    pred_key = pred.frame * 8 + pred.kind
    gt_key = gt.frame * 8 + gt.kind
    common = np.intersect1d(pred_key[pred.kind > 0], gt_key[gt.kind > 0])
    if not len(common):
        return None
    pred_order = np.argsort(pred_key, kind="stable")
    gt_order = np.argsort(gt_key, kind="stable")
    pred_lo, pred_hi = np.searchsorted(pred_key[pred_order], common), np.searchsorted(pred_key[pred_order], common, "right")
    gt_lo, gt_hi = np.searchsorted(gt_key[gt_order], common), np.searchsorted(gt_key[gt_order], common, "right")
    tiny_pred = (pred.box[:, 3:6] <= _MIN_BOX_DIM).any(axis=1)
    tiny_gt = (gt.box[:, 3:6] <= _MIN_BOX_DIM).any(axis=1)
    ps, gs, ws = [], [], []
    for key, a, b, c, d in zip(common, pred_lo, pred_hi, gt_lo, gt_hi):
        rows_p, rows_g = pred_order[a:b], gt_order[c:d]
        iou = iou_3d(pred.box[rows_p].astype(np.float64), gt.box[rows_g].astype(np.float64)).astype(np.float32)
        iou[tiny_pred[rows_p]] = 0
        iou[:, tiny_gt[rows_g]] = 0
        i, j = np.nonzero(iou >= np.float32(IOU_THRESHOLDS[int(key % 8)]))
        ps.append(rows_p[i])
        gs.append(rows_g[j])
        ws.append(quantised_weight(iou[i, j]))
    return np.concatenate(ps), np.concatenate(gs), np.concatenate(ws)


def _shares_an_end(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """True for pairs whose prediction or box is in another pair too."""
    _, p_inverse, p_count = np.unique(p, return_inverse=True, return_counts=True)
    _, g_inverse, g_count = np.unique(g, return_inverse=True, return_counts=True)
    return (p_count[p_inverse] > 1) | (g_count[g_inverse] > 1)


def _record(counts: _Counts, shard, p, g, pred: _Boxes, gt: _Boxes, start, stop) -> None:
    if len(p):
        counts.add(shard, start, stop, heading_accuracy(pred.box[p, 6], gt.box[g, 6]), np.maximum(gt.extra[g], 1))


def _match_groups(counts: _Counts, pred: _Boxes, gt: _Boxes, shard, p, g, weight, passed) -> None:
    """Solve the assignment for pairs that compete, per shard and group, at each distinct set of surviving predictions."""
    order = np.lexsort((g, p, shard))
    shard, p, g, weight, passed = shard[order], p[order], g[order], weight[order], passed[order]
    for s in np.unique(shard):
        in_shard = shard == s
        labels = components(p[in_shard], g[in_shard])
        sp, sg, sw, sn = p[in_shard], g[in_shard], weight[in_shard], passed[in_shard]
        for label in range(labels.max() + 1 if len(labels) else 0):
            part = labels == label
            _match_group(counts, int(s), sp[part], sg[part], sw[part], sn[part], pred, gt)


def _match_group(counts: _Counts, shard: int, p, g, weight, passed, pred: _Boxes, gt: _Boxes) -> None:
    """One group of competing pairs: a maximum-weight matching for each band of cut-offs with the same predictions."""
    preds, p_index = np.unique(p, return_inverse=True)
    gts, g_index = np.unique(g, return_inverse=True)
    matrix = np.zeros((len(preds), len(gts)), dtype=np.int64)
    matrix[p_index, g_index] = weight
    pred_passed = np.zeros(len(preds), dtype=np.int64)
    pred_passed[p_index] = passed
    levels = np.unique(pred_passed)[::-1]  # cut-off counts, high to low
    for i, top in enumerate(levels):
        if top == 0:
            continue
        bottom = levels[i + 1] if i + 1 < len(levels) else 0
        alive = np.flatnonzero(pred_passed >= top)
        match = max_weight_matching(matrix[alive])
        hit = match >= 0
        rows, cols = preds[alive[hit]], gts[match[hit]]
        n = len(rows)
        _record(counts, np.full(n, shard), rows, cols, pred, gt, np.full(n, bottom), np.full(n, top))
