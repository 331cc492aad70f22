"""Hostile and corrupt values behind valid CRCs: each is an InputError naming the file, record and field.

The records are real ones of the conformance segment with one value changed,
rewritten with valid CRCs by the tests' own protobuf / TFRecord writer
(``waymo_builder``), so only the value checks can catch them.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest

from rangekit import InputError
from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.io.waymo import WaymoSegment
from waymo_builder import (
    compress_matrix,
    inflate_matrix,
    laser_range_image,
    pb_double,
    pb_doubles,
    pb_encode,
    pb_fields,
    pb_len,
    read_payloads,
    set_field,
    with_box_value,
    with_calibration,
    with_label,
    with_pose,
    with_range_image,
    write_tfrecord,
)


@pytest.fixture(scope="module")
def payloads(waymo_dir):
    return read_payloads(waymo_dir / "segment.tfrecord")


def _segment_file(tmp_path, records, name="hostile.tfrecord"):
    path = tmp_path / name
    write_tfrecord(path, records)
    return path


def _expect(path, record: int, *words: str, lasers=("TOP",)) -> InputError:
    """Decoding record ``record`` raises an InputError naming the file, the record and ``words``; skip_bad skips it."""
    with pytest.raises(InputError) as info:
        segment = WaymoSegment(path, lasers=lasers, workers=1)
        for i in range(len(segment)):
            segment[i]
    error = info.value
    assert error.path == str(path) and error.record == f"record {record}", str(error)
    for word in words:
        assert word in error.reason, error.reason
    for check_first in (True, False):  # len() checks every record first; iterating checks as it goes
        skipping = WaymoSegment(path, skip_bad=True, lasers=lasers, workers=2)
        frames = [skipping[i] for i in range(len(skipping))] if check_first else list(skipping)
        assert [r for r, _ in skipping.skipped] == [record]
        assert record not in [f.record for f in frames]
    return error


def _flip_bit(blob: bytes, offset: int, bit: int) -> bytes:
    data = bytearray(blob)
    data[offset] ^= 1 << bit
    return bytes(data)


def _top_beams(payload: bytes) -> np.ndarray:
    context = next(v for f, _, v in pb_fields(payload) if f == 1)
    for f, _, v in pb_fields(context):
        if f == 3 and any(g == 1 and x == 1 for g, _, x in pb_fields(v)):
            return np.frombuffer(b"".join(x for g, _, x in pb_fields(v) if g == 2), dtype="<f8")
    raise AssertionError("no TOP calibration")


# -- calibrations ---------------------------------------------------------------------------
@pytest.mark.parametrize("lasers", [("TOP",), ("FRONT",)])
def test_flipped_bit_in_a_beam_inclination_is_an_input_error(tmp_path, payloads, lasers):
    """One flipped exponent bit makes beam 17 -2.7e307 rad (it crashed sincos: ValueError, |angle| >= 18838 rad):
    a clear error, skipped under skip_bad, even when only another laser is decoded."""
    beam = _top_beams(payloads[0])[17:18].tobytes()
    assert payloads[0].count(beam) == 1
    offset = payloads[0].find(beam) + 7  # the top byte of beam 17's double
    flipped = _flip_bit(payloads[0], offset, 6)
    value = float(np.frombuffer(flipped[offset - 7 : offset + 1], "<f8")[0])
    assert value < -1e307
    path = _segment_file(tmp_path, [flipped, payloads[1]])
    _expect(path, 0, f"TOP calibration beam_inclinations[17] is {value!r} rad, outside [-pi/2, pi/2]", lasers=lasers)


def _set_extrinsic(values):
    return lambda fields: set_field(fields, 5, pb_len(5, pb_encode([pb_doubles(1, values)])))


EYE = np.eye(4).ravel()


@pytest.mark.parametrize(
    "laser, change, words",
    [
        ("TOP", _set_extrinsic(np.zeros(16)), ("TOP calibration extrinsic", "not a rotation")),
        ("FRONT", _set_extrinsic(EYE * 1e30), ("FRONT calibration extrinsic", "not a rotation")),
        ("REAR", _set_extrinsic(np.where(np.arange(16) == 3, np.nan, EYE)), ("REAR calibration extrinsic", "non-finite")),
        ("SIDE_LEFT", _set_extrinsic(np.where(np.arange(16) == 7, 250.0, EYE)), ("SIDE_LEFT calibration extrinsic", "beyond 10 m")),
        ("FRONT", lambda f: set_field(f, 4, pb_double(4, math.nan)), ("FRONT calibration beam_inclination_min/max[1] is nan",)),
        ("TOP", lambda f: set_field(f, 3, pb_double(3, -math.inf)), ("TOP calibration beam_inclination_min/max[0] is -inf",)),
        ("SIDE_RIGHT", lambda f: set_field(f, 3, pb_double(3, 0.6)), ("SIDE_RIGHT calibration beam_inclination_min", "not below")),
    ],
)
def test_absurd_calibration_values(tmp_path, payloads, laser, change, words):
    path = _segment_file(tmp_path, [payloads[0], with_calibration(payloads[1], laser, change)])
    _expect(path, 1, *words)


def test_a_segment_whose_calibration_is_bad_in_every_record_fails_conversion_clearly(tmp_path, payloads):
    """sensor.json (calibrations) is written before any frame: NaN there crashed JSON encoding."""
    bad = [with_calibration(p, "TOP", lambda f: set_field(f, 4, pb_double(4, math.nan))) for p in payloads]
    path = _segment_file(tmp_path, bad)
    for skip_bad in (False, True):
        with pytest.raises(InputError) as info:
            convert(ConvertConfig("waymo", [str(path)], width="native", skip_bad=skip_bad), tmp_path / f"out{skip_bad}",
                    RunOptions(workers=1))
        assert info.value.path == str(path) and "TOP calibration beam_inclination_min/max[1] is nan" in str(info.value)


def test_conversion_skips_a_first_record_whose_calibration_is_bad(tmp_path, payloads):
    """With skip_bad the segment's calibrations come from the first record whose context reads; record 0 is skipped."""
    bad = with_calibration(payloads[0], "TOP", _set_extrinsic(EYE * 1e30))
    path = _segment_file(tmp_path, [bad, payloads[1]])
    result = convert(ConvertConfig("waymo", [str(path)], width="native", skip_bad=True), tmp_path / "b", RunOptions(workers=1))
    assert result.manifest.num_frames == 1
    assert [s.frame_id for s in result.manifest.skipped] == [f"{path.name}:0"]
    assert "TOP calibration extrinsic" in result.manifest.skipped[0].reason
    top = result.manifest.sensor["segments"][0]["calibrations"]["TOP"]
    assert top["extrinsic"][0][3] == 1.43 and top["extrinsic"][2][3] == 2.184  # record 1's (real) TOP mounting


# -- poses ----------------------------------------------------------------------------------
def _pose(payload: bytes) -> np.ndarray:
    pose = next(v for f, _, v in pb_fields(payload) if f == 3)
    return np.frombuffer(b"".join(v for f, _, v in pb_fields(pose) if f == 1), dtype="<f8").copy()


@pytest.mark.parametrize(
    "index, value, words",
    [
        (3, 1e300, ("frame pose", "translation", "beyond 1e+07 m")),
        (0, math.nan, ("frame pose", "non-finite")),
        (11, math.inf, ("frame pose", "non-finite")),
        (15, 0.0, ("frame pose", "last row")),
        (1, 0.5, ("frame pose", "not a rotation")),
    ],
)
def test_absurd_frame_pose(tmp_path, payloads, index, value, words):
    pose = _pose(payloads[0])
    pose[index] = value
    path = _segment_file(tmp_path, [with_pose(payloads[0], pose), payloads[1]])
    _expect(path, 0, *words)


@pytest.mark.parametrize(
    "channel, change, words",
    [
        (2, lambda column: 3e4, ("angle", "30000.0 rad")),  # passed the old |value| < 1e7 check, crashed sincos
        (3, lambda column: column + 500.0, ("far from the frame pose", "limit 100 m")),  # a point 500 m off
    ],
)
def test_absurd_pixel_pose(tmp_path, payloads, channel, change, words):
    pose = inflate_matrix(laser_range_image(payloads[1], "TOP", 2, field_number=4))
    pose[:, 100, channel] = change(pose[:, 100, channel])  # a whole column, as WOD's per-column poses are
    path = _segment_file(tmp_path, [payloads[0], with_range_image(payloads[1], "TOP", 2, compress_matrix(pose), 4)])
    _expect(path, 1, "TOP range image pose", *words, lasers=("TOP",))


# -- range images ------------------------------------------------------------------------------
def _damaged_image(payload: bytes, laser: str, ri_field: int, damage) -> bytes:
    image = inflate_matrix(laser_range_image(payload, laser, ri_field))
    damage(image)
    return with_range_image(payload, laser, ri_field, compress_matrix(image))


def _inf_ranges(image):
    image[10:30, 100:200, 0] = np.inf  # 2000 pixels


@pytest.mark.parametrize(
    "laser, ri_field, damage, words",
    [
        ("TOP", 2, _inf_ranges, ("TOP return 1 range image holds 2000 non-finite values", "range inf at row 10, column 100")),
        ("FRONT", 3, lambda im: im.__setitem__((5, 6, 1), np.nan), ("FRONT return 2 range image holds 1 non-finite", "intensity nan at row 5, column 6")),
        ("REAR", 2, lambda im: im.__setitem__((7, 8, 2), -np.inf), ("REAR return 1", "elongation -inf")),
        ("SIDE_LEFT", 2, lambda im: im.__setitem__((1, 2, 0), 1e5), ("SIDE_LEFT return 1 range image range 100000.0 m at row 1, column 2", "beyond 1000 m")),
    ],
)
def test_absurd_range_image_values(tmp_path, payloads, laser, ri_field, damage, words):
    path = _segment_file(tmp_path, [_damaged_image(payloads[0], laser, ri_field, damage), payloads[1]])
    _expect(path, 0, *words, lasers=(laser,))


def test_no_return_ranges_are_accepted(tmp_path, payloads):
    """Ranges <= 0 (WOD writes 0 or -1) mark pixels without a return: valid, and they stay empty pixels."""
    def no_returns(image):
        image[:, :50, 0] = -1.0

    path = _segment_file(tmp_path, [_damaged_image(payloads[0], "TOP", 2, no_returns)])
    top = WaymoSegment(path, lasers=("TOP",), workers=1)[0].range_images[("TOP", 1)]
    assert not top.mask[:, :50].any() and top.mask[:, 50:].sum() > 100000
    assert np.all(top.tensor[0][:, :50] == 0.0)


# -- labels ---------------------------------------------------------------------------------
def _label_int(number: int, value: int):
    return lambda label: set_field(label, number, (number, 0, value))


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda p: with_label(p, 3, _label_int(7, -5)), ("laser_labels[3].num_lidar_points_in_box is -5",)),
        (lambda p: with_label(p, 0, _label_int(13, -1)), ("laser_labels[0].num_top_lidar_points_in_box is -1",)),
        (lambda p: with_label(p, 9, _label_int(5, 7)), ("laser_labels[9].detection_difficulty_level is 7",)),
        (lambda p: with_box_value(p, 2, 1, math.nan), ("laser_labels[2].box.center_x is nan",)),
        (lambda p: with_box_value(p, 4, 5, 0.0), ("laser_labels[4].box.length is 0.0", "expected in (0, 100]")),
        (lambda p: with_box_value(p, 5, 4, -1.0), ("laser_labels[5].box.width is -1.0",)),
        (lambda p: with_box_value(p, 6, 6, math.inf), ("laser_labels[6].box.height is inf",)),
        (lambda p: with_box_value(p, 7, 7, 1e9), ("laser_labels[7].box.heading is 1000000000.0 rad",)),
        (lambda p: with_box_value(p, 8, 3, -1e5), ("laser_labels[8].box.center_z is -100000.0 m",)),
    ],
)
def test_absurd_label_values(tmp_path, payloads, edit, words):
    path = _segment_file(tmp_path, [payloads[0], edit(payloads[1])])
    _expect(path, 1, *words)


def test_box_errors_from_sample_name_the_file(waymo_dir):
    """A frame's boxes changed after decoding (augmentation gone wrong): build_sample's error names file and record."""
    path = waymo_dir / "segment.tfrecord"
    frame = WaymoSegment(path, lasers=("TOP",), workers=1)[1]
    frame.boxes.params[4, 3] = -2.0
    with pytest.raises(InputError) as info:
        frame.sample()
    assert info.value.path == str(path) and info.value.record == "record 1"
    assert "non-positive size" in info.value.reason


# -- inflate bombs ----------------------------------------------------------------------------
def _bomb(declared_floats: int, zeros: int) -> bytes:
    """A compressed MatrixFloat whose data field declares ``declared_floats`` floats, followed by ``zeros`` zero bytes."""
    head = pb_encode([pb_len(1, bytes(4 * declared_floats))])
    compressor = zlib.compressobj(1)
    parts = [compressor.compress(head)]
    chunk = bytes(1 << 20)
    for _ in range(zeros >> 20):
        parts.append(compressor.compress(chunk))
    parts.append(compressor.flush())
    return b"".join(parts)


def test_inflate_stops_at_the_declared_size(tmp_path, payloads):
    """TOP return 1: 64 x 2650 x 4 floats declared, then 96 MiB of zeros: refused after the declared bytes."""
    bomb = _bomb(64 * 2650 * 4, 96 << 20)
    assert len(bomb) < 1_000_000
    path = _segment_file(tmp_path, [with_range_image(payloads[0], "TOP", 2, bomb), payloads[1]])
    segment = WaymoSegment(path, lasers=("TOP",), returns=(1,), workers=1)
    tracemalloc.start()
    try:
        with pytest.raises(InputError) as info:
            segment[0]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert info.value.path == str(path) and info.value.record == "record 0"
    assert "TOP return 1 range image inflates to more than the 2713669 bytes its MatrixFloat declares" in info.value.reason
    assert peak < 32 << 20  # the declared 2.7 MB and the record, never the 96 MiB


def test_declared_size_beyond_the_limit_is_refused(tmp_path, payloads):
    """A data field declaring 4 TiB (the issue's 6 GiB TOP image ended in a raw MemoryError)."""
    blob = zlib.compress(b"\x0a" + bytes([0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x01]) + bytes(1000))
    path = _segment_file(tmp_path, [payloads[0], with_range_image(payloads[1], "FRONT", 3, blob)])
    _expect(path, 1, "FRONT return 2 range image declares", "more than the 67108864 allowed", lasers=("FRONT",))


def test_truncated_zlib_stream_is_still_corrupt_data(tmp_path, payloads):
    blob = laser_range_image(payloads[0], "SIDE_RIGHT", 2)
    path = _segment_file(tmp_path, [with_range_image(payloads[0], "SIDE_RIGHT", 2, blob[: len(blob) // 2]), payloads[1]])
    _expect(path, 0, "corrupt zlib data in SIDE_RIGHT return 1 range image", lasers=("SIDE_RIGHT",))


# -- frames without lidar data -------------------------------------------------------------------
def _camera_only(payload: bytes) -> bytes:
    return pb_encode([(f, w, v) for f, w, v in pb_fields(payload) if f != 5])


def _nameless_lasers(payload: bytes) -> bytes:
    """Every Laser entry emptied (a camera-only frame written with empty lasers)."""
    return pb_encode([(f, w, b"" if f == 5 else v) for f, w, v in pb_fields(payload)])


@pytest.mark.parametrize("damage, words", [(_camera_only, ("frame has no TOP laser", "camera-only")),
                                           (_nameless_lasers, ("lasers entry has no name",))])
def test_frame_without_lidar_data(tmp_path, payloads, damage, words):
    path = _segment_file(tmp_path, [damage(payloads[0]), payloads[1]])
    _expect(path, 0, *words, lasers=("TOP",))


@pytest.mark.parametrize("damage", [_camera_only, _nameless_lasers])
def test_conversion_skips_a_first_frame_without_lidar_data(tmp_path, payloads, damage):
    """The segment's calibrations come from record 0's context, which such a frame still has."""
    path = _segment_file(tmp_path, [damage(payloads[0]), payloads[1]])
    with pytest.raises(InputError) as info:
        convert(ConvertConfig("waymo", [str(path)], width="native"), tmp_path / "a", RunOptions(workers=1))
    assert info.value.path == str(path) and "record 0" in str(info.value.record)
    result = convert(ConvertConfig("waymo", [str(path)], width="native", skip_bad=True), tmp_path / "b", RunOptions(workers=1))
    assert result.manifest.num_frames == 1
    assert [(s.frame_id, s.source) for s in result.manifest.skipped] == [(f"{path.name}:0", str(path))]
    assert "TOP" in result.manifest.sensor["segments"][0]["calibrations"]


# -- conversion --------------------------------------------------------------------------------
def test_conversion_names_the_bad_value_and_skips_its_frame(tmp_path, payloads):
    damaged = _damaged_image(payloads[1], "TOP", 3, lambda im: im.__setitem__((3, 4, 1), np.nan))
    path = _segment_file(tmp_path, [payloads[0], damaged])
    with pytest.raises(InputError) as info:
        convert(ConvertConfig("waymo", [str(path)], width="native"), tmp_path / "a", RunOptions(workers=1))
    error = info.value
    assert error.path == str(path) and error.record == "record 1"
    assert "TOP return 2 range image holds 1 non-finite values (first: intensity nan at row 3, column 4)" in error.reason
    result = convert(ConvertConfig("waymo", [str(path)], width="native", skip_bad=True), tmp_path / "b", RunOptions(workers=1))
    assert result.manifest.num_frames == 1
    skipped = result.manifest.skipped
    assert [(s.frame_id, s.source) for s in skipped] == [(f"{path.name}:1", str(path))]
    assert "intensity nan" in skipped[0].reason


def test_conversion_with_a_bad_pose_skips_its_frame(tmp_path, payloads):
    """A pose translation of 1e300 was written into the shard's meta; NaN crashed its JSON encoding."""
    pose = _pose(payloads[0])
    pose[7] = math.nan
    path = _segment_file(tmp_path, [with_pose(payloads[0], pose), payloads[1]])
    result = convert(ConvertConfig("waymo", [str(path)], width="native", skip_bad=True), tmp_path / "b", RunOptions(workers=1))
    assert [s.frame_id for s in result.manifest.skipped] == [f"{path.name}:0"]
    assert "frame pose" in result.manifest.skipped[0].reason and result.manifest.num_frames == 1


# -- interpreter exit ----------------------------------------------------------------------------
def test_no_error_at_interpreter_exit_with_a_segment_still_referenced(waymo_dir):
    """A segment kept alive until module teardown (here by the os module) closes quietly."""
    script = (
        "import os\n"
        "from rangekit.io.waymo import WaymoSegment\n"
        f"segment = WaymoSegment({str(waymo_dir / 'segment.tfrecord')!r}, lasers=('TOP',), workers=1)\n"
        "frame = segment[0]\n"
        "os.kept_segment = segment\n"
    )
    checkout = str(Path(__file__).resolve().parents[1])  # this checkout's rangekit
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [checkout, os.environ.get("PYTHONPATH")]))}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0 and done.stderr == ""
