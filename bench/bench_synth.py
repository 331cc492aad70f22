"""Speed of the sensor simulator: one HDL-64E scan (64 x 4000 shots) in a random street.

Baselines measured in the same run: the same ray cast with every ray tested
against every box (no azimuth-sector culling), and reading the simulated
scan back from a KITTI ``.bin``. Prints seconds and ratios; asserts nothing.

    python bench/bench_synth.py [--repeat 3]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from rangekit.io.kitti import read_velodyne
from rangekit.synth import Scene, SensorSpec, simulate, write_kitti
from rangekit.synth.simulate import _slab
from timing import best_of


def brute_force_cast(spec: SensorSpec, scene: Scene) -> np.ndarray:
    """Nearest box hit of every ray, testing all rays against all boxes."""
    steps = spec.azimuth_steps
    azimuth = (spec.azimuth_offset[:, None] + np.arange(steps)[None, :] * spec.azimuth_step).reshape(-1)
    inclination = np.repeat(spec.inclination, steps)
    cos_inc = np.cos(inclination)
    origin = np.stack([np.zeros_like(azimuth), np.zeros_like(azimuth), np.repeat(spec.height, steps)])
    direction = np.stack([cos_inc * np.cos(azimuth), cos_inc * np.sin(azimuth), np.sin(inclination)])
    best = np.full(len(azimuth), np.inf)
    for params in np.vstack([scene.structures, scene.objects.params]):
        t, _ = _slab(params, origin, direction)
        np.minimum(best, t, out=best)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    spec, scene = SensorSpec.hdl64e(), Scene.random(0)
    scan = simulate(spec, scene, 0)
    rays = spec.num_lasers * spec.azimuth_steps
    solids = len(scene.structures) + len(scene.objects)
    sim = best_of(args.repeat, lambda: simulate(spec, scene, 0))
    brute = best_of(args.repeat, lambda: brute_force_cast(spec, scene))
    with tempfile.TemporaryDirectory() as tmp:
        write_kitti(tmp, [scan])
        path = Path(tmp) / "training" / "velodyne" / "000000.bin"
        read = best_of(args.repeat, lambda: read_velodyne(path))
    print(f"scene: {solids} solids; scan: {rays} rays -> {len(scan)} points (best of {args.repeat})")
    print(f"simulate (culled cast + noise + reflectance): {sim * 1e3:8.1f} ms  {rays / sim / 1e6:6.2f} M rays/s")
    print(f"baseline brute-force cast (boxes only):       {brute * 1e3:8.1f} ms  -> simulate is {brute / sim:5.2f}x faster")
    print(f"baseline read_velodyne of the written .bin:   {read * 1e3:8.1f} ms  -> simulate costs {sim / read:6.1f} reads")


if __name__ == "__main__":
    main()
