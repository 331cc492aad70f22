"""Mutation survivors of rangekit/io/rosbag.py and pointcloud2.py (bench/mutation.py), killed by behaviour tests."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from rangekit.errors import InputError
from rangekit.io.pointcloud2 import point_dtype
from rangekit.io.rosbag import PointCloudTopic
from rosbag_builder import small_scan, write_bag


def _split_over_two_channels(source: Path, target: Path) -> Path:
    """``source`` copied with its messages alternating between two channels of the same topic (two publishers)."""
    with open(source, "rb") as f_in, open(target, "wb") as f_out:
        writer = Writer(f_out, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="rangekit tests")
        schema_ids, channel_ids = {}, {}
        for i, (schema, channel, message) in enumerate(make_reader(f_in).iter_messages(log_time_order=False)):
            if schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if not channel_ids:
                channel_ids = {k: writer.register_channel(channel.topic, channel.message_encoding, schema_ids[schema.id])
                               for k in (0, 1)}
            writer.add_message(channel_ids[i % 2], message.log_time, message.data, message.publish_time, message.sequence)
        writer.finish()
    return target


def test_a_topic_published_on_two_channels_reads_every_message_in_log_time_order(tmp_path):
    scans = [small_scan(0), small_scan(1), small_scan(2)]
    bag = _split_over_two_channels(write_bag(tmp_path / "one.mcap", scans), tmp_path / "two.mcap")
    with PointCloudTopic(bag, "/points") as topic:
        assert len(topic) == 3
        # write_bag logs message i at 1 s + i * 0.1 s
        assert [topic.log_time(i) for i in range(3)] == [1_000_000_000, 1_100_000_000, 1_200_000_000]
        for i, scan in enumerate(scans):
            assert np.array_equal(topic[i].xyz, scan.points[:, :3])


def _field(name: str, offset: int, datatype: int, count: int = 1) -> SimpleNamespace:
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=count)


def test_pointfield_errors_name_every_datatype_by_its_sensor_msgs_name():
    # sensor_msgs/msg/PointField: INT8 = 1, UINT8 = 2, INT16 = 3, UINT16 = 4, INT32 = 5, UINT32 = 6,
    # FLOAT32 = 7, FLOAT64 = 8.
    xyz = [_field("x", 0, 7), _field("y", 4, 7), _field("z", 8, 7)]
    with pytest.raises(InputError) as caught:
        point_dtype([*xyz, _field("ring", 13, 3)], 14, False)
    assert str(caught.value) == "field 'ring' (INT16 x 1 at byte offset 13) runs past point_step 14"
    with pytest.raises(InputError) as caught:
        point_dtype([*xyz, _field("ring", 12, 9)], 16, False)
    assert str(caught.value) == ("field 'ring' has unknown datatype code 9 (PointField knows 1..8: 1 INT8, 2 UINT8, "
                                 "3 INT16, 4 UINT16, 5 INT32, 6 UINT32, 7 FLOAT32, 8 FLOAT64)")
