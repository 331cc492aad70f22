"""Speed of reading ROS 2 bags of PointCloud2, against same-run baselines.

Input: one HDL-64E-like simulator sweep (about 120 000 points) laid out as
the Velodyne driver's PCL-aligned points (x, y, z, intensity float32, ring
uint16, padding to 32 bytes), unorganised; and the same sweep organised
(64 rows x 2048 shots, NaN where no return).

1. Decoding one message, best of ``--repeats``, the three timed interleaved:
   - baseline: ``np.frombuffer`` of the message's ``data`` bytes into the same
     structured dtype, then copying out the same arrays (x, y, z as (N, 3),
     intensity float32, ring int64; an organised cloud's NaN points left
     out): the least work that gives the same output;
   - ``decode_pointcloud2`` of the message as mcap-ros2-support decodes it
     (layout checks, the strided view, finiteness and range checks, drops);
   - the CDR decode by mcap-ros2-support alone (bytes -> message object).
   Ratio ``decode_pointcloud2`` / baseline (target <= 2x), and the whole
   message (CDR + decode) / baseline.
2. A bag of ``--messages`` such messages (zstd chunks, then uncompressed):
   open + index (``PointCloudTopic``), then every message read, inflated,
   checked and decoded; against mcap-ros2-support's own ``read_ros2_messages``
   over the same bag (no point decoding) in the same run.
3. Input fingerprints: sha256 of one frame's span (its chunk record).

Prints figures and ratios; asserts nothing.

    python bench/bench_rosbag.py [--messages 20] [--repeats 15]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.reader import read_ros2_messages

from rangekit.fingerprints import fingerprint
from rangekit.io.pointcloud2 import decode_pointcloud2, point_dtype
from rangekit.io.rosbag import PointCloudTopic
from rangekit.synth import Scene, SensorSpec, simulate
from rangekit.synth.rosbag_writer import CloudLayout, pointcloud2_message, write_pointcloud2_bag

LAYOUTS = {"unorganised, 32-byte points": CloudLayout(point_padding=14),
           "organised 64 x 2048": CloudLayout(point_padding=14, organised=True)}


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _baseline(message) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """frombuffer into the same dtype, then the same output arrays: an organised cloud's NaN points left out
    (the fastest way: a column-wise mask and ``np.compress``), no other checks."""
    points = np.frombuffer(message.data, point_dtype(list(message.fields), message.point_step, message.is_bigendian))
    xyz = np.empty((len(points), 3), np.float32)
    for column, axis in enumerate("xyz"):
        xyz[:, column] = points[axis]
    intensity, ring = points["intensity"].astype(np.float32), points["ring"].astype(np.int64)
    if not message.is_dense:
        keep = np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])
        xyz, intensity, ring = np.compress(keep, xyz, axis=0), np.compress(keep, intensity), np.compress(keep, ring)
    return xyz, intensity, ring


def bench_decode(folder: Path, scan, repeats: int) -> None:
    print("1. decoding one PointCloud2 message (best of %d, ms)" % repeats)
    for name, layout in LAYOUTS.items():
        bag = write_pointcloud2_bag(folder / "one.mcap", [("/points", pointcloud2_message(scan, layout, 0), 1)])
        with PointCloudTopic(bag, "/points") as topic:
            payload = topic.bag.message_data(topic.locations[0], topic.record(0), 0)
            schema = topic.bag.schemas[topic.bag.channels[topic.locations[0].channel].schema_id]
        cdr = DecoderFactory().decoder_for("cdr", schema)
        message = cdr(payload)
        times = {"baseline": [], "decode": [], "cdr": []}
        for _ in range(repeats):  # interleaved, so that load from other work hits all three alike
            times["baseline"].append(_best(lambda: _baseline(message), 1))
            times["decode"].append(_best(lambda: decode_pointcloud2(message), 1))
            times["cdr"].append(_best(lambda: cdr(payload), 1))
        best = {key: min(values) * 1e3 for key, values in times.items()}
        cloud = decode_pointcloud2(message)
        print(f"   {name}: {message.height * message.width} cells, {len(cloud)} points, "
              f"{len(message.data) / 2**20:.1f} MiB of point data")
        print(f"     baseline frombuffer + copy out  {best['baseline']:7.2f} ms")
        print(f"     decode_pointcloud2              {best['decode']:7.2f} ms  ({best['decode'] / best['baseline']:.2f}x "
              "the baseline; target <= 2x)")
        print(f"     CDR decode (mcap-ros2-support)  {best['cdr']:7.2f} ms")
        whole = best["decode"] + best["cdr"]
        print(f"     whole message                   {whole:7.2f} ms  ({whole / best['baseline']:.2f}x the baseline)")


def _read_all(bag: Path) -> tuple[float, float, int]:
    """(open + index seconds, open + read + decode every message seconds, points) with rangekit."""
    start = time.perf_counter()
    with PointCloudTopic(bag, "/points") as topic:
        opened = time.perf_counter() - start
        points = sum(len(topic[i]) for i in range(len(topic)))
    return opened, time.perf_counter() - start, points


def bench_bag(folder: Path, scan, messages: int, repeats: int) -> None:
    print(f"2. a bag of {messages} messages (unorganised layout; best of {repeats}, rangekit and the reference "
          "interleaved)")
    message = pointcloud2_message(scan, LAYOUTS["unorganised, 32-byte points"], 0)
    payload = messages * len(message["data"]) / 2**20
    for compression in ("zstd", ""):
        bag = write_pointcloud2_bag(folder / f"bag-{compression or 'none'}.mcap",
                                    [("/points", message, 1 + i) for i in range(messages)], compression=compression)
        runs, reference = [], float("inf")
        for _ in range(repeats):
            runs.append(_read_all(bag))
            reference = min(reference, _best(lambda: sum(1 for _ in read_ros2_messages(str(bag), topics=["/points"])), 1))
        opened, total, points = min(run[0] for run in runs), min(run[1] for run in runs), runs[0][2]
        print(f"   {compression or 'uncompressed'} chunks, {bag.stat().st_size / 2**20:.0f} MiB file: open + index "
              f"{opened * 1e3:.1f} ms; open + read + decode every message {total:.2f} s = "
              f"{messages / total:.0f} messages/s, {payload / total:.0f} MiB/s of point data ({points} points)")
        print(f"     mcap-ros2-support read_ros2_messages of the same bag (CDR decode, no point decoding, no CRC "
              f"checks): {reference:.2f} s = {messages / reference:.0f} messages/s; rangekit / it: {total / reference:.2f}x")
        with PointCloudTopic(bag, "/points") as topic:
            span = topic.input_span(messages // 2)
        hashing = _best(lambda: fingerprint(span), 5)
        print(f"   3. fingerprint of one frame's span ({span.length / 2**20:.1f} MiB chunk record): "
              f"{hashing * 1e3:.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    scan = simulate(SensorSpec.hdl64e(azimuth_steps=2048), Scene.random(0), 0)
    with tempfile.TemporaryDirectory() as tmp:
        bench_decode(Path(tmp), scan, args.repeats)
        bench_bag(Path(tmp), scan, args.messages, 3)


if __name__ == "__main__":
    main()
