"""KITTI and raw-point input hardening: each broken copy of a real file gets an InputError naming it.

The broken inputs are made from the real frames in ../shared/data (and from
simulator scans for the 5-column layout); the valid frames must keep reading
exactly as before.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import rangekit
from rangekit import EstimationError, InputError, LaserIntrinsics, kitti
from rangekit.convert import ConvertConfig, convert
from rangekit.synth import Scene, SensorSpec, simulate

from conftest import FIXTURES, REPO

INTRINSICS = FIXTURES / "kitti" / "intrinsics_true.json"


@pytest.fixture()
def copy(kitti_root, tmp_path) -> Path:
    """A writable copy of the real three-frame KITTI root."""
    root = tmp_path / "kitti"
    shutil.copytree(kitti_root, root)
    return root


def _velodyne(root: Path, frame_id: str) -> Path:
    return root / "training" / "velodyne" / f"{frame_id}.bin"


def _calib(root: Path, frame_id: str) -> Path:
    return root / "training" / "calib" / f"{frame_id}.txt"


def _label(root: Path, frame_id: str) -> Path:
    return root / "training" / "label_2" / f"{frame_id}.txt"


def _replace_line(path: Path, key: str, new_line: str) -> int:
    """Replace the line starting with ``key`` by ``new_line``; returns its 1-based number."""
    lines = path.read_text().splitlines()
    index = next(i for i, line in enumerate(lines) if line.startswith(key))
    lines[index] = new_line
    path.write_text("\n".join(lines) + "\n")
    return index + 1


@pytest.fixture(scope="module")
def real_intrinsics(kitti_root, tmp_path_factory) -> str:
    """The real KITTI scanner's intrinsics, estimated once from frame 000000 (the quality gates need its own model)."""
    path = tmp_path_factory.mktemp("intrinsics") / "kitti.json"
    rangekit.estimate_intrinsics(kitti.read_velodyne(kitti_root / "training" / "velodyne" / "000000.bin")).to_json(path)
    return str(path)


@pytest.fixture()
def convert_copy(real_intrinsics):
    """``convert_copy(root, out, skip_bad=False, intrinsics=the real scanner's)``: a conversion of a KITTI copy."""

    def run(root: Path, out: Path, skip_bad: bool = False, intrinsics: str = real_intrinsics):
        return convert(ConvertConfig("kitti", [str(root)], intrinsics=intrinsics, skip_bad=skip_bad), out)

    return run


# ---- valid data reads as before ---------------------------------------------------------


def test_valid_scans_read_byte_for_byte(kitti_root):
    scans = sorted((kitti_root / "training" / "velodyne").glob("*.bin"))
    scans += sorted((FIXTURES / "kitti" / "training" / "velodyne").glob("*.bin"))
    for path in scans:
        assert kitti.read_velodyne(path).tobytes() == path.read_bytes(), path


def test_valid_scans_whose_float_count_divides_by_5_are_not_taken_for_5_columns(kitti_root, tmp_path):
    """Real scans cut to a point count that is a multiple of 5 (and 4): still read as KITTI's 4 columns."""
    for path in sorted((kitti_root / "training" / "velodyne").glob("*.bin")):
        points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
        for keep in (len(points) // 5 * 5, len(points) // 20 * 20 - 20):
            cut = tmp_path / f"{path.stem}-{keep}.bin"
            points[:keep].tofile(cut)
            np.testing.assert_array_equal(kitti.read_velodyne(cut), points[:keep])


# ---- label and calibration text ---------------------------------------------------------


def test_non_utf8_label_names_file_and_line(copy):
    path = _label(copy, "000001")
    lines = path.read_bytes().split(b"\n")
    lines[2] = lines[2].replace(b"Car", b"C\xe4r", 1) if b"Car" in lines[2] else b"\xff" + lines[2]
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(InputError, match=r"000001\.txt \[line 3\]: not UTF-8 text: byte 0x") as err:
        kitti.KittiDataset(copy)[1]
    assert err.value.path == str(path)


def test_non_utf8_calib_names_file_and_line(copy):
    path = _calib(copy, "000000")
    path.write_bytes(b"\xff\xfe" + path.read_bytes())
    with pytest.raises(InputError, match=r"\[line 1\]: not UTF-8 text: byte 0xff at offset 0") as err:
        kitti.read_calib(path)
    assert err.value.path == str(path)


def test_singular_r0_rect_names_file_and_line(copy):
    path = _calib(copy, "000000")
    line = _replace_line(path, "R0_rect", "R0_rect: 1 0 0 0 1 0 0 0 0")
    with pytest.raises(InputError, match=rf"000000\.txt \[line {line}\]: R0_rect is not a rotation") as err:
        kitti.KittiDataset(copy)[0]
    assert err.value.path == str(path)


def test_non_rotation_velo_to_cam_names_its_line(copy):
    path = _calib(copy, "000000")
    line = _replace_line(path, "Tr_velo_to_cam", "Tr_velo_to_cam: 2 0 0 0 0 2 0 0 0 0 2 0")
    with pytest.raises(InputError, match=rf"\[line {line}\]: Tr_velo_to_cam is not a rotation"):
        kitti.read_calib(path)


def test_duplicate_r0_rect_names_both_lines(copy):
    path = _calib(copy, "000000")
    text = path.read_text()
    first = next(i for i, line in enumerate(text.splitlines(), start=1) if line.startswith("R0_rect"))
    path.write_text(text.rstrip("\n") + "\nR0_rect: 1 0 0 0 1 0 0 0 1\n")
    last = len(path.read_text().splitlines())
    with pytest.raises(InputError, match=rf"\[line {last}\]: R0_rect appears twice \(first at line {first}\)"):
        kitti.read_calib(path)


def test_nan_in_a_label_names_the_label_file_and_line(copy, tmp_path, convert_copy):
    path = _label(copy, "000001")
    lines = path.read_text().splitlines()
    fields = lines[0].split()
    fields[11] = "nan"  # location x
    lines[0] = " ".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"000001\.txt \[line 1\]: \w+ row has a non-finite value 'nan'") as err:
        convert_copy(copy, tmp_path / "out")
    assert err.value.path == str(path)


def test_inf_in_a_calib_names_the_calib_file_and_line(copy, tmp_path, convert_copy):
    path = _calib(copy, "000001")
    values = next(line for line in path.read_text().splitlines() if line.startswith("Tr_velo_to_cam")).split()[1:]
    values[3] = "inf"
    line = _replace_line(path, "Tr_velo_to_cam", "Tr_velo_to_cam: " + " ".join(values))
    with pytest.raises(InputError, match=rf"\[line {line}\]: Tr_velo_to_cam has a non-finite value 'inf'") as err:
        convert_copy(copy, tmp_path / "out")
    assert err.value.path == str(path)


def test_empty_label_dir_without_calib_reads_frames_without_boxes(copy):
    shutil.rmtree(copy / "training" / "calib")
    shutil.rmtree(copy / "training" / "label_2")
    (copy / "training" / "label_2").mkdir()
    ds = kitti.KittiDataset(copy)
    frame = ds[0]
    assert not ds.has_labels and len(frame.boxes) == 0 and frame.calib is None
    assert frame.points.tobytes() == _velodyne(copy, "000000").read_bytes()


def test_missing_label_of_a_labelled_split_names_the_label_file(copy):
    _label(copy, "000002").unlink()
    shutil.rmtree(copy / "training" / "calib")
    with pytest.raises(InputError, match="file not found") as err:
        kitti.KittiDataset(copy)[2]
    assert err.value.path == str(_label(copy, "000002"))


def test_skip_bad_skips_frames_with_bad_label_or_calib_text(copy, tmp_path, convert_copy):
    label = _label(copy, "000001")
    label.write_bytes(label.read_bytes() + b"\xff\n")
    calib = _calib(copy, "000002")
    _replace_line(calib, "R0_rect", "R0_rect: 0 0 0 0 0 0 0 0 0")
    with pytest.raises(InputError) as err:
        convert_copy(copy, tmp_path / "fail")
    assert err.value.path == str(label)
    m = convert_copy(copy, tmp_path / "out", skip_bad=True).manifest
    assert [f.frame_id for f in m.frames] == ["000000"]
    assert [s.frame_id for s in m.skipped] == ["000001", "000002"]
    assert "not UTF-8" in m.skipped[0].reason and "R0_rect is not a rotation" in m.skipped[1].reason


# ---- velodyne payloads ------------------------------------------------------------------


@pytest.mark.parametrize("scale", [1e28, 3e36])
def test_huge_point_values_name_the_file(copy, scale):
    path = _velodyne(copy, "000000")
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    points[:, :3] *= np.float32(scale)  # up to 1e30 and 3e38 m
    points.tofile(path)
    with pytest.raises(InputError, match=r"000000\.bin: 100% of the \d+ points hold values no scan in metres has"):
        kitti.read_velodyne(path)


def test_float64_payload_is_named_as_such(copy):
    path = _velodyne(copy, "000000")
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    points.astype("<f8").tofile(path)
    with pytest.raises(InputError, match=r"not KITTI's float32 .*read as float64 x, y, z, reflectance") as err:
        kitti.read_velodyne(path)
    assert err.value.path == str(path)


def test_text_file_renamed_bin_is_refused_not_converted(copy, tmp_path, convert_copy):
    """A label file's text (a multiple of 16 bytes) as 000003.bin beside the real scans."""
    text = b"".join(_label(copy, f).read_bytes() for f in ("000000", "000001", "000002")) * 40
    garbage = _velodyne(copy, "000003")
    garbage.write_bytes(text[: len(text) // 16 * 16])
    for folder in ("label_2", "calib"):
        shutil.copy(copy / "training" / folder / "000000.txt", copy / "training" / folder / "000003.txt")
    with pytest.raises(InputError, match=r"000003\.bin: \d+% of the \d+ points .*not KITTI's float32"):
        kitti.read_velodyne(garbage)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # was: overflow in sensor.py, 87 layers deep
        with pytest.raises(InputError) as err:
            convert_copy(copy, tmp_path / "given")
        assert err.value.path == str(garbage) and err.value.record == "000003"
        with pytest.raises(InputError) as err:
            convert_copy(copy, tmp_path / "auto", intrinsics="auto")
        assert err.value.path == str(garbage)


def test_estimate_intrinsics_refuses_a_garbage_cloud_beside_a_real_one(kitti_root):
    real = kitti.read_velodyne(_velodyne(kitti_root, "000000"))
    text = _label(kitti_root, "000001").read_bytes() * 20
    garbage = np.frombuffer(text[: len(text) // 16 * 16], dtype="<f4").reshape(-1, 4)
    with pytest.raises(InputError, match=r"cloud 1 of 2: \d+% of the \d+ points hold values no scan in metres has"):
        rangekit.estimate_intrinsics([real, garbage])


def test_a_cloud_too_small_to_vote_is_left_out_not_an_index_error(kitti_root):
    real = kitti.read_velodyne(_velodyne(kitti_root, "000000"))
    alone = rangekit.estimate_intrinsics(real)
    both = rangekit.estimate_intrinsics([real, real[:500]])
    np.testing.assert_array_equal(both.inclination, alone.inclination)
    np.testing.assert_array_equal(both.height, alone.height)
    assert both.azimuth_steps == alone.azimuth_steps
    assert any("cloud 1 of 2: fewer than the 1000 points" in w for w in both.diagnostics["warnings"])
    with pytest.raises(EstimationError):
        rangekit.estimate_intrinsics([real[:500], real[:400]])


@pytest.mark.parametrize("size", [0, 16, 16 * 999])
def test_empty_or_tiny_scan_names_the_file(copy, tmp_path, size, convert_copy):
    path = _velodyne(copy, "000000")
    path.write_bytes(path.read_bytes()[:size])
    count = size // 16
    with pytest.raises(InputError, match=rf"000000\.bin: the scan holds {count} points?; a scan needs at least 1000"):
        kitti.read_velodyne(path)
    with pytest.raises(InputError) as err:  # never a frame with no points that still carries its boxes
        convert_copy(copy, tmp_path / "out")
    assert err.value.path == str(path)


def _five_column_scan() -> np.ndarray:
    """A simulated HDL-64E scan as nuScenes stores one: x, y, z, intensity (0..255), ring (float32)."""
    scan = simulate(SensorSpec.hdl64e(azimuth_steps=500), Scene.random(3), 3)
    n = len(scan.points) // 4 * 4  # 5 n floats: a multiple of 4, so the size is a multiple of 16
    return np.column_stack(
        [scan.points[:n, :3], np.round(scan.points[:n, 3] * 255), scan.laser[:n]]
    ).astype("<f4")


def test_five_column_layout_is_named(tmp_path):
    points = _five_column_scan()
    path = tmp_path / "nuscenes.bin"
    points.tofile(path)
    assert path.stat().st_size % 16 == 0
    with pytest.raises(InputError, match=r"nuscenes\.bin: looks like a 5-column \(x, y, z, intensity, ring\)") as err:
        kitti.read_velodyne(path)
    assert err.value.path == str(path)
    fixed = tmp_path / "fixed.bin"
    np.fromfile(path, "<f4").reshape(-1, 5)[:, :4].tofile(fixed)  # the advice the message gives
    np.testing.assert_array_equal(kitti.read_velodyne(fixed), points[:, :4])


def test_one_far_point_is_counted_and_refused_or_dropped(copy):
    path = _velodyne(copy, "000000")
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    points[7, :3] = 1e30
    points.tofile(path)
    with pytest.raises(InputError, match=r"1 of \d+ points lie beyond 1000 m.*first at point 7: 1e\+30") as err:
        kitti.read_velodyne(path)
    assert "--drop-nonfinite" in str(err.value) and err.value.path == str(path)
    kept = kitti.read_velodyne(path, drop_nonfinite=True)
    np.testing.assert_array_equal(kept, np.delete(points, 7, axis=0))
    assert len(kitti.KittiDataset(copy, drop_nonfinite=True)[0].points) == len(points) - 1


def test_estimator_leaves_out_far_points_and_counts_them(kitti_root):
    real = kitti.read_velodyne(_velodyne(kitti_root, "000000"))
    cloud = real.copy()
    cloud[7, :3] = 1e30  # was: "the points lie in one plane (thickness 1.5e22 mm ...)"
    cloud[9, :3] = (3e38, -3e38, 2e3)
    got = rangekit.estimate_intrinsics(cloud)
    want = rangekit.estimate_intrinsics(np.delete(real, [7, 9], axis=0))
    np.testing.assert_array_equal(got.inclination, want.inclination)
    np.testing.assert_array_equal(got.height, want.height)
    assert got.diagnostics["points_beyond_max_range"] == 2
    assert "2 points lie beyond 1000 m (farther than a LiDAR measures): left out" in got.diagnostics["warnings"]
    assert "points_beyond_max_range" not in want.diagnostics


def test_assigning_far_points_warns_of_no_overflow():
    intr = LaserIntrinsics.from_json(INTRINSICS)
    points = kitti.read_velodyne(FIXTURES / "kitti" / "training" / "velodyne" / "000000.bin")
    far = points.copy()
    far[[5, 6], :3] = [[1e30, 1e30, 1e30], [3e38, -3e38, 1.0]]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        row, col = intr.assign(far)
    want_row, want_col = intr.assign(points)
    keep = np.ones(len(points), dtype=bool)
    keep[[5, 6]] = False
    np.testing.assert_array_equal(row[keep], want_row[keep])
    np.testing.assert_array_equal(col[keep], want_col[keep])


# ---- open3d ----------------------------------------------------------------------------------


def test_import_rangekit_and_the_kitti_path_never_import_open3d(kitti_root):
    code = (
        "import sys, rangekit, rangekit.cli.main\n"
        "from rangekit.io.kitti import KittiDataset\n"
        f"frame = KittiDataset({str(kitti_root)!r})[0]\n"
        "rangekit.estimate_intrinsics(frame.points)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'open3d'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stderr


def test_pcd_without_a_loadable_open3d_names_libusb(tmp_path, monkeypatch):
    path = tmp_path / "scan.pcd"
    path.write_text("# .PCD v0.7\n")
    monkeypatch.setitem(sys.modules, "open3d", None)  # what `import open3d` meets without libusb-1.0
    with pytest.raises(InputError, match=re.escape("libusb-1.0-0")) as err:
        kitti.read_velodyne(path)
    assert isinstance(err.value, rangekit.RangekitError) and err.value.path == str(path)


# ---- fuzz: damaged text files ---------------------------------------------------------------

from hypothesis import given, settings, strategies as st  # noqa: E402

_EDITS = st.lists(st.tuples(st.floats(0, 1), st.binary(min_size=0, max_size=3), st.integers(0, 3)), min_size=1, max_size=4)


def _damaged(data: bytes, edits) -> bytes:
    """``data`` with each edit's bytes written over (or inserted at) a relative position."""
    for where, new, drop in edits:
        at = int(where * len(data))
        data = data[:at] + new + data[at + drop:]
    return data


@settings(derandomize=True, max_examples=150, deadline=None)
@given(edits=_EDITS)
def test_damaged_calib_and_label_text_raise_only_input_errors(kitti_root, tmp_path_factory, edits):
    folder = tmp_path_factory.mktemp("damaged")
    calib_path, label_path = folder / "calib.txt", folder / "label.txt"
    calib_path.write_bytes(_damaged(_calib(kitti_root, "000001").read_bytes(), edits))
    label_path.write_bytes(_damaged(_label(kitti_root, "000001").read_bytes(), edits))
    try:
        calib = kitti.read_calib(calib_path)
    except InputError as exc:
        assert exc.path == str(calib_path)
        calib = kitti.read_calib(_calib(kitti_root, "000001"))
    try:
        boxes, _ = kitti.read_labels(label_path, calib)
    except InputError as exc:
        assert exc.path == str(label_path)
    else:
        assert np.isfinite(boxes.params).all()
