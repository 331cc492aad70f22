"""Speed of writing a viewer recording, against the same arrays written with ``np.save``.

Input: the shipped fixture frame 0 (or ``--source``), opened once with
``rangekit.viz.open_view`` (the true intrinsics are passed, so no timing
includes the estimator). Timed, each ``--repeat`` times, best and median:

1. ``rangekit.viz.save_recording``: everything ``rangekit view frame --save`` logs
   (points, boxes, channels, mask, layers, labels, RCD fields, estimator fit, blueprint)
   into an .rrd file.
2. Baseline: ``np.save`` of the same arrays (points, channel tensor, mask, class and
   instance images, layers) into .npy files: the cost of merely writing the data.
3. The same recording with every ``target/*`` tensor (``--targets``).

Prints milliseconds, file sizes and ratios; asserts nothing.

    python bench/bench_viz.py [--source PATH] [--intrinsics FILE.json] [--repeat 10]
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from rangekit.viz import RcdOverlay, ViewOptions, open_view, save_recording

REPO = Path(__file__).resolve().parents[1]


def timed(fn, repeat: int) -> tuple[float, float]:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times) * 1e3, statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", type=Path, default=REPO / "fixtures" / "kitti")
    parser.add_argument("--intrinsics", type=Path, default=REPO / "fixtures" / "kitti" / "intrinsics_true.json")
    parser.add_argument("--repeat", type=int, default=10)
    args = parser.parse_args()

    plain = open_view(args.source, 0, ViewOptions(intrinsics=args.intrinsics))
    full = open_view(args.source, 0, ViewOptions(intrinsics=args.intrinsics, with_targets=True))
    arrays = {
        "points": plain.points,
        "tensor": plain.tensor,
        "mask": plain.mask,
        "class": plain.class_image,
        "instance": plain.instance_image,
        **{f"layer{k}": t for k, (t, _) in enumerate(plain.layers)},
    }
    print(f"frame: {args.source} [0]: {len(plain.points)} points, image {plain.mask.shape}, {len(plain.boxes)} boxes")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        rrd_best, rrd_median = timed(lambda: save_recording(plain, out / "frame.rrd", RcdOverlay()), args.repeat)
        targets_best, targets_median = timed(lambda: save_recording(full, out / "targets.rrd", RcdOverlay()), args.repeat)

        def save_npy():
            for name, value in arrays.items():
                np.save(out / f"{name}.npy", value)

        npy_best, npy_median = timed(save_npy, args.repeat)
        rrd_mb = (out / "frame.rrd").stat().st_size / 2**20
        targets_mb = (out / "targets.rrd").stat().st_size / 2**20
        npy_mb = sum((out / f"{name}.npy").stat().st_size for name in arrays) / 2**20
    print(f"{'what':34s} {'best ms':>9s} {'median ms':>10s} {'MiB':>7s}")
    print(f"{'np.save of the arrays (baseline)':34s} {npy_best:9.1f} {npy_median:10.1f} {npy_mb:7.1f}")
    print(f"{'save_recording':34s} {rrd_best:9.1f} {rrd_median:10.1f} {rrd_mb:7.1f}")
    print(f"{'save_recording --targets':34s} {targets_best:9.1f} {targets_median:10.1f} {targets_mb:7.1f}")
    print(f"recording / baseline (best): {rrd_best / npy_best:.2f}x; with targets: {targets_best / npy_best:.2f}x")


if __name__ == "__main__":
    main()
