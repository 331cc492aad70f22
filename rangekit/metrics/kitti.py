"""KITTI object detection AP (BEV, 3D and, given image boxes, 2D image), as the official devkit computes it.

:func:`kitti_detection` follows ``cpp/evaluate_object.cpp`` of the KITTI
object devkit (docs/metrics.md gives every rule): per class (Car,
Pedestrian, Cyclist) and difficulty (easy, moderate, hard), ground truth is
valid, ignored (a neighbouring class - Van for Car, Person_sitting for
Pedestrian - or too small, occluded or truncated for the difficulty) or not
evaluated; detections lower than the difficulty's minimum image height are
ignored. Each frame's boxes, in label order, take the best unassigned
detection with overlap above 0.7 (Car) / 0.5 (Pedestrian, Cyclist). The
score thresholds are picked at 41 evenly spaced recall steps; precision is
made monotone (best precision at any higher recall) and averaged over recall
steps 1..40 (``R40``) or steps 0, 4, ..., 40 (``R11``, the 11-point AP of
older tables). Values are fractions in [0, 1] (the devkit prints 100x).

The devkit picks one threshold per true positive and steps its recall
counter by 1/40 each time, whatever the true recall: with fewer than 40
valid boxes its curve stops early, so perfect detections of 16 boxes score
R40 = 15/40. ``recall_sampling="curve"`` samples the true precision-recall
curve instead (best precision at recall >= k/40, the R40 definition); the
two agree when a class has many boxes.
"""
from __future__ import annotations

import numpy as np

from ..box_iou import bev_intersection, bev_iou, iou_3d
from ..errors import ConfigError, InputError
from .arrays import box_rows
from .kitti_greedy import greedy_assign
from .pairs import same_group_overlaps

CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
NEIGHBOURS: dict[str, str] = {"Car": "van", "Pedestrian": "person_sitting"}
"""Ground truth of these classes is ignored (neither TP nor FN; a detection on it is no FP) for the key class."""
MIN_OVERLAP: dict[str, float] = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
DIFFICULTIES: tuple[str, ...] = ("easy", "moderate", "hard")
MIN_HEIGHT = (40, 25, 25)
"""Minimum image box height (px): ground truth at or below it is ignored, detections below it are ignored."""
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
N_SAMPLE_PTS = 41
RECALL_SAMPLINGS = ("devkit", "curve")


def kitti_detection(pred_box, pred_class, pred_score, pred_frame, gt_box, gt_class, gt_frame, *,
                    pred_bbox=None, gt_bbox=None, gt_occlusion=None, gt_truncation=None, gt_difficulty=None,
                    dontcare_bbox=None, dontcare_frame=None, recall_sampling: str = "devkit") -> dict[str, float]:
    """AP keyed ``"Car/bev/moderate/R40"``: class / ``bev`` | ``3d`` | ``image`` / difficulty / ``R40`` | ``R11``.

    Flat arrays over all frames. ``*_box`` (K, 7) x, y, z, length, width,
    height, heading in one frame per scan (rangekit's velodyne-frame boxes,
    z at the centre; m, rad); ``*_class`` KITTI class names (any case; ground
    truth may hold Van, Person_sitting, Truck, ...); ``pred_score`` any real
    numbers; ``*_frame`` integer frame ids. Difficulty comes either from
    ``gt_bbox`` (M, 4) image boxes left, top, right, bottom (px) with
    ``gt_occlusion`` (0, 1, 2, 3) and ``gt_truncation`` (0..1) - the devkit's
    rule - or from ``gt_difficulty`` (0 easy, 1 moderate, 2 hard, -1 none; a
    box counts at its level and the harder ones, as shards store it).
    ``pred_bbox`` (K, 4) gives the detections' image boxes: their height is
    the devkit's minimum-height filter (without it no detection is dropped),
    and with ``gt_bbox`` it adds the ``image`` (2D box) metric, where
    ``dontcare_bbox`` (D, 4) regions with ``dontcare_frame`` (D,) swallow
    unmatched detections. A class with no ground truth has AP 0.
    ``recall_sampling``: ``"devkit"`` (the official thresholds) or ``"curve"``
    (the true curve at recall k/40; see the module docstring).
    """
    if recall_sampling not in RECALL_SAMPLINGS:
        raise ConfigError(f"recall_sampling must be one of {', '.join(RECALL_SAMPLINGS)}, got {recall_sampling!r}")
    pred = _read_side("pred", pred_box, pred_class, pred_frame, pred_bbox)
    gt = _read_side("gt", gt_box, gt_class, gt_frame, gt_bbox)
    scores = np.asarray(pred_score, dtype=np.float64).reshape(-1)
    if len(scores) != len(pred["box"]) or not np.isfinite(scores).all():
        raise InputError(f"pred_score must hold {len(pred['box'])} finite scores, got {len(scores)} (finite: {int(np.isfinite(scores).sum())})")
    levels = _gt_levels(gt, gt_occlusion, gt_truncation, gt_difficulty)
    dontcare = _read_dontcare(dontcare_bbox, dontcare_frame)
    metrics = {"bev": bev_iou, "3d": iou_3d}
    with_image = pred["bbox"] is not None and gt["bbox"] is not None
    score_rank = np.searchsorted(np.unique(scores), scores) + 1.0  # a positive priority that orders like the score
    out: dict[str, float] = {}
    for name in CLASSES:
        for metric in (*metrics, *(("image",) if with_image else ())):
            pairs = _class_pairs(name, metric, pred, gt)
            for d, difficulty in enumerate(DIFFICULTIES):
                precision = _precision_curve(name, metric, d, pairs, pred, gt, scores, score_rank, levels, dontcare,
                                             recall_sampling)
                out[f"{name}/{metric}/{difficulty}/R40"] = float(precision[1:].sum() / 40)
                out[f"{name}/{metric}/{difficulty}/R11"] = float(precision[::4].sum() / 11)
    return out


def _read_side(side: str, box, names, frame, bbox) -> dict:
    box = box_rows(box, f"{side}_box")
    n = len(box)
    names = np.char.lower(np.asarray(names, dtype=str).reshape(-1))
    frame = np.asarray(frame).reshape(-1)
    if len(names) != n or len(frame) != n:
        raise InputError(f"{side}_class has {len(names)} and {side}_frame {len(frame)} entries, {side}_box has {n} rows")
    if n and not np.issubdtype(frame.dtype, np.integer):
        raise InputError(f"{side}_frame must hold integer frame ids, got dtype {frame.dtype}")
    if bbox is not None:
        bbox = np.asarray(bbox, dtype=np.float64)
        if bbox.size == 0:
            bbox = bbox.reshape(0, 4)
        if bbox.shape != (n, 4):
            raise InputError(f"{side}_bbox must be ({n}, 4) left, top, right, bottom px; got shape {bbox.shape}")
        bad = ~np.isfinite(bbox).all(axis=1) | (bbox[:, 2] <= bbox[:, 0]) | (bbox[:, 3] <= bbox[:, 1])
        if bad.any():
            raise InputError(f"{int(bad.sum())} image boxes non-finite or with right <= left or bottom <= top (first: row {int(np.argmax(bad))})", record=f"{side}_bbox")
    return {"box": box, "name": names, "frame": frame.astype(np.int64), "bbox": bbox}


def _gt_levels(gt: dict, occlusion, truncation, difficulty) -> np.ndarray:
    """(M, 3) bool: the box is evaluated (not ignored for its size or visibility) at easy, moderate, hard."""
    n = len(gt["box"])
    if difficulty is not None:
        level = np.asarray(difficulty).reshape(-1)
        if len(level) != n or not np.isin(level, (-1, 0, 1, 2)).all():
            raise InputError(f"gt_difficulty must hold {n} levels in -1, 0, 1, 2; got {len(level)} values {np.unique(level)[:5].tolist()}")
        return (level[:, None] >= 0) & (level[:, None] <= np.arange(3)[None, :])
    if gt["bbox"] is None or occlusion is None or truncation is None:
        raise ConfigError("kitti_detection needs the ground truth's difficulty: gt_bbox, gt_occlusion and gt_truncation "
                          "(the devkit's rule), or gt_difficulty (0 easy, 1 moderate, 2 hard, -1 none)")
    occlusion = np.asarray(occlusion).reshape(-1)
    truncation = np.asarray(truncation, dtype=np.float64).reshape(-1)
    if len(occlusion) != n or len(truncation) != n:
        raise InputError(f"gt_occlusion has {len(occlusion)} and gt_truncation {len(truncation)} entries, gt_box has {n} rows")
    height = gt["bbox"][:, 3] - gt["bbox"][:, 1]
    return ((occlusion[:, None] <= np.array(MAX_OCCLUSION)) & (truncation[:, None] <= np.array(MAX_TRUNCATION))
            & (height[:, None] > np.array(MIN_HEIGHT)))


def _read_dontcare(bbox, frame) -> dict | None:
    if bbox is None:
        return None
    bbox = np.asarray(bbox, dtype=np.float64).reshape(-1, 4)
    frame = np.asarray(frame if frame is not None else []).reshape(-1)
    if len(frame) != len(bbox):
        raise InputError(f"dontcare_frame has {len(frame)} entries, dontcare_bbox has {len(bbox)} rows")
    if not np.isfinite(bbox).all():
        raise InputError("dontcare_bbox holds a non-finite value")
    return {"box": _as_boxes(bbox), "frame": frame.astype(np.int64)}


def _as_boxes(bbox: np.ndarray) -> np.ndarray:
    """Image boxes as flat axis-aligned 7-boxes, so rangekit's BEV overlap is their image overlap."""
    width = np.maximum(bbox[:, 2] - bbox[:, 0], 0.0)
    height = np.maximum(bbox[:, 3] - bbox[:, 1], 0.0)
    centre = (bbox[:, :2] + bbox[:, 2:]) / 2
    return np.column_stack([centre, np.zeros(len(bbox)), width, height, np.ones(len(bbox)), np.zeros(len(bbox))])


def _class_pairs(name: str, metric: str, pred: dict, gt: dict) -> dict:
    """Candidate (box, detection, overlap) pairs for one class and metric: overlap above the class minimum."""
    key = name.lower()
    gt_code = np.where(gt["name"] == key, 1, np.where(gt["name"] == NEIGHBOURS.get(name, "\0"), 0, -1))
    considered_gt = np.flatnonzero(gt_code >= 0)
    considered = pred["name"] == key
    if pred["bbox"] is not None:  # the devkit lets a detection of another class lower than a minimum height take part
        considered |= np.abs(pred["bbox"][:, 1] - pred["bbox"][:, 3]).astype(np.int32) < max(MIN_HEIGHT)
    considered_det = np.flatnonzero(considered)
    if metric == "image":
        a, b, overlap = _as_boxes(gt["bbox"][considered_gt]), _as_boxes(pred["bbox"][considered_det]), bev_iou
    else:
        a, b, overlap = gt["box"][considered_gt], pred["box"][considered_det], (bev_iou if metric == "bev" else iou_3d)
    i, j, value = same_group_overlaps(a, b, gt["frame"][considered_gt], pred["frame"][considered_det], overlap)
    keep = value > MIN_OVERLAP[name]
    gt_rows, det_rows = considered_gt[i[keep]], considered_det[j[keep]]
    order = np.lexsort((det_rows, gt_rows))
    return {"gt": gt_rows[order], "det": det_rows[order], "overlap": value[keep][order], "gt_code": gt_code}


def _detection_codes(name: str, difficulty: int, pred: dict) -> np.ndarray:
    """Devkit ``ignored_det``: 1 lower than the minimum height (any class), 0 the class, -1 another class."""
    code = np.where(pred["name"] == name.lower(), 0, -1)
    if pred["bbox"] is not None:
        height = np.abs(pred["bbox"][:, 1] - pred["bbox"][:, 3]).astype(np.int32)
        code = np.where(height < MIN_HEIGHT[difficulty], 1, code)
    return code


def _precision_curve(name, metric, difficulty, pairs, pred, gt, scores, score_rank, levels, dontcare,
                     recall_sampling: str) -> np.ndarray:
    """(41,) monotone precision at recall steps 0, 1/40, ..., 1 (0 beyond the last reached).

    ``"devkit"``: at the devkit's recall-spaced score thresholds;
    ``"curve"``: at every true-positive score, then read at recall k/40.
    """
    det_code = _detection_codes(name, difficulty, pred)
    of_class = pairs["gt_code"]  # 1 the class, 0 its neighbour, -1 not evaluated
    gt_code = np.where(of_class == 1, np.where(levels[:, difficulty], 0, 1), np.where(of_class == 0, 1, -1))  # 0 valid, 1 ignored
    usable = det_code[pairs["det"]] != -1
    gt_rows, det_rows, overlap = pairs["gt"][usable], pairs["det"][usable], pairs["overlap"][usable]
    n_valid = int((gt_code == 0).sum())
    rank = _frame_rank(gt_rows, gt["frame"])
    # Threshold pass: each box takes the candidate with the highest score.
    chosen = greedy_assign(gt_rows, det_rows, rank, score_rank[det_rows][None, :], len(scores))[0]
    boxes = np.unique(gt_rows)
    true = (chosen >= 0) & (gt_code[boxes] == 0) & (det_code[np.maximum(chosen, 0)] == 0)
    if recall_sampling == "devkit":
        thresholds = _thresholds(scores[chosen[true]], n_valid)
    else:
        thresholds = np.unique(scores[chosen[true]])[::-1]
    precision = np.zeros(N_SAMPLE_PTS)
    if not len(thresholds):
        return precision
    # Curve pass: at each threshold, each box takes the valid candidate of largest overlap, else a too-small one.
    alive = scores[det_rows][None, :] >= thresholds[:, None]
    valid = det_code[det_rows] == 0
    priority = np.where(alive, np.where(valid, 2.0 + overlap, 1.0)[None, :], 0.0)
    chosen = greedy_assign(gt_rows, det_rows, rank, priority, len(scores))
    found = chosen >= 0
    tp = (found & (gt_code[boxes] == 0)[None, :] & (det_code[np.maximum(chosen, 0)] == 0)).sum(axis=1)
    assigned = np.zeros((len(thresholds), len(scores)), dtype=bool)
    rows, cols = np.nonzero(found)
    assigned[rows, chosen[rows, cols]] = True
    counted = (~assigned) & (det_code == 0)[None, :] & (scores[None, :] >= thresholds[:, None])
    if metric == "image" and dontcare is not None:
        counted &= ~_in_dontcare(name, pred, dontcare)[None, :]
    fp = counted.sum(axis=1)
    at_threshold = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 0.0)
    if recall_sampling == "curve":
        best_beyond = np.maximum.accumulate(at_threshold[::-1])[::-1]  # best precision at this recall or higher
        reached = np.searchsorted(tp / max(n_valid, 1), np.arange(N_SAMPLE_PTS) / (N_SAMPLE_PTS - 1) - 1e-12)
        return np.where(reached < len(tp), best_beyond[np.minimum(reached, len(tp) - 1)], 0.0)
    precision[: len(thresholds)] = at_threshold[:N_SAMPLE_PTS]
    return np.maximum.accumulate(precision[::-1])[::-1]


def _frame_rank(gt_rows: np.ndarray, gt_frame: np.ndarray) -> np.ndarray:
    """Per pair, its box's position among the boxes with candidates in the same frame (label order)."""
    boxes, box_of_pair = np.unique(gt_rows, return_inverse=True)
    frames = gt_frame[boxes]
    order = np.lexsort((boxes, frames))
    first = np.r_[True, frames[order][1:] != frames[order][:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))
    position = np.empty(len(boxes), dtype=np.int64)
    position[order] = np.arange(len(order)) - start
    return position[box_of_pair]


def _thresholds(true_scores: np.ndarray, n_valid: int) -> np.ndarray:
    """The devkit's ``getThresholds``: the TP scores nearest to recall 0, 1/40, 2/40, ... (descending)."""
    v = np.sort(true_scores)[::-1]
    picked: list[float] = []
    current = 0.0
    for i, score in enumerate(v):
        left = (i + 1) / max(n_valid, 1)
        right = (i + 2) / max(n_valid, 1) if i < len(v) - 1 else left
        if (right - current) < (current - left) and i < len(v) - 1:
            continue
        picked.append(float(score))
        current += 1.0 / (N_SAMPLE_PTS - 1.0)
    return np.array(picked, dtype=np.float64)


def _in_dontcare(name: str, pred: dict, dontcare: dict) -> np.ndarray:
    """(K,) detections whose image box lies in a DontCare region by more than the class minimum of its own area."""
    det_boxes = _as_boxes(pred["bbox"])
    area = det_boxes[:, 3] * det_boxes[:, 4]

    def share(a, b):
        return bev_intersection(a, b) / np.maximum(a[:, 3] * a[:, 4], 1e-12)[:, None]

    i, _, value = same_group_overlaps(det_boxes, dontcare["box"], pred["frame"], dontcare["frame"], share)
    out = np.zeros(len(det_boxes), dtype=bool)
    out[i[value > MIN_OVERLAP[name]]] = True
    return out & (area > 0)
