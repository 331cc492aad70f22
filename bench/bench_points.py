"""Generic point-cloud inputs: reader time per frame by format, ring fit against the Hough estimator.

Readers: one simulated HDL-32E-like sweep (nuScenes layout, x, y, z, intensity,
ring) written as a raw ``.bin``, a ``.npy`` and PCD (binary, binary_compressed,
ascii) and PLY files, each read with ``rangekit.io.points.read_points``; the
baseline measured in the same run is ``np.fromfile`` of the ``.bin`` (no checks).
Estimation: the same sweep's laser model from its ring column
(``calibration.ring_fit``) against the Hough estimator on its points alone, with
the share of points whose row is their true laser, also with an ego car under
the sensor (returns at 1-2.5 m, the lower lasers on flat road only); and the real Ouster OS-0-128
scan (``../shared/data/ouster``) with its beam as the ring column, against its
factory inclinations. Prints milliseconds and ratios; asserts nothing.

    python bench/bench_points.py [--repeat 5]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from rangekit.calibration.hough import hough_estimate
from rangekit.calibration.ring_fit import fit_rings
from rangekit.errors import EstimationError
from rangekit.io.points import PointLayout, read_points
from rangekit.synth import Scene, SensorSpec, simulate

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data"))
RING = PointLayout(("x", "y", "z", "intensity", "ring"))


def best_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * min(times)


def write_formats(folder: Path, points: np.ndarray, ring: np.ndarray) -> dict[str, Path]:
    import open3d as o3d

    paths = {"bin": folder / "f.bin", "npy": folder / "f.npy"}
    table = np.column_stack([points, ring]).astype("<f4")
    table.tofile(paths["bin"])
    np.save(paths["npy"], table)
    cloud = o3d.t.geometry.PointCloud()
    cloud.point["positions"] = o3d.core.Tensor(np.ascontiguousarray(points[:, :3]))
    cloud.point["intensity"] = o3d.core.Tensor(np.ascontiguousarray(points[:, 3:4]))
    cloud.point["ring"] = o3d.core.Tensor(ring.astype(np.uint16).reshape(-1, 1))
    for name, kwargs in (("pcd binary", {}), ("pcd binary_compressed", {"compressed": True}),
                         ("pcd ascii", {"write_ascii": True})):
        paths[name] = folder / f"{name.replace(' ', '_')}.pcd"
        o3d.t.io.write_point_cloud(str(paths[name]), cloud, **kwargs)
    paths["ply"] = folder / "f.ply"
    o3d.t.io.write_point_cloud(str(paths["ply"]), cloud)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    spec = SensorSpec.uniform(32, fov_up=math.radians(10.67), fov_down=math.radians(-30.67), azimuth_steps=1084)
    scan = simulate(spec, Scene.random(3), seed=1)
    n = len(scan.points)
    print(f"simulated HDL-32E-like sweep: {n} points, 32 lasers x 1084 shots")
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_formats(Path(tmp), scan.points, scan.laser)
        base = best_ms(lambda: np.fromfile(paths["bin"], "<f4").reshape(-1, 5), args.repeat)
        print(f"{'reader':<24} {'ms/frame':>9} {'vs fromfile':>11}")
        print(f"{'np.fromfile (baseline)':<24} {base:>9.2f} {1.0:>10.1f}x")
        for name, path in paths.items():
            ms = best_ms(lambda: read_points(path, RING), args.repeat)
            print(f"{name:<24} {ms:>9.2f} {ms / base:>10.1f}x")

    street = Scene.random(3, ground_z=-1.84)
    ego = [0.0, 0.0, -1.35, 4.6, 1.9, 1.0, 0.0]  # the car under the sensor: ego returns at 1-2.5 m
    with_ego = dataclasses.replace(street, structures=np.vstack([street.structures, ego]),
                                   structure_albedo=np.r_[street.structure_albedo, 0.3])
    ego_spec = dataclasses.replace(spec, min_range=0.5)
    sweeps = {"street": (spec, scan), "street + ego car": (ego_spec, simulate(ego_spec, with_ego, seed=2))}
    print(f"\nestimation, one sweep            {'ms':>8} {'lasers':>6} {'rows right':>10} {'max incl err [deg]':>18}")
    for label, (truth, sweep) in sweeps.items():
        ring_ms = best_ms(lambda: fit_rings([(sweep.points, sweep.laser)]), max(1, args.repeat // 2))
        fit = fit_rings([(sweep.points, sweep.laser)])
        ring_row = np.argsort(fit.rings)[sweep.laser]  # each point's row from its ring number (rings[row] = ring)
        print(f"{label + ', ring fit':<32} {ring_ms:>8.0f} {fit.intrinsics.num_lasers:>6} "
              f"{np.mean(ring_row == sweep.laser):>10.2%} "
              f"{np.degrees(np.abs(fit.intrinsics.inclination - truth.inclination)).max():>18.4f}")
        try:
            hough_ms = best_ms(lambda: hough_estimate([sweep.points]), 1)
            hough = hough_estimate([sweep.points]).intrinsics
        except EstimationError as exc:
            print(f"{label + ', hough':<32} fails: {exc}")
            continue
        same = hough.num_lasers == truth.num_lasers
        right = np.mean(hough.rows(sweep.points) == sweep.laser) if same else float("nan")
        err = np.degrees(np.abs(hough.inclination - truth.inclination)).max() if same else float("nan")
        print(f"{label + ', hough (no ring)':<32} {hough_ms:>8.0f} {hough.num_lasers:>6} {right:>10.2%} {err:>18.4f}"
              f"   ring fit / hough: {ring_ms / hough_ms:.2f}x the time")

    ouster = SHARED / "ouster"
    if (ouster / "os0-128.bin").exists():
        points = np.fromfile(ouster / "os0-128.bin", "<f4").reshape(-1, 4)
        rows = np.load(ouster / "os0-128_truth.npz")["row"]
        altitude = np.array(json.loads((ouster / "os0-128_sensor.json").read_text())["beam_altitude_angles_deg"])
        ms = best_ms(lambda: fit_rings([(points, rows)]), 1)
        real = fit_rings([(points, rows)])
        print(f"\nOuster OS-0-128 (real), channel as ring: {ms:.0f} ms, {real.intrinsics.num_lasers} lasers, "
              f"{real.intrinsics.azimuth_steps} shots, rows right {np.mean(np.argsort(real.rings)[rows] == rows):.2%}, "
              f"inclinations within {np.abs(np.degrees(real.intrinsics.inclination) - altitude).max():.5f} deg of the "
              "factory calibration")


if __name__ == "__main__":
    main()
