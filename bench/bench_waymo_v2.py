"""Speed of the Waymo v2 (parquet) reader against the v1 (.tfrecord) reader on the same frames, in the same run.

The shared data holds the same two frames in both forms. Each pass opens
both readers afresh (not timed: v2 opening reads the footers and key
columns, printed separately) and decodes every frame, so that each pass
pays v2's row-group reads and v1's record reads once, and both fill fresh
output memory. Passes alternate between the readers; the best of
``--repeat`` is printed, in ms/frame, for full frames (5 lasers x 2
returns + TOP pose) and TOP only, with the ratio v2 / v1 (the issue's
target: at most 1.3x), and beside it the CPU time of all the process's
threads (pyarrow decodes on threads of its own), which other load on the
machine disturbs less than wall time. Asserts nothing.

    python bench/bench_waymo_v2.py [--v1 SEGMENT] [--v2 SPLIT_FOLDER] [--repeat 5]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # measure this checkout, not an installed copy
import rangekit  # noqa: E402
from rangekit.io.waymo import WaymoSegment  # noqa: E402
from rangekit.io.waymo_v2 import WaymoV2Segment  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def pass_ms(open_reader, frames: int) -> tuple[float, float]:
    """(wall, CPU of all the process's threads) ms per frame of decoding every frame of a freshly opened reader
    (the opening not timed)."""
    reader = open_reader()
    start, cpu = time.perf_counter(), time.process_time()
    for i in range(frames):
        reader.decode(i)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    reader.close()
    return elapsed / frames * 1e3, cpu / frames * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--v1", type=Path, default=DATA / "waymo" / "segment.tfrecord")
    parser.add_argument("--v2", type=Path, default=DATA / "waymo_v2" / "training")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    frames = len(WaymoSegment(args.v1))
    assert len(WaymoV2Segment(args.v2)) == frames, "the two forms must hold the same frames"
    readers = {
        "v1 full": lambda: WaymoSegment(args.v1),
        "v2 full": lambda: WaymoV2Segment(args.v2),
        "v1 TOP": lambda: WaymoSegment(args.v1, lasers=("TOP",)),
        "v2 TOP": lambda: WaymoV2Segment(args.v2, lasers=("TOP",)),
        "v1 full, 1 thread": lambda: WaymoSegment(args.v1, workers=1),
        "v2 full, 1 thread": lambda: WaymoV2Segment(args.v2, workers=1),
    }
    for open_reader in readers.values():  # warm-up: page cache, imports, angle tables
        pass_ms(open_reader, frames)
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in readers}
    opening: list[float] = []
    for _ in range(args.repeat):
        for name, open_reader in readers.items():
            results[name].append(pass_ms(open_reader, frames))
        start = time.perf_counter()
        WaymoV2Segment(args.v2).close()
        opening.append((time.perf_counter() - start) * 1e3)
    ms = {name: min(wall for wall, _ in values) for name, values in results.items()}
    cpu = {name: min(used for _, used in values) for name, values in results.items()}

    print(f"rangekit: {Path(rangekit.__file__).parent}")
    print(f"v1: {args.v1}\nv2: {args.v2}  ({frames} frames in each; os.cpu_count() = {os.cpu_count()})")
    print(f"best of {args.repeat}, each pass a freshly opened reader decoding every frame")
    for kind in ("full", "TOP", "full, 1 thread"):
        v1, v2 = ms[f"v1 {kind}"], ms[f"v2 {kind}"]
        print(f"{kind:15s} v1 {v1:7.1f} ms/frame   v2 {v2:7.1f} ms/frame   v2 / v1 = {v2 / v1:.2f}x  (target <= 1.3x)"
              f"   CPU: v1 {cpu[f'v1 {kind}']:6.1f}, v2 {cpu[f'v2 {kind}']:6.1f} ms/frame, "
              f"{cpu[f'v2 {kind}'] / cpu[f'v1 {kind}']:.2f}x")
    print(f"v2 opening (footers and key columns of the five component files): {min(opening):.1f} ms per context")


if __name__ == "__main__":
    main()
