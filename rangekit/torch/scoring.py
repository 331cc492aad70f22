"""Moderate BEV AP at 40 recall points, interpolated: the figure ``examples/train_rcd.py`` reports as ``bev_ap``.

The devkit's R40 (``rangekit.metrics.kitti_detection``) samples one score
threshold per 1/40 of recall that a true positive reaches and counts the
missing points as precision 0, so with fewer than 40 ground-truth boxes of a
class even perfect detections score n / 40 (the two fixture frames: Car
15 / 40, Pedestrian and Cyclist 0). A memorisation check on a few frames
needs the interpolated figure instead, computed here:

Per class: ground truth of that class at difficulty easy or moderate (0, 1)
must be found; hard and unknown ones (2, -1) are ignored (a detection on one
is neither a hit nor a false alarm). Detections of all frames, best score
first, each take the unmatched ground-truth box of their class with the
highest BEV IoU at or above the class's threshold (Car 0.7, others 0.5).
AP is the mean over recall 1/40, 2/40, ..., 1 of the best precision at that
recall or more (1.0 for perfect detections of any number of boxes). It
leaves out the devkit's 2D-box-height rules and its neighbouring-class
(Van for Car) handling; the devkit's own figures are reported beside it.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..box_iou import bev_iou

IOU_THRESHOLDS = {"Car": 0.7, "Vehicle": 0.7}
DEFAULT_IOU = 0.5
MODERATE = (0, 1)
RECALL_POINTS = np.linspace(1 / 40, 1.0, 40)


def bev_ap(names: dict[int, str], predictions: Sequence[dict[str, np.ndarray]],
           truths: Sequence[dict[str, np.ndarray]]) -> dict[str, Any]:
    """``{"bev_ap": mean over classes present, "per_class": {name: AP}}`` of per-frame boxes.

    ``predictions[f]``: ``boxes`` (K, 7), ``scores`` (K,), ``classes`` (K,)
    (``rangekit.decode.detect``); ``truths[f]``: ``boxes`` (M, 7),
    ``classes`` (M,) training ids, ``difficulty`` (M,). A class is present
    when it has at least one moderate ground-truth box.
    """
    per_class = {}
    for ident, name in sorted(names.items()):
        ap = _class_ap(predictions, truths, ident, IOU_THRESHOLDS.get(name, DEFAULT_IOU))
        if ap is not None:
            per_class[name] = ap
    mean = float(np.mean(list(per_class.values()))) if per_class else 0.0
    return {"bev_ap": mean, "per_class": per_class}


def _class_ap(predictions, truths, ident: int, threshold: float) -> float | None:
    scored = []  # (score, frame, detection index)
    care_count = 0
    for f, (pred, truth) in enumerate(zip(predictions, truths)):
        of_class = np.asarray(truth["classes"]) == ident
        care_count += int((of_class & np.isin(truth["difficulty"], MODERATE)).sum())
        for k in np.flatnonzero(np.asarray(pred["classes"]) == ident):
            scored.append((-float(pred["scores"][k]), f, int(k)))
    if care_count == 0:
        return None
    scored.sort()
    matched = [np.zeros(len(t["classes"]), dtype=bool) for t in truths]
    hits = []
    for _, f, k in scored:
        truth = truths[f]
        of_class = np.flatnonzero(np.asarray(truth["classes"]) == ident)
        if len(of_class) == 0:
            hits.append(0)
            continue
        iou = bev_iou(np.asarray(predictions[f]["boxes"][k:k + 1], np.float64), np.asarray(truth["boxes"][of_class], np.float64))[0]
        care = np.isin(np.asarray(truth["difficulty"])[of_class], MODERATE)
        open_care = care & ~matched[f][of_class] & (iou >= threshold)
        if open_care.any():
            matched[f][of_class[np.argmax(np.where(open_care, iou, -1))]] = True
            hits.append(1)
        elif (~care & (iou >= threshold)).any():
            continue  # on an ignored box: neither hit nor false alarm
        else:
            hits.append(0)
    hits_arr = np.asarray(hits, dtype=np.float64)
    true_pos = np.cumsum(hits_arr)
    precision = true_pos / np.arange(1, len(hits_arr) + 1) if len(hits_arr) else np.zeros(0)
    recall = true_pos / care_count
    best = [precision[recall >= r].max() if (recall >= r).any() else 0.0 for r in RECALL_POINTS]
    return float(np.mean(best))
