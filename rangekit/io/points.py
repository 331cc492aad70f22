"""Generic point-cloud readers: raw ``.bin`` of any column layout, ``.npy``, ``.pcd`` and ``.ply``.

Every reader returns a :class:`PointCloud`: (N, 4) float32 x, y, z,
intensity in the sensor frame (metres; intensity 0 where the input has
none) and, when the input carries each point's laser, its ring number.
Columns are named: a raw ``.bin`` or a 2-D ``.npy`` by a
:class:`PointLayout` (``--columns``, ``--point-dtype``), a structured
``.npy``, a PCD or a PLY by its own field names. :data:`FIELD_ALIASES` maps
the names drivers use (``reflectance``, ``channel``, ...) to rangekit's;
every other named field is ignored. :func:`cloud_from_columns` is the one
place named columns become a checked cloud, for any reader (a ROS 2
PointCloud2 decoder too).

Checks, each an ``InputError`` naming the file: a size that the layout's
point size does not divide, bytes that are not coordinates in metres, a
layout that looks one ring column short, fewer than
:data:`~rangekit.io.kitti.MIN_SCAN_POINTS` points, ring values that are not
whole numbers in ``0 .. MAX_RINGS - 1``; non-finite values and points
beyond :data:`~rangekit.point_checks.MAX_RANGE_M` are refused (counted) or,
with ``drop_nonfinite``, dropped, as KITTI's reader does.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import ConfigError, InputError
from ..point_checks import GARBAGE_FRACTION, MAX_RANGE_M, MIN_MAGNITUDE_M, beyond_max_range, implausible_fraction
from .fields import FIELD_ALIASES, FIELDS
from .kitti import MIN_SCAN_POINTS
from .open3d_files import read_open3d_columns

SKIP = "_"
"""A ``--columns`` name starting with this marks a column to skip (``_time``, ``_``)."""

DEFAULT_COLUMNS: tuple[str, ...] = ("x", "y", "z", "intensity")
"""KITTI's layout: 4 float32 per point."""

POINT_DTYPES: tuple[str, ...] = ("float32", "float64")

MAX_RINGS = 256
"""Ring numbers are whole numbers from 0 to ``MAX_RINGS - 1`` (no spinning lidar has more lasers)."""

SUFFIXES: tuple[str, ...] = (".bin", ".npy", ".pcd", ".ply")
"""The point-cloud files these readers take."""


@dataclass(frozen=True)
class PointLayout:
    """How the bytes of a raw ``.bin`` (or the columns of a 2-D ``.npy``) are laid out.

    ``columns``: one name per column, in order (:data:`FIELDS`, an alias of
    :data:`FIELD_ALIASES`, or ``_name`` to skip it); ``dtype``: every
    column's little-endian float type, ``float32`` or ``float64``.
    """

    columns: tuple[str, ...] = DEFAULT_COLUMNS
    dtype: str = "float32"

    def __post_init__(self) -> None:
        columns = tuple(str(c).strip().lower() for c in self.columns)
        object.__setattr__(self, "columns", columns)
        unknown = [c for c in columns if not c.startswith(SKIP) and c not in FIELD_ALIASES]
        if unknown:
            raise ConfigError(f"unknown column name{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in "
                              f"--columns {','.join(columns)}; known: {', '.join(sorted(FIELD_ALIASES))}, or _NAME for "
                              "a column to skip")
        named = [FIELD_ALIASES[c] for c in columns if not c.startswith(SKIP)]
        twice = sorted({c for c in named if named.count(c) > 1})
        if twice:
            raise ConfigError(f"--columns {','.join(columns)} names {', '.join(twice)} more than once")
        missing = [c for c in ("x", "y", "z") if c not in named]
        if missing:
            raise ConfigError(f"--columns {','.join(columns)} lacks {', '.join(missing)}: every point needs x, y and z")
        if self.dtype not in POINT_DTYPES:
            raise ConfigError(f"--point-dtype must be one of {', '.join(POINT_DTYPES)}, got {self.dtype!r}")

    @classmethod
    def parse(cls, columns: str | Sequence[str] | None = None, dtype: str | None = None) -> "PointLayout":
        """A layout from ``--columns`` text (``x,y,z,intensity,ring``) or a list; None: KITTI's."""
        if isinstance(columns, str):
            columns = columns.split(",")
        return cls(tuple(columns) if columns else DEFAULT_COLUMNS, dtype or "float32")

    @property
    def point_bytes(self) -> int:
        """Bytes one point takes in a raw ``.bin``."""
        return len(self.columns) * np.dtype(self.dtype).itemsize

    @property
    def has_ring(self) -> bool:
        return any(FIELD_ALIASES.get(c) == "ring" for c in self.columns)

    def describe(self) -> str:
        return f"{len(self.columns)} {self.dtype} per point: {', '.join(self.columns)}"


@dataclass
class PointCloud:
    """One scan: ``points`` (N, 4) float32 x, y, z (m, sensor frame), intensity (0 where the input has none);
    ``ring`` (N,) int32 the input's laser ring number of each point, or None; ``dropped`` how many
    non-measurements ``drop_nonfinite`` left out."""

    points: np.ndarray
    ring: np.ndarray | None = None
    dropped: int = 0


def read_points(path: str | Path, layout: PointLayout | None = None, drop_nonfinite: bool = False) -> PointCloud:
    """Read one point-cloud file (``.bin``, ``.npy``, ``.pcd``, ``.ply``) as a checked :class:`PointCloud`.

    ``layout`` names a raw ``.bin``'s (or a 2-D ``.npy``'s) columns (None:
    KITTI's x, y, z, intensity as float32); named inputs use their own
    field names. See the module docstring for the checks.
    """
    path = Path(path)
    layout = layout or PointLayout()
    if not path.is_file():
        raise InputError("file not found" if not path.exists() else "not a regular file", path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        columns = _read_raw(path, layout)
    elif suffix == ".npy":
        columns = _read_npy(path, layout)
    elif suffix in (".pcd", ".ply"):
        columns = read_open3d_columns(path)
    else:
        raise InputError(f"unsupported point-cloud extension {suffix!r} (expected {', '.join(SUFFIXES)})", path)
    hint = (f" when read as {layout.describe()}: check --columns and --point-dtype (float64 values read as "
            "float32, or a text file?)") if suffix in (".bin", ".npy") else ""
    return cloud_from_columns(columns, path, drop_nonfinite, hint)


def cloud_from_columns(columns: Mapping[str, np.ndarray], where: str | Path, drop_nonfinite: bool = False,
                       layout_hint: str = "") -> PointCloud:
    """Named (N,) columns -> a checked :class:`PointCloud`; ``where`` (a file, a bag's message) names errors.

    Names are matched through :data:`FIELD_ALIASES` (case-insensitive);
    unknown names are ignored. x, y and z are required. ``layout_hint``
    ends the message of values that are not coordinates (how the bytes were read).
    """
    named: dict[str, np.ndarray] = {}
    for name, values in columns.items():
        canonical = FIELD_ALIASES.get(str(name).lower())
        if canonical is not None and canonical not in named:
            named[canonical] = np.asarray(values).reshape(-1)
    missing = [c for c in ("x", "y", "z") if c not in named]
    if missing:
        raise InputError(f"no {', '.join(missing)} field (has: {', '.join(map(str, columns)) or 'none'}); a point "
                         "cloud needs x, y and z", where)
    n = len(named["x"])
    if any(len(v) != n for v in named.values()):
        raise InputError("the fields hold different numbers of points", where)
    for name, values in named.items():
        if not np.issubdtype(values.dtype, np.number):
            raise InputError(f"field {name} holds {values.dtype}, not numbers", where)
        if np.issubdtype(values.dtype, np.complexfloating):
            raise InputError(f"field {name} holds {values.dtype}, not real numbers", where)
    points = np.zeros((n, 4), dtype=np.float32)
    with np.errstate(over="ignore"):  # float64 beyond float32's range: judged as given below
        for k, name in enumerate(("x", "y", "z", "intensity")):
            if name in named:
                points[:, k] = named[name]
    # Judge the coordinates as given: a float64 value beyond float32's range must not turn into an inf here.
    exact = all(named[c].dtype.itemsize <= 4 or not np.issubdtype(named[c].dtype, np.floating) for c in "xyz")
    xyz = points if exact else np.column_stack([named["x"], named["y"], named["z"]])
    share = implausible_fraction(_finite_rows(xyz))
    if share > GARBAGE_FRACTION:
        raise InputError(f"{share:.0%} of the {n} points hold values no scan in metres has (beyond "
                         f"{MAX_RANGE_M:g} m, or nonzero below {MIN_MAGNITUDE_M:g} m){layout_hint}", where)
    ring = named.get("ring")
    ring_values = None if ring is None else ring.astype(np.float64)
    points, ring_values, dropped = _without_non_measurements(named, xyz, points, ring_values, where, drop_nonfinite)
    if len(points) < MIN_SCAN_POINTS:
        kept = " after dropping the non-measurements" if dropped else ""
        raise InputError(f"the scan holds {len(points)} point{'' if len(points) == 1 else 's'}{kept}; a scan needs at "
                         f"least {MIN_SCAN_POINTS}: the file is empty or clipped", where)
    return PointCloud(points, None if ring_values is None else _ring_numbers(ring_values, where), dropped)


def _read_raw(path: Path, layout: PointLayout) -> dict[str, np.ndarray]:
    """A raw ``.bin``'s columns by name (skipped ones left out), after the size and plausibility checks."""
    size = path.stat().st_size
    if size == 0:
        raise InputError("the file is empty (0 bytes)", path)
    if size % layout.point_bytes:
        raise InputError(f"size {size} bytes is not a multiple of {layout.point_bytes} ({layout.describe()}); the file "
                         f"is truncated, or --columns / --point-dtype do not match its layout{_dividing(size)}", path)
    table = np.fromfile(path, dtype=np.dtype(layout.dtype).newbyteorder("<")).reshape(-1, len(layout.columns))
    columns = _named(table, layout)
    _require_ring_column(table, layout, columns, path)
    return columns


def _dividing(size: int) -> str:
    """A hint naming the column counts (3 to 8, float32 or float64) a file of ``size`` bytes divides into."""
    fits = [f"{c} {dtype}" for dtype, itemsize in (("float32", 4), ("float64", 8)) for c in range(3, 9)
            if size % (c * itemsize) == 0]
    return f" (its size divides into {', '.join(fits)} columns per point)" if fits else ""


def _named(table: np.ndarray, layout: PointLayout) -> dict[str, np.ndarray]:
    return {FIELD_ALIASES[c]: table[:, k] for k, c in enumerate(layout.columns) if not c.startswith(SKIP)}


def _require_ring_column(table: np.ndarray, layout: PointLayout, columns: dict[str, np.ndarray], path: Path) -> None:
    """Refuse a ``.bin`` that, read with ``layout``, looks one ring column short (nuScenes' 5 read as KITTI's 4)."""
    if layout.has_ring or "intensity" not in columns or not (columns["intensity"] < 0).any():
        return
    wider = len(layout.columns) + 1
    if table.size % wider == 0:
        last = table.reshape(-1, wider)[:, -1]
        if np.all(last == np.rint(last)) and last.min() >= 0 and last.max() < MAX_RINGS:
            raise InputError(
                f"looks like one more column, a laser ring: read as {layout.describe()} the intensity goes negative, "
                f"while read as {wider} columns the last holds whole ring numbers (nuScenes' .pcd.bin holds x, y, z, "
                "intensity, ring); pass --columns with that column, e.g. x,y,z,intensity,ring",
                path,
            )


def _read_npy(path: Path, layout: PointLayout) -> dict[str, np.ndarray]:
    """A ``.npy``'s columns: a structured array's fields by name, a 2-D numeric array's by ``layout``."""
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"not a readable .npy array: {exc}", path) from None
    except MemoryError:
        raise InputError(f"not a readable .npy array: its header claims shape {_npy_shape(path)}, more than memory "
                         f"holds (the file has {path.stat().st_size} bytes)", path) from None
    if array.dtype.names:
        if array.ndim != 1:
            array = array.reshape(-1)
        return {name: array[name] for name in array.dtype.names if array[name].ndim == 1}
    if array.ndim != 2 or not np.issubdtype(array.dtype, np.number):
        raise InputError(f"expected a 2-D numeric array (points x columns) or a structured array with named fields, "
                         f"got shape {array.shape} of {array.dtype}", path)
    if array.shape[1] != len(layout.columns):
        raise InputError(f"the array has {array.shape[1]} columns, --columns names {len(layout.columns)} "
                         f"({', '.join(layout.columns)})", path)
    return _named(array, layout)


def _npy_shape(path: Path) -> tuple[int, ...]:
    """The shape a ``.npy`` file's header gives (the header numpy has already read once)."""
    with open(path, "rb") as stream:
        version = np.lib.format.read_magic(stream)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        return read_header(stream)[0]


def _finite_rows(xyz: np.ndarray) -> np.ndarray:
    """The rows of ``xyz`` without a non-finite value (organised clouds mark "no return" with NaN)."""
    return xyz if np.isfinite(xyz).all() else xyz[np.isfinite(xyz).all(axis=1)]


def _without_non_measurements(named, xyz, points, ring, where, drop: bool):
    """``points`` and ``ring`` without non-finite and beyond-``MAX_RANGE_M`` points when ``drop``; else refuse them.

    Non-finite: any named column's value (ring included); far: ``xyz`` (as given) beyond the range.
    """
    floating = [v for v in named.values() if np.issubdtype(v.dtype, np.floating)]
    if all(np.isfinite(v).all() for v in floating):  # the common case, without a per-point pass
        nonfinite = np.zeros(len(points), dtype=bool)
    else:
        nonfinite = ~np.logical_and.reduce([np.isfinite(v) for v in floating])
    far = beyond_max_range(xyz)
    bad = nonfinite | far
    if not bad.any():
        return points, ring, 0
    if drop:
        return points[~bad], None if ring is None else ring[~bad], int(bad.sum())
    problems = []
    if nonfinite.any():
        problems.append(f"{int(nonfinite.sum())} of {len(points)} points have non-finite values "
                        f"(first at point {int(np.argmax(nonfinite))})")
    if far.any():
        first = int(np.argmax(far))
        problems.append(f"{int(far.sum())} of {len(points)} points lie beyond {MAX_RANGE_M:g} m, farther than a LiDAR "
                        f"measures (first at point {first}: {', '.join(f'{v:.3g}' for v in xyz[first, :3])})")
    raise InputError("; ".join(problems) + "; pass drop_nonfinite=True (rangekit convert: --drop-nonfinite) to drop them",
                     where)


def _ring_numbers(ring: np.ndarray, where) -> np.ndarray:
    """Ring values as int32; an ``InputError`` naming the first point whose ring is no whole number in range."""
    whole = ring == np.rint(ring)
    if not whole.all():
        first = int(np.argmax(~whole))
        raise InputError(f"{int((~whole).sum())} of {len(ring)} ring values are not whole numbers (first at point "
                         f"{first}: {ring[first]:g}); is the ring column where --columns says?", where)
    outside = (ring < 0) | (ring >= MAX_RINGS)
    if outside.any():
        first = int(np.argmax(outside))
        raise InputError(f"{int(outside.sum())} of {len(ring)} ring values lie outside 0..{MAX_RINGS - 1} (first at "
                         f"point {first}: {ring[first]:g}); is the ring column where --columns says?", where)
    return ring.astype(np.int32)
