"""TFRecord framing, Frame decoding and bad input, on corrupted copies of the conformance segment.

The test builds its corrupt inputs with its own small protobuf / TFRecord
writer (from the wire-format and TFRecord specs), not with rangekit's.
"""
from __future__ import annotations

import struct
import zlib

import crc32c
import numpy as np
import pytest

from rangekit import InputError
from rangekit.io.waymo import WaymoSegment, frame_boxes, masked_crc32c, parse_frame
from rangekit.io.waymo.frame import FrameDecodeError
from rangekit.io.waymo.tfrecord import TFRecordFile


# -- a minimal independent protobuf / TFRecord toolkit ---------------------------------------
def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, pos


def pb_fields(buf: bytes) -> list[tuple[int, int, object]]:
    """(field, wire type, value) of a message; length-delimited and fixed values as bytes."""
    out, pos = [], 0
    while pos < len(buf):
        tag, pos = _read_varint(buf, pos)
        field, wire = tag >> 3, tag & 7
        if wire == 0:
            value, pos = _read_varint(buf, pos)
        elif wire == 2:
            size, pos = _read_varint(buf, pos)
            value, pos = buf[pos : pos + size], pos + size
        else:
            size = 8 if wire == 1 else 4
            value, pos = buf[pos : pos + size], pos + size
        out.append((field, wire, value))
    return out


def pb_encode(fields: list[tuple[int, int, object]]) -> bytes:
    out = bytearray()
    for field, wire, value in fields:
        out += _varint(field << 3 | wire)
        if wire == 0:
            out += _varint(value)
        elif wire == 2:
            out += _varint(len(value)) + value
        else:
            out += value
    return bytes(out)


def pb_len(field: int, payload: bytes) -> tuple[int, int, bytes]:
    return (field, 2, payload)


def tfrecord_crc(data: bytes) -> int:
    crc = crc32c.crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def write_tfrecord(path, payloads: list[bytes]) -> None:
    with open(path, "wb") as f:
        for data in payloads:
            header = struct.pack("<Q", len(data))
            f.write(header + struct.pack("<I", tfrecord_crc(header)) + data + struct.pack("<I", tfrecord_crc(data)))


def read_payloads(path) -> list[bytes]:
    blob, pos, out = path.read_bytes(), 0, []
    while pos < len(blob):
        (length,) = struct.unpack_from("<Q", blob, pos)
        out.append(blob[pos + 12 : pos + 12 + length])
        pos += 16 + length
    return out


def replace_range_image(frame: bytes, new_compressed: bytes, laser: int, ri_field: int, field_number: int = 2) -> bytes:
    """The Frame with a field of laser ``laser``'s ri_return (``ri_field`` 2: first, 3: second) replaced
    (``field_number`` 2: range image, 4: pixel pose)."""
    fields = []
    for field, wire, value in pb_fields(frame):
        if field == 5:  # Frame.lasers
            parts = pb_fields(value)
            if any(f == 1 and v == laser for f, _, v in parts):  # Laser.name
                rebuilt = []
                for f, w, v in parts:
                    if f == ri_field:
                        v = pb_encode([(rf, rw, new_compressed if rf == field_number else rv) for rf, rw, rv in pb_fields(v)])
                    rebuilt.append((f, w, v))
                value = pb_encode(rebuilt)
        fields.append((field, wire, value))
    return pb_encode(fields)


def replace_top_return1(frame: bytes, new_compressed: bytes, field_number: int = 2) -> bytes:
    """The Frame with a field of the TOP laser's ri_return1 replaced (2: range image, 4: pixel pose)."""
    return replace_range_image(frame, new_compressed, laser=1, ri_field=2, field_number=field_number)


def range_image_compressed(frame: bytes, laser: int, ri_field: int) -> bytes:
    for field, _, value in pb_fields(frame):
        if field == 5 and any(f == 1 and v == laser for f, _, v in pb_fields(value)):
            ri = next(v for f, _, v in pb_fields(value) if f == ri_field)
            return next(v for f, _, v in pb_fields(ri) if f == 2)
    raise AssertionError(f"no laser {laser}")


def top_return1_compressed(frame: bytes) -> bytes:
    return range_image_compressed(frame, laser=1, ri_field=2)


@pytest.fixture(scope="module")
def payloads(waymo_dir):
    return read_payloads(waymo_dir / "segment.tfrecord")


def _expect_error(path, record: int, *words: str):
    with pytest.raises(InputError) as info:
        segment = WaymoSegment(path)
        for i in range(len(segment)):
            segment[i]
    error = info.value
    assert error.path == str(path) and error.record == f"record {record}"
    message = str(error)
    assert str(path) in message and f"record {record}" in message
    for word in words:
        assert word in message, message
    return error


# -- framing ---------------------------------------------------------------------------------
def test_masked_crc_matches_the_crc32c_check_value():
    # CRC-32C("123456789") = 0xE3069283 (the standard check value); TFRecord masks it.
    crc = 0xE3069283
    assert crc32c.crc32c(b"123456789") == crc
    assert masked_crc32c(b"123456789") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def test_offset_index_and_random_access(waymo_dir, payloads):
    records = TFRecordFile(waymo_dir / "segment.tfrecord")
    offsets = records.offsets()
    assert [length for _, length in offsets] == [len(p) for p in payloads]
    assert offsets[0][0] == 12 and offsets[1][0] == 12 + len(payloads[0]) + 16
    assert bytes(records.read(1)) == payloads[1] and bytes(records.read(0)) == payloads[0]
    assert [bytes(p) for p in records] == payloads


def test_reads_are_bounded_by_one_record(waymo_dir, payloads, monkeypatch):
    """Streaming: no read asks for more than one record's bytes (a 1 GB segment is never loaded whole)."""
    import os

    sizes = []
    real, real_v = os.pread, os.preadv

    def spy(fd, size, offset):
        sizes.append(size)
        return real(fd, size, offset)

    def spy_v(fd, buffers, offset):
        sizes.append(sum(len(b) for b in buffers))
        return real_v(fd, buffers, offset)

    monkeypatch.setattr(os, "pread", spy)
    monkeypatch.setattr(os, "preadv", spy_v)
    segment = WaymoSegment(waymo_dir / "segment.tfrecord", workers=1)
    frames = list(segment)
    assert len(frames) == 2
    assert max(sizes) == max(len(p) for p in payloads) + 4  # one record's payload and CRC at a time


def test_truncated_file(tmp_path, waymo_dir):
    data = (waymo_dir / "segment.tfrecord").read_bytes()
    path = tmp_path / "truncated.tfrecord"
    path.write_bytes(data[: len(data) - 1000])
    _expect_error(path, 1, "truncated")
    segment = WaymoSegment(path, skip_bad=True)
    assert len(segment) == 1 and segment[0].record == 0
    assert [r for r, _ in segment.skipped] == [1] and "truncated" in segment.skipped[0][1]


def test_payload_crc_mismatch(tmp_path, waymo_dir, payloads):
    data = bytearray((waymo_dir / "segment.tfrecord").read_bytes())
    data[12 + 5000] ^= 0x01  # one bit inside record 0's data
    path = tmp_path / "crc.tfrecord"
    path.write_bytes(bytes(data))
    _expect_error(path, 0, "CRC mismatch", "data")
    segment = WaymoSegment(path, skip_bad=True)
    assert len(segment) == 1
    assert segment[0].timestamp_micros == parse_frame(payloads[1]).timestamp_micros
    assert segment.skipped[0][0] == 0
    streamed = WaymoSegment(path, skip_bad=True)
    assert [f.record for f in streamed] == [1] and [r for r, _ in streamed.skipped] == [0]


def test_length_crc_mismatch(tmp_path, waymo_dir, payloads):
    data = bytearray((waymo_dir / "segment.tfrecord").read_bytes())
    second = 12 + len(payloads[0]) + 4
    data[second + 8] ^= 0xFF  # the length CRC of record 1
    path = tmp_path / "length.tfrecord"
    path.write_bytes(bytes(data))
    _expect_error(path, 1, "CRC mismatch", "length")
    segment = WaymoSegment(path, skip_bad=True)
    assert len(segment) == 1 and segment.skipped[0][0] == 1


# -- decoding --------------------------------------------------------------------------------
def test_corrupt_zlib_data(tmp_path, payloads):
    blob = bytearray(top_return1_compressed(payloads[0]))
    blob[len(blob) // 2 : len(blob) // 2 + 64] = bytes(64)
    path = tmp_path / "zlib.tfrecord"
    write_tfrecord(path, [replace_top_return1(payloads[0], bytes(blob)), payloads[1]])
    _expect_error(path, 0, "corrupt zlib data", "TOP return 1 range image")
    segment = WaymoSegment(path, skip_bad=True)
    assert len(segment) == 1 and segment[0].record == 1
    assert "zlib" in segment.skipped[0][1]


def test_range_image_shape_must_match_calibration(tmp_path, payloads):
    matrix = pb_fields(zlib.decompress(top_return1_compressed(payloads[0])))
    data = next(v for f, _, v in matrix if f == 1)
    rows = np.frombuffer(data, dtype="<f4").reshape(64, 2650, 4)[:63]  # drop the lowest beam
    shape = pb_encode([(1, 0, 63), (1, 0, 2650), (1, 0, 4)])
    smaller = zlib.compress(pb_encode([pb_len(1, rows.tobytes()), pb_len(2, shape)]))
    path = tmp_path / "shape.tfrecord"
    write_tfrecord(path, [payloads[0], replace_top_return1(payloads[1], smaller)])
    _expect_error(path, 1, "63 rows", "64 beam inclinations")
    segment = WaymoSegment(path, skip_bad=True)
    assert len(segment) == 1 and segment.skipped[0][0] == 1


def test_returns_of_one_laser_must_share_a_shape(tmp_path, payloads):
    """FRONT's second return one column narrower than its first: its calibration cannot tell, the comparison does."""
    matrix = pb_fields(zlib.decompress(range_image_compressed(payloads[0], laser=2, ri_field=3)))
    data = next(v for f, _, v in matrix if f == 1)
    narrower = np.frombuffer(data, dtype="<f4").reshape(200, 600, 4)[:, :599]
    shape = pb_encode([(1, 0, 200), (1, 0, 599), (1, 0, 4)])
    blob = zlib.compress(pb_encode([pb_len(1, np.ascontiguousarray(narrower).tobytes()), pb_len(2, shape)]))
    path = tmp_path / "returns.tfrecord"
    write_tfrecord(path, [replace_range_image(payloads[0], blob, laser=2, ri_field=3), payloads[1]])
    for workers in (1, 2):
        with pytest.raises(InputError, match=r"FRONT return 2 range image is \(200, 599\), return 1 is \(200, 600\)"):
            WaymoSegment(path, workers=workers)[0]
    segment = WaymoSegment(path, skip_bad=True)
    assert len(segment) == 1 and segment.skipped[0][0] == 0


def _with_bad_label(frame: bytes) -> bytes:
    """The Frame with its first laser label's type as a length-delimited field (a varint is due)."""
    fields, done = [], False
    for field, wire, value in pb_fields(frame):
        if field == 6 and not done:
            value, done = pb_encode([pb_len(3, b"x")]), True
        fields.append((field, wire, value))
    return pb_encode(fields)


@pytest.mark.parametrize("damage", ["two images", "label and image"])
def test_a_record_with_several_problems_reports_the_same_one_every_way(tmp_path, payloads, damage):
    """1 or 2 threads, checked up front (len with skip_bad) or while iterating: the same first problem."""
    frame = replace_range_image(payloads[0], b"bad", laser=1, ri_field=3)  # TOP return 2, decoded late
    frame = replace_range_image(frame, b"bad", laser=2, ri_field=2) if damage == "two images" else _with_bad_label(frame)
    path = tmp_path / "several.tfrecord"
    write_tfrecord(path, [frame, payloads[1]])
    reasons = set()
    for workers in (1, 2):
        with pytest.raises(InputError) as info:
            WaymoSegment(path, workers=workers)[0]
        reasons.add(info.value.reason)
        checked = WaymoSegment(path, skip_bad=True, workers=workers)
        assert len(checked) == 1
        streamed = WaymoSegment(path, skip_bad=True, workers=workers)
        assert [f.record for f in streamed] == [1]
        reasons |= {checked.skipped[0][1], streamed.skipped[0][1]}
    assert len(reasons) == 1, reasons
    assert ("FRONT return 1" if damage == "two images" else "malformed laser label") in reasons.pop()


def test_matrix_size_must_match_its_shape(tmp_path, payloads):
    shape = pb_encode([(1, 0, 64), (1, 0, 2650), (1, 0, 4)])
    short = zlib.compress(pb_encode([pb_len(1, bytes(4 * 100)), pb_len(2, shape)]))
    path = tmp_path / "size.tfrecord"
    write_tfrecord(path, [replace_top_return1(payloads[0], short)])
    _expect_error(path, 0, "holds 100 floats")


def test_pixel_pose_with_nan_is_an_input_error(tmp_path, payloads):
    shape = pb_encode([(1, 0, 64), (1, 0, 2650), (1, 0, 6)])
    pose = np.zeros((64, 2650, 6), dtype="<f4")
    pose[3, 7, 2] = np.nan
    blob = zlib.compress(pb_encode([pb_len(1, pose.tobytes()), pb_len(2, shape)]))
    path = tmp_path / "pose.tfrecord"
    write_tfrecord(path, [replace_top_return1(payloads[0], blob, field_number=4)])
    _expect_error(path, 0, "TOP range image pose", "non-finite")


@pytest.mark.parametrize(
    "payload, words",
    [
        (b"\x00\x01\x02 definitely not a protobuf", ("not a WOD Frame",)),
        # a well-formed tf.train.Example-like message: field 1 = features map, no pose, no lasers
        (pb_encode([pb_len(1, pb_encode([pb_len(1, pb_encode([pb_len(1, b"key")]))]))]), ("not a WOD Frame", "no")),
    ],
)
def test_record_that_is_not_a_frame(tmp_path, payloads, payload, words):
    path = tmp_path / "foreign.tfrecord"
    write_tfrecord(path, [payloads[0], payload])
    _expect_error(path, 1, *words)
    segment = WaymoSegment(path, skip_bad=True)
    assert len(segment) == 1 and segment.skipped[0][0] == 1


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        WaymoSegment(tmp_path / "absent.tfrecord")


# -- labels ---------------------------------------------------------------------------------
def _double(field: int, value: float) -> tuple[int, int, bytes]:
    return (field, 1, struct.pack("<d", value))


def test_label_fields_follow_label_proto():
    """A hand-encoded Label (label.proto field numbers) decodes into the right box columns."""
    box = pb_encode([_double(1, 1.5), _double(2, -2.5), _double(3, 0.75), _double(5, 4.5), _double(4, 1.9), _double(6, 1.6), _double(7, 0.3)])
    label = pb_encode([pb_len(1, box), (3, 0, 4), pb_len(4, b"track-7"), (5, 0, 0), (7, 0, 3)])
    transform = pb_encode([_double(1, float(v)) for v in np.eye(4).ravel()])
    calibration = pb_encode([(1, 0, 1), pb_len(5, transform), _double(3, -0.3), _double(4, 0.04)])
    context = pb_encode([pb_len(1, b"ctx"), pb_len(3, calibration)])
    laser = pb_encode([(1, 0, 1)])
    frame = pb_encode([pb_len(1, context), (2, 0, 123), pb_len(3, transform), pb_len(5, laser), pb_len(6, label)])
    record = parse_frame(frame)
    boxes = frame_boxes(record.labels)
    assert np.array_equal(boxes.params, [[1.5, -2.5, 0.75, 4.5, 1.9, 1.6, 0.3]])  # length is field 5, width 4
    assert list(boxes.class_names) == ["Cyclist"] and list(boxes.attrs["id"]) == ["track-7"]
    assert list(boxes.difficulty) == [2]  # 3 points <= 5: LEVEL_2
    assert record.timestamp_micros == 123 and record.context_name == "ctx"
    calib = record.calibrations["TOP"]
    assert calib.beam_inclinations is None and (calib.beam_inclination_min, calib.beam_inclination_max) == (-0.3, 0.04)
    with pytest.raises(FrameDecodeError, match="range image"):
        from rangekit.io.waymo.images import inflate_return

        inflate_return(record, "TOP", 1)


def test_real_labels(waymo_dir):
    segment = WaymoSegment(waymo_dir / "segment.tfrecord")
    frame = segment[0]
    boxes = frame.boxes
    assert len(boxes) == 75  # the conformance segment carries 75 labels
    assert set(boxes.class_names) <= {"Vehicle", "Pedestrian", "Sign", "Cyclist"}
    points = boxes.attrs["num_lidar_points_in_box"]
    level = boxes.attrs["detection_difficulty_level"]
    assert np.array_equal(boxes.difficulty == 2, (level == 2) | (points <= 5))
    assert set(np.unique(boxes.difficulty)) <= {1, 2}
    assert len(set(boxes.attrs["id"])) == 75  # track ids are unique within a frame
    rotation = frame.pose[:3, :3]
    assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    assert segment[1].timestamp_micros > frame.timestamp_micros


def test_boxes_enclose_the_decoded_points(waymo_dir):
    """The labels and the range images share the vehicle frame: boxes with many lidar points hold many points."""
    from rangekit.boxes import points_in_boxes

    frame = WaymoSegment(waymo_dir / "segment.tfrecord")[0]
    owner = points_in_boxes(frame.points[:, :3], frame.boxes.params)
    inside = np.bincount(owner[owner >= 0], minlength=len(frame.boxes))
    labelled = frame.boxes.attrs["num_lidar_points_in_box"]
    assert np.corrcoef(labelled, inside)[0, 1] > 0.8
    biggest = int(np.argmax(labelled))
    assert inside[biggest] > 0.5 * labelled[biggest]


def _child_decode(segment, queue):
    frame = segment[1]
    queue.put(float(frame.range_images[("TOP", 1)].tensor.sum(dtype=np.float64)))


def test_segment_survives_fork_and_pickle(waymo_dir):
    """Data loaders fork or pickle datasets: the decoding threads and file handle are recreated."""
    import multiprocessing
    import pickle

    segment = WaymoSegment(waymo_dir / "segment.tfrecord", lasers=("TOP",), workers=2)
    expected = float(segment[1].range_images[("TOP", 1)].tensor.sum(dtype=np.float64))  # pool and fd now exist
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_child_decode, args=(segment, queue))
    child.start()
    got = queue.get(timeout=120)
    child.join(timeout=120)
    assert child.exitcode == 0 and got == expected
    clone = pickle.loads(pickle.dumps(segment))
    assert float(clone[1].range_images[("TOP", 1)].tensor.sum(dtype=np.float64)) == expected


def test_a_folder_is_not_a_segment(tmp_path):
    with pytest.raises(InputError, match="is a folder; expected a .tfrecord segment"):
        WaymoSegment(tmp_path)
