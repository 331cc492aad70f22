"""Speed of the Waymo reader: full frames (5 lasers, both returns, TOP pixel pose).

Baselines measured in the same run, on the same frames: the time to merely
inflate the compressed payloads the reader inflates (10 range images and the
TOP pose image) with isal and with plain zlib -- the floor for any reader --
and the official utilities' figure for comparison (about 680 ms/frame for
return 1 alone on this class of machine; TensorFlow is not installed here, so
that one is quoted, not measured). Prints ms/frame and ratios; asserts nothing.

    python bench/bench_waymo.py [SEGMENT] [--repeat 5]
"""
from __future__ import annotations

import argparse
import os
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from isal import isal_zlib

from rangekit.io.waymo import WaymoSegment
from rangekit.io.waymo.frame import parse_frame

OFFICIAL_MS_RETURN1 = 680.0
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


def per_frame_ms(repeat: int, frames: int, fn) -> float:
    """Best of ``repeat`` passes over all frames, in ms per frame."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        for record in range(frames):
            fn(record)
        best = min(best, time.perf_counter() - start)
    return best / frames * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("segment", nargs="?", type=Path, default=DEFAULT_SEGMENT)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    segment = WaymoSegment(args.segment)
    serial = WaymoSegment(args.segment, workers=1)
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

    segment.decode(0), serial.decode(0)  # warm-up: page cache, imports, threads
    # Interleave the measurements so that load from other processes hits all alike.
    runs = {
        "rangekit": segment.decode,
        "rangekit_serial": serial.decode,
        "isal": inflate_isal,
        "zlib": inflate_zlib,
        "isal_threads": inflate_isal_threads,
    }
    results: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.repeat):
        for name, fn in runs.items():
            results[name].append(per_frame_ms(1, frames, fn))
    ms = {name: min(values) for name, values in results.items()}
    pool.shutdown()

    print(f"segment: {args.segment} ({frames} frames, {size / 1e6:.2f} MB compressed range images per frame)")
    print(f"best of {args.repeat}; decoding threads: {segment.workers} (os.cpu_count() = {os.cpu_count()})")
    print(f"rangekit full frame (5 lasers x 2 returns + TOP pose): {ms['rangekit']:7.1f} ms/frame")
    print(f"rangekit full frame, workers=1 (one thread):          {ms['rangekit_serial']:7.1f} ms/frame")
    print(f"floor, inflate only with isal (one thread):           {ms['isal']:7.1f} ms/frame")
    print(f"floor, inflate only with zlib (one thread):           {ms['zlib']:7.1f} ms/frame")
    print(f"floor, inflate only with isal on {segment.workers} threads:            {ms['isal_threads']:7.1f} ms/frame")
    print(f"ratio to isal floor: {ms['rangekit'] / ms['isal']:.2f}x   (target <= 1.5x); workers=1: "
          f"{ms['rangekit_serial'] / ms['isal']:.2f}x; vs the threaded isal floor: {ms['rangekit'] / ms['isal_threads']:.2f}x")
    print(f"ratio to zlib floor: {ms['rangekit'] / ms['zlib']:.2f}x; workers=1: {ms['rangekit_serial'] / ms['zlib']:.2f}x")
    print(
        f"speed-up vs official utilities (~{OFFICIAL_MS_RETURN1:.0f} ms/frame, return 1 only, quoted): "
        f"{OFFICIAL_MS_RETURN1 / ms['rangekit']:.1f}x   (target >= 10x, both returns)"
    )


if __name__ == "__main__":
    main()
