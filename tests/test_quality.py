"""Quality gates: wrong laser models and frames from another sensor fail loudly instead of writing shards.

Each case is one that converted with exit 0 before the gates: the wrong
output is made by rangekit's simulator (another sensor's scan, another
sensor's intrinsics) and the gate must name what it measured.
"""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from rangekit.cli.main import app
from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.errors import ConfigError
from rangekit.quality import QualityError, QualityGates, check_estimate, check_frame, frame_fractions, measured_shot_grid
from rangekit.sensor import LaserIntrinsics
from rangekit.shards import ShardDataset
from rangekit.synth import Scene, SensorSpec, simulate, write_kitti

from conftest import FIXTURES, require_shared
from test_convert import INTRINSICS, kitti_copy

OTHER_SENSOR = SensorSpec.uniform(32, fov_up=math.radians(22.5), fov_down=math.radians(-22.5), azimuth_steps=1024)
"""An Ouster-like 32-beam sensor with twice the fixture sensor's vertical field of view."""


def plain(text: str) -> str:
    return re.sub(r"\s+", " ", text)


@pytest.fixture
def mixed_root(tmp_path):
    """The two fixture frames plus frame 000002 recorded by another sensor (OTHER_SENSOR)."""
    root = kitti_copy(tmp_path / "mixed", 2)
    write_kitti(root, [simulate(OTHER_SENSOR, Scene.random(5), seed=5)], first_index=2)
    return root


def test_a_frame_from_another_sensor_fails_its_gate_naming_frame_and_measure(tmp_path, mixed_root):
    config = ConvertConfig("kitti", [str(mixed_root)], intrinsics=str(INTRINSICS), frames_per_shard=1)
    with pytest.raises(QualityError) as info:
        convert(config, tmp_path / "out", RunOptions(workers=1))
    error = info.value
    assert error.record == "000002" and error.path.endswith("velodyne/000002.bin")
    assert [f.gate for f in error.failures] == ["max_outside_vertical_fov_fraction"]
    assert 0.3 < error.failures[0].measured < 0.5  # the other sensor's beams above +2 and below -25 degrees
    assert "--accept-low-quality" in str(error) and "--intrinsics" in str(error)


def test_skip_bad_lists_the_gated_frame_and_accept_low_quality_records_it(tmp_path, mixed_root):
    base = dict(intrinsics=str(INTRINSICS), frames_per_shard=1)
    skipped = convert(ConvertConfig("kitti", [str(mixed_root)], skip_bad=True, **base), tmp_path / "skip",
                      RunOptions(workers=1)).manifest
    assert [f.frame_id for f in skipped.frames] == ["000000", "000001"]
    assert [s.frame_id for s in skipped.skipped] == ["000002"]
    assert "outside the lasers' vertical field of view" in skipped.skipped[0].reason

    accepted = convert(ConvertConfig("kitti", [str(mixed_root)], accept_low_quality=True, **base), tmp_path / "accept",
                       RunOptions(workers=1)).manifest
    assert [f.frame_id for f in accepted.frames] == ["000000", "000001", "000002"]
    assert accepted.quality["accept_low_quality"] is True
    assert list(accepted.quality["frame_failures"]) == ["000002"]
    assert accepted.quality["frame_failures"]["000002"][0]["gate"] == "max_outside_vertical_fov_fraction"
    on_disk = json.loads((tmp_path / "accept" / "manifest.json").read_text())
    assert on_disk["quality"]["frame_failures"]["000002"][0]["measured"] > 0.3
    assert len(ShardDataset(tmp_path / "accept")) == 3


def test_another_sensors_intrinsics_fail_the_row_and_view_gates(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 1)
    other = tmp_path / "other.json"
    OTHER_SENSOR.intrinsics().to_json(other)
    with pytest.raises(QualityError) as info:
        convert(ConvertConfig("kitti", [str(root)], intrinsics=str(other)), tmp_path / "out", RunOptions(workers=1))
    gates = {f.gate: f.measured for f in info.value.failures}
    # 64 beams squeezed into 32 rows: each row holds far more points than its laser fires in a turn
    assert gates["max_row_fill"] > 5
    assert gates["max_outside_vertical_fov_fraction"] > 0.02


def test_forcing_the_wrong_laser_count_fails_the_estimate_gate(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 2)
    config = ConvertConfig("kitti", [str(root)], num_lasers=32)
    with pytest.raises(QualityError) as info:
        convert(config, tmp_path / "out", RunOptions(workers=1))
    failure = {f.gate: f for f in info.value.failures}["min_inlier_fraction"]
    assert 0.4 < failure.measured < 0.6  # 32 lines explain about half of 64 lasers' points
    assert "laser intrinsics" in str(info.value)
    assert not (tmp_path / "out").exists()  # a run that failed before any shard leaves nothing behind


def test_the_estimate_gates_pass_the_simulators_true_geometry_and_read_a_calibrated_file(tmp_path):
    truth = LaserIntrinsics.from_json(INTRINSICS)
    assert check_estimate(truth, QualityGates(num_lasers=64)) == []
    assert [f.gate for f in check_estimate(truth, QualityGates(num_lasers=32))] == ["num_lasers"]
    # A calibration file whose estimate explained nothing (the 1 laser with 2 m RMS, flagged ok):
    one = LaserIntrinsics(inclination=truth.inclination[:1], height=truth.height[:1], azimuth_offset=[0.0],
                          azimuth_steps=2000, diagnostics={"method": "hough", "inlier_fraction": 0.97, "per_laser": {
                              "residual_rms_mm": [2000.0], "inclination_sigma_mrad": [0.01], "flags": [[]]}})
    one.to_json(tmp_path / "one.json")
    gates = {f.gate for f in check_estimate(LaserIntrinsics.from_json(tmp_path / "one.json"), QualityGates())}
    assert gates == {"min_lasers", "max_residual_rms_mm"}
    root = kitti_copy(tmp_path / "kitti", 1)
    with pytest.raises(QualityError, match="residual RMS"):
        convert(ConvertConfig("kitti", [str(root)], intrinsics=str(tmp_path / "one.json")), tmp_path / "out",
                RunOptions(workers=1))


def test_frame_fractions_take_layers_inside_the_crop_and_invalid_points_over_the_sweep():
    # The assembly sets invalid and out-of-view points aside over the whole sweep, before it crops.
    stats = {"input": 1000, "outside_crop": 600, "layer0": 300, "extra_layers": 60, "dropped": 20,
             "nonfinite": 10, "zero_range": 5, "outside_vertical_fov": 5}
    share = frame_fractions(stats)
    assert share == {"layer0": 300 / 380, "extra": 80 / 380, "invalid": 0.015, "outside_vertical_fov": 0.005}
    assert check_frame(stats, QualityGates()) == []
    tight = QualityGates(min_layer0_fraction=0.8, max_outside_vertical_fov_fraction=0.004)
    assert [f.gate for f in check_frame(stats, tight)] == ["min_layer0_fraction", "max_outside_vertical_fov_fraction"]
    assert check_frame({"input": 10, "outside_crop": 10}, tight) == []


def test_an_organised_cloud_with_no_return_zeros_passes_cropped_to_the_front(tmp_path):
    """A driver's organised cloud keeps a (0, 0, 0) point for each shot without a return (22 % of the
    real Ouster scan's pixels); --fov front90 must not count the whole sweep's zeros against the crop."""
    root = kitti_copy(tmp_path / "kitti", 1)
    scan = root / "training" / "velodyne" / "000000.bin"
    points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
    np.concatenate([points, np.zeros((len(points) // 4, 4), dtype="<f4")]).tofile(scan)
    for fov in ("full", "front90"):
        result = convert(ConvertConfig("kitti", [str(root)], intrinsics=str(INTRINSICS), fov=fov), tmp_path / fov,
                         RunOptions(workers=1))
        stats = result.manifest.frames[0].stats
        assert stats["zero_range"] == len(points) // 4
        assert abs(frame_fractions(stats)["invalid"] - 0.2) < 1e-3


def test_gate_options_are_checked_when_the_config_is_built(tmp_path):
    with pytest.raises(ConfigError, match="unknown quality gates"):
        ConvertConfig("kitti", [str(tmp_path)], gates={"max_row_filling": 2})
    with pytest.raises(ConfigError, match="finite non-negative"):
        ConvertConfig("kitti", [str(tmp_path)], gates={"max_row_fill": float("nan")})
    with pytest.raises(ConfigError, match="NAME=VALUE"):
        QualityGates().with_overrides(["max_row_fill"])
    assert QualityGates().with_overrides(["max_row_fill=3", "min_lasers=8"]).max_row_fill == 3.0


def test_cli_convert_of_a_folder_with_a_foreign_frame_fails_unless_skipped_or_accepted(tmp_path, mixed_root):
    runner = CliRunner()
    base = ["convert", "kitti", str(mixed_root), "--intrinsics", str(INTRINSICS), "--frames-per-shard", "1",
            "--workers", "1"]
    failed = runner.invoke(app, base + ["--out", str(tmp_path / "a")], env={"COLUMNS": "400"})
    assert failed.exit_code == 2
    text = plain(failed.output)
    assert "velodyne/000002.bin [000002]" in text and "max_outside_vertical_fov_fraction" in text
    assert "Traceback" not in failed.output

    skipped = runner.invoke(app, base + ["--out", str(tmp_path / "b"), "--skip-bad"], env={"COLUMNS": "400"})
    assert skipped.exit_code == 0, skipped.output
    assert "skipped" in skipped.output and "000002.bin [000002]" in plain(skipped.output)

    accepted = runner.invoke(app, base + ["--out", str(tmp_path / "c"), "--accept-low-quality"], env={"COLUMNS": "400"})
    assert accepted.exit_code == 0, accepted.output
    assert "frames below a quality gate (accepted)" in plain(accepted.output)


def test_cli_prints_the_estimates_flagged_lasers_and_refuses_a_wrong_preset(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 2)
    runner = CliRunner()
    ok = runner.invoke(app, ["convert", "kitti", str(root), "--out", str(tmp_path / "ok"), "--workers", "1"],
                       env={"COLUMNS": "400"})
    assert ok.exit_code == 0, ok.output
    # The fixtures' flat street shows the lowest lasers over a short span only: the estimator flags them.
    assert "laser intrinsics: 64 lasers" in ok.output and "low confidence rows: 53 (short-span)" in plain(ok.output)
    wrong = runner.invoke(app, ["calibrate", "kitti", str(root), "--out", str(tmp_path / "cal" / "x.json"),
                                "--sensor", "hdl-32e"], env={"COLUMNS": "400"})
    assert wrong.exit_code == 2
    assert "min_inlier_fraction" in plain(wrong.output)
    assert not (tmp_path / "cal" / "x.json").exists() and (tmp_path / "cal" / "x.hough.png").is_file()
    clash = runner.invoke(app, ["convert", "kitti", str(root), "--out", str(tmp_path / "z"), "--sensor", "vlp-16",
                                "--num-lasers", "64"])
    assert clash.exit_code == 2 and "vlp-16 has 16 lasers" in plain(clash.output)


def test_row_fill_is_not_judged_against_a_placeholder_shot_grid():
    truth = LaserIntrinsics.from_json(INTRINSICS)
    assert measured_shot_grid(truth) == truth.azimuth_steps  # a calibration file's grid is taken as measured
    truth.diagnostics = {"method": "hough", "warnings": ["no regular shot grid ..."]}
    assert measured_shot_grid(truth) is None
    stats = {"input": 100, "layer0": 100, "max_row_points": 10 ** 6}
    assert check_frame(stats, QualityGates(), None) == []
    assert [f.gate for f in check_frame(stats, QualityGates(), 2048)] == ["max_row_fill"]
    assert np.isclose(check_frame(stats, QualityGates(), 2048)[0].measured, 10 ** 6 / 2048)


def test_an_estimate_that_found_few_lasers_fails_on_the_frames_it_cannot_explain(tmp_path):
    """The issue's 32-laser sweep that got 6 lasers: here frame 0 (the only estimation frame) shows just the
    top 6 of 64 lasers (as road-only lower lasers hide from the estimator); the full frames after it fail."""
    from rangekit.synth.fixtures import fixture_scans

    scans = fixture_scans()
    first = scans[0]
    keep = first.laser < 6
    partial = type(first)(first.points[keep], first.laser[keep], first.shot[keep], first.surface[keep],
                          first.box_index[keep], first.boxes, first.spec, first.seed)
    root = tmp_path / "kitti"
    write_kitti(root, [partial, scans[1]])
    with pytest.raises(QualityError) as info:
        convert(ConvertConfig("kitti", [str(root)], intrinsics_frames=1, frames_per_shard=1), tmp_path / "out",
                RunOptions(workers=1))
    assert info.value.record == "000001"
    gates = {f.gate: f.measured for f in info.value.failures}
    assert gates["max_outside_vertical_fov_fraction"] > 0.5  # 58 of 64 lasers lie below the 6 rows found
    sensor = json.loads((tmp_path / "out" / ".rangekit" / "sensor.json").read_text())["sensor"]
    assert LaserIntrinsics.from_dict(sensor["intrinsics"]).num_lasers == 6


def test_the_progress_display_names_the_estimation_step(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 1)
    result = CliRunner().invoke(app, ["convert", "kitti", str(root), "--out", str(tmp_path / "out"), "--workers", "1"],
                                env={"COLUMNS": "400"})
    assert result.exit_code == 0, result.output
    assert "estimating the laser intrinsics from the first 1 frames" in result.output
    assert re.search(r"\d+\.\d s sensor \(intrinsics\), \d+\.\d s frames \(\d+\.\d frames/s written\)", plain(result.output))


def test_the_sensor_presets_match_the_real_sensors_laser_counts(kitti_root):
    """The presets of the sensors the shared data comes from pass on their own real scans."""
    from rangekit.io.kitti import read_velodyne
    from rangekit.calibration.hough import estimate_intrinsics
    from rangekit.quality import SENSOR_PRESETS

    kitti = estimate_intrinsics(read_velodyne(kitti_root / "training" / "velodyne" / "000000.bin"))
    assert check_estimate(kitti, QualityGates(num_lasers=SENSOR_PRESETS["hdl-64e"])) == []
    ouster = require_shared("ouster/os0-128.bin")
    scan = estimate_intrinsics(np.fromfile(ouster, dtype="<f4").reshape(-1, 4))
    assert check_estimate(scan, QualityGates(num_lasers=SENSOR_PRESETS["os-128"])) == []


def test_a_zero_threshold_is_a_strict_gate_and_failures_say_what_was_expected():
    strict = QualityGates(max_outside_vertical_fov_fraction=0, max_invalid_fraction=0)
    stats = {"input": 100, "layer0": 99, "outside_vertical_fov": 1}
    (failure,) = check_frame(stats, strict)
    assert failure.describe() == ("share of points outside the lasers' vertical field of view: measured 0.01, "
                                  "expected at most 0 (max_outside_vertical_fov_fraction)")
    count = check_estimate(LaserIntrinsics.from_json(INTRINSICS), QualityGates(num_lasers=32))[0]
    assert count.describe() == "lasers found: measured 64, expected 32 (num_lasers)"
    (collided,) = check_frame({"input": 100, "layer0": 80, "extra_layers": 20}, QualityGates(min_layer0_fraction=1))
    assert collided.describe() == "share of the kept points in layer 0: measured 0.8, expected at least 1 (min_layer0_fraction)"


def test_gates_hold_at_their_thresholds_and_judge_a_frame_of_one_point():
    at = {"input": 10, "layer0": 2, "extra_layers": 8}  # layer-0 share 0.2, extra share 0.8: both exactly at the limit
    assert check_frame(at, QualityGates()) == []
    assert [f.gate for f in check_frame({"input": 1, "outside_vertical_fov": 1}, QualityGates())] == [
        "max_outside_vertical_fov_fraction"]
    assert frame_fractions({"input": 5, "nonfinite": 5})["layer0"] == 0.0  # nothing kept: no share to speak of


def test_a_continuum_of_beams_fails_the_inclination_confidence_gate():
    """300 beams 0.13 degrees apart (a scan pattern with no distinct lasers, as a solid-state lidar's): the
    estimator still finds lines, but it cannot state their angles apart with confidence, and the gate says so.
    (Since the height-curve seeding it even puts the rows right; the gate still refuses the angles.)"""
    from rangekit.calibration.hough import estimate_intrinsics

    spec = SensorSpec.uniform(300, fov_up=math.radians(15), fov_down=math.radians(-25), azimuth_steps=600)
    estimate = estimate_intrinsics(simulate(spec, Scene.random(0), seed=0).points)
    failures = {f.gate: f for f in check_estimate(estimate, QualityGates())}
    assert failures["max_inclination_sigma_ratio"].measured > QualityGates().max_inclination_sigma_ratio


def test_two_beams_closer_than_their_uncertainty_fail_the_confidence_gate():
    two = LaserIntrinsics(inclination=[0.0, -0.001], height=[0.1, 0.1], azimuth_offset=[0.0, 0.0], azimuth_steps=2000,
                          diagnostics={"method": "hough", "inlier_fraction": 1.0, "per_laser": {
                              "residual_rms_mm": [1.0, 1.0], "inclination_sigma_mrad": [0.5, 0.1], "flags": [[], []]}})
    ratio = {f.gate: f.measured for f in check_estimate(two, QualityGates(min_lasers=2))}
    assert ratio == {"max_inclination_sigma_ratio": pytest.approx(0.5)}  # 0.5 mrad against a 1 mrad gap
