"""The Waymo reader on a tiny segment written by the test itself: no shared data needed.

The record is built with the tests' own protobuf / TFRecord writer (from the
wire-format spec and dataset.proto / label.proto field numbers), so the
expected values are the ones written, and the points' positions follow from
the documented geometry (uniform beams, column azimuths, the extrinsic).
"""
from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest

from rangekit import InputError
from rangekit.conventions import CHANNEL_INDEX
from rangekit.io.waymo import WaymoSegment
from rangekit.io.waymo.frame import LaserCalibration
from rangekit.io.waymo.images import build_range_image, output_arrays
from test_waymo_records import pb_encode, pb_len, write_tfrecord

H, W = 4, 8
INC_MIN, INC_MAX = -0.2, 0.1
SENSOR_HEIGHT = 2.0


def _double(field: int, value: float) -> tuple[int, int, bytes]:
    return (field, 1, struct.pack("<d", value))


def _transform(matrix: np.ndarray) -> bytes:
    return pb_encode([_double(1, float(v)) for v in matrix.ravel()])


def _matrix(values: np.ndarray) -> bytes:
    """A zlib-compressed MatrixFloat (data packed in field 1, shape ints in field 2)."""
    shape = pb_encode([(1, 0, int(n)) for n in values.shape])
    return zlib.compress(pb_encode([pb_len(1, values.astype("<f4").tobytes()), pb_len(2, shape)]))


def _label(points: int, top_points: int, speed: tuple[float, float], level: int = 0, box_x: float = 5.0) -> bytes:
    box = pb_encode([_double(1, box_x), _double(2, 1.0), _double(3, 0.5), _double(5, 4.0), _double(4, 2.0),
                     _double(6, 1.5), _double(7, 0.25)])
    velocity = pb_encode([_double(1, speed[0]), _double(2, speed[1])])
    return pb_encode([pb_len(1, box), pb_len(2, velocity), (3, 0, 1), pb_len(4, f"id{points}".encode()),
                      (5, 0, level), (7, 0, points), (13, 0, top_points)])


def first_return() -> np.ndarray:
    """A dense [H, W, 4] image: distinct range, intensity, elongation per pixel, two empty pixels."""
    image = np.zeros((H, W, 4), dtype=np.float32)
    k = np.arange(H * W, dtype=np.float32).reshape(H, W)
    image[..., 0] = 10.0 + k
    image[..., 1] = 0.01 * (k + 1)  # intensity
    image[..., 2] = 0.5 + 0.001 * k  # elongation
    image[..., 3] = -1.0
    image[1, 2, :3] = 0.0
    image[3, 7, :3] = 0.0
    image[2, 5, 3] = 1.0  # a no label zone pixel
    return image


def second_return() -> np.ndarray:
    """A sparse [H, W, 4] image: three valid pixels."""
    image = np.zeros((H, W, 4), dtype=np.float32)
    image[..., 3] = -1.0
    for (r, c), value in zip([(0, 6), (2, 1), (3, 3)], [30.0, 40.0, 50.0]):
        image[r, c] = (value, value / 100, value / 1000, -1.0)
    return image


def frame_payload(*, pose_rows: int = H, with_pose: bool = True, lasers=(1,), calibrated=(1,), labels=()) -> bytes:
    """One Frame: context with calibrations, identity vehicle pose, lasers with two returns, labels."""
    extrinsic = np.eye(4)
    extrinsic[2, 3] = SENSOR_HEIGHT
    calibrations = [pb_encode([(1, 0, laser), pb_len(5, _transform(extrinsic)), _double(3, INC_MIN), _double(4, INC_MAX)])
                    for laser in calibrated]
    context = pb_encode([pb_len(1, b"handbuilt"), *[pb_len(3, c) for c in calibrations]])
    laser_messages = []
    for laser in lasers:
        first = [pb_len(2, _matrix(first_return()))]
        if with_pose and laser == 1:
            first.append(pb_len(4, _matrix(np.zeros((pose_rows, W, 6), dtype=np.float32))))
        second = [pb_len(2, _matrix(second_return()))]
        laser_messages.append(pb_encode([(1, 0, laser), pb_len(2, pb_encode(first)), pb_len(3, pb_encode(second))]))
    fields = [pb_len(1, context), (2, 0, 1_000_000), pb_len(3, _transform(np.eye(4)))]
    fields += [pb_len(5, m) for m in laser_messages] + [pb_len(6, label) for label in labels]
    return pb_encode(fields)


def segment_of(tmp_path, payload: bytes, **kw) -> WaymoSegment:
    path = tmp_path / "handbuilt.tfrecord"
    write_tfrecord(path, [payload])
    return WaymoSegment(path, **kw)


def expected_xyz(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) vehicle-frame points of the documented geometry (uniform beams, identity rotation)."""
    rows = np.arange(H)
    inclination = INC_MIN + (H - 1 - rows + 0.5) / H * (INC_MAX - INC_MIN)  # row 0 is the top beam
    azimuth = math.pi - (np.arange(W) + 0.5) * 2 * math.pi / W
    r = image[..., 0].astype(np.float64)
    inc, az = inclination[:, None], azimuth[None, :]
    return np.stack([r * np.cos(inc) * np.cos(az), r * np.cos(inc) * np.sin(az), r * np.sin(inc) + SENSOR_HEIGHT], -1)


def test_channels_points_and_point_index_follow_the_written_images(tmp_path):
    frame = segment_of(tmp_path, frame_payload(), lasers=("TOP",), workers=1)[0]
    for ret, image in ((1, first_return()), (2, second_return())):
        ri = frame.range_images[("TOP", ret)]
        valid = image[..., 0] > 0
        assert np.array_equal(ri.mask, valid)
        for channel, column in (("range", 0), ("intensity", 1), ("elongation", 2)):
            np.testing.assert_array_equal(ri.tensor[CHANNEL_INDEX[channel]], np.where(valid, image[..., column], 0))
        xyz = np.moveaxis(ri.tensor[CHANNEL_INDEX["x"]:CHANNEL_INDEX["z"] + 1], 0, -1)
        np.testing.assert_allclose(xyz[valid], expected_xyz(image)[valid], atol=2e-4)
        want_index = np.full((H, W), -1)
        want_index[valid] = np.arange(valid.sum())  # row-major numbering of the valid pixels
        assert np.array_equal(ri.point_index, want_index)
    assert np.array_equal(frame.range_images[("TOP", 1)].fields["no_label_zone"], first_return()[..., 3] == 1.0)
    # points: x, y, z, intensity, range, elongation, laser, return, no_label_zone
    first = first_return()[first_return()[..., 0] > 0]
    points = frame.points
    assert points.shape == (len(first) + 3, 9)
    np.testing.assert_array_equal(points[: len(first), 3], first[:, 1])
    np.testing.assert_array_equal(points[: len(first), 4], first[:, 0])
    np.testing.assert_array_equal(points[: len(first), 5], first[:, 2])
    np.testing.assert_array_equal(points[:, 7], [1] * len(first) + [2] * 3)


@pytest.mark.parametrize("dense", [True, False])
def test_every_output_element_is_written_whatever_the_memory_held(dense):
    """Reused (slab) memory full of junk: empty pixels still read -1 in the point index and 0 in the tensor."""
    calibration = LaserCalibration("FRONT", np.eye(4), None, INC_MIN, INC_MAX)
    image = second_return()
    out = output_arrays(H, W)
    for array in out:
        array.view(np.uint8)[...] = 0x5A
    ri = build_range_image(image, calibration, dense=dense, out=out)
    valid = image[..., 0] > 0
    want_index = np.full((H, W), -1)
    want_index[valid] = np.arange(3)
    assert np.array_equal(ri.point_index, want_index)
    assert np.array_equal(ri.mask, valid)
    for channel in ("range", "intensity", "elongation", "x", "y", "z"):
        assert not ri.tensor[CHANNEL_INDEX[channel]][~valid].any(), channel
    assert not ri.fields["no_label_zone"].any()
    # every pixel holds its row's inclination and its column's azimuth (documented formulas)
    inclination = INC_MIN + (H - 1 - np.arange(H) + 0.5) / H * (INC_MAX - INC_MIN)
    azimuth = math.pi - (np.arange(W) + 0.5) * 2 * math.pi / W
    np.testing.assert_allclose(ri.tensor[CHANNEL_INDEX["inclination"]], np.broadcast_to(inclination[:, None], (H, W)), atol=1e-6)
    np.testing.assert_allclose(ri.tensor[CHANNEL_INDEX["azimuth"]], np.broadcast_to(azimuth[None, :], (H, W)), atol=1e-6)


def test_point_index_runs_on_across_row_blocks():
    """A wide dense image is computed a block of rows at a time: numbering continues row-major across blocks."""
    height, width = 20, 4096  # blocks of 8 rows
    rng = np.random.default_rng(4)
    image = np.zeros((height, width, 4), dtype=np.float32)
    valid = rng.random((height, width)) < 0.8
    valid[:, -1] = True  # the last pixel of every block is valid
    image[..., 0] = np.where(valid, rng.uniform(1, 50, (height, width)), 0).astype(np.float32)
    image[..., 3] = -1.0
    ri = build_range_image(image, LaserCalibration("FRONT", np.eye(4), None, INC_MIN, INC_MAX), dense=True)
    want = np.full((height, width), -1)
    want[valid] = np.arange(valid.sum())
    assert np.array_equal(ri.point_index, want) and ri.stats["valid"] == valid.sum()


def test_label_fields_speed_top_points_and_the_level_2_point_boundary(tmp_path):
    labels = [_label(5, 4, (1.25, -3.5)), _label(6, 6, (-0.5, 2.0)), _label(40, 0, (0.0, 0.0), level=2)]
    boxes = segment_of(tmp_path, frame_payload(labels=labels), lasers=("TOP",), workers=1)[0].boxes
    assert list(boxes.attrs["num_lidar_points_in_box"]) == [5, 6, 40]
    assert list(boxes.attrs["num_top_lidar_points_in_box"]) == [4, 6, 0]
    assert np.array_equal(boxes.attrs["speed"], [[1.25, -3.5], [-0.5, 2.0], [0.0, 0.0]])  # (x, y) m/s
    assert list(boxes.difficulty) == [2, 1, 2]  # at most 5 points: LEVEL_2; 6 points: LEVEL_1; annotated LEVEL_2
    assert np.array_equal(boxes.params[0], [5.0, 1.0, 0.5, 4.0, 2.0, 1.5, 0.25])


def test_top_pixel_pose_must_have_the_image_shape(tmp_path):
    segment = segment_of(tmp_path, frame_payload(pose_rows=H - 2), lasers=("TOP",), workers=1)
    with pytest.raises(InputError, match=r"TOP pixel pose is \(2, 8\), its range image is \(4, 8\)") as info:
        segment[0]
    assert info.value.record == "record 0"


@pytest.mark.parametrize(
    "payload, lasers, words",
    [
        (frame_payload(), ("TOP", "FRONT"), "frame has no FRONT laser"),
        (frame_payload(lasers=(1, 2), calibrated=(1,)), ("TOP", "FRONT"), "no calibration for the FRONT laser"),
        (frame_payload(with_pose=False), ("TOP",), "TOP laser has no range_image_pose_compressed"),
    ],
    ids=["no-such-laser", "no-calibration", "no-pixel-pose"],
)
def test_missing_laser_calibration_or_pixel_pose_is_an_input_error(tmp_path, payload, lasers, words):
    segment = segment_of(tmp_path, payload, lasers=lasers, workers=1)
    with pytest.raises(InputError, match=words) as info:
        segment[0]
    assert info.value.path == str(tmp_path / "handbuilt.tfrecord") and info.value.record == "record 0"


def test_unknown_box_fields_are_skipped_and_a_frame_without_labels_has_string_ids(tmp_path):
    """Protobuf readers skip fields they do not know (a newer label.proto may add some)."""
    box = pb_encode([_double(1, 2.0), _double(2, 3.0), _double(3, 0.5), _double(5, 4.0), _double(4, 2.0),
                     _double(6, 1.5), _double(7, 0.1), _double(9, 99.0), (10, 0, 7)])
    label = pb_encode([pb_len(1, box), (3, 0, 1), pb_len(4, b"new"), (7, 0, 12)])
    boxes = segment_of(tmp_path, frame_payload(labels=[label]), lasers=("TOP",), workers=1)[0].boxes
    assert np.array_equal(boxes.params, [[2.0, 3.0, 0.5, 4.0, 2.0, 1.5, 0.1]])
    empty = segment_of(tmp_path, frame_payload(), lasers=("TOP",), workers=1)[0].boxes
    assert len(empty) == 0 and empty.attrs["id"].dtype.kind == "U" and empty.params.shape == (0, 7)


def test_a_hand_built_segment_converts_with_its_second_return_as_the_layer(tmp_path):
    from rangekit.convert import ConvertConfig, RunOptions, convert
    from rangekit.shards import ShardDataset

    path = tmp_path / "handbuilt.tfrecord"
    write_tfrecord(path, [frame_payload(labels=[_label(5, 4, (1.0, 0.0))])])
    result = convert(ConvertConfig("waymo", [str(path)], width="native", accept_low_quality=True),
                     tmp_path / "out", RunOptions(workers=1))
    stats = result.manifest.frames[0].stats
    first, second = first_return()[..., 0] > 0, second_return()[..., 0] > 0
    assert stats["layers"] == 2 and stats["layer0"] == first.sum() and stats["extra_layers"] == second.sum()
    assert stats["input"] == first.sum() + second.sum() and stats["outside_crop"] == 0
    item = ShardDataset(tmp_path / "out")[0]
    assert np.array_equal(item["mask"], first) and len(item["layers/points"]) == second.sum()
