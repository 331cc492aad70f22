"""Hough laser-intrinsics estimator against real KITTI frames and the simulator's exact truth.

Ground truth for KITTI: each laser's points are stored contiguously and in
firing order (azimuth rising through one revolution, starting straight
ahead), so a new row starts where the azimuth, taken in [0, 2 pi), drops.
The helper uses storage order for that only; the estimator always gets
shuffled points.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from rangekit import estimate_intrinsics
from rangekit.errors import ConfigError, EstimationError, InputError
from rangekit.calibration.hough import HoughConfig, accumulate, hough_estimate
from rangekit.io.kitti import read_velodyne
from rangekit.sensor import LaserIntrinsics
from rangekit.synth import Scene, SensorSpec, simulate

FRAMES = ("000000", "000001", "000002")


def kitti_rows_from_storage(points: np.ndarray) -> np.ndarray:
    """True laser row of each point of a KITTI scan, from its storage order (test ground truth only)."""
    azimuth = np.mod(np.arctan2(points[:, 1], points[:, 0]), 2 * math.pi)
    new_row = np.r_[False, np.diff(azimuth) < -math.pi]
    return np.cumsum(new_row)


def shuffled(points: np.ndarray, seed: int = 0) -> np.ndarray:
    return points[np.random.default_rng(seed).permutation(len(points))]


@pytest.fixture(scope="module")
def kitti(kitti_root):
    """Points and storage-order truth of the three real frames."""
    scans = {f: read_velodyne(kitti_root / f"training/velodyne/{f}.bin") for f in FRAMES}
    return {f: (p, kitti_rows_from_storage(p)) for f, p in scans.items()}


@pytest.fixture(scope="module")
def kitti_single(kitti):
    """One estimate per frame, each from shuffled points."""
    return {f: estimate_intrinsics(shuffled(p, seed=i)) for i, (f, (p, _)) in enumerate(kitti.items())}


def test_ground_truth_helper_splits_frame_0_into_64_runs(kitti):
    points, rows = kitti["000000"]
    assert rows.max() == 63 and np.count_nonzero(np.diff(rows)) == 63
    # Rows run from the highest beam down: the median elevation falls run by run.
    elevation = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    medians = [np.median(elevation[rows == r]) for r in range(64)]
    assert np.all(np.diff(medians) < 0)


@pytest.mark.parametrize("frame", FRAMES)
def test_each_kitti_frame_gives_64_lasers_and_the_true_row_of_every_point(kitti, kitti_single, frame):
    points, truth = kitti[frame]
    intr = kitti_single[frame]
    assert intr.num_lasers == 64
    row, _ = intr.assign(points, width=2048)
    assert np.mean(row == truth) >= 0.999
    assert intr.azimuth_steps == 4000
    assert np.all(np.diff(intr.inclination) < 0)
    deg = np.degrees(intr.inclination)
    assert 1.5 < deg[0] < 2.5 and -25.5 < deg[-1] < -24.5  # the HDL-64E's fan, +2 to -24.9 degrees


def test_three_kitti_frames_voting_together(kitti):
    intr = estimate_intrinsics([shuffled(p, seed=10 + i) for i, (p, _) in enumerate(kitti.values())])
    assert intr.num_lasers == 64 and intr.diagnostics["num_frames"] == 3
    for points, truth in kitti.values():
        assert np.mean(intr.rows(points) == truth) >= 0.999


def test_kitti_native_width_gives_each_point_its_own_pixel(kitti, kitti_single):
    for frame, (points, truth) in kitti.items():
        intr = kitti_single[frame]
        row, col = intr.assign(points, width=intr.azimuth_steps)
        pixels = np.unique(row.astype(np.int64) * intr.azimuth_steps + col)
        assert len(pixels) / len(points) >= 0.999
        # The HDL-64E's emitters sit 2.6 cm beside their beams, alternately left and right.
        np.testing.assert_allclose(np.abs(intr.horizontal_offset), 0.026, atol=0.001)
        assert np.all(intr.horizontal_offset[:-1] * intr.horizontal_offset[1:] < 0)


def _agreement(a, b):
    return np.abs(a.inclination - b.inclination) * 1e3, np.abs(a.height - b.height) * 1e3


def test_kitti_frames_agree_with_one_another(kitti_single):
    """Median over lasers <= 0.05 mrad and <= 1 mm; every laser within 0.2 mrad and 5 mm or 4 stated sigmas."""
    for i, a in enumerate(FRAMES):
        for b in FRAMES[i + 1 :]:
            ea, eb = kitti_single[a], kitti_single[b]
            d_incl, d_height = _agreement(ea, eb)
            assert np.median(d_incl) <= 0.05 and np.median(d_height) <= 1.0
            assert d_height.max() <= 5.0
            sigma = np.hypot(
                ea.diagnostics["per_laser"]["inclination_sigma_mrad"],
                eb.diagnostics["per_laser"]["inclination_sigma_mrad"],
            )
            assert np.all(d_incl <= np.maximum(0.2, 4.0 * sigma))


def least_squares_on_true_rows(points: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-laser (inclination, height) fitted on the storage-order rows: the best the data allow."""
    d = np.hypot(points[:, 0], points[:, 1]).astype(np.float64)
    z = points[:, 2].astype(np.float64)
    incl, height = [], []
    for laser in range(truth.max() + 1):
        m = truth == laser
        a = np.column_stack([np.ones(m.sum()), d[m]])
        h, t = np.linalg.lstsq(a, z[m], rcond=None)[0]
        keep = np.abs(z[m] - h - t * d[m]) < 2e-3  # drop the odd mixed return before the final fit
        h, t = np.linalg.lstsq(a[keep], z[m][keep], rcond=None)[0]
        incl.append(math.atan(t))
        height.append(h)
    return np.array(incl), np.array(height)


def slopes_at_fixed_heights(points: np.ndarray, truth: np.ndarray, height: np.ndarray) -> np.ndarray:
    """Per-laser least-squares tan(inclination) on the storage-order rows with the height held at ``height``."""
    d = np.hypot(points[:, 0], points[:, 1]).astype(np.float64)
    z = points[:, 2].astype(np.float64)
    slopes = []
    for laser in range(truth.max() + 1):
        m = truth == laser
        h, t = np.linalg.lstsq(np.column_stack([np.ones(m.sum()), d[m]]), z[m], rcond=None)[0]
        keep = np.abs(z[m] - h - t * d[m]) < 2e-3
        dd, zz = d[m][keep], z[m][keep]
        slopes.append(np.sum(dd * (zz - height[laser])) / np.sum(dd * dd))
    return np.array(slopes)


@pytest.fixture(scope="module")
def kitti_free(kitti):
    """One estimate per frame without the height prior: every laser keeps its free least-squares line."""
    cfg = HoughConfig(height_prior=False)
    return {f: estimate_intrinsics(shuffled(p, seed=i), config=cfg) for i, (f, (p, _)) in enumerate(kitti.items())}


def test_kitti_estimates_match_least_squares_on_the_true_rows(kitti, kitti_free, kitti_single):
    truth_fit = {}
    for frame, (points, truth) in kitti.items():
        incl, height = least_squares_on_true_rows(points, truth)
        truth_fit[frame] = incl
        np.testing.assert_allclose(kitti_free[frame].inclination, incl, rtol=0, atol=0.01e-3)
        np.testing.assert_allclose(kitti_free[frame].height, height, rtol=0, atol=0.1e-3)
        # With the prior, the lasers it leaves alone keep the free fit; the others lie on the least-squares
        # line of their true rows through the height the prior gave them.
        est = kitti_single[frame]
        free = np.array(est.diagnostics["per_laser"]["height_prior_weight"]) == 0
        np.testing.assert_allclose(est.inclination[free], incl[free], rtol=0, atol=0.01e-3)
        np.testing.assert_allclose(est.height[free], height[free], rtol=0, atol=0.1e-3)
        held = np.arctan(slopes_at_fixed_heights(points, truth, est.height))
        np.testing.assert_allclose(est.inclination[~free], held[~free], rtol=0, atol=0.01e-3)
    # The true rows themselves put laser 60 of frames 000001 and 000002 0.25 mrad apart: a free fit cannot agree.
    assert abs(truth_fit["000001"][60] - truth_fit["000002"][60]) > 0.2e-3


def test_kitti_frames_agree_within_0_2_mrad_on_every_laser(kitti_single, kitti_free):
    """The height prior brings laser 60 of frame 000001 (only road 4.0-4.5 m away) within 0.2 mrad of the others."""
    for i, a in enumerate(FRAMES):
        for b in FRAMES[i + 1 :]:
            d_incl, d_height = _agreement(kitti_single[a], kitti_single[b])
            assert d_incl.max() <= 0.2 and d_height.max() <= 5.0
    assert _agreement(kitti_free["000001"], kitti_free["000002"])[0][60] > 0.2  # without it, it does not
    per = kitti_single["000001"].diagnostics["per_laser"]
    assert per["height_prior_weight"][60] >= 0.5 and "height-prior" in per["flags"][60]
    assert "short-span" in per["flags"][60]
    # The well-conditioned upper block needs no prior on any frame.
    for est in kitti_single.values():
        assert not np.any(est.diagnostics["per_laser"]["height_prior_weight"][:32])


def test_storage_order_does_not_matter(kitti):
    points, _ = kitti["000002"]
    a = estimate_intrinsics(points)
    b = estimate_intrinsics(shuffled(points, seed=99))
    assert a.to_json() == b.to_json()


def test_front_camera_crop_and_subsample_give_the_same_rows(kitti, kitti_single):
    points, truth = kitti["000001"]
    full = kitti_single["000001"]
    front = np.abs(np.arctan2(points[:, 1], points[:, 0])) <= math.pi / 4  # KITTI's reduced clouds
    half = np.random.default_rng(5).random(len(points)) < 0.5
    for keep in (front, half):
        intr = estimate_intrinsics(shuffled(points[keep]))
        assert intr.num_lasers == 64 and intr.azimuth_steps == 4000
        assert np.mean(intr.rows(points[keep]) == truth[keep]) >= 0.999
        d_incl, d_height = _agreement(intr, full)
        assert np.median(d_incl) <= 0.05 and np.median(d_height) <= 1.0


def test_scattered_clutter_does_not_become_lasers(kitti):
    """2% more points, scattered anywhere within 40 m (dust, rain, spurious returns)."""
    points, truth = kitti["000001"]
    rng = np.random.default_rng(7)
    n = len(points) // 50
    clutter = np.column_stack([rng.uniform(-40, 40, (n, 2)), rng.uniform(-3, 2, n), np.zeros(n)]).astype(np.float32)
    intr = estimate_intrinsics(shuffled(np.vstack([points, clutter])))
    assert intr.num_lasers == 64
    assert np.mean(intr.rows(points) == truth) >= 0.999


def test_shot_count_from_a_tenth_of_a_scan(kitti):
    points, truth = kitti["000000"]
    keep = np.random.default_rng(3).random(len(points)) < 0.1  # neighbours now ~20 shots apart
    intr = estimate_intrinsics(points[keep])
    assert intr.num_lasers == 64 and intr.azimuth_steps == 4000
    assert np.mean(intr.rows(points) == truth) >= 0.999


@pytest.mark.parametrize("lasers", [16, 32, 64, 128])
def test_simulated_sensors_give_the_right_laser_count(lasers):
    spec = SensorSpec.uniform(lasers)
    scan = simulate(spec, Scene.random(0), seed=0)
    intr = estimate_intrinsics(shuffled(scan.points))
    assert intr.num_lasers == lasers
    assert np.mean(intr.rows(scan.points) == scan.laser) >= 0.999
    assert intr.azimuth_steps == spec.azimuth_steps
    step = 2 * math.pi / spec.azimuth_steps
    phase_error = np.abs(np.mod(intr.azimuth_offset - spec.azimuth_offset + step / 2, step) - step / 2)
    assert phase_error.max() <= 0.05 * step


@pytest.fixture(scope="module")
def hdl64e_drive():
    """An HDL-64E-like sensor over three streets whose road lies at different heights (a hilly drive)."""
    spec = SensorSpec.hdl64e(azimuth_steps=2000)
    scans = [simulate(spec, Scene.random(k, ground_z=gz), seed=k) for k, gz in enumerate((-1.73, -1.45, -2.05))]
    return spec, scans


def test_simulated_drive_recovers_every_laser_within_target(hdl64e_drive):
    spec, scans = hdl64e_drive
    intr = estimate_intrinsics([shuffled(s.points, seed=k) for k, s in enumerate(scans)])
    assert intr.num_lasers == 64
    assert np.abs(intr.inclination - spec.inclination).max() <= 0.2e-3
    assert np.abs(intr.height - spec.height).max() <= 5e-3
    for scan in scans:
        row, col = intr.assign(scan.points, width=intr.azimuth_steps)
        assert np.mean(row == scan.laser) >= 0.999
        true_row, true_col = spec.intrinsics().assign(scan.points, width=spec.azimuth_steps)
        assert np.mean(col == true_col) >= 0.999
    assert intr.low_confidence_rows() == []


def test_single_simulated_scan_flags_the_lasers_it_cannot_pin(hdl64e_drive):
    """On one street the lowest lasers see only a flat road ring: those beyond target must be flagged."""
    spec, scans = hdl64e_drive
    intr = estimate_intrinsics(scans[0].points)
    assert intr.num_lasers == 64
    assert np.mean(intr.rows(scans[0].points) == scans[0].laser) >= 0.999
    off_target = np.flatnonzero(
        (np.abs(intr.inclination - spec.inclination) > 0.2e-3) | (np.abs(intr.height - spec.height) > 5e-3)
    )
    flagged = set(intr.low_confidence_rows())
    assert set(off_target.tolist()) <= flagged
    assert all("short-span" in intr.diagnostics["per_laser"]["flags"][r] for r in off_target)
    assert "low-confidence" in repr(intr)


def test_height_prior_pins_road_ring_lasers_of_a_sensor_whose_heights_follow_its_blocks(hdl64e_drive):
    """Heights exactly linear in tan(inclination) per block (KITTI's own slope): on one street the prior
    more than halves the worst errors of the lasers that see only a road ring; random heights get none."""
    base, scans = hdl64e_drive
    height = np.where(np.arange(64) < 32, 0.2065, 0.1303) + 0.06 * np.tan(base.inclination)
    spec = SensorSpec(base.inclination, height, base.azimuth_offset, azimuth_steps=base.azimuth_steps)
    scan = simulate(spec, Scene.random(0, ground_z=-1.73), seed=0)
    errors = {}
    for prior in (False, True):
        intr = estimate_intrinsics(scan.points, config=HoughConfig(height_prior=prior))
        assert intr.num_lasers == 64 and np.mean(intr.rows(scan.points) == scan.laser) >= 0.999
        errors[prior] = np.abs(intr.inclination - spec.inclination), np.abs(intr.height - spec.height)
    (free_incl, free_height), (incl, height_error) = errors[False], errors[True]
    assert free_incl.max() > 0.6e-3 and incl.max() <= 0.5 * free_incl.max()
    assert height_error.max() <= 0.5 * free_height.max()
    assert np.count_nonzero(incl > 0.2e-3) <= 1 < np.count_nonzero(free_incl > 0.2e-3)
    weight = intr.diagnostics["per_laser"]["height_prior_weight"]
    assert max(weight[:32]) == 0 and max(weight[32:]) > 0.9
    # The drive's sensor scatters its heights +-4 mm at random: no block curve, no prior, on one street too.
    random_heights = estimate_intrinsics(scans[0].points)
    assert not any(random_heights.diagnostics["per_laser"]["height_prior_weight"])
    assert not any(b["used"] for b in random_heights.diagnostics["height_prior_blocks"])


@pytest.mark.parametrize("gap", [1e-4, 3e-4])
def test_lasers_too_close_to_resolve_are_flagged_merged(gap):
    base = SensorSpec.uniform(16)
    inclination = base.inclination.copy()
    inclination[5] = inclination[4] - gap  # 0.1 / 0.3 mrad apart, a fraction of one accumulator bin
    spec = SensorSpec(inclination, base.height, base.azimuth_offset, azimuth_steps=2048)
    scan = simulate(spec, Scene.random(0), seed=0)
    intr = estimate_intrinsics(scan.points)
    row = intr.rows(scan.points)
    flags = intr.diagnostics["per_laser"]["flags"]
    for laser in (4, 5):
        home = np.bincount(row[scan.laser == laser]).argmax()
        assert "merged" in flags[home]
    for laser in (0, 1, 2, 3, 7, 8):
        assert "merged" not in flags[np.bincount(row[scan.laser == laser]).argmax()]


def test_requested_laser_count(kitti):
    points, truth = kitti["000000"]
    intr = estimate_intrinsics(points, num_lasers=64)
    assert intr.num_lasers == 64 and np.mean(intr.rows(points) == truth) >= 0.999
    with pytest.raises(EstimationError, match="supports only 64 lasers, not the 80 requested"):
        estimate_intrinsics(points, num_lasers=80)
    with pytest.raises(ConfigError, match="num_lasers"):
        estimate_intrinsics(points, num_lasers=0)


def test_bad_input_gets_a_clear_error(kitti):
    points, _ = kitti["000000"]
    with pytest.raises(EstimationError, match="too few points"):
        estimate_intrinsics(points[:500])
    plane = np.column_stack([np.random.default_rng(0).uniform(-40, 40, (20_000, 2)), np.full(20_000, -1.73)])
    with pytest.raises(EstimationError, match="one plane"):
        estimate_intrinsics(plane)
    broken = points.copy()
    broken[123, 2] = np.nan
    with pytest.raises(InputError, match=r"cloud 1 of 2: 1 of \d+ points have non-finite coordinates \(first at point 123\)") as info:
        estimate_intrinsics([points, broken])
    assert info.value.record == 1
    with pytest.raises(InputError, match=r"\(N, >=3\)"):
        estimate_intrinsics(points[:, :2])
    with pytest.raises(InputError, match="no point clouds"):
        estimate_intrinsics([])
    with pytest.raises(ConfigError, match="height_range"):
        HoughConfig(height_range=(0.5, -0.5))


def test_votes_land_on_each_points_line():
    cfg = HoughConfig(height_range=(-0.2, 0.2), height_step=0.01, tan_step=1e-3)
    d = np.array([5.0, 10.0, 20.0] * 40)
    z = 0.1 + d * -0.05  # one laser: h = 0.1 m, t = -0.05
    acc = accumulate(d, z, cfg)
    assert acc.votes.shape == (40, len(acc.tans))
    # Every point votes once per height bin whose slope falls inside the slope axis.
    t_edges = acc.tans[0] - 5e-4 + np.arange(len(acc.tans) + 1) * 1e-3
    expected = sum(np.count_nonzero(((zz - acc.heights) / dd >= t_edges[0]) & ((zz - acc.heights) / dd < t_edges[-1])) for dd, zz in zip(d, z))
    assert acc.votes.sum() == expected
    # All 120 points meet in the cell of (0.1, -0.05).
    hi, ti = np.unravel_index(np.argmax(acc.votes), acc.votes.shape)
    assert acc.votes[hi, ti] == 120
    assert abs(acc.heights[hi] - 0.1) <= 0.005 and abs(acc.tans[ti] + 0.05) <= 5e-4


def test_accumulator_stays_small_and_diagnostics_are_per_laser(kitti):
    points, _ = kitti["000000"]
    result = hough_estimate(points)
    acc = result.accumulator
    assert acc.nbytes < 16 * 2**20
    assert len(acc.peaks) == 64
    diag = result.intrinsics.diagnostics["per_laser"]
    assert len(diag["points"]) == 64 and min(diag["points"]) > 500
    assert max(diag["residual_rms_mm"]) < 1.0  # KITTI stores coordinates to the millimetre
    assert min(diag["peak_strength"]) > 0
    assert sum(diag["points"]) >= 0.999 * len(points)


def test_cli_calibrate_writes_json_png_and_a_table(kitti_root, tmp_path):
    import cv2
    from typer.testing import CliRunner

    from rangekit.cli.main import app

    out = tmp_path / "intrinsics.json"
    result = CliRunner().invoke(app, ["calibrate", "kitti", str(kitti_root), "--frames", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    intr = LaserIntrinsics.from_json(out)
    assert intr.num_lasers == 64 and intr.azimuth_steps == 4000
    points = read_velodyne(kitti_root / "training/velodyne/000000.bin")
    assert np.mean(intr.rows(points) == kitti_rows_from_storage(points)) >= 0.999
    picture = cv2.imread(str(tmp_path / "intrinsics.hough.png"))
    assert picture is not None and picture.shape[0] > 400 and picture.shape[1] > 1000
    assert "64 lasers" in result.output and "4000 shots per revolution" in result.output

    bad = CliRunner().invoke(app, ["calibrate", "kitti", str(tmp_path / "nowhere"), "--out", str(out)])
    assert bad.exit_code == 2 and "no such folder" in " ".join(bad.output.split())


def test_accumulator_picture_marks_every_laser(kitti):
    from rangekit.calibration.plot import render_accumulator

    points, _ = kitti["000002"]
    result = hough_estimate(points)
    acc, intr = result.accumulator, result.intrinsics
    picture = render_accumulator(acc, intr, "test")
    n_h, n_t = acc.votes.shape
    sx, sy = (2 if n_t < 800 else 1), max(2, 600 // n_h)
    assert picture.shape == (n_h * sy + 100, n_t * sx + 110, 3)
    ring = np.all(picture == (255, 255, 0), axis=2) | np.all(picture == (60, 60, 255), axis=2)
    for h, inc in zip(intr.height, intr.inclination):
        x = int(round(90 + ((math.tan(inc) - acc.tans[0]) / (acc.tans[1] - acc.tans[0]) + 0.5) * sx))
        y = int(round(40 + n_h * sy - ((h - acc.heights[0]) / (acc.heights[1] - acc.heights[0]) + 0.5) * sy))
        assert ring[y - 7 : y + 8, x - 7 : x + 8].any(), (h, inc)
