"""ROS ``sensor_msgs/msg/PointCloud2`` messages as point arrays: one structured-dtype view, no per-point Python.

A message's ``fields`` (name, byte offset, datatype code, count),
``point_step``, ``row_step``, ``height`` x ``width`` and ``is_bigendian``
describe its ``data`` bytes completely: :func:`point_dtype` turns them into
one numpy structured dtype (``itemsize = point_step``, byte order from
``is_bigendian``; a field with ``count`` > 1 is a sub-array, one with count 0
takes no bytes), and :func:`decode_pointcloud2` views ``data`` through it with
rows ``row_step`` bytes apart and copies out the columns rangekit uses:

- ``x``, ``y``, ``z`` (metres, the message's ``header.frame_id`` frame):
  float32 or float64, kept at the wider of the types given;
- intensity from the first of :data:`INTENSITY_FIELDS` present, as float32;
- the laser ring from the first of :data:`RING_FIELDS` present (Velodyne,
  Hesai and Ouster ROS drivers: ``ring``; Ouster exports: ``channel``).

Both name lists are :data:`rangekit.io.fields.FIELD_ALIASES`', so a
PointCloud2 names its columns as every other point-cloud input does; other
fields (``time``, ``reflectivity``, ...) are skipped over.

Points that are not measurements follow rangekit's rules
(:mod:`rangekit.point_checks`): a non-dense cloud (``is_dense`` false, the
organised clouds of most drivers) marks "no return" with NaN, so its
non-finite points are dropped and counted; a cloud that says it is dense
but holds non-finite points, and any point beyond
:data:`~rangekit.point_checks.MAX_RANGE_M`, is refused unless
``drop_nonfinite`` drops them too. Every layout problem is an ``InputError``
naming the file and the message.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..point_checks import MAX_RANGE_M, beyond_max_range
from .fields import FIELD_ALIASES

DATATYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
"""PointField datatype code -> numpy type without byte order (INT8 .. FLOAT64, sensor_msgs/msg/PointField)."""
DATATYPE_NAMES: dict[int, str] = {1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32", 6: "UINT32",
                                  7: "FLOAT32", 8: "FLOAT64"}
MAX_POINT_STEP = 1 << 16
"""Most bytes one point may take (a lidar point with every field a driver adds takes under 100)."""
INTENSITY_FIELDS: tuple[str, ...] = tuple(name for name, column in FIELD_ALIASES.items() if column == "intensity")
"""Field names read as intensity (the aliases every point-cloud reader takes), first present wins."""
RING_FIELDS: tuple[str, ...] = tuple(name for name, column in FIELD_ALIASES.items() if column == "ring")
"""Field names read as the laser ring (``ring``, Ouster's ``channel``, ...), first present wins."""


@dataclass
class CloudMessage:
    """One decoded PointCloud2 message.

    ``xyz`` (N, 3) float32 or float64 (as the message stores them), metres
    in the ``frame_id`` frame; ``intensity`` (N,) float32 or None;
    ``ring`` (N,) int64 laser number as the driver numbers it, or None;
    ``stamp_ns`` the header stamp in nanoseconds; ``height`` x ``width`` the
    message's grid; ``dropped`` how many of its points were left out as
    non-measurements; ``intensity_field`` and ``ring_field`` the fields
    read (None where absent); ``fields`` every field name of the message.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    ring: np.ndarray | None
    stamp_ns: int
    frame_id: str
    height: int
    width: int
    dropped: int
    intensity_field: str | None
    ring_field: str | None
    fields: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.xyz)


def point_dtype(fields: list[Any], point_step: int, is_bigendian: bool, path: str | Path | None = None,
                record: str | None = None) -> np.dtype:
    """The structured dtype of one point: every field at its offset, ``itemsize = point_step``.

    ``fields`` are PointField-like objects (``name``, ``offset``,
    ``datatype``, ``count``). An ``InputError`` naming ``path`` and
    ``record`` for a ``point_step`` that is no point size, a duplicate name
    of a field rangekit reads (a repeated other name, such as PCL's ``_`` padding, is skipped over),
    an unknown datatype code, a field that runs past ``point_step`` and two
    fields that share bytes.
    """
    if not 0 < point_step <= MAX_POINT_STEP:
        raise InputError(f"point_step {point_step} is not a point size (1 to {MAX_POINT_STEP} bytes)", path, record)
    order = ">" if is_bigendian else "<"
    names, formats, offsets, spans = [], [], [], []
    for field in fields:
        name, offset, code, count = field.name, int(field.offset), int(field.datatype), int(field.count)
        repeated = name in names
        if repeated and name in FIELD_ALIASES:
            raise InputError(f"field {name!r} appears twice in fields", path, record)
        if code not in DATATYPES:
            raise InputError(f"field {name!r} has unknown datatype code {code} (PointField knows 1..8: "
                             f"{', '.join(f'{k} {v}' for k, v in DATATYPE_NAMES.items())})", path, record)
        if count == 0:
            continue
        kind = np.dtype(order + DATATYPES[code])
        size = kind.itemsize * count
        if offset < 0 or count < 0 or offset + size > point_step:
            raise InputError(f"field {name!r} ({DATATYPE_NAMES[code]} x {count} at byte offset {offset}) runs past "
                             f"point_step {point_step}", path, record)
        spans.append((offset, offset + size, name))
        if repeated:  # a name rangekit does not read, given twice (PCL's "_" padding): its bytes are skipped over
            continue
        names.append(name)
        formats.append(kind if count == 1 else (kind, (count,)))
        offsets.append(offset)
    spans.sort()
    for (_, end, first), (start, _, second) in zip(spans, spans[1:]):
        if start < end:
            raise InputError(f"fields {first!r} and {second!r} share bytes (offsets overlap)", path, record)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def _scalar(dtype: np.dtype, name: str, path, record) -> np.dtype:
    """The type of scalar field ``name`` of a point dtype; an ``InputError`` for a sub-array field."""
    kind = dtype.fields[name][0]
    if kind.shape:
        raise InputError(f"field {name!r} has count {kind.shape[0]}; rangekit reads {name} as one value per point",
                         path, record)
    return kind


def _first_present(dtype: np.dtype, candidates: tuple[str, ...]) -> str | None:
    return next((name for name in candidates if name in dtype.names), None)


def _grid_view(message: Any, dtype: np.dtype, path, record) -> np.ndarray:
    """(height, width) structured view of ``message.data``; an ``InputError`` when the sizes disagree."""
    height, width, point_step, row_step = (int(message.height), int(message.width), int(message.point_step),
                                           int(message.row_step))
    data = message.data
    if height < 0 or width < 0:
        raise InputError(f"height {height}, width {width}: a cloud's sizes are not negative", path, record)
    if height and row_step < width * point_step:
        raise InputError(f"row_step {row_step} is shorter than width {width} x point_step {point_step} = "
                         f"{width * point_step} bytes", path, record)
    expected = height * row_step
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "longer than its layout"
        raise InputError(f"data is {what}: {len(data)} bytes, height {height} x row_step {row_step} = {expected}",
                         path, record)
    return np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, point_step))


def decode_pointcloud2(message: Any, path: str | Path | None = None, record: str | None = None,
                       drop_nonfinite: bool = False) -> CloudMessage:
    """A decoded ``sensor_msgs/msg/PointCloud2`` (as mcap-ros2-support returns it) as a :class:`CloudMessage`.

    ``path`` and ``record`` (the topic and message) name it in every
    ``InputError``: missing or non-float x, y, z, a used field with count
    > 1, a non-integer ring, data whose length disagrees with
    ``height * row_step``, and the layout errors of :func:`point_dtype`.
    Non-measurements follow the module docstring's rules.
    """
    _require_layout_fields(message, path, record)
    dtype = point_dtype(list(message.fields), int(message.point_step), bool(message.is_bigendian), path, record)
    missing = [axis for axis in "xyz" if axis not in dtype.names]
    if missing:
        raise InputError(f"no {', '.join(missing)} field (fields: {', '.join(dtype.names) or 'none'})", path, record)
    axes = [_scalar(dtype, axis, path, record) for axis in "xyz"]
    if any(kind.kind != "f" for kind in axes):
        raise InputError("x, y, z must be FLOAT32 or FLOAT64, got "
                         f"{', '.join(kind.name for kind in axes)}", path, record)
    view = _grid_view(message, dtype, path, record).reshape(-1) if message.height else np.empty(0, dtype)
    xyz = np.empty((len(view), 3), dtype=np.result_type(*axes).newbyteorder("="))
    for column, axis in enumerate("xyz"):
        xyz[:, column] = view[axis]
    intensity_field = _first_present(dtype, INTENSITY_FIELDS)
    intensity = None
    if intensity_field is not None:
        _scalar(dtype, intensity_field, path, record)
        intensity = view[intensity_field].astype(np.float32)
    ring_field = _first_present(dtype, RING_FIELDS)
    ring = _ring(view, dtype, ring_field, path, record) if ring_field is not None else None
    xyz, intensity, ring, dropped = _measurements(xyz, intensity, ring, bool(message.is_dense), drop_nonfinite,
                                                  path, record)
    stamp = message.header.stamp
    return CloudMessage(xyz, intensity, ring, int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec),
                      str(message.header.frame_id), int(message.height), int(message.width), dropped,
                      intensity_field, ring_field, tuple(field.name for field in message.fields))


_MESSAGE_TYPES = {"height": int, "width": int, "point_step": int, "row_step": int, "is_bigendian": int,
                  "is_dense": int, "data": bytes, "fields": list}
_FIELD_TYPES = {"name": str, "offset": int, "datatype": int, "count": int}


def _require_layout_fields(message: Any, path, record) -> None:
    """An ``InputError`` when the decoded message lacks a PointCloud2 field or holds one of another type (a bag
    whose schema is named sensor_msgs/msg/PointCloud2 but defines something else)."""
    header = getattr(message, "header", None)
    stamp = getattr(header, "stamp", None)
    wrong = [f"{name} ({kind.__name__})" for name, kind in _MESSAGE_TYPES.items()
             if not isinstance(getattr(message, name, None), kind)]
    if not (isinstance(getattr(stamp, "sec", None), int) and isinstance(getattr(stamp, "nanosec", None), int)
            and isinstance(getattr(header, "frame_id", None), str)):
        wrong.append("header (stamp.sec, stamp.nanosec, frame_id)")
    if not wrong:
        wrong = [f"fields[{k}].{name} ({kind.__name__})" for k, field in enumerate(message.fields)
                 for name, kind in _FIELD_TYPES.items() if not isinstance(getattr(field, name, None), kind)]
    if wrong:
        raise InputError(f"the message is no sensor_msgs/msg/PointCloud2: it lacks {', '.join(wrong[:4])}"
                         f"{', ...' if len(wrong) > 4 else ''} (its schema defines another message)", path, record)


def _ring(view: np.ndarray, dtype: np.dtype, name: str, path, record) -> np.ndarray:
    """The ring column as int64; a float ring must hold whole non-negative numbers."""
    kind = _scalar(dtype, name, path, record)
    values = view[name]
    if kind.kind == "f":
        whole = np.isfinite(values) & (values == np.rint(values)) & (values >= 0)
        if not whole.all():
            first = int(np.argmin(whole))
            raise InputError(f"ring field {name!r} ({kind.name}) holds {values[first]!r} at point {first}, not a "
                             "laser number", path, record)
    return values.astype(np.int64)


def _finite(xyz: np.ndarray, intensity: np.ndarray | None) -> np.ndarray | None:
    """(N,) bool: points whose x, y, z and intensity are all finite; None when every point is (the common case)."""
    if np.isfinite(xyz).all() and (intensity is None or np.isfinite(intensity).all()):
        return None
    finite = np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])  # columns: faster than all(axis=1)
    return finite if intensity is None else finite & np.isfinite(intensity)


def _measurements(xyz: np.ndarray, intensity: np.ndarray | None, ring: np.ndarray | None, is_dense: bool,
                  drop_nonfinite: bool, path, record):
    """(xyz, intensity, ring, dropped): the points kept by the module docstring's rules, and how many were left out.

    An ``InputError`` counts the points rangekit refuses. The range check
    runs on the finite points only, where it needs no per-point pass unless
    one is far; points are left out with ``np.compress``, several times
    faster than boolean indexing of (N, 3).
    """
    count = len(xyz)
    finite = _finite(xyz, intensity)
    if finite is not None:
        index = np.flatnonzero(finite)
        xyz, intensity, ring = (None if a is None else np.compress(finite, a, axis=0) for a in (xyz, intensity, ring))
    far = beyond_max_range(xyz)
    refused_nonfinite = count - len(xyz) if is_dense else 0
    if (refused_nonfinite or far.any()) and not drop_nonfinite:
        problems = []
        if refused_nonfinite:
            problems.append(f"{refused_nonfinite} of {count} points have non-finite values (first at point "
                            f"{int(np.argmin(finite))}) though is_dense says every point is finite")
        if far.any():
            first = int(np.argmax(far))
            problems.append(f"{int(far.sum())} of {count} points lie beyond {MAX_RANGE_M:g} m, farther than a LiDAR "
                            f"measures (first at point {first if finite is None else int(index[first])}: "
                            f"{', '.join(f'{v:.3g}' for v in xyz[first])})")
        raise InputError("; ".join(problems) + "; pass drop_nonfinite=True (rangekit convert: --drop-nonfinite) to "
                         "drop them", path, record)
    if far.any():
        near = ~far
        xyz, intensity, ring = (None if a is None else np.compress(near, a, axis=0) for a in (xyz, intensity, ring))
    return xyz, intensity, ring, count - len(xyz)
