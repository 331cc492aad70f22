"""KITTI readers against the three real frames in ../shared/data and against broken copies."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import rangekit
from rangekit import InputError, kitti, points_in_boxes


def _label_fields(root: Path, frame_id: str) -> list[list[str]]:
    text = (root / "training" / "label_2" / f"{frame_id}.txt").read_text()
    return [line.split() for line in text.splitlines() if line.strip() and not line.startswith("DontCare")]


def calib_matrices(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(P2 3x4, velodyne -> rectified camera 4x4 = R0_rect @ Tr_velo_to_cam), read from the file text here."""
    rows = dict(line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
    values = {key: np.array(text.split(), dtype=np.float64) for key, text in rows.items()}
    rect, velo_to_cam = np.eye(4), np.eye(4)
    rect[:3, :3] = values["R0_rect"].reshape(3, 3)
    velo_to_cam[:3] = values["Tr_velo_to_cam"].reshape(3, 4)
    return values["P2"].reshape(3, 4), rect @ velo_to_cam


def test_read_velodyne_shape_and_bytes(kitti_root):
    path = kitti_root / "training" / "velodyne" / "000000.bin"
    points = kitti.read_velodyne(path)
    assert points.dtype == np.float32 and points.shape == (path.stat().st_size // 16, 4)
    assert points.tobytes() == path.read_bytes()
    # An HDL-64E scan: tens of metres of range, reflectance in [0, 1].
    assert 70 < np.linalg.norm(points[:, :3], axis=1).max() < 130
    assert points[:, 3].min() >= 0 and points[:, 3].max() <= 1


def test_read_calib(kitti_root):
    calib = kitti.read_calib(kitti_root / "training" / "calib" / "000000.txt")
    assert calib.P2.shape == (3, 4) and calib.P2[0, 0] == pytest.approx(707.0493)
    assert calib.Tr_velo_to_cam.shape == (4, 4) and calib.R0_rect.shape == (4, 4)
    assert calib.Tr_imu_to_velo is not None and calib.Tr_imu_to_velo[0, 3] == pytest.approx(-0.8086759)
    # Rotations stay rotations after the 3x4 -> 4x4 lift.
    rot = calib.Tr_velo_to_cam[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-5)
    np.testing.assert_array_equal(calib.Tr_velo_to_cam[3], [0, 0, 0, 1])


def test_labels_in_velodyne_frame_project_into_their_2d_boxes(kitti_root):
    """Each box centre, taken back to the camera with the file's own matrices, is the label's location
    (bottom-face centre) raised by half the height, and projects with P2 inside its 2D box."""
    ds = kitti.KittiDataset(kitti_root)
    for frame in ds:
        p2, velo_to_rect = calib_matrices(kitti_root / "training" / "calib" / f"{frame.frame_id}.txt")
        centers = np.c_[frame.boxes.centers, np.ones(len(frame.boxes))]
        rect = (velo_to_rect @ centers.T).T[:, :3]
        fields = _label_fields(kitti_root, frame.frame_id)
        location = np.array([[float(v) for v in f[11:14]] for f in fields])
        height = np.array([float(f[8]) for f in fields])
        np.testing.assert_allclose(rect, location - np.c_[0 * height, height / 2, 0 * height], atol=1e-6)
        uvw = (p2 @ np.c_[rect, np.ones(len(rect))].T).T
        uv = uvw[:, :2] / uvw[:, 2:3]
        box2d = frame.boxes.attrs["bbox2d"]
        assert np.all(uvw[:, 2] > 0)
        assert np.all((uv[:, 0] >= box2d[:, 0]) & (uv[:, 0] <= box2d[:, 2])), frame.frame_id
        assert np.all((uv[:, 1] >= box2d[:, 1]) & (uv[:, 1] <= box2d[:, 3])), frame.frame_id


def test_label_sizes_and_heading_follow_the_file(kitti_root):
    ds = kitti.KittiDataset(kitti_root)
    turned = 0
    for frame in ds:
        fields = _label_fields(kitti_root, frame.frame_id)
        assert list(frame.boxes.class_names) == [f[0] for f in fields]
        h, w, l = (np.array([float(f[i]) for f in fields]) for i in (8, 9, 10))
        np.testing.assert_allclose(frame.boxes.sizes, np.c_[l, w, h])
        # The length axis is (cos ry, 0, -sin ry) in the rectified camera frame (y down, x right);
        # taken to the velodyne frame with the file's matrices, its yaw is the heading.
        ry = np.array([float(f[14]) for f in fields])
        _, velo_to_rect = calib_matrices(kitti_root / "training" / "calib" / f"{frame.frame_id}.txt")
        axis = np.linalg.inv(velo_to_rect)[:3, :3] @ np.stack([np.cos(ry), 0 * ry, -np.sin(ry)])
        diff = np.angle(np.exp(1j * (frame.boxes.headings - np.arctan2(axis[1], axis[0]))))
        assert np.all(np.abs(diff) < 1e-6), frame.frame_id
        # roughly -rotation_y - pi/2, up to the small rotation between the velodyne and camera frames
        rough = np.angle(np.exp(1j * (frame.boxes.headings - (-ry - np.pi / 2))))
        assert np.all(np.abs(rough) < 0.02), frame.frame_id
        turned += int((np.abs(np.sin(frame.boxes.headings)) > 0.3).sum())
    assert turned >= 1  # a heading well away from 0 and pi, where a flipped sign shows most


def test_every_labelled_object_in_frame_000001_holds_points_and_sits_on_the_ground(kitti_root):
    frame = kitti.KittiDataset(kitti_root)[1]
    owner = points_in_boxes(frame.points, frame.boxes.params)
    counts = np.bincount(owner[owner >= 0], minlength=len(frame.boxes))
    car = np.flatnonzero(frame.boxes.class_names == "Car")
    assert len(car) == 1 and np.all(counts[car] > 0)
    assert np.all(counts > 0)
    xyz = frame.points[:, :3]
    checked = 0
    for m, (cx, cy, cz, length, width, height, heading) in enumerate(frame.boxes.params):
        # Ground around the box: the narrowest ring outside its footprint with 20 points.
        radius = np.hypot(xyz[:, 0] - cx, xyz[:, 1] - cy)
        inner = np.hypot(length, width) / 2
        for extra in (1.5, 3.0):
            ring = (radius > inner) & (radius < inner + extra) & (owner != m)
            if ring.sum() >= 20:
                break
        else:
            continue  # too far for ground returns around it (the truck at 70 m)
        ground = np.percentile(xyz[ring, 2], 10)
        assert abs((cz - height / 2) - ground) < 0.15, (m, cz - height / 2, ground)
        checked += 1
    assert checked >= 2


def test_difficulty_follows_official_thresholds(kitti_root):
    ds = kitti.KittiDataset(kitti_root)
    names = {0: "easy", 1: "moderate", 2: "hard", -1: "unknown"}
    for frame_id, frame in zip(ds.frame_ids, ds):
        for fields, level in zip(_label_fields(kitti_root, frame_id), frame.boxes.difficulty):
            trunc, occ = float(fields[1]), int(fields[2])
            height = float(fields[7]) - float(fields[5])
            if height >= 40 and occ == 0 and trunc <= 0.15:
                want = "easy"
            elif height >= 25 and occ <= 1 and trunc <= 0.30:
                want = "moderate"
            elif height >= 25 and occ <= 2 and trunc <= 0.50:
                want = "hard"
            else:
                want = "unknown"
            assert names[int(level)] == want


def test_kitti_difficulty_boundaries():
    got = kitti.kitti_difficulty(
        np.array([40.0, 39.9, 25.0, 25.0, 24.9, 30.0]),
        np.array([0, 0, 1, 2, 0, 3]),
        np.array([0.15, 0.0, 0.30, 0.50, 0.0, 0.0]),
    )
    np.testing.assert_array_equal(got, [0, 1, 1, 2, -1, -1])


def test_dontcare_rows_become_ignore_regions_not_boxes(kitti_root):
    frame = kitti.KittiDataset(kitti_root)[1]
    assert "DontCare" not in set(frame.boxes.class_names)
    np.testing.assert_allclose(frame.extras["ignore_regions"][0], [503.89, 169.71, 590.61, 190.13])
    assert frame.extras["ignore_regions"].shape == (4, 4)


def test_dataset_without_labels_reads_points_only(kitti_root, tmp_path):
    split = tmp_path / "testing" / "velodyne"
    split.mkdir(parents=True)
    shutil.copy(kitti_root / "training" / "velodyne" / "000002.bin", split / "000007.bin")
    ds = kitti.KittiDataset(tmp_path, split="testing")
    frame = ds[0]
    assert len(ds) == 1 and frame.frame_id == "000007" and len(frame.boxes) == 0 and frame.calib is None
    assert frame.points.shape[1] == 4


def test_ply_and_pcd_read_through_open3d(kitti_root, tmp_path):
    try:
        import open3d as o3d
    except (ImportError, OSError) as exc:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"open3d cannot load here ({exc}); on Debian: apt-get install libusb-1.0-0")

    points = kitti.read_velodyne(kitti_root / "training" / "velodyne" / "000000.bin")[:5000]
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points[:, :3]))
    cloud.point["intensity"] = o3d.core.Tensor(points[:, 3:4])
    for suffix in (".ply", ".pcd"):
        path = tmp_path / f"scan{suffix}"
        o3d.t.io.write_point_cloud(str(path), cloud)
        back = kitti.read_velodyne(path)
        np.testing.assert_array_equal(back, points)


# ---- bad input -------------------------------------------------------------------------


def test_truncated_bin_names_the_file(kitti_root, tmp_path):
    bad = tmp_path / "000000.bin"
    bad.write_bytes((kitti_root / "training" / "velodyne" / "000000.bin").read_bytes()[:-6])
    with pytest.raises(InputError, match=r"000000\.bin.*not a multiple of 16") as err:
        kitti.read_velodyne(bad)
    assert err.value.path == str(bad)


def test_nonfinite_points_are_counted_or_dropped(kitti_root, tmp_path):
    points = kitti.read_velodyne(kitti_root / "training" / "velodyne" / "000000.bin")
    points[[3, 10, 11], 0] = np.nan
    points[20, 2] = np.inf
    bad = tmp_path / "nan.bin"
    points.tofile(bad)
    with pytest.raises(InputError, match=r"4 of \d+ points have non-finite values \(first at point 3\)"):
        kitti.read_velodyne(bad)
    kept = kitti.read_velodyne(bad, drop_nonfinite=True)
    assert len(kept) == len(points) - 4 and np.isfinite(kept).all()


def test_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        kitti.read_velodyne(tmp_path / "nope.bin")
    (tmp_path / "scan.xyz").write_text("1 2 3\n")
    with pytest.raises(InputError, match="unsupported point-cloud extension"):
        kitti.read_velodyne(tmp_path / "scan.xyz")


@pytest.fixture()
def calib(kitti_root):
    return kitti.read_calib(kitti_root / "training" / "calib" / "000000.txt")


def test_label_with_wrong_field_count_names_the_line(tmp_path, calib):
    path = tmp_path / "label.txt"
    path.write_text(
        "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57\n"
        "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39\n"
    )
    with pytest.raises(InputError, match=r"label\.txt \[line 2\]: 13 fields, expected 15"):
        kitti.read_labels(path, calib)


def test_label_with_unknown_class(tmp_path, calib):
    path = tmp_path / "label.txt"
    path.write_text("Spaceship 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57\n")
    with pytest.raises(InputError, match=r"\[line 1\]: unknown class 'Spaceship'"):
        kitti.read_labels(path, calib)


def test_label_with_non_positive_size(tmp_path, calib):
    path = tmp_path / "label.txt"
    path.write_text("Car 0.00 0 1.85 387.63 181.54 423.81 203.12 0.0 1.87 3.69 -16.53 2.39 58.49 1.57\n")
    with pytest.raises(InputError, match="non-positive dimension"):
        kitti.read_labels(path, calib)


@pytest.mark.parametrize("field, value", [(10, "1e300"), (12, "-2000"), (9, "1e39")])
def test_label_far_past_any_lidar_names_the_line(tmp_path, calib, field, value):
    # Finite in float64, but inf (1e300, 1e39) or meaningless (2 km) once a shard stores float32 boxes.
    fields = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57".split()
    fields[field] = value
    path = tmp_path / "label.txt"
    path.write_text("Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57\n" + " ".join(fields) + "\n")
    with pytest.raises(InputError, match=r"\[line 2\]: object 1 has a size or location beyond 1000 m"):
        kitti.read_labels(path, calib)


def test_calib_missing_a_matrix(kitti_root, tmp_path):
    text = (kitti_root / "training" / "calib" / "000000.txt").read_text()
    path = tmp_path / "calib.txt"
    path.write_text("\n".join(line for line in text.splitlines() if not line.startswith("Tr_velo_to_cam")))
    with pytest.raises(InputError, match=r"calib\.txt: missing matrix Tr_velo_to_cam"):
        kitti.read_calib(path)
    path.write_text(text.replace("R0_rect: 9.999128000000e-01", "R0_rect:"))
    with pytest.raises(InputError, match="R0_rect has 8 numbers, expected 9"):
        kitti.read_calib(path)


def test_not_a_kitti_folder(tmp_path):
    with pytest.raises(InputError, match="not a KITTI object root"):
        kitti.KittiDataset(tmp_path)
    (tmp_path / "training" / "velodyne").mkdir(parents=True)
    with pytest.raises(InputError, match="holds no .bin scans"):
        kitti.KittiDataset(tmp_path)
    with pytest.raises(InputError, match="no such folder"):
        kitti.KittiDataset(tmp_path / "missing")


def test_errors_share_one_family():
    assert issubclass(rangekit.InputError, rangekit.RangekitError)
    assert issubclass(rangekit.EstimationError, rangekit.RangekitError)
    assert issubclass(rangekit.ConfigError, rangekit.RangekitError)
