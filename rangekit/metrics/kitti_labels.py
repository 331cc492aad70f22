"""The KITTI devkit's own inputs as arrays for :func:`~rangekit.metrics.kitti_detection`.

Ground truth from ``label_2`` and detections in the devkit's result format
(label_2 rows with a 16th field, the score), both read by
:func:`rangekit.io.kitti.read_labels` and carried into each frame's velodyne
frame through its ``calib`` file, so they compare with rangekit's boxes.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.kitti import read_calib, read_labels


def kitti_ground_truth(split: str | Path, frame_ids: list[str]) -> dict[str, np.ndarray]:
    """Keyword arrays for ``kitti_detection`` from ``split/label_2`` and ``split/calib``.

    Frame k of the result is ``frame_ids[k]``. Returns ``gt_box``, ``gt_class``,
    ``gt_frame``, ``gt_bbox``, ``gt_occlusion``, ``gt_truncation``,
    ``dontcare_bbox`` and ``dontcare_frame``.
    """
    split = Path(split)
    boxes, names, frames, bbox, occlusion, truncation, dontcare, dontcare_frame = [], [], [], [], [], [], [], []
    for k, frame_id in enumerate(frame_ids):
        labels, regions = read_labels(split / "label_2" / f"{frame_id}.txt", read_calib(split / "calib" / f"{frame_id}.txt"))
        boxes.append(labels.params)
        names.append(labels.class_names)
        frames.append(np.full(len(labels), k, np.int64))
        bbox.append(labels.attrs.get("bbox2d", np.zeros((0, 4))))
        occlusion.append(labels.attrs.get("occlusion", np.zeros(0, np.int64)))
        truncation.append(labels.attrs.get("truncation", np.zeros(0)))
        dontcare.append(regions)
        dontcare_frame.append(np.full(len(regions), k, np.int64))
    return {
        "gt_box": np.concatenate(boxes).reshape(-1, 7), "gt_class": np.concatenate(names).astype(str),
        "gt_frame": np.concatenate(frames), "gt_bbox": np.concatenate(bbox).reshape(-1, 4),
        "gt_occlusion": np.concatenate(occlusion).astype(np.int64), "gt_truncation": np.concatenate(truncation).astype(np.float64),
        "dontcare_bbox": np.concatenate(dontcare).reshape(-1, 4), "dontcare_frame": np.concatenate(dontcare_frame),
    }


def kitti_results(results: str | Path, split: str | Path, frame_ids: list[str]) -> dict[str, np.ndarray]:
    """Keyword arrays for ``kitti_detection`` from devkit result files ``results/<frame_id>.txt``.

    Each row is a label_2 row plus the score; boxes are carried into the
    velodyne frame with ``split/calib``. Returns ``pred_box``, ``pred_class``,
    ``pred_score``, ``pred_frame`` and ``pred_bbox``. A row without a score
    is an :class:`~rangekit.errors.InputError` naming the file.
    """
    results, split = Path(results), Path(split)
    boxes, names, scores, frames, bbox = [], [], [], [], []
    for k, frame_id in enumerate(frame_ids):
        path = results / f"{frame_id}.txt"
        labels, _ = read_labels(path, read_calib(split / "calib" / f"{frame_id}.txt"))
        score = labels.attrs.get("score", np.zeros(0))
        if np.isnan(score).any():
            raise InputError(f"{int(np.isnan(score).sum())} rows without a score (the 16th field)", path, frame_id)
        boxes.append(labels.params)
        names.append(labels.class_names)
        scores.append(score)
        frames.append(np.full(len(labels), k, np.int64))
        bbox.append(labels.attrs.get("bbox2d", np.zeros((0, 4))))
    return {
        "pred_box": np.concatenate(boxes).reshape(-1, 7), "pred_class": np.concatenate(names).astype(str),
        "pred_score": np.concatenate(scores).astype(np.float64), "pred_frame": np.concatenate(frames),
        "pred_bbox": np.concatenate(bbox).reshape(-1, 4),
    }
