"""Time the Waymo and KITTI detection metrics on 1,000 frames x 50 predictions and 30 ground-truth boxes.

Predictions are noisy copies of the boxes (some twice) plus false positives, so
matching meets real competition. Prints seconds per metric.

    python bench/bench_metrics.py [--frames 1000]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from rangekit.metrics import kitti_detection, waymo_detection

SIZES = {1: (4.5, 1.9, 1.6), 2: (0.9, 0.8, 1.8), 3: (1.8, 0.7, 1.7)}


def scene(frames: int, n_pred: int, n_gt: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Flat arrays: ground truth spread over 70 m around the sensor, predictions near them and anywhere."""
    rng = np.random.default_rng(seed)
    m = frames * n_gt
    gt_class = rng.choice([1, 2, 3], m, p=[0.7, 0.2, 0.1])
    size = np.array([SIZES[c] for c in gt_class]) * rng.uniform(0.9, 1.1, (m, 1))
    gt = np.column_stack([rng.uniform(-70, 70, (m, 2)), rng.uniform(-1, 1, m), size, rng.uniform(-np.pi, np.pi, m)])
    gt_frame = np.repeat(np.arange(frames), n_gt)
    n_near = int(n_pred * 0.8)
    pick = (np.arange(frames)[:, None] * n_gt + rng.integers(0, n_gt, (frames, n_near))).reshape(-1)
    noise = rng.normal(0, [0.15, 0.15, 0.05, 0.05, 0.05, 0.05, 0.1], (len(pick), 7))
    near = gt[pick] + noise
    near[:, 3:6] = np.abs(near[:, 3:6])
    k_far = frames * (n_pred - n_near)
    far_class = rng.choice([1, 2, 3], k_far)
    far = np.column_stack([rng.uniform(-70, 70, (k_far, 2)), np.zeros(k_far), [SIZES[c] for c in far_class], rng.uniform(-np.pi, np.pi, k_far)])
    pred = np.concatenate([near, far])
    pred_class = np.concatenate([gt_class[pick], far_class])
    pred_frame = np.concatenate([gt_frame[pick], np.repeat(np.arange(frames), n_pred - n_near)])
    return {
        "pred": pred, "pred_class": pred_class, "pred_frame": pred_frame, "score": rng.uniform(0, 1, len(pred)).astype(np.float32),
        "gt": gt, "gt_class": gt_class, "gt_frame": gt_frame, "difficulty": rng.integers(1, 3, m),
        "pred_bbox": _image_boxes(rng, len(pred)), "gt_bbox": _image_boxes(rng, m),
        "occlusion": rng.integers(0, 3, m), "truncation": rng.uniform(0, 0.6, m),
    }


def _image_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) left, top, right, bottom image boxes 15..120 px high."""
    left, top = rng.uniform(0, 1200, n), rng.uniform(0, 250, n)
    return np.column_stack([left, top, left + rng.uniform(10, 200, n), top + rng.uniform(15, 120, n)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    args = parser.parse_args()
    data = scene(args.frames, 50, 30)
    waymo_type = {1: 1, 2: 2, 3: 4}  # vehicle, pedestrian, cyclist
    start = time.perf_counter()
    waymo = waymo_detection(data["pred"], np.vectorize(waymo_type.get)(data["pred_class"]), data["score"], data["pred_frame"],
                            data["gt"], np.vectorize(waymo_type.get)(data["gt_class"]), data["gt_frame"], data["difficulty"])
    waymo_seconds = time.perf_counter() - start
    names = np.array(["", "Car", "Pedestrian", "Cyclist"])
    start = time.perf_counter()
    kitti = kitti_detection(data["pred"], names[data["pred_class"]], data["score"], data["pred_frame"], data["gt"], names[data["gt_class"]],
                            data["gt_frame"], pred_bbox=data["pred_bbox"], gt_bbox=data["gt_bbox"],
                            gt_occlusion=data["occlusion"], gt_truncation=data["truncation"])
    kitti_seconds = time.perf_counter() - start
    print(f"{args.frames} frames x 50 predictions, 30 boxes")
    print(f"waymo_detection: {waymo_seconds:.2f} s (vehicle LEVEL_2 AP {waymo['OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2']['AP']:.3f})")
    print(f"kitti_detection: {kitti_seconds:.2f} s (Car bev moderate R40 {kitti['Car/bev/moderate/R40']:.3f})")


if __name__ == "__main__":
    main()
