"""ROS 2 bags (MCAP) of PointCloud2: decoded points equal the simulator's exactly, in every layout drivers use.

The bags are written here with mcap-ros2-support's writer from simulator
scans (``rangekit.synth``, which knows each point's true laser row); one
message is packed byte by byte with ``struct`` so that the decoder is also
checked against a writer that shares no code with it.
"""
from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.writer import CompressionType, IndexType

from rangekit.errors import ConfigError, InputError
from rangekit.io.pointcloud2 import decode_pointcloud2
from rangekit.io.rosbag import POINTCLOUD2, PointCloudTopic, RosBag
from rangekit.synth.rosbag_writer import CloudLayout, pointcloud2_message, velodyne_rings, write_pointcloud2_bag
from rosbag_builder import STAMP_NS, STRING_DEFINITION, rewrite_bag, small_scan, write_bag


@pytest.fixture(scope="module")
def scans():
    return [small_scan(0), small_scan(1)]


LAYOUTS = {
    "float32-ring-little": CloudLayout(),
    "float64-ring-big": CloudLayout(xyz_type="f8", big_endian=True),
    "float32-no-ring": CloudLayout(ring_field=None),
    "float32-channel-padded": CloudLayout(ring_field="channel", point_padding=7),
    "float64-big-padded-no-intensity": CloudLayout(xyz_type="f8", big_endian=True, point_padding=5, intensity=False),
    "organised-float32-little": CloudLayout(organised=True),
    "organised-float64-big-row-padding": CloudLayout(xyz_type="f8", big_endian=True, organised=True, point_padding=3,
                                                     row_padding=11),
    "organised-no-ring-padded": CloudLayout(organised=True, ring_field=None, point_padding=4),
}


@pytest.mark.parametrize("name", LAYOUTS)
def test_decoded_points_equal_the_simulator_s(tmp_path, scans, name):
    layout = LAYOUTS[name]
    bag = write_bag(tmp_path / "scan.mcap", scans, layout)
    with PointCloudTopic(bag, "/points") as topic:
        assert len(topic) == 2
        for i, scan in enumerate(scans):
            cloud = topic[i]
            assert cloud.xyz.dtype == np.dtype(layout.xyz_type)
            assert np.array_equal(cloud.xyz, scan.points[:, :3])
            if layout.intensity:
                assert cloud.intensity_field == "intensity" and np.array_equal(cloud.intensity, scan.points[:, 3])
            else:
                assert cloud.intensity is None and cloud.intensity_field is None
            if layout.ring_field:
                assert cloud.ring_field == layout.ring_field
                assert np.array_equal(cloud.ring, velodyne_rings(16)[scan.laser])
            else:
                assert cloud.ring is None
            cells = 16 * 900 if layout.organised else len(scan.points)
            assert (cloud.height, cloud.width) == ((16, 900) if layout.organised else (1, len(scan.points)))
            assert cloud.dropped == cells - len(scan.points)  # organised: the shots without a return
            assert (cloud.dropped > 0) == layout.organised
            assert cloud.stamp_ns == STAMP_NS + i * 100_000_000 and cloud.frame_id == f"lidar{i}"
            assert topic.log_time(i) == 1_000_000_000 + i * 100_000_000


def _field(name: str, offset: int, datatype: int, count: int = 1) -> SimpleNamespace:
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=count)


def test_a_message_packed_byte_by_byte_decodes_to_its_values():
    # Big-endian: x, y, z float64, a 3-byte gap, ring uint16 (Ouster's "channel"), intensity uint8, 1 pad byte;
    # two rows of two points, each row followed by 6 padding bytes.
    points = [(1.5, -2.25, 0.125, 7, 200), (3.0, 4.0, -1.0, 0, 13), (-0.5, 0.0, 2.0, 65535, 0), (10.0, 20.0, 30.0, 9, 255)]
    point_step, row_step = 24 + 3 + 2 + 1 + 1, 2 * 31 + 6
    rows = []
    for row in (points[:2], points[2:]):
        packed = b"".join(struct.pack(">ddd", x, y, z) + b"\xee" * 3 + struct.pack(">HB", ring, i) + b"\xee"
                          for x, y, z, ring, i in row)
        rows.append(packed + b"\xff" * 6)
    fields = [_field("x", 0, 8), _field("y", 8, 8), _field("z", 16, 8), _field("channel", 27, 4),
              _field("intensity", 29, 2)]
    message = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=12, nanosec=34), frame_id="os_lidar"),
                              height=2, width=2, fields=fields, is_bigendian=True, point_step=point_step,
                              row_step=row_step, data=b"".join(rows), is_dense=True)
    cloud = decode_pointcloud2(message)
    assert cloud.xyz.tolist() == [list(p[:3]) for p in points]
    assert cloud.ring.tolist() == [7, 0, 65535, 9] and cloud.ring_field == "channel"
    assert cloud.intensity.tolist() == [200.0, 13.0, 0.0, 255.0]
    assert cloud.stamp_ns == 12_000_000_034 and cloud.frame_id == "os_lidar"


def test_an_unused_field_with_count_above_one_is_skipped_over():
    # x, y, z float32, then "normal" FLOAT32 x 3 (a sub-array), then intensity float32.
    values = [(1.0, 2.0, 3.0, (0.1, 0.2, 0.3), 0.5), (-4.0, 5.5, 6.0, (0.0, 0.0, 1.0), 0.25)]
    data = b"".join(struct.pack("<3f3ff", *p[:3], *p[3], p[4]) for p in values)
    fields = [_field("x", 0, 7), _field("y", 4, 7), _field("z", 8, 7), _field("normal", 12, 7, 3),
              _field("intensity", 24, 7)]
    message = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id=""), height=1,
                              width=2, fields=fields, is_bigendian=False, point_step=28, row_step=56, data=data,
                              is_dense=True)
    cloud = decode_pointcloud2(message)
    assert cloud.xyz.tolist() == [[1.0, 2.0, 3.0], [-4.0, 5.5, 6.0]]
    assert cloud.intensity.tolist() == [0.5, 0.25] and cloud.ring is None


def test_messages_come_in_log_time_order(tmp_path, scans):
    layout = CloudLayout()
    third = small_scan(2)
    messages = [("/points", pointcloud2_message(scan, layout, STAMP_NS, str(seed)), log_time)
                for scan, seed, log_time in ((scans[0], 0, 300), (scans[1], 1, 100), (third, 2, 200))]
    bag = write_pointcloud2_bag(tmp_path / "shuffled.mcap", messages, chunk_size=1)
    with PointCloudTopic(bag, "/points") as topic:
        assert [topic.log_time(i) for i in range(3)] == [100, 200, 300]
        assert [topic[i].frame_id for i in range(3)] == ["1", "2", "0"]
        assert np.array_equal(topic[1].xyz, third.points[:, :3])


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
@pytest.mark.parametrize("chunk_size", [1, 1 << 24])
def test_every_chunk_compression_and_chunking_reads_back(tmp_path, scans, compression, chunk_size):
    bag = write_bag(tmp_path / "scan.mcap", scans, compression=compression, chunk_size=chunk_size)
    with PointCloudTopic(bag, "/points") as topic:
        for i in (1, 0, 1):  # out of order: a chunk kept for the next read must not serve another
            assert np.array_equal(topic[i].xyz, scans[i].points[:, :3])
        spans = [topic.input_span(i) for i in range(2)]
    size = bag.stat().st_size
    assert all(span.path == str(bag) and 0 < span.offset and span.offset + span.length < size for span in spans)
    if chunk_size == 1:  # one chunk per message: each frame's span is its own
        assert spans[0].offset + spans[0].length <= spans[1].offset
    else:
        assert spans[0] == spans[1]


def test_chunks_without_message_indexes_are_read_to_index_them(tmp_path, scans):
    bag = write_bag(tmp_path / "scan.mcap", scans, chunk_size=1)
    bare = rewrite_bag(bag, tmp_path / "bare.mcap", index_types=IndexType.CHUNK, chunk_size=1)
    with RosBag(bare) as opened:
        assert opened.chunks and all(not chunk.message_index_offsets for chunk in opened.chunks)
    with PointCloudTopic(bare, "/points") as topic:
        assert len(topic) == 2
        assert all(np.array_equal(topic[i].xyz, scans[i].points[:, :3]) for i in range(2))


def test_topics_are_listed_with_their_types_and_counts(tmp_path, scans):
    extra = [("/chatter", "std_msgs/msg/String", STRING_DEFINITION, {"data": f"hello {i}"}, 5 + i) for i in range(3)]
    messages = [(topic, pointcloud2_message(scans[0], CloudLayout(), STAMP_NS), t)
                for topic, t in (("/points", 10), ("/points", 20), ("/velodyne_points", 30))]
    bag = write_pointcloud2_bag(tmp_path / "mixed.mcap", messages, extra_topics=extra)
    with RosBag(bag) as opened:
        listed = [(t.topic, t.schema_name, t.message_count) for t in opened.topics()]
    assert listed == [("/chatter", "std_msgs/msg/String", 3), ("/points", POINTCLOUD2, 2),
                      ("/velodyne_points", POINTCLOUD2, 1)]
    # Counted from the message indexes where a bag has no statistics record.
    plain = rewrite_bag(bag, tmp_path / "no-stats.mcap", use_statistics=False, compression=CompressionType.NONE)
    with RosBag(plain) as opened:
        assert opened.statistics is None
        assert [(t.topic, t.message_count) for t in opened.topics()] == [("/chatter", 3), ("/points", 2),
                                                                          ("/velodyne_points", 1)]


# ---------------------------------------------------------------- the adapter: conversion, resume, CLI, viewer
NUMBERINGS = {
    # Velodyne's driver counts rings from the lowest laser up, Ouster's channel from the top down; the third
    # interleaves the halves as raw laser ids do.
    "velodyne-ring-bottom-up": ("ring", lambda laser: 15 - laser),
    "ouster-channel-top-down": ("channel", lambda laser: laser),
    "interleaved-ring": ("ring", lambda laser: np.r_[np.arange(15, 0, -2), np.arange(14, -1, -2)][laser]),
}


def _numbered_bag(path, scans, numbering: str, organised: bool = False):
    field, number = NUMBERINGS[numbering]
    layout = CloudLayout(ring_field=field, organised=organised, point_padding=6)
    rings = number(np.arange(16))
    messages = [("/points", pointcloud2_message(scan, layout, STAMP_NS + i, "lidar", rings), 10 + i)
                for i, scan in enumerate(scans)]
    return write_pointcloud2_bag(path, messages, chunk_size=1)


def _convert(bag, out, **config):
    from rangekit.convert import ConvertConfig, RunOptions, convert

    return convert(ConvertConfig("rosbag", [str(bag)], input_options={"topic": "/points"}, **config), out,
                   RunOptions(workers=1))


@pytest.mark.parametrize("numbering, organised", [("velodyne-ring-bottom-up", False), ("ouster-channel-top-down", True),
                                                  ("interleaved-ring", False)])
def test_converted_rows_from_the_ring_field_are_the_simulators_true_rows(tmp_path, scans, numbering, organised):
    from rangekit.shards import ShardDataset
    from test_ring_columns import point_rows

    bag = _numbered_bag(tmp_path / "drive.mcap", scans, numbering, organised)
    result = _convert(bag, tmp_path / "out", intrinsics_frames=1)
    sensor = result.manifest.sensor
    assert sensor["rings"] == [int(v) for v in NUMBERINGS[numbering][1](np.arange(16))]  # row r holds laser r's ring
    assert sensor["intrinsics"]["diagnostics"]["method"] == "ring"
    ds = ShardDataset(tmp_path / "out")
    assert ds.frame_ids == ["drive-000000", "drive-000001"]
    for k, scan in enumerate(scans):
        sample = ds.sample(k)
        assert sample.meta["source"] == f"drive.mcap:/points:{k}" and sample.meta["dataset"] == "rosbag"
        assert np.array_equal(point_rows(sample, len(scan.points)), scan.laser)  # frame 1 was not fitted on
    assert result.manifest.config["input_options"] == {"topic": "/points"}


def test_resume_reuses_unchanged_messages_and_redoes_a_changed_one(tmp_path, scans):
    bag = _numbered_bag(tmp_path / "drive.mcap", scans, "velodyne-ring-bottom-up")
    first = _convert(bag, tmp_path / "out", intrinsics_frames=1, frames_per_shard=1)
    assert (first.written, first.reused) == (2, 0)
    again = _convert(bag, tmp_path / "out", intrinsics_frames=1, frames_per_shard=1)
    assert (again.written, again.reused) == (0, 2)
    # The second message replaced by another sweep: its chunk record changes, the first message's does not.
    _numbered_bag(bag, [scans[0], small_scan(2)], "velodyne-ring-bottom-up")
    changed = _convert(bag, tmp_path / "out", intrinsics_frames=1, frames_per_shard=1)
    assert (changed.written, changed.reused) == (1, 1)
    fresh = _convert(bag, tmp_path / "fresh", intrinsics_frames=1, frames_per_shard=1)
    for name in ("shard-00000.mcap", "shard-00001.mcap"):
        assert (tmp_path / "out" / name).read_bytes() == (tmp_path / "fresh" / name).read_bytes()
    assert fresh.manifest.frames[1].inputs == changed.manifest.frames[1].inputs


def test_the_viewer_shows_the_shards_sample(tmp_path, scans):
    from rangekit.shards import ShardDataset
    from rangekit.viz import ViewOptions, open_view
    from test_adapters import assert_same_sample

    bag = _numbered_bag(tmp_path / "drive.mcap", scans, "interleaved-ring")
    _convert(bag, tmp_path / "out", intrinsics_frames=1, layers=2, split="drive")  # the CLI's split: the bag's name
    content = open_view(bag, 0, ViewOptions(layers=2, input_options={"topic": "/points"}))
    assert_same_sample(content.sample, ShardDataset(tmp_path / "out").sample(0))
    assert np.array_equal(content.rows, scans[0].laser)


def test_calibrate_fits_the_lines_of_the_ring_rows(tmp_path, scans):
    from rangekit import datasets

    bag = _numbered_bag(tmp_path / "drive.mcap", scans, "velodyne-ring-bottom-up")
    intrinsics, accumulator, root, used = datasets.estimate_laser_model(
        datasets.get("rosbag"), [bag], "", 2, None, False, {"topic": "/points"})
    assert (intrinsics.num_lasers, accumulator, root, used) == (16, None, bag, 2)
    truth = scans[0].spec
    assert np.degrees(np.abs(intrinsics.inclination - truth.inclination)).max() < 0.01
    assert np.abs(intrinsics.height - truth.height).max() < 0.01


def test_cli_inspect_lists_the_topics_and_convert_names_a_missing_one(tmp_path, scans):
    from typer.testing import CliRunner

    from rangekit.cli.main import app

    extra = [("/chatter", "std_msgs/msg/String", STRING_DEFINITION, {"data": "hi"}, 5)]
    messages = [(topic, pointcloud2_message(scans[0], CloudLayout(), STAMP_NS), t)
                for topic, t in (("/front/points", 10), ("/rear/points", 20), ("/rear/points", 30))]
    bag = write_pointcloud2_bag(tmp_path / "two.mcap", messages, extra_topics=extra)
    runner = CliRunner()
    listed = runner.invoke(app, ["inspect", str(bag)], terminal_width=200)
    assert listed.exit_code == 0, listed.output
    lines = [" ".join(line.replace("│", " ").split()) for line in listed.output.splitlines()]
    assert "/chatter std_msgs/msg/String 1" in lines
    assert "/front/points sensor_msgs/msg/PointCloud2 1 yes (--topic)" in lines
    assert "/rear/points sensor_msgs/msg/PointCloud2 2 yes (--topic)" in lines
    missing = runner.invoke(app, ["convert", "rosbag", str(bag), "--out", str(tmp_path / "o")], terminal_width=400)
    assert missing.exit_code == 2 and "Traceback" not in missing.output
    assert (f"error: {bag}: pass --topic: the bag's sensor_msgs/msg/PointCloud2 topics are /front/points, "
            "/rear/points") in " ".join(missing.output.split())
    wrong = runner.invoke(app, ["convert", str(bag), "--topic", "/chatter", "--out", str(tmp_path / "o")],
                          terminal_width=400)
    assert wrong.exit_code == 2
    assert "topic '/chatter' carries std_msgs/msg/String, not sensor_msgs/msg/PointCloud2" in " ".join(wrong.output.split())


def test_a_rosbag2_folder_s_bags_are_read_in_name_order(tmp_path, scans):
    from rangekit import datasets
    from rangekit.datasets.rosbag import BagFrames

    folder = tmp_path / "drive"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n")
    third = small_scan(2)
    write_bag(folder / "drive_1.mcap", [third])
    write_bag(folder / "drive_0.mcap", scans)
    assert datasets.detect(folder) is datasets.get("rosbag")
    frames = BagFrames([folder], "/points")
    assert len(frames) == 3
    assert [frames.frame_id(i) for i in range(3)] == ["drive_0-000000", "drive_0-000001", "drive_1-000000"]
    assert frames.source_name(2) == "drive_1.mcap:/points:0" and frames.spans(2)[0].path == str(folder / "drive_1.mcap")
    for i, scan in enumerate([*scans, third]):
        assert np.array_equal(frames[i].points[:, :3], scan.points[:, :3])
    frames.close()


def test_two_bags_of_one_name_are_refused(tmp_path, scans):
    from rangekit.datasets.rosbag import BagFrames

    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        write_bag(tmp_path / side / "drive.mcap", scans[:1])
    with pytest.raises(InputError, match="two bags are named 'drive'"):
        BagFrames([tmp_path / "left" / "drive.mcap", tmp_path / "right" / "drive.mcap"], "/points")


def test_a_bag_without_pointcloud2_and_a_schema_rangekit_cannot_decode_are_refused(tmp_path, scans):
    from mcap.writer import Writer

    from rangekit.datasets.rosbag import resolve_topic

    extra = [("/chatter", "std_msgs/msg/String", STRING_DEFINITION, {"data": "hi"}, 5)]
    chatter = write_pointcloud2_bag(tmp_path / "chatter.mcap", [], extra_topics=extra)
    with pytest.raises(ConfigError) as caught:
        resolve_topic(None, [chatter])
    assert str(caught.value) == (f"{chatter}: the bag has no sensor_msgs/msg/PointCloud2 topic (its topics: /chatter "
                                 "(std_msgs/msg/String, 1 message))")
    idl = tmp_path / "idl.mcap"
    with open(idl, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2")
        schema = writer.register_schema(POINTCLOUD2, "ros2idl", b"module sensor_msgs {};")
        channel = writer.register_channel("/points", "cdr", schema)
        writer.add_message(channel, 1, b"\0\1\0\0", 1)
        writer.finish()
    with pytest.raises(InputError) as caught:
        PointCloudTopic(idl, "/points")
    assert str(caught.value) == (f"{idl}: topic '/points': rangekit reads ROS 2 messages as cdr with a ros2msg "
                                 "schema, got cdr messages, ros2idl schema")
