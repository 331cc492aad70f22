"""Speed and accuracy of the Hough intrinsics estimator and of LaserIntrinsics.assign on real KITTI scans.

Baseline measured in the same run: the naive spherical projection most
range-view code uses (rows binned linearly in elevation between fixed field
of view limits, +3 to -25 degrees, columns in azimuth), 64 x 2048. For each
scan it prints, in milliseconds on one core (wall clock, best of --repeat):

* naive projection (row and column of every point): the floor,
* estimate_intrinsics on the shuffled scan (with its CPU time),
* assign with the estimated intrinsics, at 2048 columns and at the native
  width (steady state; the first call also builds the row lookup table,
  timed separately),

and, against the true rows from KITTI's storage order, the share of points
each method puts in the right row and the share that keeps a pixel of its
own. Asserts nothing.

    python bench/bench_intrinsics.py [--repeat 5] [--frames 000000 000001 000002]
"""
from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np

from rangekit import estimate_intrinsics
from rangekit.io.kitti import read_velodyne
from rangekit.sensor import LaserIntrinsics

REPO = Path(__file__).resolve().parents[1]
VELODYNE = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data")) / "kitti/training/velodyne"
ALICE_LRI_S = 50.0
"""ALICE-LRI's reported time per KITTI scan on this class of machine (the issue's figure, not measured here)."""


def naive_projection(points: np.ndarray, height: int = 64, width: int = 2048, fov_up: float = 3.0, fov_down: float = -25.0):
    """RangeNet++-style rows from a fixed vertical field of view and columns from azimuth."""
    up, down = math.radians(fov_up), math.radians(fov_down)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    depth = np.sqrt(x * x + y * y + z * z)
    pitch = np.arcsin(z / depth)
    yaw = np.arctan2(y, x)
    row = np.clip(np.floor((up - pitch) / (up - down) * height), 0, height - 1).astype(np.int32)
    col = np.floor((math.pi - yaw) / (2 * math.pi) * width).astype(np.int32) % width
    return row, col


def true_rows(points: np.ndarray) -> np.ndarray:
    """KITTI stores each laser's points contiguously; a row starts where the azimuth in [0, 2 pi) drops."""
    azimuth = np.mod(np.arctan2(points[:, 1], points[:, 0]), 2 * math.pi)
    return np.cumsum(np.r_[False, np.diff(azimuth) < -math.pi])


def best_of(fn, repeat: int) -> tuple[float, object]:
    best, out = math.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def own_pixel_share(row: np.ndarray, col: np.ndarray, width: int) -> float:
    return len(np.unique(row.astype(np.int64) * width + col)) / len(row)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--frames", nargs="+", default=["000000", "000001", "000002"])
    args = parser.parse_args()
    print(f"{'frame':>7} {'points':>7} | {'naive':>7} {'estimate':>9} {'(cpu)':>7} {'assign':>7} {'native':>7} "
          f"{'1st call':>8} | {'est/naive':>9} {'asg/naive':>9} | {'rows ok naive / ours':>21} | "
          f"{'own pixel naive / ours@native':>30}")
    for frame in args.frames:
        points = read_velodyne(VELODYNE / f"{frame}.bin")
        truth = true_rows(points)
        shuffled = points[np.random.default_rng(0).permutation(len(points))]
        t_naive, (n_row, n_col) = best_of(lambda: naive_projection(points), args.repeat)
        cpu0 = time.process_time()
        t_est, intr = best_of(lambda: estimate_intrinsics(shuffled), args.repeat)
        cpu_est = (time.process_time() - cpu0) / args.repeat
        fresh = LaserIntrinsics.from_json(intr.to_json())
        start = time.perf_counter()
        fresh.assign(points, 2048)
        t_first = time.perf_counter() - start
        t_asg, (row, _) = best_of(lambda: intr.assign(points, 2048), 4 * args.repeat)
        native = intr.azimuth_steps
        t_nat, (row_n, col_n) = best_of(lambda: intr.assign(points, native), 4 * args.repeat)
        # The naive projection's rows, renumbered to the laser that most of each of its rows holds, for fairness.
        naive_ok = max(np.mean(n_row == truth), np.mean(n_row == truth + int(np.median(n_row - truth))))
        print(
            f"{frame:>7} {len(points):>7} | {t_naive * 1e3:7.2f} {t_est * 1e3:9.1f} {cpu_est * 1e3:7.1f} "
            f"{t_asg * 1e3:7.2f} {t_nat * 1e3:7.2f} {t_first * 1e3:8.1f} | {t_est / t_naive:9.1f} "
            f"{t_asg / t_naive:9.2f} | {naive_ok * 100:9.2f}% / {np.mean(row == truth) * 100:7.3f}% | "
            f"{own_pixel_share(n_row, n_col, 2048) * 100:13.1f}% / {own_pixel_share(row_n, col_n, native) * 100:7.3f}%"
        )
    clouds = [read_velodyne(VELODYNE / f"{frame}.bin") for frame in args.frames]
    t_joint, joint = best_of(lambda: estimate_intrinsics(clouds), 1)
    ok = [np.mean(joint.rows(c) == true_rows(c)) * 100 for c in clouds]
    print(f"all {len(clouds)} frames voting together: {t_joint * 1e3:.0f} ms, {joint.num_lasers} lasers, true rows "
          + " / ".join(f"{v:.3f}%" for v in ok))
    print(f"targets: estimate <= 1000 ms per scan on one core, assign <= 5 ms; "
          f"ALICE-LRI's ~{ALICE_LRI_S:.0f} s per scan (reported, not run here) is {ALICE_LRI_S / t_est:.0f}x our estimate")


if __name__ == "__main__":
    main()
