"""Speed of rotated-box IoU and of decoding one KITTI-size frame (64 x 2048).

IoU: rangekit's own clipping (float64, vectorised over pairs) against
OpenCV's ``rotatedRectangleIntersection`` + ``contourArea`` (one call per
pair), on the same random overlapping pairs, with the largest disagreement
of each against a Monte Carlo estimate of that pair; then the
metrics-shaped case, 1,000 frames of 50 x 30 boxes. Decoding: ``detect`` on
a simulated street (KITTI's HDL-64E geometry) with perfect outputs (the
frame's targets), noisy ones and an untrained network's (the default caps
bound those), by grouping and by NMS, beside
``pixel_boxes`` alone (the floor every method pays). Prints figures and
ratios; asserts nothing.

    python bench/bench_decode.py [--repeat 3] [--pairs 20000]
"""
from __future__ import annotations

import argparse
import math

import cv2
import numpy as np

from rangekit.assembly import assemble
from rangekit.box_iou import _pair_intersection as own_areas  # the clipping itself, pair by pair
from rangekit.box_iou import bev_intersection, bev_iou
from rangekit.datasets.kitti import CLASS_MAP
from rangekit.decode import detect, pixel_boxes, target_outputs
from rangekit.synth import Scene, SensorSpec, simulate
from rangekit.targets import build_sample
from timing import best_of


def random_pairs(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    def boxes():
        out = np.zeros((count, 7))
        out[:, 0:2] = rng.uniform(-2.0, 2.0, (count, 2))
        out[:, 3:6] = rng.uniform(0.5, 5.0, (count, 3))
        out[:, 6] = rng.uniform(-math.pi, math.pi, count)
        return out

    return boxes(), boxes()


def opencv_areas(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(len(a))
    for k, (p, q) in enumerate(zip(a, b)):
        first = ((p[0], p[1]), (p[3], p[4]), math.degrees(p[6]))
        second = ((q[0], q[1]), (q[3], q[4]), math.degrees(q[6]))
        _, points = cv2.rotatedRectangleIntersection(first, second)
        out[k] = 0.0 if points is None or len(points) < 3 else cv2.contourArea(cv2.convexHull(points))
    return out


def monte_carlo_area(p: np.ndarray, q: np.ndarray, rng: np.random.Generator, samples: int = 2_000_000) -> float:
    local = rng.uniform(-0.5, 0.5, (samples, 2)) * p[3:5]
    c, s = math.cos(p[6]), math.sin(p[6])
    dx = p[0] + c * local[:, 0] - s * local[:, 1] - q[0]
    dy = p[1] + s * local[:, 0] + c * local[:, 1] - q[1]
    c, s = math.cos(q[6]), math.sin(q[6])
    inside = (np.abs(c * dx + s * dy) <= q[3] / 2) & (np.abs(-s * dx + c * dy) <= q[4] / 2)
    return float(inside.mean() * p[3] * p[4])


def bench_iou(repeat: int, pairs: int) -> None:
    rng = np.random.default_rng(0)
    a, b = random_pairs(rng, pairs)
    own_time = best_of(repeat, lambda: own_areas(a, b))
    cv_time = best_of(repeat, lambda: opencv_areas(a, b))
    own, opencv = own_areas(a, b), opencv_areas(a, b)
    worst = int(np.argmax(np.abs(own - opencv)))
    truth = monte_carlo_area(a[worst], b[worst], rng)
    print(f"IoU pairs/s: own {pairs / own_time:,.0f}, OpenCV {pairs / cv_time:,.0f} (own / OpenCV {cv_time / own_time:.2f}x)")
    print(f"  largest own-OpenCV area gap {abs(own[worst] - opencv[worst]):.4f} m^2 on pair {worst}: own {own[worst]:.4f}, "
          f"OpenCV {opencv[worst]:.4f}, Monte Carlo (2M samples) {truth:.4f}")
    square, turned = np.array([[0, 0, 0, 1, 1, 1, 0.0]]), np.array([[0, 0, 0, 1, 1, 1, math.pi / 4]])
    exact = 2 * (math.sqrt(2) - 1)
    print(f"  unit square vs itself at 45 deg (exact {exact:.12f}): own {bev_intersection(square, turned)[0, 0]:.12f}, "
          f"OpenCV {opencv_areas(square, turned)[0]:.12f}")
    frames = [(scene_boxes(rng, 50), scene_boxes(rng, 30)) for _ in range(1000)]
    matrices = best_of(repeat, lambda: [bev_iou(p, g) for p, g in frames])
    print(f"1,000 frames x (50 x 30) BEV IoU matrices: {matrices:.2f} s ({matrices:.2f} ms/frame)")


def scene_boxes(rng: np.random.Generator, count: int) -> np.ndarray:
    boxes = np.zeros((count, 7))
    boxes[:, 0:2] = rng.uniform(-60.0, 60.0, (count, 2))
    boxes[:, 3:6] = rng.uniform([3.5, 1.5, 1.4], [5.0, 2.0, 1.8], (count, 3))
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, count)
    return boxes


def noisy_outputs(sample, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The frame's targets blurred as a half-trained network's: soft scores, 5 cm / 0.05 rad box noise."""
    outputs = target_outputs(sample.tensors, 3)
    shape = sample["mask"].shape
    outputs["class_scores"] = np.clip(outputs["class_scores"] * 0.8 + rng.uniform(0, 0.3, outputs["class_scores"].shape), 0, 1).astype(np.float32)
    for name in ("top_same", "left_same"):
        outputs[name] = np.clip(outputs[name] * 0.8 + rng.uniform(0, 0.3, shape), 0, 1).astype(np.float32)
    outputs["box_relative"] = outputs["box_relative"] + rng.normal(0, 0.05, outputs["box_relative"].shape).astype(np.float32)
    return outputs


def garbage_outputs(sample, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """An untrained network's: every class near 0.5, same-object scores and boxes at random."""
    shape = sample["mask"].shape
    relative = rng.normal(0.0, 1.0, (7, *shape)).astype(np.float32)
    relative[3:6] = np.abs(relative[3:6]) + 1.0
    return {"class_scores": rng.uniform(0.3, 0.7, (3, *shape)).astype(np.float32),
            "top_same": rng.uniform(0, 1, shape).astype(np.float32), "left_same": rng.uniform(0, 1, shape).astype(np.float32),
            "box_relative": relative}


def bench_detect(repeat: int) -> None:
    spec = SensorSpec.hdl64e(azimuth_steps=2048)
    scan = simulate(spec, Scene.random(3), seed=3)
    sample = build_sample(assemble(scan.points, spec.intrinsics()), scan.boxes, CLASS_MAP, meta={"frame_id": "street"})
    image, mask = sample["range_image"], sample["mask"]
    foreground = int(np.count_nonzero(sample["target/class"] > 0))
    print(f"detect on a {mask.shape[0]} x {mask.shape[1]} street: {int(mask.sum())} valid pixels, {foreground} on "
          f"{int(((sample['box_class'] > 0) & (sample['box_pixels'] > 0)).sum())} boxes of training classes")
    floor = best_of(repeat, lambda: pixel_boxes(image, sample["target/box_relative"]))
    print(f"  pixel_boxes (every pixel): {floor * 1e3:.1f} ms")
    rng = np.random.default_rng(1)
    cases = (("perfect outputs", target_outputs(sample.tensors, 3), repeat), ("noisy outputs", noisy_outputs(sample, rng), repeat),
             ("garbage outputs", garbage_outputs(sample, rng), 1))
    for label, outputs, times in cases:
        for method in ("group", "nms"):
            found = detect(outputs, image, mask, method=method, full_sweep=True)
            seconds = best_of(times, lambda: detect(outputs, image, mask, method=method, full_sweep=True))
            print(f"  {label}, {method}: {seconds * 1e3:.1f} ms/frame ({seconds / floor:.1f}x pixel_boxes), {len(found['boxes'])} boxes")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--pairs", type=int, default=20000)
    args = parser.parse_args()
    bench_iou(args.repeat, args.pairs)
    bench_detect(args.repeat)


if __name__ == "__main__":
    main()
