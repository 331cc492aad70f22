"""Speed of ``rangekit convert`` and of ``ShardDataset`` reads, against same-run baselines.

Input: KITTI-size scans (the real KITTI frames in ../shared/data when present,
else the shipped fixtures), copied to N frames. The laser intrinsics are
estimated once beforehand and passed as a file, so no timing includes them.

1. Conversion frames/s on one core, and the shard-writing overhead: the whole
   conversion (read + assemble + targets + encode + zstd + write) against
   read + assemble + targets alone on the same frames.
2. Scaling: 2 worker processes against 1 on the same frames.
3. Linearity: 10 frames against 100 frames (seconds per frame).
4. ``ShardDataset`` random access of 64 x 2048 frames on one core, next to
   ``np.load`` of the same arrays from .npy files (one file per tensor), in the
   same random order; float32 and float16 storage.

Prints figures and ratios; asserts nothing.

    python bench/bench_convert.py [--frames 100] [--reads 200]
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.hough import estimate_intrinsics
from rangekit.io.kitti import KittiDataset
from rangekit.shards import ShardDataset
from rangekit.shards.sources import open_source

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data")) / "kitti"


def kitti_copy(source: Path, root: Path, n: int) -> Path:
    """A KITTI root of ``n`` frames cycling through ``source``'s scans (files copied)."""
    ids = sorted(p.stem for p in (source / "velodyne").glob("*.bin"))
    for sub, ext in (("velodyne", "bin"), ("calib", "txt"), ("label_2", "txt")):
        (root / "training" / sub).mkdir(parents=True)
        for i in range(n):
            shutil.copyfile(source / sub / f"{ids[i % len(ids)]}.{ext}", root / "training" / sub / f"{i:06d}.{ext}")
    return root


CPU = {"last": 0.0}


def timed(fn) -> float:
    """Wall seconds of ``fn()``; its CPU seconds (this process and reaped workers) go to ``CPU["last"]``."""
    before, start = os.times(), time.perf_counter()
    fn()
    wall, after = time.perf_counter() - start, os.times()
    CPU["last"] = sum(getattr(after, k) - getattr(before, k) for k in ("user", "system", "children_user", "children_system"))
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100, help="frames of the large conversion (linearity)")
    parser.add_argument("--per-core-frames", type=int, default=40, help="frames of the one-core and scaling runs")
    parser.add_argument("--reads", type=int, default=200, help="random reads per reader")
    args = parser.parse_args()

    source = SHARED / "training" if (SHARED / "training" / "velodyne").is_dir() else REPO / "fixtures" / "kitti" / "training"
    work = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    try:
        root = kitti_copy(source, work / "kitti", args.frames)
        ds_in = KittiDataset(root)
        points = np.mean([len(ds_in[i].points) for i in range(min(3, len(ds_in)))])
        intrinsics = estimate_intrinsics([ds_in[i].points for i in range(min(3, len(ds_in)))])
        intrinsics_file = work / "intrinsics.json"
        intrinsics.to_json(intrinsics_file)
        print(f"load average before the run: {os.getloadavg()[0]:.2f} (other work on this machine skews wall-clock figures)")
        print(f"input: {source} cycled to {args.frames} frames, ~{points:,.0f} points per scan, "
              f"{intrinsics.num_lasers} lasers, width 2048; {os.cpu_count()} cores")

        def config(n: int, **kw) -> ConvertConfig:
            return ConvertConfig("kitti", [str(root)], intrinsics=str(intrinsics_file), limit=n, **kw)

        def run(n: int, workers: int, name: str, **kw) -> float:
            out = work / name
            return timed(lambda: convert(config(n, **kw), out, RunOptions(workers=workers)))

        # 1. one core: pipeline alone vs the whole conversion, same frames
        n = args.per_core_frames
        cfg = config(n, frames_per_shard=n)
        src = open_source(cfg)
        sensor = {"intrinsics": intrinsics.to_dict()}
        src.sample(0, sensor)  # warm caches
        def pipeline_alone():
            for i in range(n):
                src.sample(i, sensor)  # dropped at once, as the conversion drops each written frame

        pipeline = timed(pipeline_alone)
        pipeline_cpu = CPU["last"]
        whole = run(n, 1, "one_core", frames_per_shard=n)
        whole_cpu = CPU["last"]
        print(f"\n1. conversion on one core ({n} frames; wall clock, CPU seconds in brackets)")
        print(f"   read + assemble + targets alone : {n / pipeline:6.2f} frames/s ({pipeline / n * 1e3:.0f} ms/frame; "
              f"CPU {pipeline_cpu / n * 1e3:.0f} ms/frame)")
        print(f"   whole conversion (writes shards): {n / whole:6.2f} frames/s ({whole / n * 1e3:.0f} ms/frame; "
              f"CPU {whole_cpu / n * 1e3:.0f} ms/frame)")
        print(f"   shard-writing overhead          : {100 * (whole - pipeline) / pipeline:+.1f} % wall, "
              f"{100 * (whole_cpu - pipeline_cpu) / pipeline_cpu:+.1f} % CPU  (target <= 30 %)")

        # 2. scaling: 2 workers vs 1 on the same frames (8 shards)
        per_shard = max(1, n // 8)
        one = run(n, 1, "scale_1", frames_per_shard=per_shard)
        two = run(n, 2, "scale_2", frames_per_shard=per_shard)
        print("\n2. scaling on this machine")
        print(f"   1 worker : {one:6.2f} s   2 workers: {two:6.2f} s   speed-up {one / two:.2f}x  (target >= 1.7x)")

        # 3. linearity: 10 vs N frames, 2 workers, 5 frames per shard
        small = run(10, 2, "lin_10", frames_per_shard=5)
        large = run(args.frames, 2, "lin_n", frames_per_shard=5)
        print("\n3. cost against frames (2 workers)")
        print(f"   10 frames : {small:6.2f} s ({small / 10 * 1e3:.0f} ms/frame)")
        print(f"   {args.frames} frames: {large:6.2f} s ({large / args.frames * 1e3:.0f} ms/frame)"
              f"   time ratio {large / small:.1f} for {args.frames / 10:.0f}x the frames")

        # 4. random access reads vs np.load of the same arrays
        print("\n4. random-access reads on one core (64 x 2048 frames)")
        rng = np.random.default_rng(0)
        for dtype, folder in (("float32", "lin_n"), ("float16", "half")):
            if dtype == "float16":
                run(min(args.frames, 20), 2, folder, frames_per_shard=5, dtype="float16")
            ds = ShardDataset(work / folder)
            order = rng.integers(0, len(ds), args.reads)
            npy = work / f"npy_{dtype}"
            for i in range(len(ds)):
                item = ds[i]
                (npy / str(i)).mkdir(parents=True)
                for name, array in item.items():
                    if name != "meta":
                        np.save(npy / str(i) / (name.replace("/", "__") + ".npy"), array)
            files = {i: sorted((npy / str(i)).iterdir()) for i in range(len(ds))}
            ds[0], [np.load(f) for f in files[0]]  # warm both
            def read_shards():
                for i in order:
                    ds[int(i)]  # dropped at once, as a training loop would

            def read_npy():
                for i in order:
                    [np.load(f) for f in files[int(i)]]

            shards = timed(read_shards)
            loads = timed(read_npy)
            size = sum(a.nbytes for k, a in ds[0].items() if k != "meta") / 2**20
            print(f"   {dtype}: ShardDataset {args.reads / shards:6.1f} frames/s   np.load {args.reads / loads:6.1f} frames/s"
                  f"   ratio {loads / shards:.2f}   ({size:.1f} MiB of arrays per frame; target >= 200 frames/s)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
