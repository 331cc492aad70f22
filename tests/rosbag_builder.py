"""ROS 2 bags for the rosbag tests: simulator scans as PointCloud2 (mcap-ros2-support's writer), and re-written bags.

``small_scan`` is a 16-laser simulator scan (true rows known); ``write_bag``
stores scans with a :class:`~rangekit.synth.rosbag_writer.CloudLayout`;
``rewrite_bag`` copies a bag record by record with mcap's own writer, each
message payload passed through ``edit`` and the writer's options changed
(no message indexes, no chunks), for the inputs no ROS 2 writer makes on
purpose.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from rangekit.synth import Scene, SensorSpec, simulate
from rangekit.synth.rosbag_writer import CloudLayout, pointcloud2_message, write_pointcloud2_bag

STAMP_NS = 1_700_000_000_123_456_789
STRING_DEFINITION = "string data\n"


def small_scan(seed: int = 0):
    """A 16-laser, 900-shot simulator scan of a random street (about 13 000 points)."""
    spec = SensorSpec.uniform(16, math.radians(15.0), math.radians(-15.0), azimuth_steps=900)
    return simulate(spec, Scene.random(seed), seed)


def write_bag(path: Path, scans, layout: CloudLayout = CloudLayout(), topic: str = "/points", **options) -> Path:
    """``scans`` as messages of ``topic``, message i stamped STAMP_NS + i * 0.1 s and logged at i * 0.1 s + 1 s."""
    messages = [(topic, pointcloud2_message(scan, layout, STAMP_NS + i * 100_000_000, f"lidar{i}"),
                 1_000_000_000 + i * 100_000_000) for i, scan in enumerate(scans)]
    return write_pointcloud2_bag(path, messages, **options)


def rewrite_bag(source: Path, target: Path, edit: Callable[[int, bytes], bytes] = lambda i, data: data,
                **writer_options) -> Path:
    """Copy ``source`` to ``target`` with mcap's writer (``writer_options``), message i's payload through ``edit``."""
    with open(source, "rb") as f_in, open(target, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out, compression=writer_options.pop("compression", CompressionType.ZSTD), **writer_options)
        writer.start(profile="ros2", library="rangekit tests")
        schemas, channels = {}, {}
        for i, (schema, channel, message) in enumerate(reader.iter_messages(log_time_order=False)):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id])
            writer.add_message(channels[channel.id], message.log_time, edit(i, message.data), message.publish_time,
                               message.sequence)
        writer.finish()
    return target
