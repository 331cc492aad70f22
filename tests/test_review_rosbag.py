"""Review of the ROS 2 bag input on the PointCloud2 layouts real drivers publish (Velodyne, Ouster, Hesai/Livox),
odd-but-valid layouts, rosbag2 folders and encodings, and the CLI's messages.

Each message is packed here field by field from a simulated scan (its float32 values and true lasers known),
with numpy structured arrays that share no code with rangekit's decoder, and written with mcap-ros2-support.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from rangekit.datasets.rosbag import BagFrames
from rangekit.io.rosbag import PointCloudTopic
from rangekit.errors import InputError
from rangekit.synth.rosbag_writer import write_pointcloud2_bag
from rosbag_builder import small_scan

CODES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


@pytest.fixture(scope="module")
def scan():
    return small_scan(0)


def packed_message(scan, fields, point_step: int, values: dict, big_endian: bool = False, stamp_ns: int = 0) -> dict:
    """A PointCloud2 message dict of ``scan``: ``fields`` (name, offset, numpy type code, [count]) packed at their
    offsets in ``point_step``-byte points, ``values[name]`` the column of each named field (others 0)."""
    order = ">" if big_endian else "<"
    formats = [order + f[2] if len(f) < 4 else (order + f[2], (f[3],)) for f in fields]
    dtype = np.dtype({"names": [f"field{k}" for k in range(len(fields))], "formats": formats,
                      "offsets": [f[1] for f in fields], "itemsize": point_step})
    points = np.zeros(len(scan.points), dtype)
    for k, field in enumerate(fields):
        if field[0] in values:
            points[f"field{k}"] = values[field[0]]
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return {"header": {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": "lidar"}, "height": 1,
            "width": len(points), "is_bigendian": big_endian, "point_step": point_step,
            "row_step": point_step * len(points), "data": points.tobytes(), "is_dense": True,
            "fields": [{"name": f[0], "offset": f[1], "datatype": CODES[f[2]], "count": f[3] if len(f) > 3 else 1}
                       for f in fields]}


def scan_values(scan) -> dict:
    """The scan's columns by field name; ring numbered bottom-up as the Velodyne driver does."""
    return {"x": scan.points[:, 0], "y": scan.points[:, 1], "z": scan.points[:, 2], "intensity": scan.points[:, 3],
            "ring": 15 - scan.laser}


def assert_frame_is_the_scan(bag: Path, scan, ring: bool = True) -> None:
    frames = BagFrames([bag], "/points")
    cloud = frames.read(0).cloud
    assert np.array_equal(cloud.points, scan.points)
    assert (cloud.ring is not None) == ring
    if ring:
        assert np.array_equal(cloud.ring, 15 - scan.laser)
    frames.close()


# -------------------------------------------------------------- layouts
def test_repeated_padding_fields_named_underscore_are_skipped_over(tmp_path, scan):
    # pcl::PointXYZI as a PCLPointCloud2 read from a PCD: x y z, "_" x 4 bytes, intensity, "_" x 12 bytes.
    fields = [("x", 0, "f4"), ("y", 4, "f4"), ("z", 8, "f4"), ("_", 12, "u1", 4), ("intensity", 16, "f4"),
              ("ring", 20, "u2"), ("_", 22, "u1", 10)]
    bag = write_pointcloud2_bag(tmp_path / "pcl.mcap", [("/points", packed_message(scan, fields, 32, scan_values(scan)),
                                                         1)])
    assert_frame_is_the_scan(bag, scan)


# -------------------------------------------------------------- rosbag2 folders
def test_a_split_rosbag2_folder_s_bags_come_in_their_numbers_order(tmp_path, scan):
    # rosbag2 splits a recording (--max-bag-size) into NAME_0.mcap, NAME_1.mcap, ..., NAME_10.mcap.
    folder = tmp_path / "rosbag2_2024_05_01-10_00_00"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n")
    message = packed_message(scan, [("x", 0, "f4"), ("y", 4, "f4"), ("z", 8, "f4")], 12, scan_values(scan))
    for k in range(12):
        write_pointcloud2_bag(folder / f"{folder.name}_{k}.mcap", [("/points", message, (k + 1) * 100_000_000)])
    frames = BagFrames([folder], "/points")
    assert [Path(frames.source_path(i)).name for i in range(12)] == [f"{folder.name}_{k}.mcap" for k in range(12)]
    assert [frames.topics[i].log_time(0) for i in range(12)] == [(k + 1) * 100_000_000 for k in range(12)]
    frames.close()


XYZ = [("x", 0, "f4"), ("y", 4, "f4"), ("z", 8, "f4")]
DRIVER_LAYOUTS = {
    # ROS 2 velodyne_pointcloud: 22-byte points, ring and time unaligned.
    "velodyne-22": (XYZ + [("intensity", 12, "f4"), ("ring", 16, "u2"), ("time", 18, "f4")], 22),
    "velodyne-pcl-32": (XYZ + [("intensity", 16, "f4"), ("ring", 20, "u2"), ("time", 24, "f4")], 32),
    "ouster-48": (XYZ + [("intensity", 16, "f4"), ("t", 20, "u4"), ("reflectivity", 24, "u2"), ("ring", 26, "u2"),
                         ("ambient", 28, "u2"), ("range", 32, "u4")], 48),
    "ouster-48-uint8-ring": (XYZ + [("intensity", 16, "f4"), ("t", 20, "u4"), ("reflectivity", 24, "u2"),
                                    ("ring", 26, "u1"), ("ambient", 28, "u2"), ("range", 32, "u4")], 48),
    "hesai-float64-timestamp": (XYZ + [("intensity", 12, "f4"), ("timestamp", 16, "f8"), ("ring", 24, "u2")], 32),
    "int32-ring": (XYZ + [("intensity", 12, "f4"), ("ring", 16, "i4")], 20),
    "float32-ring": (XYZ + [("intensity", 12, "f4"), ("ring", 16, "f4")], 20),
    "count-3-normal-before": (XYZ + [("normal", 12, "f4", 3), ("intensity", 24, "f4"), ("ring", 28, "u2")], 32),
    "count-0-field": (XYZ + [("nothing", 12, "f4", 0), ("intensity", 12, "f4"), ("ring", 16, "u2")], 20),
}


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("name", DRIVER_LAYOUTS)
def test_driver_layouts_decode_to_the_scan_and_its_rings(tmp_path, scan, name, big_endian):
    fields, point_step = DRIVER_LAYOUTS[name]
    message = packed_message(scan, fields, point_step, scan_values(scan), big_endian)
    bag = write_pointcloud2_bag(tmp_path / "drive.mcap", [("/points", message, 1)])
    assert_frame_is_the_scan(bag, scan)


def test_a_ring_of_a_signed_type_below_zero_is_refused(tmp_path, scan):
    values = dict(scan_values(scan), ring=np.where(np.arange(len(scan.points)) == 5, -1, 15 - scan.laser))
    message = packed_message(scan, XYZ + [("intensity", 12, "f4"), ("ring", 16, "i4")], 20, values)
    bag = write_pointcloud2_bag(tmp_path / "drive.mcap", [("/points", message, 1)])
    with pytest.raises(InputError, match=r"drive.mcap \[/points message 0.*ring values lie outside 0..255 \(first at "
                                         r"point 5: -1\)"):
        BagFrames([bag], "/points").read(0)


def _cdr_big_endian(message: dict) -> bytes:
    """A PointCloud2 serialised as big-endian CDR (encapsulation 00 00), alignment from after the header."""
    out = bytearray(b"\x00\x00\x00\x00")

    def u32(value: int, code: str = ">I") -> None:
        out.extend(b"\x00" * (-(len(out) - 4) % 4))
        out.extend(struct.pack(code, value))

    def string(text: str) -> None:
        u32(len(text) + 1)
        out.extend(text.encode() + b"\x00")

    u32(message["header"]["stamp"]["sec"], ">i")
    u32(message["header"]["stamp"]["nanosec"])
    string(message["header"]["frame_id"])
    for key in ("height", "width"):
        u32(message[key])
    u32(len(message["fields"]))
    for field in message["fields"]:
        string(field["name"])
        u32(field["offset"])
        out.append(field["datatype"])
        u32(field["count"])
    out.append(int(message["is_bigendian"]))
    for key in ("point_step", "row_step"):
        u32(message[key])
    u32(len(message["data"]))
    out.extend(message["data"])
    out.append(int(message["is_dense"]))
    return bytes(out)


def test_a_big_endian_cdr_message_on_a_channel_with_qos_metadata_decodes(tmp_path, scan):
    from mcap.writer import Writer

    from rangekit.synth.rosbag_writer import POINTCLOUD2_DEFINITION

    fields, point_step = DRIVER_LAYOUTS["ouster-48"]
    message = packed_message(scan, fields, point_step, scan_values(scan), True, stamp_ns=1_700_000_000_000_000_001)
    qos = ("- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 2147483647\n"
           "    nsec: 4294967295\n  avoid_ros_namespace_conventions: false\n")
    bag = tmp_path / "be.mcap"
    with open(bag, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="rosbag2")
        schema = writer.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", POINTCLOUD2_DEFINITION.encode())
        channel = writer.register_channel("/points", "cdr", schema, metadata={"offered_qos_profiles": qos})
        writer.add_message(channel, 5, _cdr_big_endian(message), 5, 0)
        writer.finish()
    assert_frame_is_the_scan(bag, scan)
    with PointCloudTopic(bag, "/points") as topic:
        assert topic[0].stamp_ns == 1_700_000_000_000_000_001


def test_messages_of_different_sizes_in_log_time_order_whatever_their_stamps(tmp_path):
    scans = [small_scan(seed) for seed in (0, 1, 2)]
    assert len({len(s.points) for s in scans}) == 3
    # Logged in file order 2, 0, 1 by log time; header stamps run backwards.
    log_times = [3_000, 1_000, 2_000]
    messages = [("/points", packed_message(s, XYZ + [("ring", 12, "u2")], 14, scan_values(s), stamp_ns=10_000 - t), t)
                for s, t in zip(scans, log_times)]
    bag = write_pointcloud2_bag(tmp_path / "drive.mcap", messages)
    frames = BagFrames([bag], "/points")
    for index, expected in enumerate((scans[1], scans[2], scans[0])):
        cloud = frames.read(index).cloud
        assert np.array_equal(cloud.points[:, :3], expected.points[:, :3])
        assert np.array_equal(cloud.ring, 15 - expected.laser)
    frames.close()


# -------------------------------------------------------------- the command line
def test_cli_errors_on_bags_are_one_line_without_a_traceback(tmp_path, scan):
    import subprocess
    import sys

    bag = write_pointcloud2_bag(tmp_path / "drive.mcap", [("/points", packed_message(
        scan, DRIVER_LAYOUTS["ouster-48"][0], 48, scan_values(scan)), 1)])
    (tmp_path / "cut.mcap").write_bytes(bag.read_bytes()[:5000])
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    cases = [
        (["convert", "rosbag", str(bag), "--topic", "/nope", "--out", str(tmp_path / "o1")],
         "no topic '/nope' in the bag; its topics: /points (sensor_msgs/msg/PointCloud2, 1 message)"),
        (["convert", "rosbag", str(tmp_path / "cut.mcap"), "--out", str(tmp_path / "o2")],
         "the bag is truncated or was not closed"),
        (["inspect", "rosbag", str(tmp_path / "empty")], "the folder holds no .mcap bag"),
        (["convert", "rosbag", str(bag), "--columns", "x,y,z", "--out", str(tmp_path / "o3")],
         "the rosbag dataset takes no option columns"),
    ]
    for args, message in cases:
        run = subprocess.run([sys.executable, "-m", "rangekit.cli.main", *args], capture_output=True, text=True,
                             timeout=300)
        output = run.stdout + run.stderr
        assert run.returncode == 2 and "Traceback" not in output, output
        assert message in " ".join(output.split()), output


def test_ouster_points_without_intensity_decode_with_intensity_zero(tmp_path, scan):
    fields = XYZ + [("t", 16, "u4"), ("reflectivity", 20, "u2"), ("ring", 22, "u2"), ("ambient", 24, "u2"),
                    ("range", 28, "u4")]
    bag = write_pointcloud2_bag(tmp_path / "os.mcap", [("/points", packed_message(scan, fields, 48,
                                                                                    scan_values(scan)), 1)])
    cloud = BagFrames([bag], "/points").read(0).cloud
    assert np.array_equal(cloud.points[:, :3], scan.points[:, :3]) and not cloud.points[:, 3].any()
    assert np.array_equal(cloud.ring, 15 - scan.laser)
