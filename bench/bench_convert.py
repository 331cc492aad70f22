"""Speed of ``rangekit convert`` and of ``ShardDataset`` reads, against same-run baselines.

Input: KITTI-size scans (the real KITTI frames in ../shared/data when present,
else the shipped fixtures), copied to N frames. The laser intrinsics are
estimated once beforehand and passed as a file, so no timing includes them.

1. Conversion frames/s on one core, and the shard-writing overhead: per frame,
   read + assemble + targets, then encode + zstd + write of the same frame,
   timed interleaved (so load from other work hits both alike); and the
   end-to-end ``convert()`` on one core.
2. Scaling: 2 worker processes against 1 on the same frames (best of 3).
3. Linearity: 10 frames against 100 frames (best of 2), and the start-up + per-frame line through them.
4. ``ShardDataset`` random access of 64 x 2048 frames on one core, next to
   ``np.load`` of the same arrays from .npy files (one file per tensor), in the
   same random order, alternating, best of 3; float32 and float16 storage.
5. What one frame stores: bytes per stored tensor, raw and zstd-compressed
   alone; then, for each ``--compression`` (zstd, lz4, none), a shard of the
   section-1 frames written (encode, compress, sha256, write, fsync) and read
   back: MB/frame and ms/frame, against the pipeline time of section 1.
6. Input fingerprints: the sha256 of every input file of a frame (what a
   conversion adds per frame), and a resume's check of them (one ``stat`` each).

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
import zstandard

from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.calibration.hough import estimate_intrinsics
from rangekit.io.kitti import KittiDataset
from rangekit.fingerprints import all_unchanged, fingerprint
from rangekit.shards import ShardDataset, ShardReader, ShardWriter
from rangekit.shards.codec import cast_for_storage
from rangekit.shards.mcapio import COMPRESSIONS, ZSTD_LEVEL
from rangekit.convert.sources import open_source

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


LAST_CPU = [0.0]


def timed(fn) -> float:
    """Wall seconds of ``fn()``; its CPU seconds (this process and reaped workers) go to ``LAST_CPU[0]``."""
    before, start = os.times(), time.perf_counter()
    fn()
    wall, after = time.perf_counter() - start, os.times()
    LAST_CPU[0] = sum(getattr(after, k) - getattr(before, k) for k in ("user", "system", "children_user", "children_system"))
    return wall


def best_ms(fn, repeat: int = 5) -> float:
    """Best wall milliseconds of ``repeat`` calls of ``fn``."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best * 1e3


def stored_form(samples: list, work: Path, pipeline_ms: float) -> None:
    """Section 5: bytes per stored tensor of one frame, and each chunk compression's size and cost."""
    sample = samples[0]
    zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL, write_checksum=True, write_content_size=True)
    stored = cast_for_storage(sample, "float32")
    print(f"\n5. one stored frame (float32, zstd level {ZSTD_LEVEL}; tensors over 10 kB, largest first)")
    for name, array in sorted(stored.items(), key=lambda item: -item[1].nbytes):
        if array.nbytes > 10_000:
            packed = len(zstd.compress(array.tobytes()))
            print(f"   {name:32s} {str(array.dtype):8s} {str(list(array.shape)):16s} {array.nbytes / 1e6:6.2f} MB -> {packed / 1e6:5.2f} MB")
    print(f"   each --compression: a shard of these {len(samples)} frames written (encode, compress, sha256, write, "
          f"fsync; best of 3) and read back on one core, against this run's {pipeline_ms:.1f} ms/frame pipeline")
    for compression in COMPRESSIONS:
        best_write = best_read = float("inf")
        for k in range(3):
            path = work / f"compression_{compression}_{k}.mcap"
            began = time.perf_counter()
            with ShardWriter(path, compression=compression) as writer:
                for i, frame in enumerate(samples):
                    writer.add(frame, i)
            best_write = min(best_write, time.perf_counter() - began)
            reader = ShardReader(path)
            began = time.perf_counter()
            for i in range(len(samples)):
                reader[i]
            best_read = min(best_read, time.perf_counter() - began)
            size = path.stat().st_size
        n = len(samples)
        print(f"     {compression:5s}: {size / n / 1e6:5.2f} MB/frame, write {best_write / n * 1e3:5.1f} ms/frame "
              f"({100 * best_write / n * 1e3 / pipeline_ms:+4.0f} %), read {best_read / n * 1e3:5.1f} ms/frame")


def fingerprint_cost(source, count: int) -> None:
    """Section 6: what fingerprinting a frame's inputs costs when converting, and when checking on resume."""
    spans = [source.frame_inputs(i) for i in range(count)]
    stored = [[fingerprint(span) for span in frame] for frame in spans]  # warm: the files are in the page cache
    hashing = best_ms(lambda: [[fingerprint(span) for span in frame] for frame in spans], repeat=3) / count
    checking = best_ms(lambda: [all_unchanged(s, frame) for s, frame in zip(stored, spans)], repeat=3) / count
    size = sum(os.path.getsize(span.path) for span in spans[0] if os.path.exists(span.path))
    print(f"\n6. input fingerprints ({len(spans[0])} files, {size / 1e6:.2f} MB a frame)")
    print(f"   sha256 of a frame's inputs (converting): {hashing:5.2f} ms/frame")
    print(f"   checking them on resume (stat only)     : {checking * 1e3:5.1f} us/frame")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100, help="frames of the large conversion (linearity)")
    parser.add_argument("--per-core-frames", type=int, default=40, help="frames of the one-core and scaling runs")
    parser.add_argument("--reads", type=int, default=100, help="random reads per reader and pass")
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

        # 1. one core: per frame, the pipeline then the shard writer, interleaved on the same frames
        n = args.per_core_frames
        src = open_source(config(n))
        sensor = {"intrinsics": intrinsics.to_dict()}
        src.sample(0, sensor)  # warm caches
        pipeline_s = write_s = pipeline_cpu = write_cpu = 0.0
        with ShardWriter(work / "interleaved.mcap") as writer:
            for i in range(n):
                t0, c0 = time.perf_counter(), time.thread_time()
                sample, _ = src.sample(i, sensor)
                t1, c1 = time.perf_counter(), time.thread_time()
                writer.add(sample, i)
                write_s += time.perf_counter() - t1
                write_cpu += time.thread_time() - c1
                pipeline_s += t1 - t0
                pipeline_cpu += c1 - c0
                del sample
            t3, c3 = time.perf_counter(), time.thread_time()
        write_s += time.perf_counter() - t3  # finish, fsync, sha256, rename
        write_cpu += time.thread_time() - c3
        whole = min(run(n, 1, f"one_core_{k}", frames_per_shard=n) for k in range(2))
        print(f"\n1. conversion on one core ({n} frames)")
        print(f"   read + assemble + targets: {pipeline_s / n * 1e3:5.0f} ms/frame   ({n / pipeline_s:5.2f} frames/s)")
        print(f"   + shard writing          : {write_s / n * 1e3:5.0f} ms/frame   (encode, zstd, write, fsync, sha256)")
        print(f"   shard-writing overhead   : {100 * write_s / pipeline_s:+5.1f} %  (same frames, interleaved)")
        print(f"   the same in CPU time     : {pipeline_cpu / n * 1e3:5.1f} + {write_cpu / n * 1e3:.1f} ms/frame = "
              f"{100 * write_cpu / pipeline_cpu:+5.1f} %  (without waits for the disk: fsync, writeback throttling)")
        print(f"   end-to-end convert()     : {whole / n * 1e3:5.0f} ms/frame   ({n / whole:5.2f} frames/s per core, best of 2)")

        # 2. scaling: 2 workers vs 1 on the same frames (all of them, 5 a shard: runs of seconds, which
        # other load disturbs less than runs of one)
        runs = {}
        for k in range(3):  # alternate, keep the best of each
            for workers in (1, 2):
                wall = run(args.frames, workers, f"scale_{workers}_{k}", frames_per_shard=5)
                if wall < runs.get(workers, (float("inf"),))[0]:
                    runs[workers] = (wall, LAST_CPU[0])
        (one, one_cpu), (two, two_cpu) = runs[1], runs[2]
        print(f"\n2. scaling on this machine ({args.frames} frames, best of 3 each; cores = CPU seconds / wall seconds)")
        print(f"   1 worker : {one:6.2f} s ({one_cpu / one:.2f} cores)   2 workers: {two:6.2f} s ({two_cpu / two:.2f} cores)"
              f"   speed-up {one / two:.2f}x  (target >= 1.7x)")
        print(f"   CPU seconds 2 workers / 1 worker: {two_cpu / one_cpu:.2f} (1.00 = no parallel overhead; "
              f"a run given fewer than 2 cores by other work cannot reach 2x)")

        # 3. linearity: 10 vs N frames, 2 workers, 5 frames per shard
        small = min(run(10, 2, f"lin_10_{k}", frames_per_shard=5) for k in range(2))
        large = min(run(args.frames, 2, f"lin_n_{k}", frames_per_shard=5) for k in range(2))
        print("\n3. cost against frames (2 workers, best of 2 each)")
        print(f"   10 frames : {small:6.2f} s ({small / 10 * 1e3:.0f} ms/frame)")
        print(f"   {args.frames} frames: {large:6.2f} s ({large / args.frames * 1e3:.0f} ms/frame)"
              f"   time ratio {large / small:.1f} for {args.frames / 10:.0f}x the frames")
        per_frame = (large - small) / (args.frames - 10)
        print(f"   as a line through both: {small - 10 * per_frame:.2f} s to start + {per_frame * 1e3:.0f} ms per frame "
              "(start: worker processes, the sensor, the manifest)")

        # 4. random access reads vs np.load of the same arrays
        print("\n4. random-access reads on one core (64 x 2048 frames)")
        rng = np.random.default_rng(0)
        for dtype, folder in (("float32", "lin_n_0"), ("float16", "half")):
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

            shards = loads = float("inf")
            for _ in range(3):  # alternate, best of 3 each
                shards = min(shards, timed(read_shards))
                loads = min(loads, timed(read_npy))
            size = sum(a.nbytes for k, a in ds[0].items() if k != "meta") / 2**20
            print(f"   {dtype}: ShardDataset {args.reads / shards:6.1f} frames/s   np.load {args.reads / loads:6.1f} frames/s"
                  f"   ratio {loads / shards:.2f}   ({size:.1f} MiB of arrays per frame; target >= 200 frames/s)")
        stored_form([src.sample(i, sensor)[0] for i in range(min(n, 10))], work, pipeline_s / n * 1e3)
        fingerprint_cost(src, min(n, 20))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
