"""Speed of the Waymo reader: full frames (5 lasers, both returns, TOP pixel pose).

Baselines measured in the same run, on the same frames: the time to merely
inflate the compressed payloads the reader inflates (10 range images and the
TOP pose image) with isal and with plain zlib -- the floor for any reader --
and the official utilities' figure for comparison (about 680 ms/frame for
return 1 alone on this class of machine; TensorFlow is not installed here, so
that one is quoted, not measured, and also shown scaled by this run's zlib floor
against the ~66 ms/frame measured with it). Prints wall ms/frame (best of
``--repeat``), single-thread CPU ms/frame, and ratios; asserts nothing.

Where the protobuf runtime is installed, it also times parsing a record
(structure and labels) with rangekit's wire decoder against protobuf's own
parser, on a schema of the fields rangekit reads built here from
``dataset.proto``'s field numbers (the issue asks for whichever is faster).

    python bench/bench_waymo.py [SEGMENT] [--repeat 5]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from isal import isal_zlib

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # measure this checkout, not an installed copy
import rangekit  # noqa: E402
from rangekit.io.waymo import WaymoSegment  # noqa: E402
from rangekit.io.waymo.frame import parse_frame  # noqa: E402

OFFICIAL_MS_RETURN1 = 680.0
OFFICIAL_ZLIB_FLOOR_MS = 66.0  # the zlib floor measured alongside that figure (issue 5)
DEFAULT_SEGMENT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "waymo" / "segment.tfrecord"


def payloads(segment: WaymoSegment, record: int) -> list:
    """The compressed blobs the reader inflates for one frame."""
    parsed = parse_frame(segment.records.read(record))
    blobs = []
    for laser in parsed.lasers.values():
        blobs.extend(laser.range_images.values())
        if laser.pixel_pose is not None:
            blobs.append(laser.pixel_pose)
    return blobs


def protobuf_frame_class():
    """A protobuf message class for the part of WOD's ``Frame`` rangekit reads (field numbers of dataset.proto)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    f = descriptor_pb2.FieldDescriptorProto
    one, many = f.LABEL_OPTIONAL, f.LABEL_REPEATED
    double, int32, int64, string, bytes_, message = (f.TYPE_DOUBLE, f.TYPE_INT32, f.TYPE_INT64, f.TYPE_STRING,
                                                     f.TYPE_BYTES, f.TYPE_MESSAGE)
    schema = {
        "Transform": [("transform", 1, double, many, "")],
        "LaserCalibration": [("name", 1, int32, one, ""), ("beam_inclinations", 2, double, many, ""),
                             ("beam_inclination_min", 3, double, one, ""), ("beam_inclination_max", 4, double, one, ""),
                             ("extrinsic", 5, message, one, "Transform")],
        "Context": [("name", 1, string, one, ""), ("laser_calibrations", 3, message, many, "LaserCalibration")],
        "RangeImage": [("range_image_compressed", 2, bytes_, one, ""), ("range_image_pose_compressed", 4, bytes_, one, "")],
        "Laser": [("name", 1, int32, one, ""), ("ri_return1", 2, message, one, "RangeImage"),
                  ("ri_return2", 3, message, one, "RangeImage")],
        "Box": [(name, number, double, one, "") for number, name in enumerate(
            ("center_x", "center_y", "center_z", "width", "length", "height", "heading"), start=1)],
        "Label": [("box", 1, message, one, "Box"), ("type", 3, int32, one, ""), ("id", 4, string, one, ""),
                  ("detection_difficulty_level", 5, int32, one, ""), ("num_lidar_points_in_box", 7, int32, one, "")],
        "Frame": [("context", 1, message, one, "Context"), ("timestamp_micros", 2, int64, one, ""),
                  ("pose", 3, message, one, "Transform"), ("lasers", 5, message, many, "Laser"),
                  ("laser_labels", 6, message, many, "Label")],
    }
    file = descriptor_pb2.FileDescriptorProto(name="wod_subset.proto", package="wod_subset", syntax="proto2")
    for name, fields in schema.items():
        described = file.message_type.add(name=name)
        for field_name, number, kind, label, type_name in fields:
            entry = described.field.add(name=field_name, number=number, type=kind, label=label)
            if type_name:
                entry.type_name = f".wod_subset.{type_name}"
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("wod_subset.Frame"))


def parse_with_protobuf(frame_class, payload: bytes):
    """What the reader takes from a record, through protobuf: the compressed blobs and the label boxes."""
    frame = frame_class()
    frame.ParseFromString(payload)
    blobs = [r.range_image_compressed for laser in frame.lasers for r in (laser.ri_return1, laser.ri_return2)]
    boxes = [(b.center_x, b.center_y, b.center_z, b.length, b.width, b.height, b.heading)
             for b in (label.box for label in frame.laser_labels)]
    return blobs, boxes


def parse_with_rangekit(payload: bytes):
    record = parse_frame(payload)
    return record, record.labels


def per_frame_ms(frames: int, fn, clock=time.perf_counter) -> float:
    """One pass over all frames, in ms per frame of ``clock``."""
    start = clock()
    for record in range(frames):
        fn(record)
    return (clock() - start) / frames * 1e3


def protobuf_version() -> str:
    from google.protobuf import __version__
    from google.protobuf.internal import api_implementation

    return f"{__version__} ({api_implementation.Type()})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("segment", nargs="?", type=Path, default=DEFAULT_SEGMENT)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    segment = WaymoSegment(args.segment)
    serial = WaymoSegment(args.segment, workers=1)
    top = WaymoSegment(args.segment, lasers=("TOP",))  # what a TOP-lidar conversion decodes
    frames = len(segment)
    blobs = [payloads(segment, r) for r in range(frames)]
    size = sum(len(b) for frame in blobs for b in frame) / frames

    def inflate_isal(record: int) -> None:
        for blob in blobs[record]:
            isal_zlib.decompress(blob)

    def inflate_zlib(record: int) -> None:
        for blob in blobs[record]:
            zlib.decompress(blob)

    pool = ThreadPoolExecutor(segment.workers)

    def inflate_isal_threads(record: int) -> None:
        list(pool.map(isal_zlib.decompress, blobs[record]))

    segment.decode(0), serial.decode(0), top.decode(0)  # warm-up: page cache, imports, threads
    # Interleave the measurements so that load from other processes hits all alike.
    runs = {
        "rangekit": segment.decode,
        "rangekit_serial": serial.decode,
        "isal": inflate_isal,
        "zlib": inflate_zlib,
        "isal_threads": inflate_isal_threads,
        "top": top.decode,
    }
    serial_cpu = ("rangekit_serial", "isal", "zlib")  # one thread: its CPU time is less disturbed by other load
    results: dict[str, list[float]] = {name: [] for name in [*runs, *(f"{n}_cpu" for n in serial_cpu)]}
    for _ in range(args.repeat):
        for name, fn in runs.items():
            results[name].append(per_frame_ms(frames, fn))
        for name in serial_cpu:
            results[f"{name}_cpu"].append(per_frame_ms(frames, runs[name], clock=time.thread_time))
    ms = {name: min(values) for name, values in results.items()}
    pool.shutdown()

    print(f"rangekit: {Path(rangekit.__file__).parent}")
    print(f"segment: {args.segment} ({frames} frames, {size / 1e6:.2f} MB compressed range images per frame)")
    print(f"best of {args.repeat}; decoding threads: {segment.workers} (os.cpu_count() = {os.cpu_count()})")
    print(f"rangekit full frame (5 lasers x 2 returns + TOP pose): {ms['rangekit']:7.1f} ms/frame")
    print(f"rangekit full frame, workers=1 (one thread):          {ms['rangekit_serial']:7.1f} ms/frame")
    print(f"floor, inflate only with isal (one thread):           {ms['isal']:7.1f} ms/frame")
    print(f"floor, inflate only with zlib (one thread):           {ms['zlib']:7.1f} ms/frame")
    print(f"floor, inflate only with isal on {segment.workers} threads:            {ms['isal_threads']:7.1f} ms/frame")
    print(f"rangekit TOP only, both returns + pose, {top.workers} threads:    {ms['top']:7.1f} ms/frame")
    print(f"ratio to zlib floor (the issue's floor: 'merely inflate (zlib)'; target <= 1.5x): {ms['rangekit'] / ms['zlib']:.2f}x; "
          f"workers=1: {ms['rangekit_serial'] / ms['zlib']:.2f}x")
    print(f"ratio to isal floor (stricter: the inflater rangekit uses): {ms['rangekit'] / ms['isal']:.2f}x; workers=1: "
          f"{ms['rangekit_serial'] / ms['isal']:.2f}x; vs the threaded isal floor: {ms['rangekit'] / ms['isal_threads']:.2f}x")
    print(
        f"CPU time, one thread: rangekit {ms['rangekit_serial_cpu']:.1f}, isal floor {ms['isal_cpu']:.1f}, "
        f"zlib floor {ms['zlib_cpu']:.1f} ms/frame -> {ms['rangekit_serial_cpu'] / ms['isal_cpu']:.2f}x isal, "
        f"{ms['rangekit_serial_cpu'] / ms['zlib_cpu']:.2f}x zlib"
    )
    try:
        frame_class = protobuf_frame_class()
    except ImportError:
        print("record parsing: protobuf is not installed here, so the wire decoder is not compared with it")
    else:
        records = [bytes(segment.records.read(r)) for r in range(frames)]
        ours = theirs = float("inf")
        for _ in range(args.repeat * 4):  # alternate, best of each
            ours = min(ours, per_frame_ms(frames, lambda r: parse_with_rangekit(records[r])))
            theirs = min(theirs, per_frame_ms(frames, lambda r: parse_with_protobuf(frame_class, records[r])))
        print(f"record parsing (structure + labels): rangekit wire decoder {ours:.2f} ms/frame, "
              f"protobuf {protobuf_version()} runtime {theirs:.2f} ms/frame ({theirs / ours:.2f}x)")
    best = min(ms["rangekit"], ms["rangekit_serial"])
    print(
        f"speed-up vs official utilities (~{OFFICIAL_MS_RETURN1:.0f} ms/frame, return 1 only, quoted): "
        f"{OFFICIAL_MS_RETURN1 / best:.1f}x   (target >= 10x, both returns)"
    )
    # The quoted figure came with a zlib floor of ~66 ms/frame; scale it to this run's load.
    scaled = OFFICIAL_MS_RETURN1 * ms["zlib"] / OFFICIAL_ZLIB_FLOOR_MS
    print(f"  same, official figure scaled by this run's zlib floor ({scaled:.0f} ms/frame): {scaled / best:.1f}x")


if __name__ == "__main__":
    main()
