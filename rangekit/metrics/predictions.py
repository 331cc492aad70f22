"""Predictions files, and the metrics of a shard folder's frames against them.

A predictions folder holds one ``<frame_id>.npz`` (``numpy.savez``) for every
frame of the shard folder, the frame id as the shard manifest names it, with:

- ``boxes`` (K, 7) float: x, y, z, length, width, height, heading in the
  shard's frame and convention (``boxes`` of a sample: sensor / vehicle
  frame, z at the box centre; m, rad);
- ``scores`` (K,) float;
- ``classes`` (K,) int: training class ids of the shard's class map (1..C);
- ``bbox`` (K, 4) float, optional, KITTI only: image boxes left, top, right,
  bottom (px), for the devkit's minimum-height filter on detections.

A frame without detections has a file with K = 0. A missing file, a file for
no frame of the shards, or a malformed array is an
:class:`~rangekit.errors.InputError` naming the file and the frame.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError, InputError
from ..shards.dataset import ShardDataset
from .kitti import kitti_detection
from .waymo import waymo_detection

WAYMO_TYPES: dict[str, int] = {"Vehicle": 1, "Pedestrian": 2, "Sign": 3, "Cyclist": 4}
"""Waymo class names -> the official label types (the shards' training ids differ: Cyclist 3, Sign 4)."""


@dataclass
class FramePredictions:
    """One frame's detections as read from its file."""

    boxes: np.ndarray  # (K, 7) float64
    scores: np.ndarray  # (K,) float64
    classes: np.ndarray  # (K,) int64 training ids
    bbox: np.ndarray | None  # (K, 4) float64 or None


def read_predictions(folder: str | Path, frame_ids: list[str]) -> list[FramePredictions]:
    """Each frame's predictions from ``folder/<frame_id>.npz``, in ``frame_ids`` order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("no such predictions folder (one <frame_id>.npz per frame)", folder)
    wanted = set(frame_ids)
    strays = sorted(p.name for p in folder.glob("*.npz") if p.stem not in wanted)
    if strays:
        raise InputError(f"{len(strays)} prediction files name no frame of the shards (first: {strays[0]})", folder)
    return [_read_frame(folder / f"{frame_id}.npz", frame_id) for frame_id in frame_ids]


def _read_frame(path: Path, frame_id: str) -> FramePredictions:
    if not path.is_file():
        raise InputError("missing predictions file for this frame (write one with K = 0 for no detections)", path, frame_id)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"not a readable .npz file: {exc}", path, frame_id) from None
    missing = [key for key in ("boxes", "scores", "classes") if key not in arrays]
    if missing:
        raise InputError(f"missing array(s) {', '.join(missing)} (needs boxes (K, 7), scores (K,), classes (K,))", path, frame_id)
    boxes = np.asarray(arrays["boxes"], dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 7)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise InputError(f"boxes must be (K, 7) x, y, z, length, width, height, heading; got shape {boxes.shape}", path, frame_id)
    k = len(boxes)
    scores, classes = arrays["scores"].reshape(-1), arrays["classes"].reshape(-1)
    if len(scores) != k or len(classes) != k:
        raise InputError(f"scores has {len(scores)} and classes {len(classes)} entries, boxes has {k} rows", path, frame_id)
    if k and not np.issubdtype(classes.dtype, np.integer):
        raise InputError(f"classes must be integer training ids, got dtype {classes.dtype}", path, frame_id)
    bad = ~np.isfinite(boxes).all(axis=1) | ~(boxes[:, 3:6] > 0).all(axis=1) | ~np.isfinite(scores.astype(np.float64))
    if bad.any():
        raise InputError(f"{int(bad.sum())} detections with a non-finite value or non-positive size (first: row {int(np.argmax(bad))})", path, frame_id)
    bbox = arrays.get("bbox")
    if bbox is not None:
        bbox = np.asarray(bbox, dtype=np.float64).reshape(-1, 4) if np.size(bbox) else np.zeros((0, 4))
        if len(bbox) != k:
            raise InputError(f"bbox has {len(bbox)} rows, boxes has {k}", path, frame_id)
    return FramePredictions(boxes, scores.astype(np.float64), classes.astype(np.int64), bbox)


def evaluate_shards(shards: str | Path, predictions: str | Path, metric: str | None = None) -> dict:
    """The metrics of every frame in a shard folder against a predictions folder.

    ``metric`` ``"waymo"`` (:func:`~rangekit.metrics.waymo_detection`) or
    ``"kitti"`` (:func:`~rangekit.metrics.kitti_detection`); by default the
    shards' dataset. Ground truth is the shards' ``boxes``, ``box_class`` and
    ``box_difficulty``; class ids are named by the shards' class map. From
    KITTI shards, difficulty is the stored level and boxes of ignored classes
    (id -1: Van, Truck, Person_sitting, ...) are of no evaluated class, so a
    detection on one is a false positive (the devkit spares Van for Car and
    Person_sitting for Pedestrian); read the label_2 files for the devkit's
    exact figures.
    """
    dataset = ShardDataset(shards)
    frame_ids = dataset.frame_ids
    samples = [dataset.sample(i) for i in range(len(dataset))]
    if not samples:
        raise InputError("the shard folder holds no frames", shards)
    meta = samples[0].meta
    metric = metric or meta.get("dataset")
    if metric not in ("waymo", "kitti"):
        raise ConfigError(f"no metric for dataset {metric!r}; pass metric='waymo' or metric='kitti'")
    names = _class_names(meta, shards)
    preds = read_predictions(predictions, frame_ids)
    for frame_id, frame in zip(frame_ids, preds):
        unknown = sorted(set(frame.classes.tolist()) - set(names))
        if unknown:
            raise InputError(f"class ids {unknown} are not in the shards' class map ({names})", Path(predictions) / f"{frame_id}.npz", frame_id)
    frame_of = np.concatenate([np.full(len(f.boxes), i, np.int64) for i, f in enumerate(preds)])
    gt_frame = np.concatenate([np.full(len(s["boxes"]), i, np.int64) for i, s in enumerate(samples)])
    pred_box = np.concatenate([f.boxes for f in preds]).reshape(-1, 7)
    pred_class = np.concatenate([f.classes for f in preds])
    scores = np.concatenate([f.scores for f in preds])
    gt_box = np.concatenate([s["boxes"] for s in samples]).astype(np.float64).reshape(-1, 7)
    gt_class = np.concatenate([s["box_class"] for s in samples]).astype(np.int64)
    gt_difficulty = np.concatenate([s["box_difficulty"] for s in samples]).astype(np.int64)
    if metric == "waymo":
        to_type = np.vectorize(lambda c: WAYMO_TYPES.get(names.get(int(c), ""), 0), otypes=[np.int64])
        return waymo_detection(pred_box, to_type(pred_class) if len(pred_class) else pred_class, scores, frame_of,
                               gt_box, to_type(gt_class) if len(gt_class) else gt_class, gt_frame, gt_difficulty)
    to_name = np.vectorize(lambda c: names.get(int(c), "Ignored"), otypes=[object])
    with_bbox = all(f.bbox is not None for f in preds)
    pred_bbox = np.concatenate([f.bbox for f in preds]).reshape(-1, 4) if with_bbox else None
    return kitti_detection(pred_box, to_name(pred_class).astype(str) if len(pred_class) else [], scores, frame_of,
                           gt_box, to_name(gt_class).astype(str) if len(gt_class) else [], gt_frame,
                           pred_bbox=pred_bbox, gt_difficulty=gt_difficulty)


def _class_names(meta: dict, where) -> dict[int, str]:
    """Training id -> class name from a sample's stored class map."""
    try:
        ids = meta["class_map"]["ids"]
    except (KeyError, TypeError):
        raise InputError("the shards' metadata holds no class map (class_map.ids)", where) from None
    names: dict[int, str] = {}
    for name, value in ids.items():
        if int(value) > 0:
            names.setdefault(int(value), str(name))
    return names
