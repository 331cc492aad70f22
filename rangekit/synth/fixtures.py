"""The shipped KITTI-layout fixtures: ``python -m rangekit.synth fixtures/kitti`` rewrites them.

Two street scans of one HDL-64E-like unit at 2000 shots per revolution
(about KITTI's own density), written by :func:`rangekit.synth.write_kitti`
under ``ROOT/training``, plus ``ROOT/intrinsics_true.json``, the sensor's
true geometry (readable with ``LaserIntrinsics.from_json``), so estimates
can be checked.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..atomic import write_atomic
from .kitti_writer import write_kitti
from .scene import Scene
from .simulate import SimScan, simulate
from .spec import SensorSpec

FIXTURE_SCENES = (0, 1)
"""Scene and noise seed of each fixture frame."""

FIXTURE_AZIMUTH_STEPS = 2000


def fixture_scans() -> list[SimScan]:
    """The simulated scans behind the fixtures (deterministic)."""
    spec = SensorSpec.hdl64e(azimuth_steps=FIXTURE_AZIMUTH_STEPS)
    return [simulate(spec, Scene.random(seed), seed) for seed in FIXTURE_SCENES]


def make_fixtures(root: str | Path) -> list[Path]:
    """Write the fixture frames under ``root``; returns every file written."""
    root = Path(root)
    scans = fixture_scans()
    frame_ids = write_kitti(root, scans)
    truth = root / "intrinsics_true.json"
    write_atomic(truth, (json.dumps(truth_dict(scans[0].spec), indent=2, sort_keys=True) + "\n").encode())
    split = root / "training"
    files = [split / folder / f"{frame_id}.{ext}" for frame_id in frame_ids
             for folder, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt"))]
    return files + [truth]


def truth_dict(spec: SensorSpec) -> dict:
    """The sensor's true geometry in the keys ``LaserIntrinsics.from_json`` reads."""
    return {
        "num_lasers": spec.num_lasers,
        "azimuth_steps": spec.azimuth_steps,
        "inclination": [float(v) for v in spec.inclination],
        "height": [float(v) for v in spec.height],
        "azimuth_offset": [float(v) for v in spec.azimuth_offset],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m rangekit.synth", description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="KITTI object root to write (e.g. fixtures/kitti)")
    args = parser.parse_args(argv)
    for path in make_fixtures(args.root):
        print(f"{path}  {path.stat().st_size} bytes")
