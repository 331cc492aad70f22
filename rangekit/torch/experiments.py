"""Simulator frames as shard folders, for the model's learning checks (no torch needed here).

:func:`synthetic_shards` simulates street scans with :mod:`rangekit.synth`
(HDL-64E-like sensor at the fixtures' 2000 shots per revolution, one scene and
noise seed per frame), writes them in KITTI's layout with the sensor's true
intrinsics and converts them, so held-out frames can be made in any number.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from ..convert import ConvertConfig, convert
from ..convert.config import RunOptions
from ..synth import Scene, SensorSpec, simulate, write_kitti
from ..synth.fixtures import FIXTURE_AZIMUTH_STEPS, truth_dict


def synthetic_shards(folder: str | Path, seeds: Sequence[int], fov: str = "front90", workers: int = 1) -> Path:
    """Convert simulated frames (scene and noise seed ``seeds``) into ``folder/shards``; returns that folder."""
    folder = Path(folder)
    spec = SensorSpec.hdl64e(azimuth_steps=FIXTURE_AZIMUTH_STEPS)
    scans = [simulate(spec, Scene.random(seed), seed) for seed in seeds]
    root = folder / "kitti"
    write_kitti(root, scans)
    truth = root / "intrinsics_true.json"
    truth.write_text(json.dumps(truth_dict(spec), indent=2, sort_keys=True) + "\n")
    out = folder / "shards"
    convert(ConvertConfig(dataset="kitti", inputs=[str(root)], fov=fov, intrinsics=str(truth)), out,
            RunOptions(workers=workers))
    return out
