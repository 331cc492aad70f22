"""Seeded fuzzing of the Waymo reader's values: one field of a valid small record changed, CRCs valid.

The record is ``waymo_builder.small_spec`` of the conformance segment's first
frame (real calibrations, pose and labels; TOP images cut to 64 x 8, the other
lasers' to 4 x 8). One mutation changes a double (a bit flip or a chosen
value), an integer, a float of an image, the shape of a matrix or a byte of a
compressed image. Reading the record must then either give finite, in-range
outputs or raise ``InputError``: never another exception.
"""
from __future__ import annotations

import functools
import math
import struct
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rangekit import InputError
from rangekit.io.waymo import WaymoSegment, limits
from waymo_builder import FrameSpec, compress_matrix, read_payloads, small_spec, write_tfrecord

import conftest

LASER_NAMES = ("TOP", "FRONT", "SIDE_LEFT", "SIDE_RIGHT", "REAR")
IMAGE_KEYS = [(laser, ret) for laser in LASER_NAMES for ret in (1, 2)]
MAX_POINT_DISTANCE_M = limits.MAX_RANGE_M + limits.MAX_EXTRINSIC_TRANSLATION_M + limits.MAX_SWEEP_MOTION_M
"""Farthest a decoded point can be from the vehicle origin with every input within the limits."""


@functools.cache
def base_spec() -> FrameSpec:
    path = conftest.require_shared("waymo/segment.tfrecord")
    return small_spec(read_payloads(path)[0])


# -- mutations --------------------------------------------------------------------------------
SPECIAL_DOUBLES = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e300, -1e300, 1e30, 18838.0, -18838.0,
                   math.pi / 2 + 1e-9, 2 * math.pi + 1e-6, 1e7 + 1, 5e-324, -1.0, 100.0, 1000.5]

doubles = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 63)),  # one bit of the stored double
    st.tuples(st.just("value"), st.sampled_from(SPECIAL_DOUBLES) | st.floats(allow_nan=True, allow_infinity=True)),
)
float32s = st.sampled_from([math.nan, math.inf, -math.inf, 3e38, -3e38, 1e5, 1000.1, -1.0, 0.0, 1e-45]) | st.floats(width=32)
int64s = st.sampled_from([-1, -(2**31), 2**31, 2**63 - 1, -(2**63), 0, 3, 7]) | st.integers(-(2**63), 2**63 - 1)

mutations = st.one_of(
    st.tuples(st.just("pose"), st.integers(0, 15), doubles),
    st.tuples(st.just("extrinsic"), st.sampled_from(LASER_NAMES), st.integers(0, 15), doubles),
    st.tuples(st.just("beam"), st.integers(0, 63), doubles),
    st.tuples(st.just("beam_min_max"), st.sampled_from(LASER_NAMES), st.sampled_from(["min", "max"]), doubles),
    st.tuples(st.just("box"), st.integers(0, 1), st.integers(1, 7), doubles),
    st.tuples(st.just("speed"), st.integers(0, 1), st.integers(0, 1), doubles),
    st.tuples(st.just("label_int"), st.integers(0, 1), st.sampled_from([3, 5, 6, 7, 13]), int64s),
    st.tuples(st.just("image"), st.sampled_from(IMAGE_KEYS), st.integers(0, 10**6), float32s),
    st.tuples(st.just("pixel_pose"), st.integers(0, 10**6), float32s),
    st.tuples(st.just("pixel_pose_column"), st.integers(0, 7), st.integers(0, 5), float32s),
    st.tuples(st.just("dims"), st.sampled_from(IMAGE_KEYS + [("TOP", 0)]), st.lists(int64s | st.integers(0, 70), max_size=4)),
    st.tuples(st.just("compressed"), st.sampled_from(IMAGE_KEYS + [("TOP", 0)]), st.integers(0, 10**6), st.integers(0, 255)),
    st.tuples(st.just("timestamp"), int64s),
)


def _changed_double(original: float, change) -> float:
    kind, value = change
    if kind == "flip":
        (bits,) = struct.unpack("<Q", struct.pack("<d", original))
        return struct.unpack("<d", struct.pack("<Q", bits ^ (1 << value)))[0]
    return value


def apply(spec: FrameSpec, mutation) -> FrameSpec:
    """A copy of ``spec`` with ``mutation`` (a draw of ``mutations``) applied."""
    spec = spec.copy()
    kind, *args = mutation
    if kind == "pose":
        index, change = args
        spec.pose[index] = _changed_double(spec.pose[index], change)
    elif kind == "extrinsic":
        laser, index, change = args
        extrinsic = spec.calibrations[laser]["extrinsic"]
        extrinsic[index] = _changed_double(extrinsic[index], change)
    elif kind == "beam":
        index, change = args
        beams = spec.calibrations["TOP"]["beams"]
        beams[index] = _changed_double(beams[index], change)
    elif kind == "beam_min_max":
        laser, which, change = args
        spec.calibrations[laser][which] = _changed_double(spec.calibrations[laser][which], change)
    elif kind == "box":
        label, box_field, change = args
        box = spec.labels[label]["box"]
        box[box_field] = _changed_double(box.get(box_field, 0.0), change)
    elif kind == "speed":
        label, axis, change = args
        speed = spec.labels[label]["speed"]
        speed[axis] = _changed_double(speed[axis], change)
    elif kind == "label_int":
        label, number, value = args
        spec.labels[label]["ints"][number] = value
    elif kind == "image":
        key, index, value = args
        flat = spec.images[key].reshape(-1)
        flat[index % flat.size] = value
    elif kind == "pixel_pose":
        index, value = args
        flat = spec.pixel_pose.reshape(-1)
        flat[index % flat.size] = value
    elif kind == "pixel_pose_column":  # WOD's poses are constant down a column: change a whole one
        column, channel, value = args
        spec.pixel_pose[:, column, channel] = value
    elif kind == "dims":
        key, dims = args
        array = spec.pixel_pose if key == ("TOP", 0) else spec.images[key]
        spec.compressed[key] = compress_matrix(array, dims)
    elif kind == "compressed":
        key, position, value = args
        blob = bytearray(spec.compressed_image(key))
        blob[position % len(blob)] = value
        spec.compressed[key] = bytes(blob)
    elif kind == "timestamp":
        (spec.timestamp,) = args
    return spec


# -- the oracle ---------------------------------------------------------------------------------
def check_frame(frame) -> None:
    """Assert that a decoded frame holds only finite, in-range numbers."""
    assert np.isfinite(frame.pose).all() and np.abs(frame.pose[:3, 3]).max() <= limits.MAX_POSE_TRANSLATION_M
    for calibration in frame.calibrations.values():
        assert np.isfinite(calibration.extrinsic).all()
        assert abs(calibration.beam_inclination_min) <= limits.MAX_INCLINATION_RAD
        assert abs(calibration.beam_inclination_max) <= limits.MAX_INCLINATION_RAD
        if calibration.beam_inclinations is not None:
            assert (np.abs(calibration.beam_inclinations) <= limits.MAX_INCLINATION_RAD).all()
    for key, image in frame.range_images.items():
        tensor = image.tensor
        assert np.isfinite(tensor).all(), key
        assert (tensor[0] <= limits.MAX_RANGE_M).all() and (tensor[0][~image.mask] == 0).all(), key
        assert (np.abs(tensor[3]) <= limits.MAX_INCLINATION_RAD + 1e-6).all(), key
        assert (np.linalg.norm(tensor[5:8], axis=0) <= MAX_POINT_DISTANCE_M).all(), key
    boxes = frame.boxes
    assert np.isfinite(boxes.params).all() and (boxes.params[:, 3:6] > 0).all()
    assert (boxes.attrs["num_lidar_points_in_box"] >= 0).all()
    assert (boxes.attrs["num_top_lidar_points_in_box"] >= 0).all()
    assert np.isfinite(boxes.attrs["speed"]).all()


def read_mutated(spec: FrameSpec, folder: Path) -> str:
    """Write ``spec`` as a one-record segment and read it: "read" (checked by ``check_frame``) or "input error"."""
    path = folder / "fuzz.tfrecord"
    write_tfrecord(path, [spec.encode()])
    segment = WaymoSegment(path, workers=1)
    try:
        frame = segment[0]
        sample = frame.sample()
    except InputError as exc:
        assert exc.path == str(path) and exc.record == "record 0", str(exc)
        return "input error"
    finally:
        segment.close()
    check_frame(frame)
    assert np.isfinite(np.asarray(sample.meta["pose"])).all()
    return "read"


def test_the_unmutated_small_record_reads():
    """The fuzzer's base record is valid: its points and boxes come out (the oracle holds on it)."""
    with tempfile.TemporaryDirectory() as folder:
        assert read_mutated(base_spec(), Path(folder)) == "read"


@settings(derandomize=True, max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutations)
def test_mutated_values_read_in_range_or_raise_input_error(mutation):
    with tempfile.TemporaryDirectory() as folder:
        read_mutated(apply(base_spec(), mutation), Path(folder))
