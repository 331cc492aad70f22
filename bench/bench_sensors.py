"""Estimation time per sweep and row accuracy of the Hough estimator on simulated and real sensors.

Cases: one hard sweep of each simulated sensor (:func:`rangekit.synth.road_scene.hard_sweep`:
open road, ego car, no shot grid; truth = the simulator's laser, scored on the
points at least 2 m from the spin axis), the three real KITTI frames (truth
from storage order) and the shared Ouster OS-0-128 scan (truth rows shipped
with it), whichever are present. Each estimate gets the shuffled points and
no laser count. Per case it prints the lasers found (against the true count),
the share of points in their true row (rows are compared by index, as a
user sees them) and the best wall-clock time of ``--repeat`` estimates (ms,
after one warm-up estimate that pays the imports), and the least CPU time of this
process (``time.process_time``, ms) over them, which other jobs on the machine disturb less.

``--baseline REF`` measures the estimator of git revision REF (default: the
commit this branch started from) on the very same inputs in the same run: its
``rangekit`` is exported to a temporary folder and run in a child process, and
the two estimators alternate run by run, so both see the same machine load.
Asserts nothing.

    python bench/bench_sensors.py [--repeat 3] [--baseline 7bd3169] [--seed 0]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data"))
BASELINE = "7bd3169"
"""The commit before the height-curve seeding (the estimator the issue measured)."""


def kitti_rows(points: np.ndarray) -> np.ndarray:
    """KITTI stores each laser's points contiguously; a row starts where the azimuth in [0, 2 pi) drops."""
    azimuth = np.mod(np.arctan2(points[:, 1], points[:, 0]), 2 * math.pi)
    return np.cumsum(np.r_[False, np.diff(azimuth) < -math.pi])


def build_cases(seed: int) -> dict[str, dict[str, np.ndarray]]:
    """Every case's shuffled points, their true rows, the scored points and the true laser count."""
    from rangekit.synth.road_scene import hard_sweep
    from rangekit.synth.sensors import SENSORS

    cases = {}
    for name in SENSORS:
        scan = hard_sweep(name, seed)
        scored = np.hypot(scan.points[:, 0], scan.points[:, 1]) >= 2.0
        cases[f"sim {name}"] = {"points": scan.points, "truth": scan.laser, "scored": scored,
                                "lasers": np.array(scan.spec.num_lasers)}
    for frame in ("000000", "000001", "000002"):
        path = SHARED / f"kitti/training/velodyne/{frame}.bin"
        if path.exists():
            points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
            cases[f"kitti {frame}"] = {"points": points, "truth": kitti_rows(points),
                                       "scored": np.ones(len(points), bool), "lasers": np.array(64)}
    path = SHARED / "ouster/os0-128.bin"
    if path.exists():
        points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
        truth = np.load(SHARED / "ouster/os0-128_truth.npz")["row"]
        cases["ouster os0-128"] = {"points": points, "truth": truth, "scored": np.ones(len(points), bool),
                                   "lasers": np.array(128)}
    for i, case in enumerate(cases.values()):
        order = np.random.default_rng(i).permutation(len(case["points"]))
        case["shuffled"] = case["points"][order]
    return cases


def estimate_once(case: dict[str, np.ndarray]) -> dict:
    """One estimate of the importable ``rangekit`` on a case: lasers, true-row share, wall and CPU time (ms),
    prior count."""
    from rangekit import estimate_intrinsics

    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        intr = estimate_intrinsics(case["shuffled"])
    except Exception as exc:  # a refusal is a result here: the bench reports it
        return {"lasers": 0, "rows": 0.0, "ms": (time.perf_counter() - start) * 1e3,
                "cpu_ms": (time.process_time() - cpu_start) * 1e3, "error": f"{type(exc).__name__}: {exc}"[:60]}
    ms = (time.perf_counter() - start) * 1e3
    cpu_ms = (time.process_time() - cpu_start) * 1e3
    scored = case["scored"]
    rows = float(np.mean(intr.rows(case["points"][scored]) == case["truth"][scored]))
    prior = getattr(intr, "prior_rows", lambda: {})()
    return {"lasers": intr.num_lasers, "rows": rows, "ms": ms, "cpu_ms": cpu_ms, "prior": len(prior)}


def serve(cases_file: Path) -> None:
    """Child process: estimate the case named on each line of stdin, answer with one JSON line."""
    cases = load(cases_file)
    estimate_once(next(iter(cases.values())))  # warm-up: imports and first-call costs
    print("ready", flush=True)
    for line in sys.stdin:
        print(json.dumps(estimate_once(cases[line.strip()])), flush=True)


class Baseline:
    """The estimator of git revision ``ref`` in a child process, asked case by case (interleaved timing)."""

    def __init__(self, cases: dict[str, dict[str, np.ndarray]], ref: str):
        self.tmp = tempfile.TemporaryDirectory()
        tree = Path(self.tmp.name)
        archive = subprocess.run(["git", "-C", str(REPO), "archive", ref, "rangekit"], check=True,
                                 capture_output=True).stdout
        with tarfile.open(fileobj=BytesIO(archive)) as tar:
            tar.extractall(tree)
        save(cases, tree / "cases.npz")
        self.child = subprocess.Popen([sys.executable, __file__, "--serve", str(tree / "cases.npz")],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tree,
                                      env=dict(os.environ, PYTHONPATH=str(tree)))
        assert self.child.stdout.readline().strip() == "ready"

    def estimate(self, name: str) -> dict:
        self.child.stdin.write(name + "\n")
        self.child.stdin.flush()
        return json.loads(self.child.stdout.readline())

    def close(self) -> None:
        self.child.stdin.close()
        self.child.wait()
        self.tmp.cleanup()


def best(results: list[dict]) -> dict:
    """The first result with the least time (the runs agree on everything else), with the least CPU time of all."""
    return dict(min(results, key=lambda r: r["ms"]), cpu_ms=min(r.get("cpu_ms", math.nan) for r in results))


def save(cases: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    flat = {f"{name}|{key}": value for name, case in cases.items() for key, value in case.items()}
    np.savez(path, **flat)


def load(path: Path) -> dict[str, dict[str, np.ndarray]]:
    cases: dict[str, dict[str, np.ndarray]] = {}
    with np.load(path) as data:
        for key in data.files:
            name, field = key.split("|")
            cases.setdefault(name, {})[field] = data[key]
    return cases


def cell(result: dict | None, lasers: int) -> str:
    if result is None:
        return f"{'-':>34}"
    if result.get("error"):
        return f"{result['error'][:34]:>34}"
    return f"{result['lasers']:>4}/{lasers:<4} {result['rows'] * 100:8.3f}% {result['ms']:8.0f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="scene and noise seed of the simulated sweeps")
    parser.add_argument("--baseline", default=BASELINE, help="git revision to compare with ('' for none)")
    parser.add_argument("--serve", type=Path, help=argparse.SUPPRESS)  # the baseline's child process
    args = parser.parse_args()
    if args.serve:
        serve(args.serve)
        return
    sys.path.insert(0, str(REPO))
    cases = build_cases(args.seed)
    estimate_once(next(iter(cases.values())))  # warm-up: imports and first-call costs
    old = Baseline(cases, args.baseline) if args.baseline else None
    after, before = {}, {}
    try:
        for name, case in cases.items():  # before and now alternate, so both see the same machine load
            runs_now, runs_old = [], []
            for _ in range(args.repeat):
                runs_now.append(estimate_once(case))
                if old:
                    runs_old.append(old.estimate(name))
            after[name] = best(runs_now)
            if old:
                before[name] = best(runs_old)
    finally:
        if old:
            old.close()
    label = f"before ({args.baseline})" if args.baseline else "before"
    print(f"{'case':<16} {'points':>7} | {label + ': lasers, rows, time':>34} | {'now: lasers, rows, time':>34} "
          f"| {'prior':>5} | {'speed-up':>8} | {'cpu ms: before, now':>19}")
    for name, case in cases.items():
        lasers = int(case["lasers"])
        now, then = after[name], before.get(name)
        ratio = f"{then['ms'] / now['ms']:7.1f}x" if then and not then.get("error") else f"{'-':>8}"
        cpu = f"{then['cpu_ms'] if then else math.nan:8.0f}, {now['cpu_ms']:8.0f}"
        print(f"{name:<16} {len(case['points']):>7} | {cell(then, lasers)} | {cell(now, lasers)} | "
              f"{now.get('prior', 0):>5} | {ratio} | {cpu:>19}")
    print("rows: share of the scored points (simulated: >= 2 m from the axis) in their true row; "
          "prior: lasers flagged seeded / height-curve / height-prior; target <= 1000 ms per sweep")


if __name__ == "__main__":
    main()
