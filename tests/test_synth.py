"""The sensor simulator against its own physics, KITTI's label format, and the shipped fixtures."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rangekit.boxes import Boxes, points_in_boxes
from rangekit.errors import ConfigError
from rangekit.io.kitti import KittiDataset, read_calib, read_labels
from rangekit.sensor import LaserIntrinsics
from rangekit.synth import SURFACE_NAMES, Scene, SensorSpec, simulate
from rangekit.synth.fixtures import make_fixtures
from rangekit.synth.kitti_writer import IMAGE_SIZE, format_calib, label_rows, typical_calib, write_kitti

from conftest import FIXTURES
from test_kitti import calib_matrices

GROUND, STRUCTURE, OBJECT = (SURFACE_NAMES.index(name) for name in ("ground", "structure", "object"))
FLOAT32_SLACK = 2e-5  # m: float32 storage of coordinates up to ~120 m


@pytest.fixture(scope="module")
def hdl_scan():
    return simulate(SensorSpec.hdl64e(), Scene.random(3), seed=5)


def _wrap(angle):
    return np.mod(angle + np.pi, 2 * np.pi) - np.pi


def _cone_residual(scan) -> np.ndarray:
    """z - (h_l + d tan(theta_l)) of every point under its true laser."""
    xyz = scan.points[:, :3].astype(np.float64)
    d = np.hypot(xyz[:, 0], xyz[:, 1])
    return xyz[:, 2] - scan.spec.height[scan.laser] - d * np.tan(scan.spec.inclination[scan.laser])


def test_same_inputs_same_bytes_other_seed_other_noise():
    spec, scene = SensorSpec.hdl64e(azimuth_steps=1000), Scene.random(2)
    a, b, c = simulate(spec, scene, 9), simulate(spec, scene, 9), simulate(spec, scene, 10)
    for field in ("points", "laser", "shot", "surface", "box_index"):
        assert getattr(a, field).tobytes() == getattr(b, field).tobytes(), field
    assert a.points.tobytes() != c.points.tobytes()
    assert Scene.random(2).structures.tobytes() == scene.structures.tobytes()
    assert Scene.random(2).objects.params.tobytes() != Scene.random(4).objects.params.tobytes()


def test_points_lie_on_their_lasers_cone_up_to_the_storage_quantum(hdl_scan):
    spec = hdl_scan.spec
    tan = np.abs(np.tan(spec.inclination[hdl_scan.laser]))
    bound = spec.quantum / 2 * (1 + math.sqrt(2) * tan) + FLOAT32_SLACK
    assert np.all(np.abs(_cone_residual(hdl_scan)) <= bound)
    # Without quantisation or range noise the points sit on the cone to float32 precision.
    exact = simulate(SensorSpec.hdl64e(azimuth_steps=500, quantum=0.0, range_noise=0.0), Scene.random(3), 5)
    assert np.abs(_cone_residual(exact)).max() < FLOAT32_SLACK


def test_azimuth_matches_shot_index_and_offset(hdl_scan):
    spec = hdl_scan.spec
    xyz = hdl_scan.points[:, :3].astype(np.float64)
    d = np.hypot(xyz[:, 0], xyz[:, 1])
    expected = spec.azimuth_offset[hdl_scan.laser] + hdl_scan.shot * (2 * np.pi / spec.azimuth_steps)
    error = np.abs(_wrap(np.arctan2(xyz[:, 1], xyz[:, 0]) - expected))
    assert np.all(error <= spec.quantum / d + 1e-6)
    # One shot is 1.57 mrad at 4000 steps: an off-by-one shot index would fail by far.
    assert error.max() < 0.2 * spec.azimuth_step


def test_horizontal_offsets_shift_azimuth_by_asin_offset_over_distance():
    spec = SensorSpec.hdl64e(azimuth_steps=1000, horizontal_offset=0.026)
    scan = simulate(spec, Scene.random(3), 5)
    shift = spec.horizontal_offset[scan.laser]
    assert set(np.unique(shift)) == {-0.026, 0.026}
    xyz = scan.points[:, :3].astype(np.float64)
    d = np.hypot(xyz[:, 0], xyz[:, 1])
    beam = spec.azimuth_offset[scan.laser] + scan.shot * spec.azimuth_step
    seen = _wrap(np.arctan2(xyz[:, 1], xyz[:, 0]) - beam)
    assert np.all(np.abs(seen - np.arcsin(shift / d)) <= spec.quantum / d + 1e-6)
    tan = np.tan(spec.inclination[scan.laser])
    residual = xyz[:, 2] - spec.height[scan.laser] - np.sqrt(d**2 - shift**2) * tan
    assert np.all(np.abs(residual) <= spec.quantum / 2 * (1 + math.sqrt(2) * np.abs(tan)) + FLOAT32_SLACK)
    assert np.array_equal(spec.intrinsics().horizontal_offset, spec.horizontal_offset)


def test_known_geometry_a_wall_ahead_and_the_ground_rings():
    # A wall whose face is the plane x = 20 m, 40 m wide and 30 m tall, on the ground.
    wall = np.array([[20.5, 0.0, -1.73 + 15.0, 1.0, 40.0, 30.0, 0.0]])
    scene = Scene(structures=wall, structure_albedo=[0.5])
    spec = SensorSpec.hdl64e(dropout=0.0)
    scan = simulate(spec, scene, 0)
    on_wall = scan.surface == STRUCTURE
    x = scan.points[on_wall, 0].astype(np.float64)
    assert np.all(np.abs(x - 20.0) <= 5 * spec.range_noise + spec.quantum)
    # The top laser reaches the wall within +-45 deg of straight ahead: a quarter of its shots.
    top = on_wall & (scan.laser == 0)
    assert abs(int(top.sum()) - spec.azimuth_steps // 4) <= 3
    assert np.all(np.abs(np.arctan2(scan.points[top, 1], scan.points[top, 0])) <= math.radians(45.0) + 1e-3)
    # The lowest laser draws a ring on the ground at d = (h - ground_z) / tan(-inclination).
    low = (scan.laser == spec.num_lasers - 1) & (scan.surface == GROUND)
    ring = (spec.height[-1] + 1.73) / math.tan(-spec.inclination[-1])
    d = np.hypot(scan.points[low, 0], scan.points[low, 1])
    assert low.sum() == spec.azimuth_steps and np.all(np.abs(d - ring) < 5 * spec.range_noise + spec.quantum)


def test_storage_order_is_laser_major_in_firing_order(hdl_scan):
    key = hdl_scan.laser.astype(np.int64) * hdl_scan.spec.azimuth_steps + hdl_scan.shot
    assert np.all(np.diff(key) > 0)
    assert hdl_scan.points.dtype == np.float32 and hdl_scan.points.shape[1] == 4


def test_ground_points_lie_on_the_ground_plane(hdl_scan):
    spec, scene = hdl_scan.spec, Scene.random(3)
    ground = hdl_scan.surface == GROUND
    z = hdl_scan.points[ground, 2].astype(np.float64)
    sin = np.abs(np.sin(spec.inclination[hdl_scan.laser[ground]]))
    assert np.all(np.abs(z - scene.ground_z) <= 5 * spec.range_noise * sin + spec.quantum / 2 + FLOAT32_SLACK)
    assert ground.sum() > 0.3 * len(hdl_scan)


def test_points_inside_boxes_are_hits_on_that_box(hdl_scan):
    boxes = hdl_scan.boxes
    owner = points_in_boxes(hdl_scan.points, boxes.params)
    inside = owner >= 0
    assert inside.sum() > 1000
    assert np.array_equal(owner[inside], hdl_scan.box_index[inside])
    # Every object hit lies on its own box, up to the range noise and the quantum.
    hits = hdl_scan.surface == OBJECT
    margin = 5 * hdl_scan.spec.range_noise + hdl_scan.spec.quantum
    grown = points_in_boxes(hdl_scan.points[hits], boxes.params, margin=margin)
    assert np.array_equal(grown, hdl_scan.box_index[hits])
    assert np.array_equal(hdl_scan.box_index >= 0, hits)
    assert np.array_equal(boxes.attrs["num_points"], np.bincount(hdl_scan.box_index[hits], minlength=len(boxes)))


def test_dropout_range_limits_and_reflectance():
    scene = Scene.random(1)
    full = simulate(SensorSpec.hdl64e(azimuth_steps=1000, dropout=0.0), scene, 0)
    thinned = simulate(SensorSpec.hdl64e(azimuth_steps=1000, dropout=0.25), scene, 0)
    assert abs(len(thinned) / len(full) - 0.75) < 0.01
    near = simulate(SensorSpec.hdl64e(azimuth_steps=1000, max_range=30.0, min_range=5.0), scene, 0)
    distance = np.linalg.norm(near.points[:, :3] - np.c_[np.zeros((len(near), 2)), near.spec.height[near.laser]], axis=1)
    assert distance.min() >= 5.0 - 1e-3 and distance.max() <= 30.0 + 1e-3
    assert len(near) < len(full)
    reflectance = full.points[:, 3].astype(np.float64)
    assert reflectance.min() >= 0 and reflectance.max() <= 1
    assert np.allclose(reflectance * 100, np.round(reflectance * 100), atol=1e-3)
    # Lane markings (albedo 0.85) return brighter than asphalt (0.45).
    ground = full.surface == GROUND
    y = full.points[ground, 1]
    on_marking = np.min(np.abs(y[:, None] - scene.marking_y[None, :]), axis=1) < 0.05
    assert on_marking.sum() > 20
    assert reflectance[ground][on_marking].mean() > 1.5 * reflectance[ground][~on_marking].mean()
    # Dim surfaces are seen less far: out to max_range * sqrt(reflectance / bright_reflectance).
    spec = full.spec
    distance = np.linalg.norm(full.points[:, :3] - np.c_[np.zeros((len(full), 2)), spec.height[full.laser]], axis=1)
    seen_to = spec.max_range * np.sqrt(np.minimum((reflectance + 0.005) / spec.bright_reflectance, 1.0))
    assert np.all(distance <= seen_to + spec.quantum)
    assert distance[ground].max() < 0.75 * spec.max_range
    assert distance[~ground].max() > distance[ground].max() + 5.0  # brighter walls and cars reach further


def test_occlusion_is_measured_by_rays_reaching_the_box_first():
    z = -1.73 + 0.75
    params = [[10.0, 0.0, z, 4.0, 1.7, 1.5, 0.0], [18.0, 0.0, z, 4.0, 1.7, 1.5, 0.0], [12.0, 8.0, z, 4.0, 1.7, 1.5, 0.3]]
    objects = Boxes(np.array(params), np.array(["Car", "Car", "Car"]), np.full(3, -1))
    scan = simulate(SensorSpec.hdl64e(azimuth_steps=2000), Scene(objects=objects, object_albedo=np.full(3, 0.5)), 0)
    visible = scan.boxes.attrs["visible_fraction"]
    assert visible[0] == 1.0 and visible[2] == 1.0
    assert visible[1] < 0.4  # hidden behind the first car
    rows, labelled = label_rows(scan.boxes, typical_calib())
    occlusion = {int(m): int(row.split()[2]) for row, m in zip(rows, labelled)}
    assert occlusion[0] == 0 and occlusion[2] == 0 and occlusion[1] == 2


@pytest.mark.parametrize("num_lasers", [16, 32, 64, 128])
def test_uniform_sensors_give_every_laser_its_returns(num_lasers):
    spec = SensorSpec.uniform(num_lasers, math.radians(10.0), math.radians(-25.0), azimuth_steps=1024)
    scan = simulate(spec, Scene.random(num_lasers), 1)
    per_laser = np.bincount(scan.laser, minlength=num_lasers)
    assert per_laser.min() > 0.2 * spec.azimuth_steps  # every row sees walls or ground
    assert np.all(np.abs(_cone_residual(scan)) <= spec.quantum * 1.3 + FLOAT32_SLACK)
    assert np.all(np.diff(spec.inclination) < 0)
    assert spec.height[0] - spec.height[-1] > 0.09  # two height blocks 0.1 m apart
    truth = spec.intrinsics()
    assert isinstance(truth, LaserIntrinsics) and truth.azimuth_steps == 1024
    assert np.array_equal(truth.inclination, spec.inclination) and np.array_equal(truth.height, spec.height)


def test_hdl64e_geometry_is_shaped_like_the_real_sensor():
    spec = SensorSpec.hdl64e()
    deg = np.degrees(spec.inclination)
    assert spec.num_lasers == 64 and spec.azimuth_steps == 4000
    assert abs(deg[0] - 2.0) < 0.1 and abs(deg[-1] + 24.9) < 0.15
    upper, lower = np.diff(deg[:32]), np.diff(deg[32:])
    assert -0.45 < upper.mean() < -0.25 and -0.6 < lower.mean() < -0.45  # upper block denser
    assert np.all(np.abs(spec.height[:32] - 0.2) < 0.005) and np.all(np.abs(spec.height[32:] - 0.1) < 0.005)
    assert np.abs(np.degrees(spec.azimuth_offset)).max() <= 4.0 and np.ptp(spec.azimuth_offset) > math.radians(3)
    assert not np.array_equal(SensorSpec.hdl64e(unit=1).inclination, spec.inclination)


def test_bad_specs_are_config_errors():
    with pytest.raises(ConfigError, match="radians"):
        SensorSpec.uniform(16, 15.0, -15.0)
    with pytest.raises(ConfigError, match="dropout"):
        SensorSpec.hdl64e(dropout=1.5)
    with pytest.raises(ConfigError, match="decrease"):
        SensorSpec(np.array([0.0, 0.1]), np.zeros(2), np.zeros(2))
    car = Boxes(np.array([[10.0, 0.0, -1.0, 4.0, 1.7, 1.5, 0.0]]), np.array(["Car"]), np.full(1, -1))
    with pytest.raises(ConfigError, match="albedo"):
        Scene(objects=car)
    tree = Boxes(car.params, np.array(["Tree"]), np.full(1, -1))
    with pytest.raises(ConfigError, match="Tree"):
        Scene(objects=tree, object_albedo=[0.5])


def test_calib_file_round_trips(tmp_path):
    calib = typical_calib()
    path = tmp_path / "calib.txt"
    path.write_text(format_calib(calib))
    back = read_calib(path)
    assert sorted(back.P) == ["P0", "P1", "P2", "P3"]
    for key in back.P:
        assert np.array_equal(back.P[key], calib.P[key])
    for name in ("R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        assert np.array_equal(getattr(back, name), getattr(calib, name)), name
    # The velodyne sits about 0.27 m behind and 0.08 m above the reference camera.
    origin = back.velo_to_rect @ [0.0, 0.0, 0.0, 1.0]
    assert abs(origin[2] + 0.27) < 0.01 and abs(origin[1] + 0.08) < 0.01


def test_labels_read_back_as_the_simulated_boxes(tmp_path, hdl_scan):
    assert write_kitti(tmp_path, [hdl_scan], first_index=7) == ["000007"]
    assert not list(tmp_path.rglob("*.partial"))
    assert write_kitti(tmp_path, [hdl_scan]) == ["000000"]
    calib = read_calib(tmp_path / "training" / "calib" / "000000.txt")
    boxes, ignore = read_labels(tmp_path / "training" / "label_2" / "000000.txt", calib)
    _, labelled = label_rows(hdl_scan.boxes, calib)
    truth = hdl_scan.boxes[labelled]
    assert len(boxes) == len(truth) >= 5 and len(ignore) == 0
    assert list(boxes.class_names) == list(truth.class_names)
    # KITTI prints 2 decimals: each location coordinate is within 0.005 m, a rotation keeps that norm.
    assert np.linalg.norm(boxes.centers - truth.centers, axis=1).max() <= math.sqrt(3) * 0.005 + 1e-3
    assert np.abs(boxes.sizes - truth.sizes).max() <= 0.005 + 1e-9
    assert np.abs(_wrap(boxes.headings - truth.headings)).max() <= 0.005 + 1e-3
    # The written locations are the true centres in the rectified camera frame, by the file's own matrices.
    _, velo_to_rect = calib_matrices(tmp_path / "training" / "calib" / "000000.txt")
    fields = [line.split() for line in (tmp_path / "training" / "label_2" / "000000.txt").read_text().splitlines()]
    written = np.array([[float(v) for v in f[11:14]] for f in fields])
    rect = truth.centers @ velo_to_rect[:3, :3].T + velo_to_rect[:3, 3] + np.c_[0 * truth.sizes[:, 2], truth.sizes[:, 2] / 2, 0 * truth.sizes[:, 2]]
    assert np.abs(written - rect).max() <= 0.005 + 1e-9
    bbox = boxes.attrs["bbox2d"]
    assert np.all(bbox[:, :2] >= 0) and np.all(bbox[:, 2] <= IMAGE_SIZE[0] - 1) and np.all(bbox[:, 3] <= IMAGE_SIZE[1] - 1)
    assert np.all(bbox[:, 2] > bbox[:, 0]) and np.all(bbox[:, 3] > bbox[:, 1])
    # Objects well inside the camera's view (within 25 deg of straight ahead) with returns are labelled.
    params = hdl_scan.boxes.params
    ahead = (params[:, 0] > 5) & (np.abs(params[:, 1]) < params[:, 0] * math.tan(math.radians(25)))
    seen = hdl_scan.boxes.attrs["num_points"] > 0
    assert set(np.flatnonzero(ahead & seen)) <= set(labelled)
    assert np.all(params[labelled, 0] > 0)  # nothing behind the camera


def test_truncated_objects_at_the_image_edge():
    z = -1.73 + 0.75
    params = [[15.0, 0.0, z, 4.0, 1.7, 1.5, 0.0], [6.0, 5.5, z, 4.0, 1.7, 1.5, 0.0]]
    objects = Boxes(np.array(params), np.array(["Car", "Car"]), np.full(2, -1))
    scan = simulate(SensorSpec.hdl64e(azimuth_steps=2000), Scene(objects=objects, object_albedo=np.full(2, 0.5)), 0)
    rows, labelled = label_rows(scan.boxes, typical_calib())
    truncation = {int(m): float(row.split()[1]) for row, m in zip(rows, labelled)}
    assert truncation[0] == 0.0
    assert 0.2 < truncation[1] < 1.0
    # The box straight ahead projects around the principal point column (609.6 px).
    bbox = [float(v) for v in rows[list(labelled).index(0)].split()[4:8]]
    assert bbox[0] < 609.6 < bbox[2]


def test_shipped_fixtures_are_byte_identical_to_a_fresh_build(tmp_path):
    written = make_fixtures(tmp_path)
    shipped_root = FIXTURES / "kitti"
    shipped = sorted(p.relative_to(shipped_root) for p in shipped_root.rglob("*") if p.is_file())
    assert shipped == sorted(p.relative_to(tmp_path) for p in written)
    for rel in shipped:
        assert (tmp_path / rel).read_bytes() == (shipped_root / rel).read_bytes(), rel


def test_kitti_dataset_reads_the_fixtures():
    dataset = KittiDataset(FIXTURES / "kitti")
    assert len(dataset) == 2 and dataset.has_labels
    truth = LaserIntrinsics.from_json(FIXTURES / "kitti" / "intrinsics_true.json")
    assert truth.num_lasers == 64
    for frame in dataset:
        assert 80_000 < len(frame.points) < 140_000
        assert len(frame.boxes) >= 5 and {"Car", "Pedestrian"} <= set(frame.boxes.class_names)
        assert np.isin(frame.boxes.difficulty, [0, 1, 2]).sum() >= 3
        # The labelled boxes hold points of the scan, as real labels do.
        owner = points_in_boxes(frame.points, frame.boxes.params, margin=0.05)
        assert len(np.unique(owner[owner >= 0])) == len(frame.boxes)
