"""Speed of assembly + box targets on a real KITTI scan, and of augmentation per sample.

Baseline measured in the same run: the naive spherical projection most range-view
code uses (rows binned linearly in elevation between fixed field-of-view limits,
columns in azimuth, points written farthest first so the closest wins), producing
the same 8-channel 64 x 2048 tensor, mask and point index. rangekit's assembly
uses the laser model instead, keeps every displaced point in extra layers and
counts every point; the targets add the per-pixel box targets of docs/targets.md.
Also prints the peak memory allocated while assembling and building targets,
beyond the output itself. Prints milliseconds and ratios; asserts nothing.
Runs on one core (numpy's own threads are not used by these operations).

    python bench/bench_assembly.py [--frame PATH.bin] [--intrinsics FILE.json] [--repeat 30]
"""
from __future__ import annotations

import argparse
import math
import os
import time
import tracemalloc
from pathlib import Path

import numpy as np

from rangekit import augment
from rangekit.datasets.kitti import CLASS_MAP as KITTI_CLASSES
from rangekit.assembly import assemble
from rangekit.io import kitti
from rangekit.sensor import LaserIntrinsics
from rangekit.targets import build_sample

REPO = Path(__file__).resolve().parents[1]
SHARED_KITTI = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data")) / "kitti"


def naive_projection(points: np.ndarray, height: int = 64, width: int = 2048, fov_up: float = 3.0, fov_down: float = -25.0):
    """The usual spherical projection: (8, H, W) float32 channels, mask, point index."""
    up, down = math.radians(fov_up), math.radians(fov_down)
    xyz = points[:, :3]
    depth = np.linalg.norm(xyz, 2, axis=1)
    yaw = np.arctan2(xyz[:, 1], xyz[:, 0])
    pitch = np.arcsin(xyz[:, 2] / depth)
    col = np.clip(np.floor(0.5 * (1.0 - yaw / np.pi) * width), 0, width - 1).astype(np.int64)
    row = np.clip(np.floor((up - pitch) / (up - down) * height), 0, height - 1).astype(np.int64)
    order = np.argsort(depth)[::-1]
    row, col = row[order], col[order]
    tensor = np.zeros((8, height, width), dtype=np.float32)
    for channel, values in enumerate((depth, points[:, 3], None, pitch, yaw, xyz[:, 0], xyz[:, 1], xyz[:, 2])):
        if values is not None:
            tensor[channel, row, col] = values[order]
    index = np.full((height, width), -1, dtype=np.int32)
    index[row, col] = order
    return tensor, index >= 0, index


def timed(repeat: int, fn) -> tuple[float, float]:
    """(best, median) milliseconds of ``repeat`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * min(times), 1e3 * float(np.median(times))


def peak_beyond_output(fn) -> tuple[float, float]:
    """(peak MB allocated during ``fn``, MB of its result still held at the end)."""
    tracemalloc.start()
    result = fn()
    held, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del result
    return peak / 1e6, held / 1e6


def _mb(sample) -> float:
    return sum(v.nbytes for v in sample.tensors.values()) / 1e6


def frame_and_intrinsics(args) -> tuple[kitti.Frame, LaserIntrinsics, str]:
    if args.frame:
        path = Path(args.frame)
        root = path.parents[1]
    else:
        root = SHARED_KITTI / "training"
        if not root.is_dir():
            root = REPO / "fixtures" / "kitti" / "training"
        path = sorted((root / "velodyne").glob("*.bin"))[0]
    ds = kitti.KittiDataset(root)
    frame = ds[ds.frame_ids.index(path.stem)]
    if args.intrinsics:
        return frame, LaserIntrinsics.from_json(args.intrinsics), args.intrinsics
    from rangekit.calibration.hough import estimate_intrinsics

    return frame, estimate_intrinsics([ds[i].points for i in range(min(len(ds), 3))]), f"estimated from {root}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frame", help="a KITTI velodyne .bin inside ROOT/training/velodyne (default: the first shared frame)")
    parser.add_argument("--intrinsics", help="a LaserIntrinsics JSON (default: estimated from the frames)")
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args()
    frame, intrinsics, origin = frame_and_intrinsics(args)
    points, boxes = frame.points, frame.boxes
    print(f"frame {frame.source}: {len(points)} points, {len(boxes)} boxes; intrinsics {origin}")

    image = assemble(points, intrinsics, width=2048)
    print(f"stats at width 2048: {image.stats}")
    native = assemble(points, intrinsics, width="native")
    print(f"native width {native.full_width}: layer 0 holds {native.stats['layer0'] / len(points):.4%} of the points")

    rows = [
        ("naive spherical projection (baseline)", timed(args.repeat, lambda: naive_projection(points))),
        ("assemble", timed(args.repeat, lambda: assemble(points, intrinsics, width=2048))),
        ("  of which intrinsics.assign", timed(args.repeat, lambda: intrinsics.assign(points, 2048))),
        ("build_sample (targets)", timed(args.repeat, lambda: build_sample(image, boxes, KITTI_CLASSES))),
        ("assemble + build_sample", timed(args.repeat, lambda: build_sample(assemble(points, intrinsics, width=2048), boxes, KITTI_CLASSES))),
        ("naive spherical projection (again)", timed(args.repeat, lambda: naive_projection(points))),
    ]
    print(f"\n{'64 x 2048, one core':40s} {'best ms':>9s} {'median ms':>10s}")
    for name, (best, median) in rows:
        print(f"{name:40s} {best:9.2f} {median:10.2f}")
    naive = min(rows[0][1][0], rows[-1][1][0])
    total = rows[4][1][0]
    print(f"ratio (assemble + targets) / naive projection, best times: {total / naive:.2f}")

    for name, fn in (
        ("assemble", lambda: assemble(points, intrinsics, width=2048)),
        ("build_sample", lambda: build_sample(image, boxes, KITTI_CLASSES)),
    ):
        peak, held = peak_beyond_output(fn)
        print(f"memory, {name}: peak {peak:.1f} MB allocated, {held:.1f} MB of it the result: {peak - held:.1f} MB of intermediates")

    sample = build_sample(image, boxes, KITTI_CLASSES, meta={"frame_id": frame.frame_id})
    single = build_sample(assemble(points, intrinsics, width=2048, layers=1), boxes, KITTI_CLASSES)
    front = build_sample(assemble(points, intrinsics, width=2048, fov="front90"), boxes, KITTI_CLASSES)
    policy = augment.AugmentPolicy(flip_probability=0.5, seed=0)
    print(f"\naugment, per sample ({_mb(sample):.1f} MB of tensors, {int(sample['layers/layer'].max(initial=0))} extra layers, {len(sample['layers/points'])} points in them)")
    augment_rows = [
        ("flip, 64 x 2048", timed(args.repeat, lambda: augment.flip(sample))),
        ("shift 100 columns, 64 x 2048 (roll)", timed(args.repeat, lambda: augment.shift(sample, 100))),
        ("flip, front90 64 x 512", timed(args.repeat, lambda: augment.flip(front))),
        ("shift 100 columns, front90 (window)", timed(args.repeat, lambda: augment.shift(front, 100))),
        ("AugmentPolicy (flip p=0.5 + shift), 64 x 2048", timed(args.repeat, lambda: policy(sample))),
        ("baseline: copy of every tensor, 64 x 2048", timed(args.repeat, lambda: sample.copy())),
        (f"flip, 64 x 2048, no extra layer ({_mb(single):.1f} MB)", timed(args.repeat, lambda: augment.flip(single))),
        ("shift 100 columns, same", timed(args.repeat, lambda: augment.shift(single, 100))),
        ("baseline: copy of every tensor, same", timed(args.repeat, lambda: single.copy())),
    ]
    for name, (best, median) in augment_rows:
        print(f"{name:46s} {best:9.2f} {median:10.2f}")


if __name__ == "__main__":
    main()
