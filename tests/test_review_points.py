"""Review of the generic point-cloud inputs on the layouts real exporters write (PCL's PCD, nuScenes .pcd.bin),
on ring columns with odd numbering, on wrong labels, and on determinism and resumes.

Every file is built here from a simulated scan whose float32 values and true lasers are known.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from rangekit.errors import InputError
from rangekit.io.points import read_points
from rangekit.synth import Scene, SensorSpec, simulate


@pytest.fixture(scope="module")
def scan():
    spec = SensorSpec.uniform(16, fov_up=math.radians(15.0), fov_down=math.radians(-15.0), azimuth_steps=900)
    return simulate(spec, Scene.random(5), seed=5)


def pcd_header(fields, sizes, types, counts, points: int, data: str = "binary", height: int = 1) -> bytes:
    """A PCD v0.7 header as PCL writes it."""
    return ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
            f"COUNT {' '.join(map(str, counts))}\nWIDTH {points // height}\nHEIGHT {height}\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n").encode()


def pcl_point_xyzi(scan) -> bytes:
    """``scan`` as PCL saves pcl::PointXYZI in binary: 32-byte points, x y z, 4 padding bytes, intensity, 12 more."""
    dtype = np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 16],
                      "itemsize": 32})
    points = np.zeros(len(scan.points), dtype)
    for k, name in enumerate(("x", "y", "z", "intensity")):
        points[name] = scan.points[:, k]
    header = pcd_header(["x", "y", "z", "_", "intensity", "_"], [4, 4, 4, 1, 4, 1], list("FFFUFU"),
                        [1, 1, 1, 4, 1, 12], len(points))
    return header + points.tobytes()


def read_in_a_child(path) -> subprocess.CompletedProcess:
    """``read_points(path)`` in a child process (a native crash there fails the test, not the test run);
    it prints the points' and ring's sha256 or the InputError."""
    code = ("import hashlib, sys\nfrom rangekit.errors import InputError\nfrom rangekit.io.points import read_points\n"
            "try:\n    c = read_points(sys.argv[1])\nexcept InputError as e:\n    print('InputError', e); sys.exit(3)\n"
            "print(hashlib.sha256(c.points.tobytes()).hexdigest(), None if c.ring is None else "
            "hashlib.sha256(c.ring.tobytes()).hexdigest())\n")
    return subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)


# ------------------------------------------------------------------ PCD as PCL writes it
def test_pcl_point_xyzi_pcd_with_repeated_padding_fields_reads_the_points(tmp_path, scan):
    # open3d crashes the process (heap corruption) on a PCD that names two fields "_".
    path = tmp_path / "pcl_xyzi.pcd"
    path.write_bytes(pcl_point_xyzi(scan))
    child = read_in_a_child(path)
    assert child.returncode == 0, child.stderr[-500:] + child.stdout
    cloud = read_points(path)
    assert np.array_equal(cloud.points, scan.points) and cloud.ring is None


@pytest.mark.parametrize("compressed", [False, True])
def test_open3d_pcd_with_fields_renamed_to_repeated_padding_reads_the_points(tmp_path, scan, compressed):
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud()
    cloud.point["positions"] = o3d.core.Tensor(np.ascontiguousarray(scan.points[:, :3]))
    cloud.point["intensity"] = o3d.core.Tensor(np.ascontiguousarray(scan.points[:, 3:4]))
    cloud.point["padone"] = o3d.core.Tensor(np.zeros((len(scan.points), 1), np.uint8))
    cloud.point["padtwo"] = o3d.core.Tensor(np.zeros((len(scan.points), 1), np.uint8))
    cloud.point["ring"] = o3d.core.Tensor(scan.laser.astype(np.uint16).reshape(-1, 1))
    written = tmp_path / "written.pcd"
    assert o3d.t.io.write_point_cloud(str(written), cloud, compressed=compressed)
    data = written.read_bytes()
    end = data.index(b"\nDATA")
    header = data[:end].replace(b" padone", b" _").replace(b" padtwo", b" _")
    assert header.count(b" _") == 2
    path = tmp_path / "padded.pcd"
    path.write_bytes(header + data[end:])
    child = read_in_a_child(path)
    assert child.returncode == 0, child.stderr[-500:] + child.stdout
    read = read_points(path)
    assert np.array_equal(read.points, scan.points) and np.array_equal(read.ring, scan.laser)


def test_a_pcd_naming_a_used_field_twice_is_refused(tmp_path, scan):
    data = pcl_point_xyzi(scan).replace(b"FIELDS x y z _ intensity _", b"FIELDS x y z _ intensity x")
    path = tmp_path / "twice.pcd"
    path.write_bytes(data)
    with pytest.raises(InputError, match=r"twice.pcd.*names field x more than once"):
        read_points(path)


@pytest.mark.parametrize("header_edit", [(b"SIZE 4 4 4 1 4 1", b"SIZE 4 4 4 3 4 1"),
                                         (b"TYPE F F F U F U", b"TYPE F F F Q F U"),
                                         (b"POINTS ", b"POINTS 1000000000000")],
                         ids=["size-3", "type-Q", "points-1e12"])
def test_a_pcd_header_open3d_cannot_take_names_the_file(tmp_path, scan, header_edit):
    # open3d raised RuntimeError ("Unsupported size 3 for data type F", "CPU malloc failed").
    data = pcl_point_xyzi(scan).replace(b"FIELDS x y z _ intensity _", b"FIELDS x y z _ intensity _pad")
    old, new = header_edit
    if old.endswith(b" "):
        start = data.index(old)
        data = data[:start] + new + data[data.index(b"\n", start):]
    else:
        data = data.replace(old, new)
    path = tmp_path / "bad.pcd"
    path.write_bytes(data)
    with pytest.raises(InputError, match=r"bad.pcd: open3d cannot read it"):
        read_points(path)


def test_an_npy_whose_header_claims_more_than_memory_names_the_file(tmp_path):
    # numpy's MemoryError ("Unable to allocate 146. TiB") came through.
    path = tmp_path / "huge.npy"
    with open(path, "wb") as stream:
        np.lib.format.write_array_header_1_0(stream, {"descr": "<f4", "fortran_order": False, "shape": (10**13, 4)})
        stream.write(np.zeros((10, 4), np.float32).tobytes())
    with pytest.raises(InputError, match=r"huge.npy: not a readable .npy array: its header claims shape "
                                         r"\(10000000000000, 4\)"):
        read_points(path)


def test_complex_coordinates_are_refused(tmp_path, scan):
    # They were cast to their real parts with only numpy's ComplexWarning.
    path = tmp_path / "complex.npy"
    np.save(path, scan.points.astype(np.complex64))
    with pytest.raises(InputError, match=r"complex.npy: field x holds complex64, not real numbers"):
        read_points(path)


PCD_HEADER_FUZZ = """\
import sys, random, numpy as np
from pathlib import Path
from rangekit.errors import InputError
from rangekit.io.points import read_points
folder = Path(sys.argv[1]); seed = int(sys.argv[2]); cases = int(sys.argv[3])
rng = random.Random(seed)
n = 1500
pts = np.random.default_rng(seed).uniform(-20, 20, (n, 4)).astype("<f4")
names = ["x", "y", "z", "intensity", "ring", "_", "rgb", "t"]
for k in range(cases):
    m = rng.randint(3, 7)
    fields = [rng.choice(names) for _ in range(m)]
    if rng.random() < 0.7:
        fields[:3] = ["x", "y", "z"]
    sizes = [rng.choice([1, 2, 4, 4, 4, 8]) for _ in range(m)]
    types = [rng.choice("FFUI") for _ in range(m)]
    counts = [rng.choice([1, 1, 1, 2, 4, 0]) for _ in range(m)]
    data = rng.choice(["binary", "ascii", "binary_compressed", "binary"])
    width = rng.choice([n, n // 2, n * 2, 0])
    height = rng.choice([1, 1, 3])
    header = (f"VERSION 0.7\\nFIELDS {' '.join(fields)}\\nSIZE {' '.join(map(str, sizes))}\\nTYPE {' '.join(types)}\\n"
              f"COUNT {' '.join(map(str, counts))}\\nWIDTH {width}\\nHEIGHT {height}\\nVIEWPOINT 0 0 0 1 0 0 0\\n"
              f"POINTS {width * height}\\nDATA {data}\\n")
    body = pts.tobytes()[: rng.choice([len(pts.tobytes()), 1000, 0])]
    path = folder / f"case{k}.pcd"
    path.write_bytes(header.encode() + body)
    print(k, header.replace("\\n", "|"), flush=True)
    try:
        read_points(path)
        print(k, "OK", flush=True)
    except InputError:
        print(k, "InputError", flush=True)
    except Exception as exc:
        print(k, "OTHER", type(exc).__name__, str(exc)[:200], flush=True)
"""


def test_fuzz_pcd_headers_give_the_points_or_a_clear_error_in_a_child(tmp_path):
    # Seeded: 50 PCD headers of random fields (x y z, intensity, ring, "_" padding, repeats), sizes, types,
    # counts, encodings and point counts, read in one child process, since open3d crashes natively on some.
    child = subprocess.run([sys.executable, "-c", PCD_HEADER_FUZZ, str(tmp_path), "7", "50"], capture_output=True,
                           text=True, timeout=300)
    lines = child.stdout.splitlines()
    assert child.returncode == 0, (lines[-2:], child.stderr[-300:])
    results = [line.split(" ", 2)[1] for line in lines if line.split(" ", 2)[1] in ("OK", "InputError", "OTHER")]
    assert len(results) == 50 and "OTHER" not in results, [line for line in lines if "OTHER" in line]


def ply_bytes(scan, ring_type: str = "", encoding: str = "binary_little_endian") -> bytes:
    """``scan`` as a PLY of float x, y, z, intensity (and a ``ring_type`` ring): as plyfile writes numpy types."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
    kinds = {"ushort": "<u2", "short": "<i2", "uint": "<u4", "uint16": "<u2"}
    if ring_type:
        fields.append(("ring", kinds[ring_type]))
    vertices = np.zeros(len(scan.points), fields)
    for k, name in enumerate(("x", "y", "z", "intensity")):
        vertices[name] = scan.points[:, k]
    if ring_type:
        vertices["ring"] = scan.laser
    header = (f"ply\nformat {encoding} 1.0\nelement vertex {len(vertices)}\n"
              + "".join(f"property {'float' if kind == '<f4' else ring_type} {name}\n" for name, kind in fields)
              + "end_header\n").encode()
    if encoding == "ascii":
        return header + "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in vertices.tolist()).encode()
    return header + vertices.tobytes()


@pytest.mark.parametrize("encoding, keep", [("binary_little_endian", 0.5), ("binary_little_endian", 0.999),
                                            ("ascii", 0.5)])
def test_a_truncated_ply_is_refused(tmp_path, scan, encoding, keep):
    # open3d only warned "Read PLY failed" and gave back every point, the missing ones as zeros or garbage.
    data = ply_bytes(scan, encoding=encoding)
    path = tmp_path / "cut.ply"
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError, match=r"cut.ply: the file is truncated: its header describes 12494 vertex"):
        read_points(path)


@pytest.mark.parametrize("ring_type", ["ushort", "uint16"])
def test_a_ply_ushort_ring_is_read(tmp_path, scan, ring_type):
    # open3d skips "ushort" (plyfile's name of uint16) with only a warning: the ring column was lost.
    path = tmp_path / "ring.ply"
    path.write_bytes(ply_bytes(scan, ring_type))
    cloud = read_points(path)
    assert np.array_equal(cloud.points, scan.points) and np.array_equal(cloud.ring, scan.laser)


@pytest.mark.parametrize("ring_type", ["short", "uint"])
def test_a_ply_ring_in_a_type_open3d_skips_is_refused(tmp_path, scan, ring_type):
    path = tmp_path / "ring.ply"
    path.write_bytes(ply_bytes(scan, ring_type))
    with pytest.raises(InputError, match=rf"ring.ply: property ring is {ring_type}, a type open3d does not read"):
        read_points(path)


# ------------------------------------------------------------------ ring columns
HDL32_STEPS = 1084


def hdl32e_spec(min_range: float = 0.3) -> SensorSpec:
    return SensorSpec.uniform(32, fov_up=math.radians(10.67), fov_down=math.radians(-30.67),
                              azimuth_steps=HDL32_STEPS, min_range=min_range)


def ego_street(seed: int, roof_z: float, half_width: float = 0.95, length: float = 4.6, centre_x: float = 0.0):
    """A street with the ego car under the sensor (its roof ``roof_z`` m below it), ground 1.84 m below."""
    import dataclasses

    street = Scene.random(seed, ground_z=-1.84)
    ego = [centre_x, 0.0, roof_z - 0.5, length, 2 * half_width, 1.0, 0.0]
    return dataclasses.replace(street, structures=np.vstack([street.structures, ego]),
                               structure_albedo=np.r_[street.structure_albedo, 0.3])


def converted_rows(tmp_path, files, columns="x,y,z,intensity,ring", **config):
    from rangekit.convert import ConvertConfig, convert
    from rangekit.shards import ShardDataset

    cfg = ConvertConfig("points", [str(p) for p in files], input_options={"columns": columns}, **config)
    result = convert(cfg, tmp_path / "out")
    dataset = ShardDataset(tmp_path / "out")
    rows = []
    for k in range(len(files)):
        sample = dataset.sample(k)
        index = sample["point_index"]
        found = np.full(np.fromfile(files[k], "<f4").size // 5, -1)
        found[index[index >= 0]] = np.nonzero(index >= 0)[0]
        found[sample["layers/point_index"]] = sample["layers/row"]
        rows.append(found)
    return result, rows


def test_a_ring_wholly_on_the_ego_roof_keeps_its_row(tmp_path):
    # The lowest laser (-30.67 deg) meets the roof 0.45 m below at 0.76 m in every direction: none of its
    # returns lies 1 m from the spin axis, where the ring fit's ego filter starts.
    spec = hdl32e_spec()
    scans = [simulate(spec, ego_street(seed, -0.45, centre_x=-1.0), seed=seed) for seed in (2, 3)]
    d = np.hypot(scans[0].points[:, 0], scans[0].points[:, 1])
    assert (d[scans[0].laser == 31] < 1.0).all() and np.median(d[scans[0].laser == 30]) < 1.0
    files = []
    for k, scan in enumerate(scans):
        files.append(tmp_path / f"sweep{k}.pcd.bin")
        np.column_stack([scan.points, 31 - scan.laser]).astype("<f4").tofile(files[-1])
    result, rows = converted_rows(tmp_path, files, num_lasers=32)
    assert result.manifest.sensor["rings"] == list(range(31, -1, -1))
    for scan, found in zip(scans, rows):
        assert np.array_equal(found, scan.laser)
    error = np.degrees(np.abs(np.asarray(result.manifest.sensor["intrinsics"]["inclination"]) - spec.inclination))
    # The roof ring's line rests on one distance, 0.76 m: its slope comes from its block's height.
    assert error[:31].max() < 0.01 and error[31] < 0.2
    assert "block-height" in result.manifest.sensor["intrinsics"]["diagnostics"]["per_laser"]["flags"][31]


@pytest.fixture(scope="module")
def street_scans():
    spec = hdl32e_spec()
    return [simulate(spec, Scene.random(seed, ground_z=-1.84), seed=seed) for seed in (3, 4, 5)]


def write_ring_bins(folder, scans, keep) -> list:
    """Each scan as nuScenes' x, y, z, intensity, ring (ring bottom-up), only the points ``keep(k, ring)``."""
    folder.mkdir(exist_ok=True)
    files = []
    for k, scan in enumerate(scans):
        ring = 31 - scan.laser
        files.append(folder / f"sweep{k}.pcd.bin")
        np.column_stack([scan.points, ring])[keep(k, ring)].astype("<f4").tofile(files[-1])
    return files


def test_a_ring_numbering_with_gaps_gives_one_row_per_present_ring(tmp_path, street_scans):
    from rangekit.errors import EstimationError

    files = write_ring_bins(tmp_path / "in", street_scans, lambda k, ring: ~np.isin(ring, [5, 6]))
    result, rows = converted_rows(tmp_path, files)
    present = [r for r in range(31, -1, -1) if r not in (5, 6)]
    assert result.manifest.sensor["rings"] == present
    for scan, found in zip(street_scans, rows):
        ring = (31 - scan.laser)[~np.isin(31 - scan.laser, [5, 6])]
        assert np.array_equal(found, np.searchsorted(-np.asarray(present), -ring))
    with pytest.raises(EstimationError, match=r"holds 30 distinct rings \(0, 1, 2, 3, 4, 7, 8.*not the 32 lasers"):
        converted_rows(tmp_path / "again", files, num_lasers=32)


def test_a_ring_seen_in_one_estimation_frame_only_has_its_row_in_all(tmp_path, street_scans):
    files = write_ring_bins(tmp_path / "in", street_scans, lambda k, ring: (ring != 9) | (k == 1))
    result, rows = converted_rows(tmp_path, files)
    assert result.manifest.sensor["rings"] == list(range(31, -1, -1))
    for k, (scan, found) in enumerate(zip(street_scans, rows)):
        assert np.array_equal(found, scan.laser[(31 - scan.laser != 9) | (k == 1)])


def test_a_ring_first_seen_after_the_estimation_frames_names_the_frame(tmp_path, street_scans):
    files = write_ring_bins(tmp_path / "in", street_scans, lambda k, ring: (ring != 9) | (k == 2))
    with pytest.raises(InputError, match=r"sweep2.pcd.bin.*points carry ring 9, which the laser model's frames did "
                                         r"not hold \(it has 31 rings\)"):
        converted_rows(tmp_path, files, intrinsics_frames=2)


def test_a_sparse_ring_of_30_points_a_frame_keeps_its_rows(tmp_path, street_scans):
    rng = np.random.default_rng(0)

    def keep(k, ring):
        mask = ring != 12
        mask[rng.choice(np.flatnonzero(ring == 12), 30, replace=False)] = True
        return mask

    files = write_ring_bins(tmp_path / "in", street_scans, keep)
    result, rows = converted_rows(tmp_path, files, num_lasers=32)
    for file, found in zip(files, rows):
        ring = np.fromfile(file, "<f4").reshape(-1, 5)[:, 4]
        assert np.array_equal(found, 31 - ring)


# ------------------------------------------------------------------ labels
GOOD_BOX = {"class": "Car", "center": [10.0, 2.0, -1.0], "size": [4.0, 2.0, 1.5], "heading": 0.1}


def labelled_frames(tmp_path, scan, label_text: str):
    from rangekit.datasets.point_frames import FileFrames

    (tmp_path / "points").mkdir()
    (tmp_path / "labels").mkdir()
    scan.points.astype("<f4").tofile(tmp_path / "points" / "000000.bin")
    (tmp_path / "labels" / "000000.json").write_text(label_text)
    return FileFrames([tmp_path / "points"], labels=tmp_path / "labels")


@pytest.mark.parametrize("text, problem", [
    ('{"boxes": [{"class": "Car", "center": [1' + "0" * 400 + ', 0, 0], "size": [4, 2, 1.5], "heading": 0}]}',
     r"\[box 0\]: center must be 3 finite numbers"),
    ('{"boxes": [{"class": "Car", "center": [1, 0, 0], "size": [4, 2, 1.5], "heading": 1' + "0" * 400 + '}]}',
     r"\[box 0\]: heading must be 1 finite number"),
    ('{"boxes": ' + "[" * 100_000 + "]" * 100_000 + "}", r"invalid JSON: nested too deeply"),
    (json.dumps({"boxes": [dict(GOOD_BOX, center=[1e300, 0.0, 0.0])]}), r"\[box 0\]: center must lie within"),
    (json.dumps({"boxes": [dict(GOOD_BOX, size=[4.0, 1e39, 1.5])]}), r"\[box 0\]: size must lie within"),
    (json.dumps({"boxes": [dict(GOOD_BOX, heading=1e300)]}), r"\[box 0\]: heading must lie within"),
])
def test_label_numbers_no_box_has_are_named(tmp_path, scan, text, problem):
    # A huge integer raised OverflowError, deep nesting RecursionError, and a float64 past float32's range
    # became an inf in the shard's boxes tensor.
    frames = labelled_frames(tmp_path, scan, text)
    with pytest.raises(InputError, match=r"000000.json.*" + problem):
        frames.read(0)


def test_no_return_points_at_the_origin_stay_out_of_a_roof_ring_s_fit(tmp_path):
    # Ouster-style "no return" points (0, 0, 0) carry their ring too; the roof ring is fitted from its real returns.
    spec = hdl32e_spec()
    scans = [simulate(spec, ego_street(seed, -0.45, centre_x=-1.0), seed=seed) for seed in (2, 3)]
    files = []
    for k, scan in enumerate(scans):
        columns = np.column_stack([scan.points, 31 - scan.laser])
        origin = np.zeros((300, 5))
        origin[:, 4] = 0  # the lowest laser, bottom-up ring 0
        files.append(tmp_path / f"sweep{k}.pcd.bin")
        np.vstack([columns, origin]).astype("<f4").tofile(files[-1])
    result, rows = converted_rows(tmp_path, files, num_lasers=32)
    error = np.degrees(np.abs(np.asarray(result.manifest.sensor["intrinsics"]["inclination"]) - spec.inclination))
    assert error[:31].max() < 0.01 and error[31] < 0.2
    for scan, found in zip(scans, rows):
        assert np.array_equal(found[: len(scan.points)], scan.laser)


def test_a_laser_that_sees_only_sky_does_not_fail_its_frame(tmp_path, street_scans):
    # Ouster drivers publish every shot; one without a return is (0, 0, 0). A top laser that sees only sky in
    # the frames the laser model is fitted from has no line, and its no-return points need no row.
    from rangekit.shards import ShardDataset

    scan = street_scans[0]
    columns = np.column_stack([scan.points, scan.laser]).astype("<f4")
    columns[scan.laser == 0, :3] = 0
    path = tmp_path / "sweep.bin"
    columns.tofile(path)
    result, rows = converted_rows(tmp_path, [path])
    assert result.manifest.sensor["rings"] == list(range(1, 32))
    returned = scan.laser != 0
    assert np.array_equal(rows[0][returned], scan.laser[returned] - 1)
    stats = ShardDataset(tmp_path / "out").sample(0).meta["stats"]
    assert stats["zero_range"] == int((~returned).sum())


def test_a_label_path_that_is_a_folder_names_it(tmp_path, scan):
    # IsADirectoryError came through.
    frames = labelled_frames(tmp_path, scan, "{}")
    (tmp_path / "labels" / "000000.json").unlink()
    (tmp_path / "labels" / "000000.json").mkdir()
    with pytest.raises(InputError, match=r"000000.json: cannot read the label file: Is a directory"):
        frames.read(0)


# ------------------------------------------------------------------ determinism and resumes
KITTI_CALIB = """P0: 7.215377e+02 0.0 6.095593e+02 0.0 0.0 7.215377e+02 1.728540e+02 0.0 0.0 0.0 1.0 0.0
P1: 7.215377e+02 0.0 6.095593e+02 -3.875744e+02 0.0 7.215377e+02 1.728540e+02 0.0 0.0 0.0 1.0 0.0
P2: 7.215377e+02 0.0 6.095593e+02 4.485728e+01 0.0 7.215377e+02 1.728540e+02 2.163791e-01 0.0 0.0 1.0 2.745884e-03
P3: 7.215377e+02 0.0 6.095593e+02 -3.395242e+02 0.0 7.215377e+02 1.728540e+02 2.199936e+00 0.0 0.0 1.0 2.729905e-03
R0_rect: 1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0
Tr_velo_to_cam: 0.0 -1.0 0.0 0.0 0.0 0.0 -1.0 0.0 1.0 0.0 0.0 {dx}
Tr_imu_to_velo: 1.0 0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0 0.0
"""
KITTI_CAR = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 16.70 -1.59\n"


def test_kitti_labels_with_a_calibration_convert_deterministically_and_a_changed_calibration_redoes_them(tmp_path):
    import hashlib

    from rangekit.convert import ConvertConfig, convert
    from rangekit.shards import ShardDataset

    spec = SensorSpec.uniform(16, fov_up=math.radians(15.0), fov_down=math.radians(-15.0), azimuth_steps=900)
    (tmp_path / "points").mkdir()
    (tmp_path / "labels").mkdir()
    for k in range(2):
        simulate(spec, Scene.random(k), seed=k).points.astype("<f4").tofile(tmp_path / "points" / f"{k:06d}.bin")
        (tmp_path / "labels" / f"{k:06d}.txt").write_text(KITTI_CAR)
    calib = tmp_path / "calib.txt"
    calib.write_text(KITTI_CALIB.format(dx="0.0"))
    options = {"labels": str(tmp_path / "labels"), "calib": str(calib)}

    def run(out):
        result = convert(ConvertConfig("points", [str(tmp_path / "points")], input_options=options, frames_per_shard=1),
                         tmp_path / out)
        shards = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (tmp_path / out).glob("shard-*")}
        return result, shards

    first, first_shards = run("a")
    second, second_shards = run("b")
    assert first_shards == second_shards and len(first_shards) == 2
    # Velodyne x = camera z: the car 16.70 m ahead of the camera, its bottom-centre 1.71 m below it.
    boxes = ShardDataset(tmp_path / "a").sample(0)["boxes"]
    assert np.allclose(boxes[0, :3], [16.70, 0.65, -1.71 + 1.65 / 2], atol=1e-5)
    calib.write_text(KITTI_CALIB.format(dx="-0.5"))
    resumed, resumed_shards = run("a")
    assert (resumed.written, resumed.reused) == (2, 0)
    moved = ShardDataset(tmp_path / "a").sample(0)["boxes"]
    assert np.allclose(moved[0, :3], [16.70 + 0.5, 0.65, -1.71 + 1.65 / 2], atol=1e-5)


def test_cli_errors_on_point_inputs_are_one_line_without_a_traceback(tmp_path, scan):
    (tmp_path / "points").mkdir()
    (tmp_path / "labels").mkdir()
    np.column_stack([scan.points, scan.laser]).astype("<f4").tofile(tmp_path / "points" / "000000.bin")
    (tmp_path / "labels" / "000000.json").write_text('{"boxes": ' + "[" * 100_000 + "]" * 100_000 + "}")
    (tmp_path / "pcd").mkdir()
    (tmp_path / "pcd" / "a.pcd").write_bytes(pcl_point_xyzi(scan).replace(b" intensity _", b" intensity x"))
    points = str(tmp_path / "points")
    cases = [
        (["convert", "points", points, "--columns", "x,y,z,intensity,rong", "--out", str(tmp_path / "o1")],
         "unknown column name 'rong'"),
        (["convert", "points", points, "--columns", "x,y,z,intensity,ring", "--labels", str(tmp_path / "labels"),
          "--out", str(tmp_path / "o2")], "000000.json: invalid JSON: nested too deeply"),
        (["convert", "points", points, "--columns", "x,y,z,intensity,ring", "--num-lasers", "32", "--out",
          str(tmp_path / "o3")], "the ring column holds 16 distinct rings"),
        (["inspect", "points", str(tmp_path / "pcd")], "a.pcd: the PCD names field x more than once"),
    ]
    for args, message in cases:
        run = subprocess.run([sys.executable, "-m", "rangekit.cli.main", *args], capture_output=True, text=True,
                             timeout=300)
        output = run.stdout + run.stderr
        assert run.returncode == 2 and "Traceback" not in output, output
        assert message in " ".join(output.split()), output


def test_kitti_format_labels_far_past_any_lidar_are_refused(tmp_path, scan):
    # A location of 1e300 m became an inf in the shard's boxes tensor.
    from rangekit.datasets.point_frames import FileFrames

    (tmp_path / "points").mkdir()
    (tmp_path / "labels").mkdir()
    scan.points.astype("<f4").tofile(tmp_path / "points" / "000000.bin")
    (tmp_path / "labels" / "000000.txt").write_text(KITTI_CAR + KITTI_CAR.replace("16.70", "1e300"))
    (tmp_path / "calib.txt").write_text(KITTI_CALIB.format(dx="0.0"))
    frames = FileFrames([tmp_path / "points"], labels=tmp_path / "labels", calib=tmp_path / "calib.txt")
    with pytest.raises(InputError, match=r"000000.txt \[line 2\]: object 1 has a size or location beyond 1000 m"):
        frames.read(0)
