"""The Hough estimator on the sweeps that used to defeat it, and on the shared real Ouster scan.

Simulated sensors carry their makers' published per-laser calibrations
(:mod:`rangekit.synth.sensors`) and see the hard cases at once
(:func:`rangekit.synth.road_scene.hard_sweep`): the lower lasers see only a
flat road ring, the car's own body sits under the sensor, shots leave no
regular grid, and the HDL-32E fires only ~1080 shots a laser. Truth is the
simulator's own laser of every point; the estimator always gets shuffled
points and no laser count.
"""
from __future__ import annotations

import json
import math
from functools import lru_cache

import numpy as np
import pytest

from rangekit.assembly import assemble
from rangekit.calibration.hough import estimate_intrinsics
from rangekit.quality import SENSOR_PRESETS, QualityGates, check_estimate
from rangekit.synth.road_scene import hard_sweep
from rangekit.synth.sensors import SENSORS
from rangekit.synth.simulate import SURFACE_NAMES

from conftest import require_shared

GROUND = SURFACE_NAMES.index("ground")


@lru_cache(maxsize=None)
def estimated(sensor: str, seed: int = 0):
    """The hard sweep of ``sensor`` and the estimate from its shuffled points."""
    scan = hard_sweep(sensor, seed)
    shuffled = scan.points[np.random.default_rng(seed).permutation(len(scan.points))]
    return scan, estimate_intrinsics(shuffled)


def far_points(scan) -> np.ndarray:
    return np.hypot(scan.points[:, 0], scan.points[:, 1]) >= 2.0


def road_ring_lasers(scan) -> list[int]:
    """Lasers whose every return beyond 1 m is road, within a distance band of under 0.3 m (5-95 %)."""
    d = np.hypot(scan.points[:, 0], scan.points[:, 1])
    rings = []
    for laser in range(scan.spec.num_lasers):
        mine = (scan.laser == laser) & (d >= 1.0)
        if mine.sum() > 100 and np.all(scan.surface[mine] == GROUND):
            lo, hi = np.percentile(d[mine], [5, 95])
            if hi - lo < 0.3:
                rings.append(laser)
    return rings


def road_and_car_lasers(scan) -> set[int]:
    """Lasers that see nothing but the road and, within 3 m, the car's own body."""
    d = np.hypot(scan.points[:, 0], scan.points[:, 1])
    seen = (d >= 1.0) & ~((scan.surface == GROUND) | (d < 3.0))
    return set(range(scan.spec.num_lasers)) - set(np.unique(scan.laser[seen]).tolist())


def test_the_hdl32e_sweep_shows_every_failure_mode():
    scan, estimate = estimated("hdl-32e")
    rings = road_ring_lasers(scan)
    assert len(rings) >= 12  # most lasers below the horizon see only the road
    assert np.bincount(scan.laser).max() <= 1080  # sparse: 20 Hz, ~1080 shots a laser
    d = np.hypot(scan.points[:, 0], scan.points[:, 1])
    assert np.count_nonzero((d >= 1.0) & (d <= 2.5)) >= 1000  # the car's bonnet and boot
    rng = np.linalg.norm(scan.points[:, :3], axis=1)
    lowest = [np.median(rng[scan.laser == laser]) for laser in range(28, 32)]
    assert all(0.6 <= m <= 0.9 for m in lowest)  # the roof under the lowest rings
    assert any("no regular shot grid" in w for w in estimate.diagnostics["warnings"])


@pytest.mark.parametrize("sensor", list(SENSORS))
def test_each_sensor_gives_its_laser_count_and_true_rows_beyond_2_m(sensor):
    scan, estimate = estimated(sensor)
    assert estimate.num_lasers == scan.spec.num_lasers == SENSOR_PRESETS[sensor]
    far = far_points(scan)
    assert np.mean(estimate.rows(scan.points[far]) == scan.laser[far]) >= 0.995
    # The estimate passes the quality gates with the sensor's preset count.
    assert check_estimate(estimate, QualityGates(num_lasers=SENSOR_PRESETS[sensor])) == []


@pytest.mark.parametrize("sensor, seed", [("hdl-32e", 1), ("pandar64", 1), ("vls-128", 2)])
def test_other_streets_too(sensor, seed):
    scan, estimate = estimated(sensor, seed)
    assert estimate.num_lasers == scan.spec.num_lasers
    far = far_points(scan)
    assert np.mean(estimate.rows(scan.points[far]) == scan.laser[far]) >= 0.995


def test_the_lasers_seen_only_as_road_rings_are_reported_as_coming_from_a_prior():
    scan, estimate = estimated("hdl-32e")
    rings = set(road_ring_lasers(scan))
    prior = estimate.prior_rows()
    seeded = {row for row, how in prior.items() if "seeded" in how}
    assert seeded & rings and seeded <= road_and_car_lasers(scan)  # found by the height curve: no walls seen
    assert rings <= set(prior)  # every ring laser's geometry leans on a prior, and says so
    walls = set(range(10))  # +10.67 to -1.33 degrees: buildings at many distances, no prior needed
    assert not walls & set(prior)
    # All HDL-32E lasers sit at one height: the seeded ones come out on it, at their true inclinations.
    rows = sorted(seeded)
    np.testing.assert_allclose(estimate.height[rows], scan.spec.height[rows], atol=2e-3)
    np.testing.assert_allclose(estimate.inclination[rows], scan.spec.inclination[rows], atol=0.5e-3)
    flags = estimate.diagnostics["per_laser"]["flags"]
    assert all("seeded" in flags[row] for row in rows) and "low-confidence" in repr(estimate)


def test_the_shared_ouster_scan_keeps_every_row_layer_0_and_the_factory_angles():
    cloud = np.fromfile(require_shared("ouster/os0-128.bin"), dtype="<f4").reshape(-1, 4)
    truth = np.load(require_shared("ouster/os0-128_truth.npz"))
    factory = json.loads(require_shared("ouster/os0-128_sensor.json").read_text())
    estimate = estimate_intrinsics(cloud[np.random.default_rng(0).permutation(len(cloud))])
    assert estimate.num_lasers == 128
    assert np.array_equal(estimate.rows(cloud), truth["row"])
    image = assemble(cloud, estimate, width=estimate.azimuth_steps)
    assert image.stats["layer0"] >= 0.999 * len(cloud)
    error = np.abs(np.degrees(estimate.inclination) - np.asarray(factory["beam_altitude_angles_deg"]))
    assert error.max() <= 0.01
    assert estimate.prior_rows() == {}  # every beam sees walls: nothing leans on a prior


def test_no_laser_count_is_needed_but_a_given_one_is_honoured():
    scan, _ = estimated("vlp-16")
    estimate = estimate_intrinsics(scan.points, num_lasers=16)
    far = far_points(scan)
    assert estimate.num_lasers == 16 and np.mean(estimate.rows(scan.points[far]) == scan.laser[far]) >= 0.995
    assert math.isclose(np.degrees(estimate.inclination[0]), 15.0, abs_tol=0.05)


def test_calibrate_prints_the_lasers_that_came_from_a_prior(tmp_path):
    from typer.testing import CliRunner

    from rangekit.cli.main import app
    from rangekit.sensor import LaserIntrinsics
    from rangekit.synth import write_kitti

    scan, estimate = estimated("hdl-32e")
    write_kitti(tmp_path / "kitti", [scan])
    out = tmp_path / "intrinsics.json"
    result = CliRunner().invoke(app, ["calibrate", "kitti", str(tmp_path / "kitti"), "--frames", "1", "--out", str(out)],
                                env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    seeded = sorted(row for row, how in LaserIntrinsics.from_json(out).prior_rows().items() if "seeded" in how)
    assert seeded == sorted(row for row, how in estimate.prior_rows().items() if "seeded" in how)
    assert f"seeded {', '.join(map(str, seeded))}" in " ".join(result.output.split())
    assert "32 lasers" in result.output


def test_an_unknown_simulated_sensor_or_a_negative_jitter_is_a_clear_error():
    from rangekit.errors import ConfigError
    from rangekit.synth.sensors import sensor_spec

    with pytest.raises(ConfigError, match=r"unknown simulated sensor 'hdl-64'; known: vlp-16, hdl-32e"):
        sensor_spec("hdl-64")
    with pytest.raises(ConfigError, match="azimuth_jitter must be non-negative"):
        sensor_spec("vlp-16", azimuth_jitter=-0.001)
