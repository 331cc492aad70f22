"""Generic point-cloud inputs (``rangekit convert points``): raw .bin layouts, .npy, PCD, PLY, labels, bad input.

Every format is checked against the same simulated scan (its float32 values
and true lasers), and the KITTI-format labels against the KITTI reader's boxes.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from rangekit import datasets
from rangekit.cli.main import app
from rangekit.convert import ConvertConfig, convert
from rangekit.datasets.point_frames import FileFrames
from rangekit.errors import ConfigError, InputError
from rangekit.io.kitti import KittiDataset
from rangekit.io.points import PointLayout, read_points
from rangekit.shards import ShardDataset
from rangekit.synth import Scene, SensorSpec, simulate

from conftest import FIXTURES

RING_LAYOUT = PointLayout(("x", "y", "z", "intensity", "ring"))


@pytest.fixture(scope="module")
def scan():
    spec = SensorSpec.uniform(16, fov_up=math.radians(15.0), fov_down=math.radians(-15.0), azimuth_steps=900)
    return simulate(spec, Scene.random(5), seed=5)


def five_columns(scan) -> np.ndarray:
    return np.column_stack([scan.points, scan.laser]).astype("<f4")


def write_open3d(path, scan, **kwargs) -> None:
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud()
    cloud.point["positions"] = o3d.core.Tensor(np.ascontiguousarray(scan.points[:, :3]))
    cloud.point["intensity"] = o3d.core.Tensor(np.ascontiguousarray(scan.points[:, 3:4]))
    cloud.point["ring"] = o3d.core.Tensor(scan.laser.astype(np.uint16).reshape(-1, 1))
    assert o3d.t.io.write_point_cloud(str(path), cloud, **kwargs)


def assert_same_cloud(cloud, scan) -> None:
    assert np.array_equal(cloud.points, scan.points)
    assert np.array_equal(cloud.ring, scan.laser)


# ------------------------------------------------------------------ formats
def test_five_column_bin_reads_points_and_ring(tmp_path, scan):
    path = tmp_path / "a.bin"
    five_columns(scan).tofile(path)
    assert_same_cloud(read_points(path, RING_LAYOUT), scan)


def test_float64_layout_reads_the_same_values(tmp_path, scan):
    path = tmp_path / "a.bin"
    five_columns(scan).astype("<f8").tofile(path)
    assert_same_cloud(read_points(path, PointLayout(RING_LAYOUT.columns, "float64")), scan)
    with pytest.raises(InputError, match="check --columns and --point-dtype") as info:
        read_points(path, PointLayout(("x", "y", "z", "intensity", "ring", "_a", "_b", "_c", "_d", "_e")))
    assert str(path) in str(info.value)


def test_skipped_and_aliased_columns(tmp_path, scan):
    table = np.column_stack([scan.laser, scan.points[:, 3], np.zeros(len(scan.points)), scan.points[:, :3]])
    path = tmp_path / "a.bin"
    table.astype("<f4").tofile(path)
    cloud = read_points(path, PointLayout.parse("channel,reflectance,_time,x,y,z"))
    assert_same_cloud(cloud, scan)


def test_npy_plain_and_structured_equal_the_bin(tmp_path, scan):
    np.save(tmp_path / "plain.npy", five_columns(scan))
    assert_same_cloud(read_points(tmp_path / "plain.npy", RING_LAYOUT), scan)
    structured = np.zeros(len(scan.points), dtype=[("t", "<f8"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                   ("intensity", "<f4"), ("ring", "<u2")])
    for k, name in enumerate(("x", "y", "z", "intensity")):
        structured[name] = scan.points[:, k]
    structured["ring"] = scan.laser
    np.save(tmp_path / "structured.npy", structured)
    assert_same_cloud(read_points(tmp_path / "structured.npy"), scan)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip_equals_the_bin(tmp_path, scan, encoding):
    path = tmp_path / "a.pcd"
    write_open3d(path, scan, write_ascii=encoding == "ascii", compressed=encoding == "binary_compressed")
    assert f"DATA {encoding}".encode() in path.read_bytes()[:400]
    cloud = read_points(path)
    if encoding == "ascii":  # ten significant digits of text give back the float32 values
        assert np.array_equal(cloud.points, scan.points) and np.array_equal(cloud.ring, scan.laser)
    else:
        assert_same_cloud(cloud, scan)


def test_ply_round_trip_equals_the_bin(tmp_path, scan):
    path = tmp_path / "a.ply"
    write_open3d(path, scan)
    assert_same_cloud(read_points(path), scan)


def test_pcd_and_bin_conversions_hold_the_same_image(tmp_path, scan):
    (tmp_path / "bin").mkdir()
    (tmp_path / "pcd").mkdir()
    five_columns(scan).tofile(tmp_path / "bin" / "f.bin")
    write_open3d(tmp_path / "pcd" / "f.pcd", scan, write_ascii=False, compressed=True)
    from_bin = _convert(tmp_path / "bin", tmp_path / "out_bin", {"columns": "x,y,z,intensity,ring"}).sample(0)
    from_pcd = _convert(tmp_path / "pcd", tmp_path / "out_pcd", None).sample(0)
    for name in ("range_image", "mask", "point_index", "layers/point_index"):
        assert np.array_equal(from_bin[name], from_pcd[name])


# ------------------------------------------------------------------ bad input
def test_size_the_layout_does_not_divide_names_the_file_and_sizes(tmp_path, scan):
    path = tmp_path / "odd.bin"
    five_columns(scan)[:1001].tofile(path)  # 1001 points of 20 bytes: 20020 bytes, no multiple of 16
    with pytest.raises(InputError) as info:
        read_points(path)
    message = str(info.value)
    assert str(path) in message and "size 20020 bytes is not a multiple of 16" in message
    assert "5 float32" in message


def test_five_columns_read_as_four_are_named(tmp_path, scan):
    path = tmp_path / "nuscenes.bin"
    five_columns(scan)[:4000].tofile(path)  # 80000 bytes: divisible by 16 as well
    with pytest.raises(InputError, match="looks like one more column, a laser ring") as info:
        read_points(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("columns, problem", [
    ("x,y,z,intensty", "unknown column name 'intensty'"),
    ("x,y,intensity", "lacks z"),
    ("x,y,z,x", "names x more than once"),
])
def test_bad_columns_are_config_errors(columns, problem):
    with pytest.raises(ConfigError, match=problem):
        PointLayout.parse(columns)


def test_unknown_point_dtype_is_a_config_error():
    with pytest.raises(ConfigError, match="--point-dtype must be one of float32, float64"):
        PointLayout.parse(None, "int16")


@pytest.mark.parametrize("bad, problem", [
    (2.5, "not whole numbers (first at point 7: 2.5)"),
    (300.0, "outside 0..255 (first at point 7: 300)"),
    (-1.0, "outside 0..255 (first at point 7: -1)"),
])
def test_bad_ring_values_name_the_file_and_point(tmp_path, scan, bad, problem):
    table = five_columns(scan)
    table[7, 4] = bad
    path = tmp_path / "ring.bin"
    table.tofile(path)
    with pytest.raises(InputError) as info:
        read_points(path, RING_LAYOUT)
    assert problem in str(info.value) and str(path) in str(info.value)


def test_empty_and_tiny_files_name_the_file(tmp_path, scan):
    for name, data in (("empty.bin", b""), ("tiny.bin", five_columns(scan)[:10].tobytes())):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError) as info:
            read_points(tmp_path / name, RING_LAYOUT)
        assert str(tmp_path / name) in str(info.value)
    (tmp_path / "empty.pcd").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        read_points(tmp_path / "empty.pcd")
    (tmp_path / "damaged.pcd").write_bytes(b"# not a pcd\nFIELDS x\n")
    with pytest.raises(InputError, match="open3d read no points"):
        read_points(tmp_path / "damaged.pcd")


def test_nan_points_are_refused_or_dropped_as_kitti_does(tmp_path, scan):
    table = five_columns(scan)
    table[[3, 9], 1] = np.nan
    table[11, 4] = np.nan  # a NaN ring is a non-measurement too
    path = tmp_path / "nan.bin"
    table.tofile(path)
    with pytest.raises(InputError, match=r"3 of \d+ points have non-finite values \(first at point 3\).*--drop-nonfinite"):
        read_points(path, RING_LAYOUT)
    cloud = read_points(path, RING_LAYOUT, drop_nonfinite=True)
    keep = np.ones(len(table), dtype=bool)
    keep[[3, 9, 11]] = False
    assert cloud.dropped == 3
    assert np.array_equal(cloud.points, scan.points[keep]) and np.array_equal(cloud.ring, scan.laser[keep])


def test_npy_without_z_or_with_other_columns_names_the_file(tmp_path, scan):
    structured = np.zeros(2000, dtype=[("x", "<f4"), ("y", "<f4"), ("intensity", "<f4")])
    np.save(tmp_path / "noz.npy", structured)
    with pytest.raises(InputError, match="no z field"):
        read_points(tmp_path / "noz.npy")
    np.save(tmp_path / "three.npy", scan.points[:, :3])
    with pytest.raises(InputError, match="the array has 3 columns, --columns names 4") as info:
        read_points(tmp_path / "three.npy")
    assert str(tmp_path / "three.npy") in str(info.value)
    (tmp_path / "text.npy").write_text("not an array")
    with pytest.raises(InputError, match="not a readable .npy array"):
        read_points(tmp_path / "text.npy")


def test_bad_json_labels_name_the_file_and_box(tmp_path, scan):
    (tmp_path / "scans").mkdir()
    (tmp_path / "labels").mkdir()
    five_columns(scan).tofile(tmp_path / "scans" / "f.bin")
    frames = FileFrames([tmp_path / "scans"], RING_LAYOUT, tmp_path / "labels")
    with pytest.raises(InputError, match="no label file for frame 'f'"):
        frames.read(0)
    label = tmp_path / "labels" / "f.json"
    label.write_text(json.dumps({"boxes": [{"class": "Car", "center": [1, 2, 0], "size": [4, -2, 1.5], "heading": 0}]}))
    with pytest.raises(InputError, match=r"\[box 0\]: size must be positive") as info:
        frames.read(0)
    assert str(label) in str(info.value)
    label.write_text('{"boxes": [')
    with pytest.raises(InputError, match="invalid JSON"):
        frames.read(0)


def test_kitti_txt_labels_without_a_calibration_are_refused(tmp_path, scan):
    (tmp_path / "scans").mkdir()
    (tmp_path / "labels").mkdir()
    five_columns(scan).tofile(tmp_path / "scans" / "f.bin")
    (tmp_path / "labels" / "f.txt").write_text("")
    with pytest.raises(InputError, match="KITTI-format labels need a calibration"):
        FileFrames([tmp_path / "scans"], RING_LAYOUT, tmp_path / "labels").read(0)


def test_other_datasets_refuse_point_layout_options():
    with pytest.raises(ConfigError, match="takes no input options"):
        ConvertConfig("kitti", [str(FIXTURES / "kitti")], input_options={"columns": "x,y,z"})


# ------------------------------------------------------------- conversion
def _convert(inputs, out, options, **config):
    inputs = inputs if isinstance(inputs, list) else [inputs]
    convert(ConvertConfig("points", [str(p) for p in inputs], input_options=options, **config), out)
    return ShardDataset(out)


def test_convert_points_with_json_labels_reads_back_deterministically(tmp_path, scan):
    scans, labels = tmp_path / "scans", tmp_path / "labels"
    scans.mkdir()
    labels.mkdir()
    for k in range(3):
        five_columns(scan).tofile(scans / f"{k:06d}.bin")
        boxes = [{"class": "Car", "center": [float(b[0]), float(b[1]), float(b[2])], "size": [float(v) for v in b[3:6]],
                  "heading": float(b[6]), "difficulty": 1} for b in scan.boxes.params[: k + 1]]
        (labels / f"{k:06d}.json").write_text(json.dumps({"boxes": boxes}))
    options = {"columns": "x,y,z,intensity,ring", "labels": str(labels)}
    ds = _convert(scans, tmp_path / "a", options, frames_per_shard=2)
    assert len(ds) == 3 and ds.frame_ids == ["000000", "000001", "000002"]
    for k in range(3):
        sample = ds.sample(k)
        truth = scan.boxes.params[: k + 1]
        assert np.allclose(sample["boxes"][:, :6], truth[:, :6], atol=1e-5)
        assert np.allclose(np.angle(np.exp(1j * (sample["boxes"][:, 6] - truth[:, 6]))), 0.0, atol=1e-6)  # wrapped
        assert sample["box_class"].tolist() == [1] * (k + 1)
        assert sample.meta["source"] == f"scans/{k:06d}.bin" and sample.meta["dataset"] == "points"
    stored = ds.manifest.config["input_options"]
    assert stored == {"columns": ["x", "y", "z", "intensity", "ring"], "point_dtype": "float32",
                      "labels": str(labels.resolve()), "calib": None}
    # A second folder, same inputs and config: the same bytes; a rerun in place reuses every shard.
    _convert(scans, tmp_path / "b", options, frames_per_shard=2)
    for shard in ("shard-00000.mcap", "shard-00001.mcap"):
        assert (tmp_path / "a" / shard).read_bytes() == (tmp_path / "b" / shard).read_bytes()
    again = convert(ConvertConfig("points", [str(scans)], input_options=options, frames_per_shard=2), tmp_path / "a")
    assert again.reused == 2 and again.written == 0
    (labels / "000002.json").write_text(json.dumps({"boxes": []}))  # a changed label: only its shard again
    changed = convert(ConvertConfig("points", [str(scans)], input_options=options, frames_per_shard=2), tmp_path / "a")
    assert changed.reused == 1 and changed.written == 1


def test_kitti_format_labels_with_a_calibration_equal_the_kitti_readers_boxes(tmp_path):
    split = FIXTURES / "kitti" / "training"
    options = {"labels": str(split / "label_2"), "calib": str(split / "calib")}
    ds = _convert(split / "velodyne", tmp_path / "out", options, limit=2,
                  intrinsics=str(FIXTURES / "kitti" / "intrinsics_true.json"))
    kitti = KittiDataset(split)
    for k in range(2):
        assert np.allclose(ds.sample(k)["boxes"], kitti[k].boxes.params.astype(np.float32), atol=1e-6)


def test_folder_of_npy_files_is_detected_as_points(tmp_path, scan):
    np.save(tmp_path / "a.npy", scan.points)
    assert datasets.detect(tmp_path) is datasets.get("points")
    assert datasets.detect(tmp_path / "a.npy") is datasets.get("points")
    assert datasets.detect(FIXTURES / "kitti") is datasets.get("kitti")


def test_cli_convert_points_reports_a_bad_size_without_a_traceback(tmp_path, scan):
    (tmp_path / "scans").mkdir()
    five_columns(scan).tofile(tmp_path / "scans" / "f.bin")
    runner = CliRunner()
    bad = runner.invoke(app, ["convert", "points", str(tmp_path / "scans"), "--out", str(tmp_path / "out")])
    assert bad.exit_code == 2 and "Traceback" not in bad.output
    assert "is not a multiple of 16" in " ".join(bad.output.split())
    good = runner.invoke(app, ["convert", "points", str(tmp_path / "scans"), "--columns", "x,y,z,intensity,ring",
                               "--out", str(tmp_path / "out")])
    assert good.exit_code == 0, good.output
    assert len(ShardDataset(tmp_path / "out")) == 1


def test_a_float64_point_beyond_float32_range_is_a_far_point_not_an_inf(tmp_path, scan):
    table = five_columns(scan).astype("<f8")
    table[4, 0] = 1e39  # no float32 holds it
    path = tmp_path / "far.bin"
    table.tofile(path)
    layout = PointLayout(RING_LAYOUT.columns, "float64")
    with pytest.raises(InputError, match=r"1 of \d+ points lie beyond 1000 m.*first at point 4: 1e\+39"):
        read_points(path, layout)
    assert read_points(path, layout, drop_nonfinite=True).dropped == 1


def test_explicit_files_keep_the_order_given(tmp_path, scan):
    for name in ("a.bin", "b.bin"):
        scan.points.astype("<f4").tofile(tmp_path / name)
    ds = _convert([tmp_path / "b.bin", tmp_path / "a.bin"], tmp_path / "out", None)
    assert ds.frame_ids == ["b", "a"]
    assert [ds.sample(k).meta["source"] for k in range(2)] == ["b.bin", "a.bin"]
    with pytest.raises(InputError, match="two inputs have the frame id 'a'"):
        FileFrames([tmp_path / "a.bin", tmp_path / "a.bin"])


@settings(derandomize=True, max_examples=60, deadline=None)
@given(data=st.binary(min_size=0, max_size=4096), repeat=st.integers(1, 10), columns=st.integers(3, 6),
       wide=st.booleans(), suffix=st.sampled_from([".bin", ".npy", ".pcd", ".ply"]))
def test_damaged_files_raise_only_input_errors(tmp_path_factory, data, repeat, columns, wide, suffix):
    """Any bytes under any point-cloud name: a checked cloud or an InputError naming the file, nothing else."""
    path = tmp_path_factory.mktemp("fuzz") / f"f{suffix}"
    header = b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 9\nHEIGHT 1\nPOINTS 9\nDATA binary\n"
    path.write_bytes((header if suffix == ".pcd" and data[:1] == b"\0" else b"") + data * repeat)
    layout = PointLayout(("x", "y", "z", "intensity", "ring", "_a")[:columns], "float64" if wide else "float32")
    try:
        cloud = read_points(path, layout)
    except InputError as exc:
        assert str(path) in str(exc)
    else:
        assert cloud.points.dtype == np.float32 and len(cloud.points) >= 1000
