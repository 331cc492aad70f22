"""KITTI object-detection readers: velodyne scans, calibration, label_2 boxes.

Boxes come out in the velodyne frame (x forward, y left, z up, metres) as
(x, y, z centre, length, width, height, heading about +z). KITTI stores the
bottom-face centre in rectified camera coordinates and a yaw ``rotation_y``
about the camera's y axis; both are carried through the frame's own
calibration, not a fixed axis swap.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..boxes import Boxes
from ..errors import InputError
from ..frame import Frame

KITTI_CLASSES: tuple[str, ...] = (
    "Car",
    "Van",
    "Truck",
    "Pedestrian",
    "Person_sitting",
    "Cyclist",
    "Tram",
    "Misc",
    "DontCare",
)

DIFFICULTY_NAMES: dict[int, str] = {0: "easy", 1: "moderate", 2: "hard", -1: "unknown"}

# Official KITTI object benchmark thresholds, easy / moderate / hard:
# minimum 2D box height (px), maximum occlusion level, maximum truncation.
_MIN_HEIGHT = (40.0, 25.0, 25.0)
_MAX_OCCLUSION = (0, 1, 2)
_MAX_TRUNCATION = (0.15, 0.30, 0.50)


def _require_file(path: Path) -> Path:
    if not path.is_file():
        raise InputError("file not found" if not path.exists() else "not a regular file", path)
    return path


def read_velodyne(path: str | Path, drop_nonfinite: bool = False) -> np.ndarray:
    """Read a scan as (N, 4) float32 (x, y, z, reflectance) in the velodyne frame.

    ``.bin`` is KITTI's raw float32 layout; ``.pcd`` and ``.ply`` are read with
    open3d (reflectance from an ``intensity`` attribute, else 0). Non-finite
    rows raise an ``InputError`` that says how many, unless ``drop_nonfinite``.
    """
    path = _require_file(Path(path))
    suffix = path.suffix.lower()
    if suffix == ".bin":
        size = path.stat().st_size
        if size % 16:
            raise InputError(
                f"size {size} bytes is not a multiple of 16 (4 float32 per point: x, y, z, reflectance); "
                "the file is truncated or not a KITTI velodyne scan",
                path,
            )
        points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    elif suffix in (".pcd", ".ply"):
        points = _read_open3d(path)
    else:
        raise InputError(f"unsupported point-cloud extension {suffix!r} (expected .bin, .pcd or .ply)", path)
    if np.isfinite(points).all():  # the common case, without a per-point pass (all(axis=1) is slow)
        return points
    bad = ~np.isfinite(points).all(axis=1)
    if not drop_nonfinite:
        raise InputError(
            f"{int(bad.sum())} of {len(points)} points have non-finite values (first at point {int(np.argmax(bad))}); "
            "pass drop_nonfinite=True to drop them",
            path,
        )
    return points[~bad]


def _read_open3d(path: Path) -> np.ndarray:
    try:
        import open3d as o3d
    except (ImportError, OSError) as exc:  # open3d's native libraries need e.g. libusb-1.0
        raise InputError(f"reading {path.suffix} needs open3d, which failed to load: {exc}", path) from None

    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point:
        raise InputError("no points could be read (empty or not a point cloud)", path)
    xyz = cloud.point["positions"].numpy().astype(np.float32)
    out = np.zeros((len(xyz), 4), dtype=np.float32)
    out[:, :3] = xyz
    for key in ("intensity", "reflectance", "intensities"):
        if key in cloud.point:
            out[:, 3] = cloud.point[key].numpy().reshape(-1).astype(np.float32)
            break
    return out


@dataclass
class KittiCalib:
    """A KITTI object calibration file, matrices as 4x4 homogeneous transforms.

    ``P`` holds the 3x4 camera projections P0..P3 that the file has;
    ``R0_rect`` rectifying rotation (4x4); ``Tr_velo_to_cam`` velodyne to
    reference camera (4x4); ``Tr_imu_to_velo`` (4x4) or None.
    """

    P: dict[str, np.ndarray]
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray | None = None

    @property
    def P2(self) -> np.ndarray:
        return self.P["P2"]

    @property
    def velo_to_rect(self) -> np.ndarray:
        """4x4 transform from the velodyne frame to rectified camera coordinates."""
        return self.R0_rect @ self.Tr_velo_to_cam

    @property
    def rect_to_velo(self) -> np.ndarray:
        return np.linalg.inv(self.velo_to_rect)


def _homogeneous(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def read_calib(path: str | Path) -> KittiCalib:
    """Read a KITTI object ``calib/*.txt`` (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo)."""
    path = _require_file(Path(path))
    values: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise InputError(f"expected 'NAME: numbers', got {line[:60]!r}", path, f"line {lineno}")
        try:
            values[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"{key.strip()} has a non-numeric value", path, f"line {lineno}") from None
    expected = {"R0_rect": 9, "Tr_velo_to_cam": 12, "P2": 12}
    for key, n in expected.items():
        if key not in values:
            raise InputError(f"missing matrix {key} (has: {', '.join(values) or 'nothing'})", path)
        if values[key].size != n:
            raise InputError(f"{key} has {values[key].size} numbers, expected {n}", path)
    for key in ("P0", "P1", "P3", "Tr_imu_to_velo"):
        if key in values and values[key].size != 12:
            raise InputError(f"{key} has {values[key].size} numbers, expected 12", path)
    projections = {k: values[k].reshape(3, 4) for k in ("P0", "P1", "P2", "P3") if k in values}
    imu = values.get("Tr_imu_to_velo")
    return KittiCalib(
        P=projections,
        R0_rect=_homogeneous(values["R0_rect"].reshape(3, 3)),
        Tr_velo_to_cam=_homogeneous(values["Tr_velo_to_cam"].reshape(3, 4)),
        Tr_imu_to_velo=None if imu is None else _homogeneous(imu.reshape(3, 4)),
    )


def kitti_difficulty(bbox_height: np.ndarray, occlusion: np.ndarray, truncation: np.ndarray) -> np.ndarray:
    """KITTI difficulty per object: 0 easy, 1 moderate, 2 hard, -1 unknown (official thresholds)."""
    out = np.full(len(bbox_height), -1, dtype=np.int8)
    for level in (2, 1, 0):  # hardest first, so the easiest level that fits wins
        fits = (
            (bbox_height >= _MIN_HEIGHT[level])
            & (occlusion <= _MAX_OCCLUSION[level])
            & (truncation <= _MAX_TRUNCATION[level])
        )
        out[fits] = level
    return out


def read_labels(label_path: str | Path, calib: KittiCalib, classes: tuple[str, ...] = KITTI_CLASSES) -> tuple[Boxes, np.ndarray]:
    """Read a ``label_2`` file as velodyne-frame boxes plus DontCare regions.

    Returns ``(boxes, ignore_regions)``: ``boxes`` holds every object but
    DontCare, with ``attrs`` truncation, occlusion, alpha, bbox2d (M, 4:
    left, top, right, bottom px) and score (NaN in ground truth);
    ``ignore_regions`` is the (K, 4) float64 2D boxes of DontCare rows.
    """
    path = _require_file(Path(label_path))
    names, rows, ignore = [], [], []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (15, 16):
            raise InputError(
                f"{len(fields)} fields, expected 15 (or 16 with a score): "
                "type truncated occluded alpha bbox(4) dimensions(3) location(3) rotation_y [score]",
                path,
                f"line {lineno}",
            )
        name = fields[0]
        if name not in classes:
            raise InputError(f"unknown class {name!r} (known: {', '.join(classes)})", path, f"line {lineno}")
        try:
            numbers = [float(v) for v in fields[1:]]
        except ValueError:
            raise InputError("non-numeric field", path, f"line {lineno}") from None
        if name == "DontCare":
            ignore.append(numbers[3:7])
            continue
        if len(numbers) == 14:
            numbers.append(np.nan)
        names.append(name)
        rows.append(numbers)
    ignore_regions = np.array(ignore, dtype=np.float64).reshape(-1, 4)
    if not rows:
        return Boxes.empty(), ignore_regions
    table = np.array(rows, dtype=np.float64)
    truncation, occlusion, alpha = table[:, 0], table[:, 1].astype(np.int64), table[:, 2]
    bbox2d = table[:, 3:7]
    height, width, length = table[:, 7], table[:, 8], table[:, 9]
    location, rotation_y, score = table[:, 10:13], table[:, 13], table[:, 14]
    bad = ~((height > 0) & (width > 0) & (length > 0))
    if bad.any():
        raise InputError(f"object {int(np.argmax(bad))} has a non-positive dimension", path)

    to_velo = calib.rect_to_velo
    # Box centre: KITTI's location is the bottom-face centre; the camera's y axis points down.
    centre_rect = location - np.stack([np.zeros_like(height), height / 2.0, np.zeros_like(height)], axis=1)
    centre = centre_rect @ to_velo[:3, :3].T + to_velo[:3, 3]
    # Heading: the box's length axis is (cos ry, 0, -sin ry) in camera coordinates.
    axis_rect = np.stack([np.cos(rotation_y), np.zeros_like(rotation_y), -np.sin(rotation_y)], axis=1)
    axis = axis_rect @ to_velo[:3, :3].T
    heading = np.arctan2(axis[:, 1], axis[:, 0])
    params = np.column_stack([centre, length, width, height, heading])
    difficulty = kitti_difficulty(bbox2d[:, 3] - bbox2d[:, 1], occlusion, truncation)
    boxes = Boxes(
        params,
        np.array(names),
        difficulty,
        {"truncation": truncation, "occlusion": occlusion, "alpha": alpha, "bbox2d": bbox2d, "score": score},
    )
    return boxes, ignore_regions


class KittiDataset:
    """A KITTI object split (``ROOT/training`` or ``ROOT/testing``) as a sequence of frames.

    ``root`` is the object root holding ``training/`` and ``testing/``, or a
    split folder itself (holding ``velodyne/``). Labels and calibration are
    read when present (a testing split has no ``label_2``). ``ds[i]`` returns
    a :class:`~rangekit.frame.Frame` with velodyne-frame points and boxes.
    """

    def __init__(self, root: str | Path, split: str = "training", drop_nonfinite: bool = False):
        root = Path(root)
        if not root.exists():
            raise InputError("no such folder; pass a KITTI object root (holding training/velodyne/*.bin)", root)
        split_dir = root if (root / "velodyne").is_dir() else root / split
        if not (split_dir / "velodyne").is_dir():
            raise InputError(
                f"not a KITTI object root: expected {split_dir / 'velodyne'} holding NNNNNN.bin scans "
                "(layout: ROOT/training/{velodyne,label_2,calib})",
                root,
            )
        self.root = split_dir
        self.split = split_dir.name
        self.drop_nonfinite = drop_nonfinite
        self.frame_ids = sorted(p.stem for p in (split_dir / "velodyne").glob("*.bin"))
        if not self.frame_ids:
            raise InputError("velodyne/ holds no .bin scans", split_dir / "velodyne")
        self.has_labels = (split_dir / "label_2").is_dir()

    def __len__(self) -> int:
        return len(self.frame_ids)

    def velodyne_path(self, index: int) -> Path:
        return self.root / "velodyne" / f"{self.frame_ids[index]}.bin"

    def __getitem__(self, index: int) -> Frame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        frame_id = self.frame_ids[index]
        points = read_velodyne(self.velodyne_path(index), drop_nonfinite=self.drop_nonfinite)
        calib_path = self.root / "calib" / f"{frame_id}.txt"
        calib = read_calib(calib_path) if calib_path.exists() else None
        boxes, ignore = Boxes.empty(), np.zeros((0, 4))
        label_path = self.root / "label_2" / f"{frame_id}.txt"
        if self.has_labels:
            if calib is None:
                raise InputError("labels need the frame's calibration, which is missing", calib_path)
            boxes, ignore = read_labels(label_path, calib)
        return Frame(
            frame_id=frame_id,
            points=points,
            boxes=boxes,
            calib=calib,
            source=str(self.velodyne_path(index)),
            extras={"ignore_regions": ignore},
        )

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"KittiDataset({str(self.root)!r}, {len(self)} frames, labels={self.has_labels})"
