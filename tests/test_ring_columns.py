"""Ring / laser columns: rows come from the input's ring column, whatever its numbering; only the lines are fitted.

Ground truth is the simulator's own laser of every point (and, on real data,
the Ouster scan's beam rows and factory calibration).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rangekit.calibration.ring_fit import fit_rings, ring_order
from rangekit.convert import ConvertConfig, convert
from rangekit.errors import EstimationError, InputError
from rangekit.quality import QualityError, QualityGates, check_estimate
from rangekit.shards import ShardDataset
from rangekit.synth import Scene, SensorSpec, simulate

from conftest import require_shared

HDL32_STEPS = 1084
"""nuScenes' HDL-32E at 20 Hz fires about 1,084 shots per laser per sweep."""


def hdl32e_spec() -> SensorSpec:
    """An HDL-32E-like sensor: 32 lasers from +10.67 to -30.67 degrees, 1.33 degrees apart."""
    return SensorSpec.uniform(32, fov_up=math.radians(10.67), fov_down=math.radians(-30.67),
                              azimuth_steps=HDL32_STEPS, heights=(0.02, 0.0))


@pytest.fixture(scope="module")
def hdl32_scans():
    spec = hdl32e_spec()
    return spec, [simulate(spec, Scene.random(seed), seed=seed) for seed in (3, 4)]


NUMBERINGS = {
    # The Velodyne driver's ring counts from the lowest laser up; Ouster's channel from the top down;
    # raw HDL-32E laser ids interleave the lower and upper halves (id 0 lowest, id 1 in the middle, ...).
    "velodyne-bottom-up": lambda laser: 31 - laser,
    "ouster-top-down": lambda laser: laser,
    "hdl32-interleaved": lambda laser: np.r_[np.arange(31, 0, -2), np.arange(30, -1, -2)][laser],
}


def write_nuscenes_bin(path, scan, numbering) -> np.ndarray:
    """The scan as nuScenes' .pcd.bin: float32 x, y, z, intensity, ring; returns the ring column."""
    ring = NUMBERINGS[numbering](scan.laser)
    np.column_stack([scan.points, ring]).astype("<f4").tofile(path)
    return ring


def point_rows(sample, n: int) -> np.ndarray:
    """Each input point's row in a converted sample (layer 0 and extra layers); -1 where it has none."""
    rows = np.full(n, -1, dtype=np.int64)
    index = sample["point_index"]
    r, _ = np.nonzero(index >= 0)
    rows[index[index >= 0]] = r
    rows[sample["layers/point_index"]] = sample["layers/row"]
    return rows


def convert_points(tmp_path, inputs, columns, name="out", **config):
    cfg = ConvertConfig("points", [str(p) for p in inputs],
                        input_options={"columns": columns} if columns else None, **config)
    result = convert(cfg, tmp_path / name)
    return result, ShardDataset(tmp_path / name)


@pytest.mark.parametrize("numbering", sorted(NUMBERINGS))
def test_nuscenes_five_column_bin_rows_are_the_simulators_true_rows(tmp_path, hdl32_scans, numbering):
    spec, scans = hdl32_scans
    scans_dir = tmp_path / "sweeps"
    scans_dir.mkdir()
    for k, scan in enumerate(scans):
        write_nuscenes_bin(scans_dir / f"sweep{k}.pcd.bin", scan, numbering)
    result, ds = convert_points(tmp_path, [scans_dir], "x,y,z,intensity,ring", intrinsics_frames=1)
    sensor = result.manifest.sensor
    assert sensor["rings"] == [int(v) for v in NUMBERINGS[numbering](np.arange(32))]  # row r holds laser r's ring
    assert sensor["intrinsics"]["diagnostics"]["method"] == "ring"
    for k, scan in enumerate(scans):
        rows = point_rows(ds.sample(k), len(scan.points))
        assert (rows >= 0).all()
        assert np.array_equal(rows, scan.laser)  # 100 %, including the frame the model was not fitted on
    assert ds.frame_ids == ["sweep0", "sweep1"]


def test_ring_fit_recovers_the_simulated_geometry(hdl32_scans):
    spec, scans = hdl32_scans
    fit = fit_rings([(s.points, s.laser) for s in scans])
    intr = fit.intrinsics
    assert np.array_equal(fit.rings, np.arange(32))
    assert np.degrees(np.abs(intr.inclination - spec.inclination)).max() < 0.06
    assert np.abs(intr.height - spec.height).max() < 0.006
    assert intr.azimuth_steps == HDL32_STEPS
    assert check_estimate(intr, QualityGates(num_lasers=32)) == []


def test_without_a_ring_column_the_estimator_assigns_the_rows(tmp_path, hdl32_scans):
    spec, scans = hdl32_scans
    scan = scans[0]
    path = tmp_path / "scans"
    path.mkdir()
    scan.points.astype("<f4").tofile(path / "sweep.bin")
    result, ds = convert_points(tmp_path, [path], None)
    assert "rings" not in result.manifest.sensor
    assert result.manifest.sensor["intrinsics"]["diagnostics"]["method"] == "hough"
    rows = point_rows(ds.sample(0), len(scan.points))
    far = np.hypot(scan.points[:, 0], scan.points[:, 1]) >= 2.0
    assert np.mean(rows[far] == scan.laser[far]) >= 0.995


def test_scrambled_ring_column_fails_the_quality_gate(tmp_path, hdl32_scans):
    """A ring column that does not follow the lasers: rows would be wrong, so the fit's gates refuse it."""
    scan = hdl32_scans[1][0]
    ring = np.random.default_rng(0).permutation(scan.laser)
    path = tmp_path / "scrambled.bin"
    np.column_stack([scan.points, ring]).astype("<f4").tofile(path)
    with pytest.raises(QualityError) as info:
        convert_points(tmp_path, [path], "x,y,z,intensity,ring")
    assert "residual RMS" in str(info.value) or "noise band" in str(info.value)


def test_intrinsics_file_with_a_ring_column_orders_rings_by_measured_inclination(tmp_path, hdl32_scans):
    spec, scans = hdl32_scans
    scan = scans[0]
    path = tmp_path / "sweep.bin"
    write_nuscenes_bin(path, scan, "hdl32-interleaved")
    truth = tmp_path / "truth.json"
    spec.intrinsics().to_json(truth)
    result, ds = convert_points(tmp_path, [path], "x,y,z,intensity,ring", intrinsics=str(truth))
    assert result.manifest.sensor["intrinsics"]["inclination"] == spec.intrinsics().to_dict()["inclination"]
    assert np.array_equal(point_rows(ds.sample(0), len(scan.points)), scan.laser)
    assert np.array_equal(ring_order([(scan.points, NUMBERINGS["hdl32-interleaved"](scan.laser))]),
                          NUMBERINGS["hdl32-interleaved"](np.arange(32)))


def test_a_ring_the_laser_model_never_saw_names_the_file(tmp_path, hdl32_scans):
    spec, scans = hdl32_scans
    folder = tmp_path / "sweeps"
    folder.mkdir()
    first, second = scans
    keep = first.laser != 5  # the model's frame lacks laser 5; the next frame has it
    np.column_stack([first.points[keep], first.laser[keep]]).astype("<f4").tofile(folder / "a.bin")
    np.column_stack([second.points, second.laser]).astype("<f4").tofile(folder / "b.bin")
    with pytest.raises(InputError) as info:
        convert_points(tmp_path, [folder], "x,y,z,intensity,ring", intrinsics_frames=1)
    assert str(folder / "b.bin") in str(info.value) and "ring 5" in str(info.value)


def test_expected_laser_count_against_the_rings_found(hdl32_scans):
    scan = hdl32_scans[1][0]
    with pytest.raises(EstimationError, match="32 distinct rings .*not the 64 lasers expected"):
        fit_rings([(scan.points, scan.laser)], num_lasers=64)


def test_ouster_channel_column_gives_the_true_rows_and_factory_inclinations(tmp_path):
    """The real OS-0-128 scan with its beam as an Ouster ``channel`` column (top-down)."""
    folder = require_shared("ouster")
    points = np.fromfile(folder / "os0-128.bin", "<f4").reshape(-1, 4)
    rows = np.load(folder / "os0-128_truth.npz")["row"]
    calibration = json.loads((folder / "os0-128_sensor.json").read_text())
    structured = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reflectivity", "<f4"),
                                              ("channel", "<u2")])
    for k, name in enumerate(("x", "y", "z", "reflectivity")):
        structured[name] = points[:, k]
    structured["channel"] = rows
    np.save(tmp_path / "os0.npy", structured)
    result, ds = convert_points(tmp_path, [tmp_path / "os0.npy"], None, width="native")
    intrinsics = result.manifest.sensor["intrinsics"]
    assert intrinsics["num_lasers"] == 128 and intrinsics["azimuth_steps"] == 1024
    altitude = np.array(calibration["beam_altitude_angles_deg"])
    assert np.abs(np.degrees(intrinsics["inclination"]) - altitude).max() < 0.01
    assert np.array_equal(point_rows(ds.sample(0), len(points)), rows)


def test_assembly_puts_points_in_the_rows_given_not_the_geometrys(hdl32_scans):
    """Rows from a ring column are taken as given: shifted by one laser, every point follows them."""
    from rangekit.assembly import assemble

    spec, scans = hdl32_scans
    scan = scans[0]
    intrinsics = spec.intrinsics()
    given = (scan.laser + 1) % 32
    image = assemble(scan.points, intrinsics, width=HDL32_STEPS, rows=given, vertical_margin=100.0)
    assert np.array_equal(image.point_row, given)
    # Columns are the sensor model's for each point's own laser.
    assert np.array_equal(image.point_col, intrinsics.columns(scan.points, given, HDL32_STEPS))
    with pytest.raises(InputError, match="row outside 0..31 .first: point 0, row 32"):
        assemble(scan.points, intrinsics, rows=np.full(len(scan.points), 32))


def test_ring_fit_of_a_sweep_with_ego_returns_and_road_only_lower_lasers(tmp_path):
    """nuScenes' failure modes: the lower lasers see the ego car's roof (1-2.5 m) and flat road only.

    Every return of a laser lies on its cone, the ego car's too, so with the ring column known
    those returns only widen the distance span; the fit stays within 0.01 degrees and passes the gates.
    """
    import dataclasses

    spec = SensorSpec.uniform(32, fov_up=math.radians(10.67), fov_down=math.radians(-30.67),
                              azimuth_steps=HDL32_STEPS, min_range=0.5)
    street = Scene.random(3, ground_z=-1.84)
    ego = [0.0, 0.0, -1.35, 4.6, 1.9, 1.0, 0.0]  # the car under the sensor, its roof 0.85 m below it
    scene = dataclasses.replace(street, structures=np.vstack([street.structures, ego]),
                                structure_albedo=np.r_[street.structure_albedo, 0.3])
    scan = simulate(spec, scene, seed=2)
    d = np.hypot(scan.points[:, 0], scan.points[:, 1])
    lowest = scan.laser == 31
    assert np.mean((d[lowest] > 1.0) & (d[lowest] < 2.5)) > 0.3  # the scene has the failure mode
    path = tmp_path / "sweep.pcd.bin"
    write_nuscenes_bin(path, scan, "velodyne-bottom-up")
    result, ds = convert_points(tmp_path, [path], "x,y,z,intensity,ring", num_lasers=32)
    intrinsics = result.manifest.sensor["intrinsics"]
    assert np.degrees(np.abs(np.asarray(intrinsics["inclination"]) - spec.inclination)).max() < 0.01
    assert intrinsics["azimuth_steps"] == HDL32_STEPS
    assert np.array_equal(point_rows(ds.sample(0), len(scan.points)), scan.laser)


def test_frame_sample_takes_rows_from_the_ring_mapping(hdl32_scans):
    """With rings 15 and 16 swapped in the model's mapping, their points go to the swapped rows (not the geometry's)."""
    from rangekit.datasets import points
    from rangekit.datasets.point_frames import PointFrame
    from rangekit.datasets.point_source import frame_sample
    from rangekit.io.points import PointCloud

    spec, scans = hdl32_scans
    scan = scans[0]
    frame = PointFrame("f", PointCloud(scan.points, scan.laser.astype(np.int32)), None, "f.bin")
    rings = list(range(32))
    rings[15], rings[16] = 16, 15
    options = points.ADAPTER.sample_options(width=HDL32_STEPS)
    sample, stats = frame_sample(frame, spec.intrinsics(), rings, options, "f.bin", "points")
    expected = np.where(scan.laser == 15, 16, np.where(scan.laser == 16, 15, scan.laser))
    assert np.array_equal(point_rows(sample, len(scan.points)), expected)
    assert stats["input"] == len(scan.points) and sample.meta["dataset"] == "points"


def test_calibrate_and_view_take_the_ring_column(tmp_path, hdl32_scans):
    from typer.testing import CliRunner

    from rangekit.cli.main import app
    from rangekit.sensor import LaserIntrinsics
    from rangekit.viz import ViewOptions, open_view

    spec, scans = hdl32_scans
    scan = scans[0]
    path = tmp_path / "sweep.bin"
    write_nuscenes_bin(path, scan, "velodyne-bottom-up")
    out = tmp_path / "intrinsics.json"
    result = CliRunner().invoke(app, ["calibrate", "points", str(path), "--columns", "x,y,z,intensity,ring",
                                      "--frames", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "rows from the ring column" in " ".join(result.output.split())
    calibrated = LaserIntrinsics.from_json(out)
    assert calibrated.num_lasers == 32 and calibrated.diagnostics["method"] == "ring"
    assert not out.with_suffix(".hough.png").exists()  # a ring fit has no accumulator
    # The viewer: a lone .bin given a layout is a generic cloud; its rows are the ring's.
    content = open_view(path, 0, ViewOptions(input_options={"columns": "x,y,z,intensity,ring"}))
    assert np.array_equal(content.rows, scan.laser)
    _, ds = convert_points(tmp_path, [path], "x,y,z,intensity,ring", intrinsics_frames=1)
    assert np.array_equal(content.sample["range_image"], ds.sample(0)["range_image"])  # the shard's sample
