"""Bad ROS 2 bags and PointCloud2 messages: each gives a clear InputError naming the bag, the topic and the message.

Messages are simulator scans written with mcap-ros2-support's writer, one
part changed; corrupt files are valid bags with bytes flipped or cut. The
fuzzers check that whatever is changed, a read either gives the original
points or an InputError, never another exception.
"""
from __future__ import annotations

import copy
import math
import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, IndexType

from rangekit.errors import InputError
from rangekit.io.pointcloud2 import DATATYPES, decode_pointcloud2
from rangekit.io.rosbag import PointCloudTopic, RosBag
from rangekit.synth.rosbag_writer import CloudLayout, pointcloud2_message, write_pointcloud2_bag
from rosbag_builder import STAMP_NS, STRING_DEFINITION, rewrite_bag, small_scan, write_bag

RECORD = "/points message 0, log time 1000000000 ns"


@pytest.fixture(scope="module")
def scan():
    return small_scan(0)


def _bag_of(tmp_path: Path, scan, edit, layout: CloudLayout = CloudLayout()) -> Path:
    """A bag of one /points message (logged at 1 s): the scan laid out by ``layout``, then ``edit(message)``."""
    message = pointcloud2_message(scan, layout, STAMP_NS)
    edit(message)
    return write_pointcloud2_bag(tmp_path / "bad.mcap", [("/points", message, 1_000_000_000)])


def _decode_error(bag: Path, drop_nonfinite: bool = False) -> str:
    with PointCloudTopic(bag, "/points", drop_nonfinite) as topic, pytest.raises(InputError) as caught:
        topic[0]
    text = str(caught.value)
    assert text.startswith(f"{bag} [{RECORD}]: "), text
    return caught.value.reason


def _field(message: dict, name: str) -> dict:
    return next(f for f in message["fields"] if f["name"] == name)


def test_truncated_point_data_is_refused(tmp_path, scan):
    bag = _bag_of(tmp_path, scan, lambda m: m.update(data=m["data"][:-5]))
    size = len(scan.points) * 18
    assert _decode_error(bag) == f"data is truncated: {size - 5} bytes, height 1 x row_step {size} = {size}"


def test_point_data_longer_than_its_layout_is_refused(tmp_path, scan):
    bag = _bag_of(tmp_path, scan, lambda m: m.update(data=m["data"] + b"\0" * 18))
    assert _decode_error(bag).startswith("data is longer than its layout:")


def test_a_row_step_shorter_than_its_points_is_refused(tmp_path, scan):
    bag = _bag_of(tmp_path, scan, lambda m: m.update(row_step=m["row_step"] - 1))
    width = len(scan.points)
    assert _decode_error(bag) == (f"row_step {width * 18 - 1} is shorter than width {width} x point_step 18 = "
                                  f"{width * 18} bytes")


def test_a_field_that_runs_past_point_step_is_refused(tmp_path, scan):
    bag = _bag_of(tmp_path, scan, lambda m: _field(m, "ring").update(offset=17))
    assert _decode_error(bag) == "field 'ring' (UINT16 x 1 at byte offset 17) runs past point_step 18"


@pytest.mark.parametrize("point_step", [0, 1 << 31])
def test_a_point_step_that_is_no_point_size_is_refused(tmp_path, scan, point_step):
    # 2**31 bytes: numpy cannot make such a dtype ("integer won't fit into a C int"), found by the payload fuzzer.
    bag = _bag_of(tmp_path, scan, lambda m: m.update(point_step=point_step))
    assert _decode_error(bag) == f"point_step {point_step} is not a point size (1 to 65536 bytes)"


@pytest.mark.parametrize("code", [0, 9, 255])
def test_an_unknown_datatype_code_is_refused(tmp_path, scan, code):
    bag = _bag_of(tmp_path, scan, lambda m: _field(m, "intensity").update(datatype=code))
    assert _decode_error(bag).startswith(f"field 'intensity' has unknown datatype code {code} (PointField knows 1..8")


def test_a_duplicate_field_name_is_refused(tmp_path, scan):
    bag = _bag_of(tmp_path, scan, lambda m: m["fields"].append(dict(_field(m, "z"), offset=18)),
                  CloudLayout(point_padding=4))
    assert _decode_error(bag) == "field 'z' appears twice in fields"


def test_fields_sharing_bytes_are_refused(tmp_path, scan):
    bag = _bag_of(tmp_path, scan, lambda m: _field(m, "intensity").update(offset=10))
    assert _decode_error(bag) == "fields 'z' and 'intensity' share bytes (offsets overlap)"


@pytest.mark.parametrize("axis", "xyz")
def test_a_missing_coordinate_is_refused(tmp_path, scan, axis):
    bag = _bag_of(tmp_path, scan, lambda m: _field(m, axis).update(name="w"))
    names = ", ".join("w" if a == axis else a for a in "xyz")
    assert _decode_error(bag) == f"no {axis} field (fields: {names}, intensity, ring)"


def test_integer_coordinates_are_refused(tmp_path, scan):
    bag = _bag_of(tmp_path, scan, lambda m: _field(m, "y").update(datatype=5))
    assert _decode_error(bag) == "x, y, z must be FLOAT32 or FLOAT64, got float32, int32, float32"


def test_a_used_field_with_count_above_one_is_refused(tmp_path, scan):
    bag = _bag_of(tmp_path, scan, lambda m: _field(m, "intensity").update(count=2),
                  CloudLayout(ring_field=None, point_padding=4))
    assert _decode_error(bag) == "field 'intensity' has count 2; rangekit reads intensity as one value per point"


def test_a_float_ring_that_is_no_laser_number_is_refused(tmp_path, scan):
    # The uint16 ring and the two padding bytes after it (0xABAB) read as one float32.
    bag = _bag_of(tmp_path, scan, lambda m: _field(m, "ring").update(datatype=7), CloudLayout(point_padding=2))
    assert "ring field 'ring' (float32) holds" in _decode_error(bag)


def test_a_dense_cloud_with_nan_points_is_refused_unless_dropping(tmp_path, scan):
    def nan_points(message):
        data = np.frombuffer(message["data"], np.uint8).copy()
        data.view([("x", "<f4"), ("rest", "V14")])["x"][[5, 9]] = np.nan
        message["data"] = data.tobytes()

    bag = _bag_of(tmp_path, scan, nan_points)
    assert _decode_error(bag) == ("2 of {} points have non-finite values (first at point 5) though is_dense says "
                                  "every point is finite; pass drop_nonfinite=True (rangekit convert: "
                                  "--drop-nonfinite) to drop them").format(len(scan.points))
    with PointCloudTopic(bag, "/points", drop_nonfinite=True) as topic:
        cloud = topic[0]
    assert cloud.dropped == 2 and np.array_equal(cloud.xyz, np.delete(scan.points[:, :3], [5, 9], axis=0))


def test_points_beyond_1000_m_are_refused_unless_dropping(tmp_path, scan):
    far = copy.deepcopy(scan)
    far.points[3, :3] = (1500.0, 0.0, 0.0)
    bag = _bag_of(tmp_path, far, lambda m: None, CloudLayout(organised=True))
    reason = _decode_error(bag)
    assert reason.startswith(f"1 of {16 * 900} points lie beyond 1000 m, farther than a LiDAR measures")
    with PointCloudTopic(bag, "/points", drop_nonfinite=True) as topic:
        assert np.array_equal(topic[0].xyz, np.delete(scan.points[:, :3], 3, axis=0))


def test_a_missing_topic_is_refused_listing_the_bag_s_topics(tmp_path, scan):
    extra = [("/chatter", "std_msgs/msg/String", STRING_DEFINITION, {"data": "hi"}, 7)]
    bag = write_pointcloud2_bag(tmp_path / "mixed.mcap", [("/points", pointcloud2_message(scan, CloudLayout(), 0), 9)],
                                extra_topics=extra)
    with pytest.raises(InputError) as caught:
        PointCloudTopic(bag, "/lidar/points")
    assert str(caught.value) == (f"{bag}: no topic '/lidar/points' in the bag; its topics: /chatter "
                                 "(std_msgs/msg/String, 1 message), /points (sensor_msgs/msg/PointCloud2, 1 message)")
    with pytest.raises(InputError) as caught:
        PointCloudTopic(bag, "/chatter")
    assert str(caught.value) == (f"{bag}: topic '/chatter' carries std_msgs/msg/String, not sensor_msgs/msg/PointCloud2; "
                                 "the bag's sensor_msgs/msg/PointCloud2 topics: /points")


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory, scan):
    return write_bag(tmp_path_factory.mktemp("bag") / "good.mcap", [scan, small_scan(1)], chunk_size=1)


@pytest.mark.parametrize("keep", [0.0, 0.5, 0.999])
def test_a_cut_bag_is_refused(tmp_path, good_bag, keep):
    cut = tmp_path / "cut.mcap"
    data = good_bag.read_bytes()
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError) as caught:
        RosBag(cut)
    reason = caught.value.reason
    assert str(caught.value).startswith(f"{cut}: ")
    assert reason.startswith("not an MCAP file" if keep == 0.0 else "the bag is truncated or was not closed")


def test_text_is_no_bag(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("these are not the bytes you are looking for\n" * 10)
    with pytest.raises(InputError, match="not an MCAP file"):
        RosBag(text)


def test_a_corrupt_summary_is_refused(tmp_path, good_bag):
    with RosBag(good_bag) as opened:
        summary_start = opened._summary_start
    data = bytearray(good_bag.read_bytes())
    data[summary_start + 20] ^= 0x40
    broken = tmp_path / "summary.mcap"
    broken.write_bytes(bytes(data))
    with pytest.raises(InputError, match="summary CRC mismatch"):
        RosBag(broken)


@pytest.mark.parametrize("compression", ["zstd", ""])
def test_corrupt_chunk_bytes_are_refused(tmp_path, scan, compression):
    bag = write_bag(tmp_path / "scan.mcap", [scan], compression=compression)
    with RosBag(bag) as opened:
        chunk = opened.chunks[0]
    data = bytearray(bag.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x01  # inside the point data
    bag.write_bytes(bytes(data))
    reason = _decode_error(bag)
    assert reason.startswith("chunk CRC mismatch" if compression == "" else "corrupt chunk"), reason


@pytest.mark.parametrize("options", [{"use_chunking": False}, {"use_chunking": False, "use_statistics": False},
                                     {"index_types": IndexType.NONE}])
def test_a_bag_without_indexed_chunks_is_refused(tmp_path, good_bag, options):
    flat = rewrite_bag(good_bag, tmp_path / "flat.mcap", compression=CompressionType.NONE, **options)
    with pytest.raises(InputError, match="not in indexed chunks, so it has no message index; `mcap recover"):
        RosBag(flat)


@pytest.mark.parametrize("keep", [3, 40, 0.5])
def test_a_cut_message_payload_is_refused(tmp_path, good_bag, keep):
    cut = rewrite_bag(good_bag, tmp_path / "cut-message.mcap",
                      edit=lambda i, data: data[: keep if isinstance(keep, int) else int(len(data) * keep)])
    reason = _decode_error(cut)
    assert reason.startswith("the message does not decode as sensor_msgs/msg/PointCloud2"), reason


def _clouds(bag: Path) -> list:
    with PointCloudTopic(bag, "/points") as topic:
        return [(c.xyz.tolist(), c.ring.tolist(), c.stamp_ns) for c in (topic[i] for i in range(len(topic)))]


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    """Two 3-point messages, one chunk each, so that a byte flip lands in every kind of record often."""
    messages = []
    for i in range(2):
        points = np.array([[1.0 + i, 2.0, 3.0, 0.5], [-4.0, 5.0, -6.0, 0.25], [7.0, -8.0, 9.0, 1.0]], np.float32)
        scan = SimpleNamespace(points=points, laser=np.array([0, 1, 2]), shot=np.array([0, 0, 0]),
                               spec=SimpleNamespace(num_lasers=3, azimuth_steps=1))
        messages.append(("/points", pointcloud2_message(scan, CloudLayout(), STAMP_NS + i), 10 + i))
    return write_pointcloud2_bag(tmp_path_factory.mktemp("tiny") / "tiny.mcap", messages, chunk_size=1)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(position=st.floats(0.0, 1.0, exclude_max=True), mask=st.integers(1, 255))
def test_fuzz_flipped_bytes_give_the_points_or_a_clear_error(tmp_path_factory, tiny_bag, position, mask):
    data = bytearray(tiny_bag.read_bytes())
    data[int(position * len(data))] ^= mask
    broken = tmp_path_factory.mktemp("flip") / "flip.mcap"
    broken.write_bytes(bytes(data))
    try:
        clouds = _clouds(broken)
    except InputError:
        return
    assert clouds == _clouds(tiny_bag)  # no error: the flip hit bytes the points do not depend on


@st.composite
def point_layouts(draw):
    """(fields, point_step): x, y, z (and maybe intensity and others) packed with gaps, FLOAT32 or FLOAT64, the
    step a few bytes past the last; in three of ten, one field's offset, type or count is then made bad."""
    fields, offset = [], 0
    extra = draw(st.lists(st.sampled_from(["intensity", "ring", "t"]), max_size=2, unique=True))
    for name in draw(st.permutations(["x", "y", "z"])) + extra:
        offset += draw(st.sampled_from([0, 0, 1, 3]))
        datatype = draw(st.sampled_from([7, 8] if name in "xyz" else [2, 4, 7]))
        fields.append(SimpleNamespace(name=name, offset=offset, datatype=datatype, count=1))
        offset += _SIZES[datatype]
    point_step = offset + draw(st.sampled_from([0, 0, 2, 5]))
    if draw(st.integers(0, 9)) < 3:
        field = draw(st.sampled_from(fields))
        what = draw(st.sampled_from(["offset", "datatype", "count", "name", "point_step"]))
        if what == "point_step":
            point_step = max(point_step - draw(st.integers(1, 3)), 0)
        else:
            setattr(field, what, draw({"offset": st.integers(0, 30), "datatype": st.sampled_from([0, 2, 5, 9]),
                                       "count": st.sampled_from([0, 2]),
                                       "name": st.sampled_from(["x", "y", "w"])}[what]))
    return fields, point_step


_SIZES = {7: 4, 8: 8, 2: 1, 4: 2, 5: 4}
_STRUCT = {7: "f", 8: "d", 2: "B", 4: "H", 5: "i"}


def _cloud_bytes(fields, height, width, point_step, row_step, big, size, rng, scale) -> bytes:
    """``size`` random bytes, with x, y, z at each point overwritten by normal values x ``scale``, one in ten NaN."""
    data = bytearray(rng.integers(0, 256, size, np.uint8).tobytes())
    order = ">" if big else "<"
    axes = [f for f in fields if f.name in "xyz" and f.datatype in (7, 8)]
    for base in (r * row_step + c * point_step for r in range(height) for c in range(width)):
        for field in axes:
            value = float("nan") if rng.random() < 0.1 else float(rng.normal() * scale)
            start = base + field.offset
            if start + _SIZES[field.datatype] <= size:
                with np.errstate(over="ignore"):  # 1e200 as float32 is inf
                    data[start : start + _SIZES[field.datatype]] = np.array(value, order + DATATYPES[field.datatype]).tobytes()
    return bytes(data)


def _packed_points(fields, data, height, width, point_step, row_step, big):
    """Each point's (x, y, z, intensity or None), read value by value with struct: the fuzzer's oracle."""
    where = {f.name: f for f in fields}
    order = ">" if big else "<"
    points = []
    for base in (r * row_step + c * point_step for r in range(height) for c in range(width)):
        values = [struct.unpack_from(order + _STRUCT[where[a].datatype], data, base + where[a].offset)[0] for a in "xyz"]
        intensity = where.get("intensity")
        values.append(struct.unpack_from(order + _STRUCT[intensity.datatype], data, base + intensity.offset)[0]
                      if intensity else None)
        points.append(values)
    return points


@settings(derandomize=True, max_examples=400, deadline=None)
@given(layout=point_layouts(), height=st.integers(0, 3), width=st.integers(0, 5), row_extra=st.sampled_from([0, 3, -1]),
       data_extra=st.sampled_from([0, 0, 0, -1, 2]), big=st.booleans(), dense=st.booleans(), seed=st.integers(0, 99),
       scale=st.sampled_from([1.0, 30.0, 1e3, 1e200]))
def test_fuzz_any_pointcloud2_layout_decodes_exactly_or_gives_a_clear_error(layout, height, width, row_extra,
                                                                             data_extra, big, dense, seed, scale):
    fields, point_step = layout
    row_step = max(width * point_step + row_extra, 0)
    size = max(height * row_step + data_extra, 0)
    data = _cloud_bytes(fields, height, width, point_step, row_step, big, size, np.random.default_rng(seed), scale)
    message = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=2), frame_id="f"),
                              height=height, width=width, fields=fields, is_bigendian=big, point_step=point_step,
                              row_step=row_step, data=data, is_dense=dense)
    try:
        cloud = decode_pointcloud2(message, "fuzz.mcap", "/points message 0")
    except InputError as exc:
        assert str(exc).startswith("fuzz.mcap [/points message 0]: ")
        return
    points = _packed_points(fields, data, height, width, point_step, row_step, big)
    measured = [p for p in points if all(math.isfinite(v) for v in p if v is not None) and math.dist(p[:3], (0, 0, 0)) <= 1000]
    assert dense is False or len(measured) == len(points)
    assert cloud.xyz.tolist() == [p[:3] for p in measured] and len(cloud) + cloud.dropped == height * width
    assert cloud.intensity is None or cloud.intensity.tolist() == [np.float32(p[3]) for p in measured]


def test_float64_points_too_far_to_square_are_refused_as_beyond_1000_m(tmp_path, scan):
    # 1e200 m is finite in float64, but its square overflows to inf: still a point beyond 1000 m.
    def far_x(message):
        data = bytearray(message["data"])
        step = message["point_step"]
        data[7 * step : 7 * step + 8] = struct.pack("<d", 1e200)
        message["data"] = bytes(data)

    bag = _bag_of(tmp_path, scan, far_x, CloudLayout(xyz_type="f8"))
    assert _decode_error(bag).startswith(f"1 of {len(scan.points)} points lie beyond 1000 m, farther than a LiDAR "
                                         "measures (first at point 7: 1e+200, ")


def test_message_indexes_disagreeing_with_the_statistics_are_refused(tmp_path, scan):
    bag = write_bag(tmp_path / "two.mcap", [scan, small_scan(1)], chunk_size=1 << 24)  # both messages in one chunk
    with RosBag(bag) as opened:
        (offset,) = opened.chunks[0].message_index_offsets.values()
    data = bytearray(bag.read_bytes())
    opcode, length, channel, entries = struct.unpack_from("<BQHI", data, offset)
    struct.pack_into("<BQHI", data, offset, opcode, length - 16, channel, entries - 16)  # now it lists one message
    bag.write_bytes(bytes(data))
    with pytest.raises(InputError) as caught:
        PointCloudTopic(bag, "/points")
    assert caught.value.reason.startswith("the message indexes list 1 messages of '/points', the summary's statistics "
                                          "count 2: the bag's index is corrupt; `mcap recover")


@pytest.mark.parametrize("definition, message", [
    ("string data\n", {"data": "hello"}),
    ("uint32 height\nuint32 width\nstring fields\n", {"height": 1, "width": 2, "fields": "x"}),
])
def test_a_schema_named_pointcloud2_that_defines_another_message_is_refused(tmp_path, definition, message):
    from mcap_ros2.writer import Writer

    bag = tmp_path / "impostor.mcap"
    with open(bag, "wb") as stream:
        writer = Writer(stream)
        schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", definition)
        writer.write_message("/points", schema, message, log_time=1_000_000_000)
        writer.finish()
    reason = _decode_error(bag)
    assert reason.startswith("the message is no sensor_msgs/msg/PointCloud2: it lacks "), reason


def test_a_schema_that_does_not_parse_is_refused(tmp_path):
    from mcap.writer import Writer

    bag = tmp_path / "garbled.mcap"
    with open(bag, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2")
        schema = writer.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", b"uint32[ height\n!!! ???\n")
        writer.add_message(writer.register_channel("/points", "cdr", schema), 1, b"\0\1\0\0", 1)
        writer.finish()
    with pytest.raises(InputError, match="topic '/points': its sensor_msgs/msg/PointCloud2 schema does not parse"):
        PointCloudTopic(bag, "/points")


@settings(derandomize=True, max_examples=300, deadline=None)
@given(flips=st.lists(st.tuples(st.integers(0, 159), st.integers(1, 255)), min_size=1, max_size=3),
       cut=st.sampled_from([None, None, None, 20, 90, 150]))
def test_fuzz_mutated_message_payloads_decode_or_give_a_clear_error(tiny_bag, flips, cut):
    # The CDR bytes of the header, the sizes and the field descriptions (the first 160 of a tiny message) changed.
    with PointCloudTopic(tiny_bag, "/points") as topic:
        payload = bytearray(topic.bag.message_data(topic.locations[0], topic.record(0), 0))
        for position, mask in flips:
            payload[position] ^= mask
        topic.bag.message_data = lambda *args: bytes(payload[:cut])
        try:
            cloud = topic[0]
        except InputError as exc:
            assert str(exc).startswith(f"{tiny_bag} [/points message 0, log time 10 ns]: ")
            return
    assert cloud.xyz.shape == (len(cloud), 3) and len(cloud) + cloud.dropped == cloud.height * cloud.width
