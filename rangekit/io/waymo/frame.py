"""Decoding of WOD ``Frame`` protos (dataset.proto, label.proto) into plain records.

Field numbers are those of waymo-open-dataset's ``dataset.proto`` and
``label.proto``. Only what range-image work needs is decoded: the context
(name, laser calibrations), timestamp, vehicle pose, each laser's two
returns (still zlib-compressed) with the TOP lidar's pixel pose, and the 3D
laser labels. Camera images and projections are skipped without copying.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from isal import isal_zlib  # inflates these payloads about twice as fast as zlib

from . import limits
from .wire import (
    LENGTH,
    WireError,
    as_bytes,
    as_double,
    as_int,
    as_str,
    group_fields,
    iter_fields,
    read_varint,
    repeated_doubles,
    repeated_floats,
    repeated_ints,
)


LASER_NAMES: dict[int, str] = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
LASER_IDS: dict[str, int] = {name: i for i, name in LASER_NAMES.items()}

# Label.Type -> readable class name (TYPE_UNKNOWN stays "Unknown").
LABEL_TYPES: dict[int, str] = {0: "Unknown", 1: "Vehicle", 2: "Pedestrian", 3: "Sign", 4: "Cyclist"}

class FrameDecodeError(ValueError):
    """A record that is not a well-formed WOD Frame; the message says what is wrong."""


@dataclass
class LaserCalibration:
    """One lidar's calibration from the segment context.

    ``extrinsic`` (4, 4) float64 maps the laser frame to the vehicle frame.
    ``beam_inclinations`` (H,) float64 radians, ascending as stored (lowest
    beam first), or None when the laser has uniform beams between
    ``beam_inclination_min`` and ``beam_inclination_max`` (radians).
    """

    name: str
    extrinsic: np.ndarray
    beam_inclinations: np.ndarray | None
    beam_inclination_min: float
    beam_inclination_max: float

    @property
    def laser_id(self) -> int:
        return LASER_IDS[self.name]

    def row_inclinations(self, height: int) -> np.ndarray:
        """(H,) float32 inclination of each range-image row, row 0 the highest beam.

        Official semantics: the stored (ascending) beam inclinations, or for
        uniform beams ``min + (i + 0.5) / H * (max - min)`` in float32,
        reversed so that row 0 is the top beam.
        """
        if self.beam_inclinations is not None:
            if len(self.beam_inclinations) != height:
                raise FrameDecodeError(
                    f"{self.name} range image has {height} rows but its calibration has "
                    f"{len(self.beam_inclinations)} beam inclinations"
                )
            ascending = self.beam_inclinations.astype(np.float32)
        else:
            lo = np.float32(self.beam_inclination_min)
            hi = np.float32(self.beam_inclination_max)
            steps = (np.float32(0.5) + np.arange(height, dtype=np.float32)) / np.float32(height)
            ascending = steps * (hi - lo) + lo
        return np.ascontiguousarray(ascending[::-1])

    def column_azimuths(self, width: int) -> np.ndarray:
        """(W,) float32 azimuth (radians, laser frame) of each column, official semantics.

        Column c looks along vehicle-frame azimuth ``pi - (c + 0.5) * 2 pi / W``;
        subtracting the extrinsic's yaw gives the azimuth in the laser frame.
        The result is not wrapped to (-pi, pi].
        """
        e = self.extrinsic.astype(np.float32)
        yaw = np.arctan2(e[1, 0], e[0, 0])
        ratios = (np.arange(width, 0, -1).astype(np.float32) - np.float32(0.5)) / np.float32(width)
        return (ratios * np.float32(2.0) - np.float32(1.0)) * np.float32(math.pi) - yaw


@dataclass
class LaserReturns:
    """The compressed payloads of one laser: ``range_images[r]`` for return r = 1, 2.

    ``pixel_pose`` is the TOP lidar's compressed per-pixel pose (return 1
    only; the official utilities use it for both returns), else None.
    """

    name: str
    range_images: dict[int, bytes | memoryview] = field(default_factory=dict)
    pixel_pose: bytes | memoryview | None = None


@dataclass
class FrameRecord:
    """One decoded Frame proto; range images still compressed (see ``inflate_matrix``).

    ``labels`` (the laser labels' columns, see ``decode_labels``) is decoded
    on first access.
    """

    context_name: str
    timestamp_micros: int
    pose: np.ndarray
    calibrations: dict[str, LaserCalibration]
    lasers: dict[str, LaserReturns]
    label_messages: list[memoryview] = field(default_factory=list, repr=False)
    _labels: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @property
    def labels(self) -> dict[str, np.ndarray]:
        if self._labels is None:
            try:
                labels = decode_labels(self.label_messages)
            except WireError as exc:
                raise FrameDecodeError(f"malformed laser label ({exc})") from None
            problem = limits.labels_problem(labels)
            if problem:
                raise FrameDecodeError(problem)
            self._labels = labels
        return self._labels


def parse_frame(buf: bytes | memoryview) -> FrameRecord:
    """Decode a serialized ``Frame``; raise ``FrameDecodeError`` if it is not one or its numbers are absurd.

    A frame without lasers (camera-only) parses; asking it for a laser's
    images is then the error (``images.inflate_return``).
    """
    try:
        return _parse_frame(memoryview(buf))
    except WireError as exc:
        raise FrameDecodeError(f"not a WOD Frame proto ({exc})") from None


def parse_context(buf: bytes | memoryview) -> tuple[str, dict[str, LaserCalibration]]:
    """(context name, checked laser calibrations) of a serialized ``Frame``, nothing else decoded."""
    try:
        context = None
        for number, wire_type, value in iter_fields(memoryview(buf)):
            if number == 1:
                context = as_bytes(wire_type, value, number)
        if context is None:
            raise FrameDecodeError("not a WOD Frame proto (no context)")
        return _checked_context(context)
    except WireError as exc:
        raise FrameDecodeError(f"not a WOD Frame proto ({exc})") from None


def _parse_frame(buf: memoryview) -> FrameRecord:
    context = None
    timestamp = 0
    pose = None
    lasers: dict[str, LaserReturns] = {}
    labels: list[memoryview] = []
    for number, wire_type, value in iter_fields(buf):
        if number == 1:
            context = as_bytes(wire_type, value, number)
        elif number == 2:
            timestamp = as_int(wire_type, value, number)
        elif number == 3:
            pose = _transform(as_bytes(wire_type, value, number), "frame pose")
            problem = limits.rigid_transform_problem(pose, limits.MAX_POSE_TRANSLATION_M)
            if problem:
                raise FrameDecodeError(f"frame pose: {problem}")
        elif number == 5:
            laser = _laser(as_bytes(wire_type, value, number))
            lasers[laser.name] = laser
        elif number == 6:
            labels.append(as_bytes(wire_type, value, number))
    missing = [what for what, v in (("context", context), ("pose", pose)) if v is None]
    if missing:
        raise FrameDecodeError(f"not a WOD Frame proto (no {', '.join(missing)})")
    name, calibrations = _checked_context(context)
    return FrameRecord(name, timestamp, pose, calibrations, lasers, labels)


def _checked_context(buf: memoryview) -> tuple[str, dict[str, LaserCalibration]]:
    name, calibrations = _context(buf)
    if not calibrations:
        raise FrameDecodeError("not a WOD Frame proto (context has no laser calibrations)")
    return name, calibrations


def _transform(buf: memoryview, what: str) -> np.ndarray:
    values = repeated_doubles(group_fields(buf).get(1, []), 1)
    if values.size != 16:
        raise FrameDecodeError(f"{what} has {values.size} values, expected a 4x4 transform (16)")
    return values.reshape(4, 4).copy()


def _laser_name(wire_type: int, value, number: int) -> str:
    laser_id = as_int(wire_type, value, number)
    if laser_id not in LASER_NAMES:
        raise FrameDecodeError(f"unknown laser name {laser_id} (expected 1..5)")
    return LASER_NAMES[laser_id]


def _context(buf: memoryview) -> tuple[str, dict[str, LaserCalibration]]:
    name = ""
    calibrations: dict[str, LaserCalibration] = {}
    for number, wire_type, value in iter_fields(buf):
        if number == 1:
            name = as_str(wire_type, value, number)
        elif number == 3:
            calibration = _calibration(as_bytes(wire_type, value, number))
            calibrations[calibration.name] = calibration
    return name, calibrations


def _calibration(buf: memoryview) -> LaserCalibration:
    fields = group_fields(buf)
    if 1 not in fields or 5 not in fields:
        raise FrameDecodeError("laser calibration without name or extrinsic")
    name = _laser_name(*fields[1][-1], 1)
    inclinations = repeated_doubles(fields[2], 2).copy() if 2 in fields else None
    if inclinations is not None and inclinations.size == 0:
        inclinations = None
    lo = as_double(*fields[3][-1], 3) if 3 in fields else 0.0
    hi = as_double(*fields[4][-1], 4) if 4 in fields else 0.0
    extrinsic = _transform(as_bytes(*fields[5][-1], 5), f"{name} extrinsic")
    check_calibration(name, extrinsic, inclinations, lo, hi)
    return LaserCalibration(name, extrinsic, inclinations, lo, hi)


def check_calibration(name: str, extrinsic: np.ndarray, inclinations: np.ndarray | None, lo: float, hi: float) -> None:
    """Raise ``FrameDecodeError`` for a calibration outside ``limits`` (it would corrupt every frame)."""
    problem = limits.rigid_transform_problem(extrinsic, limits.MAX_EXTRINSIC_TRANSLATION_M)
    if problem:
        raise FrameDecodeError(f"{name} calibration extrinsic: {problem}")
    for values, field_name in ((inclinations, "beam_inclinations"), (np.array([lo, hi]), "beam_inclination_min/max")):
        problem = None if values is None else limits.inclinations_problem(values, field_name)
        if problem:
            raise FrameDecodeError(f"{name} calibration {problem}")
    if not (lo < hi if inclinations is None else lo <= hi):
        raise FrameDecodeError(f"{name} calibration beam_inclination_min {lo!r} is not below beam_inclination_max {hi!r}")


def _laser(buf: memoryview) -> LaserReturns:
    fields = group_fields(buf)
    if 1 not in fields:
        raise FrameDecodeError("a lasers entry has no name (Laser.name)")
    laser = LaserReturns(_laser_name(*fields[1][-1], 1))
    for number, return_index in ((2, 1), (3, 2)):
        if number not in fields:
            continue
        ri = group_fields(as_bytes(*fields[number][-1], number))
        if 2 in ri:
            laser.range_images[return_index] = as_bytes(*ri[2][-1], 2)
        if return_index == 1 and 4 in ri:
            laser.pixel_pose = as_bytes(*ri[4][-1], 4)
    return laser


def decode_labels(messages: list[memoryview]) -> dict[str, np.ndarray]:
    """Columns of the 3D laser labels: box (M, 7), type, id, points, difficulty."""
    m = len(messages)
    box = np.zeros((m, 7), dtype=np.float64)
    types = np.zeros(m, dtype=np.int64)
    ids = []
    points = np.zeros(m, dtype=np.int64)
    top_points = np.zeros(m, dtype=np.int64)
    detection = np.zeros(m, dtype=np.int64)
    tracking = np.zeros(m, dtype=np.int64)
    speed = np.zeros((m, 2), dtype=np.float64)
    # Label.Box fields -> column of (x, y, z, length, width, height, heading)
    box_column = {1: 0, 2: 1, 3: 2, 5: 3, 4: 4, 6: 5, 7: 6}
    for i, message in enumerate(messages):
        label_id = ""
        for number, wire_type, value in iter_fields(message):
            if number == 1:
                for bn, bw, bv in iter_fields(as_bytes(wire_type, value, number)):
                    if bn in box_column:
                        box[i, box_column[bn]] = as_double(bw, bv, bn)
            elif number == 2:
                for mn, mw, mv in iter_fields(as_bytes(wire_type, value, number)):
                    if mn in (1, 2):
                        speed[i, mn - 1] = as_double(mw, mv, mn)
            elif number == 3:
                types[i] = as_int(wire_type, value, number)
            elif number == 4:
                label_id = as_str(wire_type, value, number)
            elif number == 5:
                detection[i] = as_int(wire_type, value, number)
            elif number == 6:
                tracking[i] = as_int(wire_type, value, number)
            elif number == 7:
                points[i] = as_int(wire_type, value, number)
            elif number == 13:
                top_points[i] = as_int(wire_type, value, number)
        ids.append(label_id)
    return {
        "box": box,
        "type": types,
        "id": np.array(ids, dtype=str) if ids else np.zeros(0, dtype=str),
        "num_lidar_points_in_box": points,
        "num_top_lidar_points_in_box": top_points,
        "detection_difficulty_level": detection,
        "tracking_difficulty_level": tracking,
        "speed": speed,
    }


_PEEK_BYTES = 64  # inflated bytes that hold a MatrixFloat's data field header (after a shape, if first)
_PEEK_INPUT = 4096  # compressed bytes that usually yield them
_SHAPE_BYTES = 64  # room for the MatrixShape field after the data (3 dims: at most 3 x 11 + 2 bytes)


def _declared_size(head: bytes) -> int:
    """Most bytes a serialized MatrixFloat starting with ``head`` can take: up to its data, the data's
    declared length, then at most a shape. Unpacked data (never written by WOD) gets the global bound."""
    buf = memoryview(head)
    pos = 0
    while pos < len(buf):
        tag, pos = read_varint(buf, pos)
        if tag & 7 != LENGTH:
            return limits.MAX_MATRIX_BYTES
        size, pos = read_varint(buf, pos)
        if tag >> 3 == 1:
            return pos + size + _SHAPE_BYTES
        pos += size
    return pos + _SHAPE_BYTES


def inflate_bounded(blob: bytes | memoryview, what: str) -> bytes:
    """Inflate a zlib-compressed ``MatrixFloat``, never past the size its first bytes declare.

    A stream that inflates to more (a zip bomb) or declares more than
    ``limits.MAX_MATRIX_BYTES`` is refused after at most that many bytes.
    """
    try:
        peek = isal_zlib.decompressobj()
        head = peek.decompress(blob[:_PEEK_INPUT], _PEEK_BYTES)
        if len(head) < _PEEK_BYTES and not peek.eof and len(blob) > _PEEK_INPUT:
            head = isal_zlib.decompressobj().decompress(blob, _PEEK_BYTES)
        try:
            limit = _declared_size(head)
        except WireError as exc:
            raise FrameDecodeError(f"{what} is not a MatrixFloat ({exc})") from None
        if limit > limits.MAX_MATRIX_BYTES:
            raise FrameDecodeError(f"{what} declares {limit} bytes, more than the {limits.MAX_MATRIX_BYTES} allowed")
        inflater = isal_zlib.decompressobj()
        raw = inflater.decompress(blob, limit + 1)
    except isal_zlib.error as exc:
        raise FrameDecodeError(f"corrupt zlib data in {what} ({exc})") from None
    if len(raw) > limit:
        raise FrameDecodeError(f"{what} inflates to more than the {limit} bytes its MatrixFloat declares")
    if not inflater.eof:
        raise FrameDecodeError(f"corrupt zlib data in {what} (incomplete or truncated stream)")
    return raw


def inflate_matrix(blob: bytes | memoryview, channels: int, what: str) -> np.ndarray:
    """Inflate a zlib-compressed ``MatrixFloat`` into a float32 (H, W, channels) array."""
    raw = inflate_bounded(blob, what)
    try:
        fields = group_fields(memoryview(raw))
        data = repeated_floats(fields.get(1, []), 1)
        dims = repeated_ints(group_fields(as_bytes(*fields[2][-1], 2)).get(1, []), 1) if 2 in fields else []
    except WireError as exc:
        raise FrameDecodeError(f"{what} is not a MatrixFloat ({exc})") from None
    return shaped_matrix(data, dims, channels, what)


def shaped_matrix(data: np.ndarray, dims, channels: int, what: str) -> np.ndarray:
    """Flat float32 ``data`` as the (H, W, channels) array its declared shape ``dims`` says; a
    ``FrameDecodeError`` unless ``dims`` is [H, W, channels] (all > 0) and ``data`` holds H * W * channels values."""
    dims = [int(d) for d in dims]
    if len(dims) != 3 or dims[2] != channels or min(dims) <= 0:
        raise FrameDecodeError(f"{what} has shape {dims}, expected [H, W, {channels}]")
    if data.size != dims[0] * dims[1] * dims[2]:
        raise FrameDecodeError(f"{what} holds {data.size} floats, its shape {dims} needs {dims[0] * dims[1] * dims[2]}")
    return data.reshape(dims)
