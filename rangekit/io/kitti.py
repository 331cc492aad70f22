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
from ..point_checks import GARBAGE_FRACTION, MAX_RANGE_M, MIN_MAGNITUDE_M, beyond_max_range, implausible_fraction
from .open3d_files import read_open3d_columns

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


MIN_SCAN_POINTS = 1000
"""Fewest points a scan must hold (after dropping): a KITTI HDL-64E sweep holds about 120 000, a
90-degree crop of a 16-laser one still several thousand; fewer is an empty or clipped file."""


def read_velodyne(path: str | Path, drop_nonfinite: bool = False) -> np.ndarray:
    """Read a scan as (N, 4) float32 (x, y, z, reflectance) in the velodyne frame.

    ``.bin`` is KITTI's raw float32 layout; ``.pcd`` and ``.ply`` are read with
    open3d (reflectance from an ``intensity`` attribute, else 0). Points that
    are not measurements (a non-finite value, or farther than
    :data:`~rangekit.point_checks.MAX_RANGE_M`, 1000 m, from the sensor)
    raise an ``InputError`` that counts them, unless ``drop_nonfinite`` drops
    them. A ``.bin`` whose bytes are not float32 x, y, z, reflectance (text,
    float64 values, a 5-column x, y, z, intensity, ring layout) and a scan
    with fewer than :data:`MIN_SCAN_POINTS` points raise an ``InputError``.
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
        _require_float32_layout(points, path)
    elif suffix in (".pcd", ".ply"):
        points = _read_open3d(path)
    else:
        raise InputError(f"unsupported point-cloud extension {suffix!r} (expected .bin, .pcd or .ply)", path)
    points = _without_non_measurements(points, path, drop_nonfinite)
    if len(points) < MIN_SCAN_POINTS:
        kept = " after dropping the non-measurements" if drop_nonfinite else ""
        raise InputError(
            f"the scan holds {len(points)} point{'' if len(points) == 1 else 's'}{kept}; a scan needs at least {MIN_SCAN_POINTS} "
            "(a KITTI sweep holds about 120 000): the file is empty or clipped",
            path,
        )
    return points


def _require_float32_layout(points: np.ndarray, path: Path) -> None:
    """Refuse a ``.bin`` whose bytes, read as 4 float32 per point, are not LiDAR points.

    Non-finite rows are left out of the judgement: organised clouds mark "no
    return" with NaN, and :func:`_without_non_measurements` counts them.
    """
    measured = points if np.isfinite(points).all() else points[np.isfinite(points).all(axis=1)]
    share = implausible_fraction(measured)
    if share > GARBAGE_FRACTION:
        as_float64 = points.view("<f8").reshape(-1, 4) if points.size % 8 == 0 else None
        hint = "a text file, float64 values or another layout"
        if as_float64 is not None and implausible_fraction(as_float64) <= GARBAGE_FRACTION:
            hint = "its bytes read as float64 x, y, z, reflectance: write them as float32"
        raise InputError(
            f"{share:.0%} of the {len(points)} points hold values no scan in metres has (non-finite, beyond "
            f"{MAX_RANGE_M:g} m, or nonzero below {MIN_MAGNITUDE_M:g} m): the file is not KITTI's float32 "
            f"x, y, z, reflectance ({hint})",
            path,
        )
    if _looks_five_column(points):
        raise InputError(
            "looks like a 5-column (x, y, z, intensity, ring) layout, e.g. nuScenes' .pcd.bin: read as 5 float32 "
            "per point, the fifth column holds whole laser ring numbers, while read as KITTI's 4 (x, y, z, "
            "reflectance) the reflectance goes negative; keep the first 4 columns: "
            "np.fromfile(path, '<f4').reshape(-1, 5)[:, :4]",
            path,
        )


def _looks_five_column(points: np.ndarray) -> bool:
    """Whether a 4-column reading is really a 5-column x, y, z, intensity, ring payload.

    KITTI reflectance is never negative; read as 4 columns, a 5-column file's
    fourth column cycles through x, y, z, intensity and ring, so it is. Read as
    5 columns, a 4-column scan's fifth column cycles through x, y, z and
    reflectance (rarely whole numbers), a 5-column one's holds ring numbers.
    """
    if points.size % 5 or not (points[:, 3] < 0).any():
        return False
    ring = points.reshape(-1, 5)[:, 4]
    return bool(np.all(ring == np.rint(ring)) and ring.min() >= 0 and ring.max() < 256)


def _without_non_measurements(points: np.ndarray, path: Path, drop: bool) -> np.ndarray:
    """``points`` without non-finite and beyond-``MAX_RANGE_M`` rows when ``drop``; else refuse them, counted."""
    if np.isfinite(points).all():  # the common case, without a per-point pass (all(axis=1) is slow)
        nonfinite = np.zeros(len(points), dtype=bool)
    else:
        nonfinite = ~np.isfinite(points).all(axis=1)
    far = beyond_max_range(points)
    bad = nonfinite | far
    if not bad.any():
        return points
    if drop:
        return points[~bad]
    problems = []
    if nonfinite.any():
        problems.append(
            f"{int(nonfinite.sum())} of {len(points)} points have non-finite values "
            f"(first at point {int(np.argmax(nonfinite))})"
        )
    if far.any():
        first = int(np.argmax(far))
        problems.append(
            f"{int(far.sum())} of {len(points)} points lie beyond {MAX_RANGE_M:g} m, farther than a LiDAR measures "
            f"(first at point {first}: {', '.join(f'{v:.3g}' for v in points[first, :3])})"
        )
    raise InputError(
        "; ".join(problems) + "; pass drop_nonfinite=True (rangekit convert: --drop-nonfinite) to drop them",
        path,
    )


def _read_open3d(path: Path) -> np.ndarray:
    """A ``.pcd`` / ``.ply`` scan as (N, 4) float32 x, y, z, intensity (0 where the file has none)."""
    columns = read_open3d_columns(path)
    out = np.zeros((len(columns["x"]), 4), dtype=np.float32)
    for k, key in enumerate(("x", "y", "z")):
        out[:, k] = columns[key]
    for key in ("intensity", "reflectance", "intensities"):
        if key in columns:
            out[:, 3] = columns[key]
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


def _read_text(path: Path) -> list[str]:
    """The lines of a KITTI text file; bytes that are not UTF-8 raise an ``InputError`` naming the line."""
    data = path.read_bytes()
    try:
        return data.decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise InputError(
            f"not UTF-8 text: byte {data[exc.start]:#04x} at offset {exc.start} ({exc.reason}); "
            "KITTI label and calibration files are plain ASCII",
            path,
            f"line {line}",
        ) from None


def _finite_numbers(fields: list[str], what: str, path: Path, lineno: int) -> list[float]:
    """``fields`` as floats; a non-numeric or non-finite (nan, inf) one raises an ``InputError`` naming the line."""
    try:
        numbers = [float(v) for v in fields]
    except ValueError:
        raise InputError(f"{what} has a non-numeric value", path, f"line {lineno}") from None
    bad = [v for v, x in zip(fields, numbers) if not np.isfinite(x)]
    if bad:
        raise InputError(f"{what} has a non-finite value {bad[0]!r}", path, f"line {lineno}")
    return numbers


_ROTATION_TOLERANCE = 1e-3
"""Largest |R R^T - I| entry of a calibration rotation (KITTI's own are orthonormal to 1e-7)."""


def _require_rotation(m: np.ndarray, key: str, path: Path, lineno: int) -> None:
    """Refuse a 3x3 block that is not a rotation (singular, scaled, mirrored): frames could not be inverted."""
    deviation = float(np.abs(m @ m.T - np.eye(3)).max())
    det = float(np.linalg.det(m))
    if deviation > _ROTATION_TOLERANCE or det <= 0:
        raise InputError(
            f"{key} is not a rotation (largest |R R^T - I| entry {deviation:.3g}, determinant {det:.3g}): "
            "the velodyne-to-camera transform must be a rigid motion",
            path,
            f"line {lineno}",
        )


def read_calib(path: str | Path) -> KittiCalib:
    """Read a KITTI object ``calib/*.txt`` (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo).

    Every matrix appears once, with finite values; ``R0_rect`` and the
    rotation of ``Tr_velo_to_cam`` must be rotations.
    """
    path = _require_file(Path(path))
    values: dict[str, np.ndarray] = {}
    line_of: dict[str, int] = {}
    for lineno, line in enumerate(_read_text(path), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise InputError(f"expected 'NAME: numbers', got {line[:60]!r}", path, f"line {lineno}")
        key = key.strip()
        if key in values:
            raise InputError(f"{key} appears twice (first at line {line_of[key]})", path, f"line {lineno}")
        values[key] = np.array(_finite_numbers(rest.split(), key, path, lineno), dtype=np.float64)
        line_of[key] = lineno
    expected = {"R0_rect": 9, "Tr_velo_to_cam": 12, "P2": 12}
    for key, n in expected.items():
        if key not in values:
            raise InputError(f"missing matrix {key} (has: {', '.join(values) or 'nothing'})", path)
        if values[key].size != n:
            raise InputError(f"{key} has {values[key].size} numbers, expected {n}", path)
    for key in ("P0", "P1", "P3", "Tr_imu_to_velo"):
        if key in values and values[key].size != 12:
            raise InputError(f"{key} has {values[key].size} numbers, expected 12", path)
    rectify = values["R0_rect"].reshape(3, 3)
    velo_to_cam = values["Tr_velo_to_cam"].reshape(3, 4)
    _require_rotation(rectify, "R0_rect", path, line_of["R0_rect"])
    _require_rotation(velo_to_cam[:, :3], "Tr_velo_to_cam", path, line_of["Tr_velo_to_cam"])
    projections = {k: values[k].reshape(3, 4) for k in ("P0", "P1", "P2", "P3") if k in values}
    imu = values.get("Tr_imu_to_velo")
    return KittiCalib(
        P=projections,
        R0_rect=_homogeneous(rectify),
        Tr_velo_to_cam=_homogeneous(velo_to_cam),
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
    names, rows, ignore, row_lines = [], [], [], []
    for lineno, line in enumerate(_read_text(path), start=1):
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
        numbers = _finite_numbers(fields[1:], f"{name} row", path, lineno)
        if name == "DontCare":
            ignore.append(numbers[3:7])
            continue
        if len(numbers) == 14:
            numbers.append(np.nan)
        names.append(name)
        rows.append(numbers)
        row_lines.append(lineno)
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
        first = int(np.argmax(bad))
        raise InputError(f"object {first} has a non-positive dimension", path, f"line {row_lines[first]}")
    far = (np.abs(table[:, 7:13]) > MAX_RANGE_M).any(axis=1)
    if far.any():
        first = int(np.argmax(far))
        raise InputError(f"object {first} has a size or location beyond {MAX_RANGE_M:g} m (no lidar measures it)", path,
                         f"line {row_lines[first]}")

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
    read when present (a testing split has no ``label_2``; an empty
    ``label_2/`` counts as none). ``ds[i]`` returns a
    :class:`~rangekit.frame.Frame` with velodyne-frame points and boxes;
    ``drop_nonfinite`` is passed to :func:`read_velodyne`.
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
        label_dir = split_dir / "label_2"
        self.has_labels = label_dir.is_dir() and any(label_dir.glob("*.txt"))

    def __len__(self) -> int:
        return len(self.frame_ids)

    def velodyne_path(self, index: int) -> Path:
        return self.root / "velodyne" / f"{self.frame_ids[index]}.bin"

    def scan(self, index: int) -> np.ndarray:
        """Frame ``index``'s scan alone, (N, 4) float32 x, y, z, intensity in the sensor frame (see :func:`read_velodyne`)."""
        return read_velodyne(self.velodyne_path(index), drop_nonfinite=self.drop_nonfinite)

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
            _require_file(label_path)
            if calib is None:
                raise InputError(f"the labels {label_path} need the frame's calibration, which is missing", calib_path)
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
