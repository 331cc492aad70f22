"""Build WOD Frame records with chosen values (valid CRCs, hostile numbers) for the hardening tests and the fuzzer.

Extends the independent protobuf / TFRecord writer of ``test_waymo_records``
(field numbers from WOD's dataset.proto and label.proto). ``FrameSpec`` is a
frame as plain numbers (the real segment's calibrations and pose, small
range images cut from its real ones) that ``encode`` serializes; the
``with_*`` functions edit one part of a real serialized record and leave the
rest byte for byte.
"""
from __future__ import annotations

import copy
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

from test_waymo_records import pb_encode, pb_fields, pb_len, read_payloads, write_tfrecord  # noqa: F401 (re-exported)

LASERS = {"TOP": 1, "FRONT": 2, "SIDE_LEFT": 3, "SIDE_RIGHT": 4, "REAR": 5}


def pb_double(number: int, value: float) -> tuple[int, int, bytes]:
    return (number, 1, struct.pack("<d", value))


def pb_doubles(number: int, values) -> tuple[int, int, bytes]:
    return pb_len(number, np.asarray(values, dtype="<f8").tobytes())


def doubles(message: bytes, number: int = 1) -> np.ndarray:
    """A ``repeated double`` field of a message, packed or not."""
    return np.frombuffer(b"".join(v for f, _, v in pb_fields(message) if f == number), dtype="<f8").copy()


def matrix_float(array: np.ndarray, dims=None) -> bytes:
    """A serialized ``MatrixFloat`` (packed data, then the shape) of a float32 array."""
    dims = array.shape if dims is None else dims
    shape = pb_encode([(1, 0, int(d)) for d in dims])
    return pb_encode([pb_len(1, np.ascontiguousarray(array, dtype="<f4").tobytes()), pb_len(2, shape)])


def compress_matrix(array: np.ndarray, dims=None) -> bytes:
    return zlib.compress(matrix_float(array, dims))


def inflate_matrix(blob: bytes) -> np.ndarray:
    """The float32 array of a compressed ``MatrixFloat`` (test-side decoding)."""
    fields = pb_fields(zlib.decompress(blob))
    data = next(v for f, _, v in fields if f == 1)
    dims = [v for f, _, v in pb_fields(next(v for f, _, v in fields if f == 2))]
    return np.frombuffer(data, dtype="<f4").reshape(dims).copy()


# -- edits of a real serialized Frame --------------------------------------------------------
def _edit(fields, number: int, pick, change):
    """Fields with ``change(value)`` applied to each length-delimited ``number`` entry that ``pick(i, value)`` selects."""
    out, seen = [], 0
    for f, w, v in fields:
        if f == number and w == 2:
            if pick(seen, v):
                v = change(v)
            seen += 1
        out.append((f, w, v))
    return out


def _is_laser(laser_id: int):
    return lambda _, value: any(f == 1 and v == laser_id for f, _, v in pb_fields(value))


def with_calibration(frame: bytes, laser: str, change) -> bytes:
    """The Frame with ``change(calibration fields) -> fields`` applied to ``laser``'s context calibration."""
    def context(value):
        return pb_encode(_edit(pb_fields(value), 3, _is_laser(LASERS[laser]), lambda c: pb_encode(change(pb_fields(c)))))

    return pb_encode(_edit(pb_fields(frame), 1, lambda i, v: True, context))


def set_field(fields, number: int, *entries):
    """``fields`` with every ``number`` entry replaced by ``entries`` (at the first one's place, else appended)."""
    out, placed = [], False
    for f, w, v in fields:
        if f == number:
            if not placed:
                out.extend(entries)
                placed = True
            continue
        out.append((f, w, v))
    return out if placed else out + list(entries)


def with_pose(frame: bytes, matrix) -> bytes:
    """The Frame with its vehicle pose replaced by the 16 values of ``matrix``."""
    pose = pb_encode([pb_doubles(1, np.ravel(matrix))])
    return pb_encode(set_field(pb_fields(frame), 3, pb_len(3, pose)))


def with_label(frame: bytes, index: int, change) -> bytes:
    """The Frame with ``change(label fields) -> fields`` applied to laser label ``index``."""
    return pb_encode(_edit(pb_fields(frame), 6, lambda i, v: i == index, lambda v: pb_encode(change(pb_fields(v)))))


def with_box_value(frame: bytes, index: int, box_field: int, value: float) -> bytes:
    """The Frame with field ``box_field`` (label.proto Box: 1..3 centre, 4 width, 5 length, 6 height, 7 heading) set."""
    def change(label):
        return _edit(label, 1, lambda i, v: True, lambda box: pb_encode(set_field(pb_fields(box), box_field, pb_double(box_field, value))))

    return with_label(frame, index, change)


def laser_range_image(frame: bytes, laser: str, ri_field: int, field_number: int = 2) -> bytes:
    """The compressed bytes of a laser's return (``ri_field`` 2: first, 3: second); ``field_number`` 4: pixel pose."""
    for f, _, value in pb_fields(frame):
        if f == 5 and _is_laser(LASERS[laser])(0, value):
            ri = next(v for g, _, v in pb_fields(value) if g == ri_field)
            return next(v for g, _, v in pb_fields(ri) if g == field_number)
    raise AssertionError(f"no {laser} laser")


def with_range_image(frame: bytes, laser: str, ri_field: int, blob: bytes, field_number: int = 2) -> bytes:
    """The Frame with a laser's return ``ri_field`` (2, 3) field ``field_number`` (2: image, 4: pixel pose) replaced."""
    def laser_entry(value):
        return pb_encode(_edit(pb_fields(value), ri_field, lambda i, v: True,
                               lambda ri: pb_encode(set_field(pb_fields(ri), field_number, pb_len(field_number, blob)))))

    return pb_encode(_edit(pb_fields(frame), 5, _is_laser(LASERS[laser]), laser_entry))


def without_field(frame: bytes, number: int) -> bytes:
    return pb_encode([(f, w, v) for f, w, v in pb_fields(frame) if f != number])


# -- a small frame from plain numbers ----------------------------------------------------
@dataclass
class FrameSpec:
    """A Frame as numbers: real calibrations and pose, range images cut from the real ones, real labels.

    ``calibrations[laser]``: {"extrinsic": (16,), "beams": (H,) or None, "min": float, "max": float}.
    ``images[(laser, ret)]``: float32 [H, W, 4]; ``pixel_pose``: float32 [64, W, 6] (TOP).
    ``labels``: {"box": {field: value}, "speed": (2,), "ints": {field: value}, "id": str}.
    """

    context_name: str
    timestamp: int
    pose: np.ndarray
    calibrations: dict[str, dict]
    images: dict[tuple[str, int], np.ndarray]
    pixel_pose: np.ndarray
    labels: list[dict] = field(default_factory=list)
    compressed: dict[tuple[str, int], bytes] = field(default_factory=dict)
    """Compressed bytes overriding ``images`` (and ("TOP", 0) the pixel pose), for byte-level damage."""

    def copy(self) -> "FrameSpec":
        return copy.deepcopy(self)

    def compressed_image(self, key: tuple[str, int]) -> bytes:
        if key in self.compressed:
            return self.compressed[key]
        return compress_matrix(self.pixel_pose if key == ("TOP", 0) else self.images[key])

    def encode(self) -> bytes:
        calibrations = []
        for name, c in self.calibrations.items():
            entry = [(1, 0, LASERS[name])]
            if c["beams"] is not None:
                entry.append(pb_doubles(2, c["beams"]))
            entry += [pb_double(3, c["min"]), pb_double(4, c["max"]), pb_len(5, pb_encode([pb_doubles(1, c["extrinsic"])]))]
            calibrations.append(pb_len(3, pb_encode(entry)))
        context = pb_encode([pb_len(1, self.context_name.encode()), *calibrations])
        lasers = []
        for name in self.calibrations:
            first = [pb_len(2, self.compressed_image((name, 1)))]
            if name == "TOP":
                first.append(pb_len(4, self.compressed_image(("TOP", 0))))
            second = [pb_len(2, self.compressed_image((name, 2)))]
            lasers.append(pb_len(5, pb_encode([(1, 0, LASERS[name]), pb_len(2, pb_encode(first)), pb_len(3, pb_encode(second))])))
        labels = []
        for label in self.labels:
            box = pb_encode([pb_double(f, v) for f, v in label["box"].items()])
            metadata = pb_encode([pb_double(1, label["speed"][0]), pb_double(2, label["speed"][1])])
            ints = [(f, 0, v) for f, v in label["ints"].items()]
            labels.append(pb_len(6, pb_encode([pb_len(1, box), pb_len(2, metadata), pb_len(4, label["id"].encode()), *ints])))
        pose = pb_encode([pb_doubles(1, self.pose)])
        return pb_encode([pb_len(1, context), (2, 0, self.timestamp), pb_len(3, pose), *lasers, *labels])


def small_spec(payload: bytes, width: int = 8, rows: int = 4) -> FrameSpec:
    """A small FrameSpec from a real record: its context numbers, pose and first two labels, with TOP images
    cut to ``width`` columns (all 64 rows) and the other lasers' to ``rows`` x ``width``."""
    fields = pb_fields(payload)
    context = next(v for f, _, v in fields if f == 1)
    name = next(v for f, _, v in pb_fields(context) if f == 1).decode()
    calibrations = {}
    for f, _, value in pb_fields(context):
        if f != 3:
            continue
        c = {g: v for g, _, v in pb_fields(value)}
        laser = next(k for k, i in LASERS.items() if i == c[1])
        calibrations[laser] = {
            "extrinsic": doubles(c[5]),
            "beams": doubles(value, 2) if 2 in c and len(c[2]) else None,
            "min": struct.unpack("<d", c[3])[0],
            "max": struct.unpack("<d", c[4])[0],
        }
    calibrations = dict(sorted(calibrations.items(), key=lambda kv: LASERS[kv[0]]))
    pose = doubles(next(v for f, _, v in fields if f == 3))
    images = {}
    for laser in calibrations:
        for ret, ri_field in ((1, 2), (2, 3)):
            image = inflate_matrix(laser_range_image(payload, laser, ri_field))
            # the columns around the front (W/2), where both returns have points
            mid = image.shape[1] // 2
            cut = image[:, mid : mid + width] if laser == "TOP" else image[:: image.shape[0] // rows, mid : mid + width]
            images[(laser, ret)] = np.ascontiguousarray(cut)
    full_pose = inflate_matrix(laser_range_image(payload, "TOP", 2, field_number=4))
    mid = full_pose.shape[1] // 2
    pixel_pose = np.ascontiguousarray(full_pose[:, mid : mid + width])
    labels = []
    for f, _, value in fields:
        if f != 6 or len(labels) == 2:
            continue
        label = {"box": {}, "speed": [0.0, 0.0], "ints": {}, "id": ""}
        for g, w, v in pb_fields(value):
            if g == 1:
                label["box"] = {b: struct.unpack("<d", bv)[0] for b, _, bv in pb_fields(v)}
            elif g == 2:
                for m, _, mv in pb_fields(v):
                    if m in (1, 2):
                        label["speed"][m - 1] = struct.unpack("<d", mv)[0]
            elif g == 4:
                label["id"] = v.decode()
            elif w == 0:
                label["ints"][g] = v
        labels.append(label)
    timestamp = next(v for f, _, v in fields if f == 2)
    return FrameSpec(name, timestamp, pose, calibrations, images, pixel_pose, labels)
