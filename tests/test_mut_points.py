"""Mutation survivors of the point-cloud inputs (bench/mutation.py), killed by behaviour tests."""
from __future__ import annotations

import json
import math

import numpy as np

from rangekit.convert import ConvertConfig
from rangekit.datasets.points import PointsSource
from rangekit.synth import Scene, SensorSpec, simulate


def _labelled_scans(tmp_path, frames: int):
    spec = SensorSpec.uniform(16, fov_up=math.radians(15.0), fov_down=math.radians(-15.0), azimuth_steps=900)
    scan = simulate(spec, Scene.random(5), seed=5)
    scans, labels = tmp_path / "scans", tmp_path / "labels"
    scans.mkdir()
    labels.mkdir()
    for k in range(frames):
        np.column_stack([scan.points, scan.laser]).astype("<f4").tofile(scans / f"{k:06d}.bin")
        (labels / f"{k:06d}.json").write_text(json.dumps({"boxes": []}))
    return scans, {"columns": "x,y,z,intensity,ring", "labels": str(labels)}


def test_the_estimated_sensor_comes_from_the_clouds_of_the_frames_tried_not_their_labels(tmp_path):
    scans, options = _labelled_scans(tmp_path, 2)
    source = PointsSource(ConvertConfig("points", [str(scans)], input_options=options))
    assert source.sensor_stage() == "estimating the laser intrinsics from the first 2 frames"
    sensor, spans = source.sensor()
    assert "estimated from the first" in sensor["origin"]
    # the laser model is fitted to the points alone: the label files are no input of it
    assert [span.path for span in spans] == [str(scans / "000000.bin"), str(scans / "000001.bin")]


def test_a_conversion_with_an_intrinsics_file_has_no_estimation_stage(tmp_path):
    scans, options = _labelled_scans(tmp_path, 1)
    estimated = PointsSource(ConvertConfig("points", [str(scans)], input_options=options)).sensor()[0]
    intrinsics = tmp_path / "intrinsics.json"
    intrinsics.write_text(json.dumps(estimated["intrinsics"]))
    source = PointsSource(ConvertConfig("points", [str(scans)], input_options=options, intrinsics=str(intrinsics)))
    assert source.sensor_stage() is None
