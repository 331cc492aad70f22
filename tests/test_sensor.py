"""LaserIntrinsics: row lookup against brute force, columns, unproject, JSON, report."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rangekit.conventions import azimuth_to_column
from rangekit.errors import InputError
from rangekit.io.kitti import read_velodyne
from rangekit.sensor import LaserIntrinsics
from rangekit.synth import Scene, SensorSpec, simulate


def brute_rows(intr: LaserIntrinsics, points: np.ndarray) -> np.ndarray:
    """The least-inclination-error laser of every point, by comparing with every laser."""
    xyz = points[:, :3].astype(np.float64)
    d = np.hypot(xyz[:, 0], xyz[:, 1])[:, None]
    err = np.abs(np.arctan2(xyz[:, 2:3] - intr.height[None, :], d) - intr.inclination[None, :])
    return np.argmin(err, axis=1)


@pytest.fixture(scope="module")
def sim64():
    spec = SensorSpec.hdl64e()
    return spec, simulate(spec, Scene.random(3), seed=3)


def test_rows_match_brute_force_on_simulated_and_random_points(sim64):
    spec, scan = sim64
    intr = spec.intrinsics()
    rng = np.random.default_rng(0)
    # Real returns plus points anywhere (between lasers, above and below the fan, very near the axis).
    wild = np.column_stack([rng.uniform(-30, 30, 50_000), rng.uniform(-30, 30, 50_000), rng.uniform(-8, 4, 50_000)])
    near = np.column_stack([rng.uniform(-0.6, 0.6, 5_000), rng.uniform(-0.6, 0.6, 5_000), rng.uniform(-1, 1, 5_000)])
    for points in (scan.points, wild, near):
        row = intr.rows(points)
        assert row.dtype == np.int32
        np.testing.assert_array_equal(row, brute_rows(intr, points))
        others = np.stack([intr.reconstruction_error(points, np.full(len(points), k)) for k in range(64)])
        np.testing.assert_allclose(intr.reconstruction_error(points, row), others.min(axis=0), rtol=0, atol=1e-12)


def test_true_intrinsics_give_every_simulated_point_its_laser(sim64):
    spec, scan = sim64
    row, col = spec.intrinsics().assign(scan.points, width=spec.azimuth_steps)
    assert np.mean(row == scan.laser) > 0.9999
    # At the native width each shot has its own column: no two points of one laser share a pixel.
    pixels = row.astype(np.int64) * spec.azimuth_steps + col
    assert len(np.unique(pixels)) == len(pixels)


def test_columns_follow_the_image_convention():
    centre = math.pi - 0.5 * 2 * math.pi / 2048  # shots on column centres: no shift
    intr = LaserIntrinsics([0.1, -0.1], [0.2, 0.1], azimuth_offset=[centre, centre], azimuth_steps=2048)
    assert np.allclose(intr.column_shift(), 0.0, atol=1e-12)
    azimuth = np.array([math.pi - 1e-6, 1e-6, -1e-6, -math.pi + 1e-6, 0.5])
    points = np.column_stack([10 * np.cos(azimuth), 10 * np.sin(azimuth), np.zeros(5)])
    _, col = intr.assign(points, width=2048)
    shift = intr.column_shift()[0]
    expected = np.floor(azimuth_to_column(azimuth - shift, 2048)).astype(int) % 2048
    np.testing.assert_array_equal(col, expected)
    # Behind (+pi) is column 0, straight ahead the centre column, azimuth falls with the column.
    assert col[0] == 0 and col[1] == 1023 and col[2] == 1024 and col[3] == 2047
    assert col[4] < col[1]


def test_column_shift_puts_shots_on_column_centres():
    steps = 1000
    offset = np.array([0.3, -1.234, 2.0]) * (2 * math.pi / steps)  # fractions and multiples of a shot
    intr = LaserIntrinsics([0.1, 0.0, -0.1], [0.0, 0.0, 0.0], azimuth_offset=offset, azimuth_steps=steps)
    shift = intr.column_shift()
    assert np.all(np.abs(shift) <= 0.5 * 2 * math.pi / steps + 1e-12)
    k = np.arange(steps)
    for laser in range(3):
        shot = offset[laser] + k * 2 * math.pi / steps
        u = azimuth_to_column(shot - shift[laser], steps)
        frac = np.mod(u, 1.0)
        assert np.allclose(frac, 0.5, atol=1e-6)


def test_unproject_inverts_assign_on_the_native_grid(sim64):
    spec, scan = sim64
    intr = spec.intrinsics()
    row, col = intr.assign(scan.points, width=spec.azimuth_steps)
    rng = np.linalg.norm(scan.points[:, :3].astype(np.float64), axis=1)
    back = intr.unproject(row, col, rng, width=spec.azimuth_steps)
    err = np.linalg.norm(back - scan.points[:, :3], axis=1)
    # The simulator stores coordinates to 1 mm, so a point is back within about a millimetre.
    assert np.percentile(err, 99.9) < 2.5e-3


def test_unproject_with_horizontal_offset_recovers_the_point():
    intr = LaserIntrinsics([0.05, -0.2], [0.21, 0.12], azimuth_offset=[0.0, 0.0], azimuth_steps=4000,
                           horizontal_offset=[-0.026, 0.03])
    width = 4000
    row = np.array([0, 1, 0, 1])
    col = np.array([0, 1000, 2000, 3999])
    rng = np.array([3.0, 7.5, 40.0, 1.5])
    pts = intr.unproject(row, col, rng, width)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), rng, rtol=0, atol=1e-9)
    row2, col2 = intr.assign(pts, width)
    np.testing.assert_array_equal(row2, row)
    np.testing.assert_array_equal(col2, col)
    # Each point lies on its laser's line z = h + d_beam tan(inclination), d_beam from the emitter.
    d_beam = np.sqrt(np.hypot(pts[:, 0], pts[:, 1]) ** 2 - intr.horizontal_offset[row] ** 2)
    np.testing.assert_allclose(pts[:, 2], intr.height[row] + d_beam * np.tan(intr.inclination[row]), atol=1e-9)


def test_assign_on_kitti_is_int32_and_in_range(kitti_root):
    points = read_velodyne(kitti_root / "training/velodyne/000000.bin")
    intr = SensorSpec.hdl64e().intrinsics()
    row, col = intr.assign(points, width=2048)
    assert row.dtype == np.int32 and col.dtype == np.int32
    assert row.min() >= 0 and row.max() < 64 and col.min() >= 0 and col.max() < 2048


def test_json_round_trip_keeps_every_value(tmp_path):
    intr = LaserIntrinsics(
        [0.03, -0.01, -0.2], [0.2, 0.19, 0.12], azimuth_offset=[1e-4, -2e-4, 3e-4], azimuth_steps=4000,
        diagnostics={"per_laser": {"points": [10, 20, 30], "flags": [[], ["weak-peak"], []]}},
        horizontal_offset=[-0.026, -0.026, 0.01],
    )
    path = tmp_path / "sub" / "intrinsics.json"
    text = intr.to_json(path)
    assert json.loads(path.read_text()) == json.loads(text)
    back = LaserIntrinsics.from_json(path)
    assert back == intr
    assert back.diagnostics == intr.diagnostics
    assert LaserIntrinsics.from_json(text) == intr
    assert not list(path.parent.glob("*.partial"))


def test_from_json_rejects_bad_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        LaserIntrinsics.from_json(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(InputError, match="invalid JSON") as info:
        LaserIntrinsics.from_json(bad)
    assert str(bad) in str(info.value)
    unordered = tmp_path / "unordered.json"
    unordered.write_text(json.dumps({"inclination": [-0.1, 0.1], "height": [0, 0]}))
    with pytest.raises(InputError, match="highest beam first"):
        LaserIntrinsics.from_json(unordered)
    mismatch = tmp_path / "mismatch.json"
    mismatch.write_text(json.dumps({"num_lasers": 3, "inclination": [0.1, -0.1], "height": [0, 0]}))
    with pytest.raises(InputError, match="num_lasers says 3"):
        LaserIntrinsics.from_json(mismatch)


def test_constructor_rejects_inconsistent_values():
    with pytest.raises(ValueError, match="one entry per laser"):
        LaserIntrinsics([0.1, 0.0], [0.1])
    with pytest.raises(ValueError, match="finite"):
        LaserIntrinsics([0.1, np.nan], [0.1, 0.1])
    with pytest.raises(ValueError, match="pi/2"):
        LaserIntrinsics([2.0], [0.0])


def test_repr_and_report_are_readable():
    intr = LaserIntrinsics(
        [0.03, -0.2], [0.2, 0.12], azimuth_steps=4000,
        diagnostics={"num_points": 1234, "per_laser": {"points": [900, 12], "residual_rms_mm": [0.3, 2.0],
                                                        "peak_strength": [150.0, 3.0], "flags": [[], ["weak-peak"]]}},
    )
    text = repr(intr)
    assert "2 lasers" in text and "+1.72..-11.46 deg" in text and "azimuth_steps=4000" in text
    assert "1 low-confidence" in text
    report = intr.report().splitlines()
    assert len(report) == 4  # repr, header, one line per laser
    assert report[2].endswith("ok") and report[3].endswith("weak-peak")
    assert intr.low_confidence_rows() == [1]


def test_zero_offsets_put_straight_ahead_in_the_centre_column():
    intr = LaserIntrinsics([0.0], [0.0], azimuth_steps=2048)  # shots at azimuth k * 2 pi / 2048
    step = 2 * math.pi / 2048
    azimuth = np.array([0.0, 0.49 * step, -0.49 * step, math.pi - 0.49 * step, 0.51 * step])
    points = np.column_stack([10 * np.cos(azimuth), 10 * np.sin(azimuth), np.zeros(5)])
    _, col = intr.assign(points, width=2048)
    np.testing.assert_array_equal(col, [1024, 1024, 1024, 0, 1023])
