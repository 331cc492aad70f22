"""Store simulated scans as ROS 2 ``sensor_msgs/msg/PointCloud2`` messages in an MCAP bag (mcap-ros2-support's writer).

:class:`CloudLayout` says how a scan's points are laid out: x, y, z as
float32 or float64, an intensity field (the scan's reflectance), a ring
field (``ring`` or ``channel``, the driver's laser number: by default
Velodyne's, 0 = the lowest beam), padding bytes inside ``point_step`` and
after each row, byte order, and organised (one row per laser, one column per
shot, NaN where a shot has no return, ``is_dense`` false) or unorganised
(one row of the returns, ``is_dense`` true). Decoding a written message
gives back the scan's points in the simulator's order, exactly.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer

from .simulate import SimScan

POINTCLOUD2_DEFINITION = """\
std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""
"""The ROS 2 message definition of sensor_msgs/msg/PointCloud2 with its dependencies, as rosbag2 stores it."""

_CODES = {"f4": 7, "f8": 8, "u2": 4}


@dataclass(frozen=True)
class CloudLayout:
    """How a scan becomes a PointCloud2: field types, ring, padding (bytes), byte order, organised or not."""

    xyz_type: str = "f4"
    intensity: bool = True
    ring_field: str | None = "ring"
    point_padding: int = 0
    row_padding: int = 0
    big_endian: bool = False
    organised: bool = False


def velodyne_rings(num_lasers: int) -> np.ndarray:
    """Ring of each laser row (row 0 the highest beam) as Velodyne's driver numbers it: 0 is the lowest."""
    return np.arange(num_lasers)[::-1].copy()


def _point_dtype(layout: CloudLayout) -> tuple[np.dtype, list[dict]]:
    order = ">" if layout.big_endian else "<"
    columns = [(axis, layout.xyz_type) for axis in "xyz"]
    if layout.intensity:
        columns.append(("intensity", "f4"))
    if layout.ring_field:
        columns.append((layout.ring_field, "u2"))
    names, formats, offsets, fields, offset = [], [], [], [], 0
    for name, kind in columns:
        names.append(name)
        formats.append(order + kind)
        offsets.append(offset)
        fields.append({"name": name, "offset": offset, "datatype": _CODES[kind], "count": 1})
        offset += np.dtype(kind).itemsize
    itemsize = offset + layout.point_padding
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize}), fields


def pointcloud2_message(scan: SimScan, layout: CloudLayout, stamp_ns: int, frame_id: str = "lidar",
                        rings: np.ndarray | None = None) -> dict:
    """``scan`` as a PointCloud2 message (a dict the mcap-ros2-support writer takes).

    ``rings`` gives the ring number of each laser row (default
    :func:`velodyne_rings`); padding bytes hold 0xAB, so a reader that
    takes them for data sees garbage.
    """
    dtype, fields = _point_dtype(layout)
    lasers, steps = scan.spec.num_lasers, scan.spec.azimuth_steps
    rings = velodyne_rings(lasers) if rings is None else np.asarray(rings)
    height, width = (lasers, steps) if layout.organised else (1, len(scan.points))
    row_step = width * dtype.itemsize + layout.row_padding
    buffer = np.full(height * row_step, 0xAB, dtype=np.uint8)
    grid = np.ndarray((height, width), dtype=dtype, buffer=buffer, strides=(row_step, dtype.itemsize))
    cells = scan.laser.astype(np.int64) * steps + scan.shot if layout.organised else np.arange(len(scan.points))
    values = {axis: scan.points[:, column] for column, axis in enumerate("xyz")}
    values["intensity"] = scan.points[:, 3]
    values[layout.ring_field] = rings[scan.laser]
    flat_rows, flat_cols = np.divmod(cells, width)
    for name in dtype.names:
        if layout.organised:
            grid[name] = np.nan if dtype.fields[name][0].kind == "f" else 0
        grid[name][flat_rows, flat_cols] = values[name]
    stamp_sec, stamp_nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {
        "header": {"stamp": {"sec": stamp_sec, "nanosec": stamp_nsec}, "frame_id": frame_id},
        "height": height, "width": width, "fields": fields, "is_bigendian": layout.big_endian,
        "point_step": dtype.itemsize, "row_step": row_step, "data": buffer.tobytes(), "is_dense": not layout.organised,
    }


def write_pointcloud2_bag(path: str | Path, messages: Iterable[tuple[str, dict, int]], chunk_size: int = 1 << 20,
                          compression: str = "zstd", extra_topics: Iterable[tuple[str, str, str, dict, int]] = ()) -> Path:
    """Write ``(topic, message dict, log_time ns)`` PointCloud2 messages to the bag ``path``.

    ``extra_topics`` adds messages of other types: ``(topic, type name,
    definition, message dict, log_time)``. ``compression``: "zstd", "lz4" or
    "" (none).
    """
    path = Path(path)
    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size, compression=kinds[compression])
        schemas = {"sensor_msgs/msg/PointCloud2": writer.register_msgdef("sensor_msgs/msg/PointCloud2",
                                                                         POINTCLOUD2_DEFINITION)}
        for topic, message, log_time in messages:
            writer.write_message(topic, schemas["sensor_msgs/msg/PointCloud2"], message, log_time=log_time)
        for topic, type_name, definition, message, log_time in extra_topics:
            if type_name not in schemas:
                schemas[type_name] = writer.register_msgdef(type_name, definition)
            writer.write_message(topic, schemas[type_name], message, log_time=log_time)
        writer.finish()
    return path
