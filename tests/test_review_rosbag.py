"""Review of the ROS 2 bag input on the PointCloud2 layouts real drivers publish (Velodyne, Ouster, Hesai/Livox),
odd-but-valid layouts, rosbag2 folders and encodings, and the CLI's messages.

Each message is packed here field by field from a simulated scan (its float32 values and true lasers known),
with numpy structured arrays that share no code with rangekit's decoder, and written with mcap-ros2-support.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rangekit.datasets.rosbag import BagFrames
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
