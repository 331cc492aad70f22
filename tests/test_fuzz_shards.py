"""Seeded fuzzing of the shard reader and the manifest: only an InputError or the right data may come out.

Inputs: byte flips and truncations of a shard file (biased towards its
structure: magic, records' heads, metadata, summary, footer), mutations of a
frame's safetensors header, and JSON mutations of the manifest (types,
indexes, duplicated or dropped entries). Each case must give an
``InputError`` or read back exactly the frames that were written, never
another exception and never other data. ``check_*`` return ``"error"`` or
``"ok"`` so that a longer run (a script) can count outcomes.
"""
from __future__ import annotations

import copy
import functools
import json
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rangekit.errors import InputError
from rangekit.sample import Sample
from rangekit.shards import FrameEntry, Manifest, ShardDataset, ShardEntry, ShardReader, ShardWriter
from rangekit.shards.codec import blob_header, decode_sample
from rangekit.shards.writer import merge_specs

H, W = 8, 32
FUZZ = settings(derandomize=True, deadline=None, max_examples=150, suppress_health_check=list(HealthCheck))


def make_sample(i: int, rng: np.random.Generator) -> Sample:
    mask = rng.random((H, W)) > 0.3
    instance = np.where(rng.random((H, W)) < 0.2, rng.integers(0, 3, (H, W)), -1).astype(np.int32)
    tensors = {
        "range_image": rng.normal(10, 3, (8, H, W)).astype(np.float32),
        "mask": mask,
        "point_index": np.where(mask, rng.integers(0, 1000, (H, W)), -1).astype(np.int32),
        "target/instance": instance,
        "target/box": np.where(instance >= 0, rng.normal(0, 1, (7, H, W)), 0).astype(np.float32),
        "boxes": rng.normal(0, 5, (i % 3 + 1, 7)).astype(np.float32),
        "box_class": np.arange(i % 3 + 1, dtype=np.int8),
    }
    return Sample(tensors, {"frame_id": f"{i:06d}", "dataset": "fuzz"})


@functools.cache
def corpus() -> tuple[Path, list[Sample], dict[str, bytes]]:
    """A folder of two 2-frame shards and a manifest (made once), its samples and its files' bytes."""
    root = Path(tempfile.mkdtemp(prefix="rangekit-fuzz-"))
    rng = np.random.default_rng(5)
    samples = [make_sample(i, rng) for i in range(4)]
    shards, frames, tensors = [], [], {}
    for s in range(2):
        name = f"shard-{s:05d}.mcap"
        with ShardWriter(root / name) as writer:
            for k in range(2):
                writer.add(samples[2 * s + k], 2 * s + k)
        shards.append(ShardEntry(name, 2, writer.size, writer.sha256, 2 * s))
        frames += [FrameEntry(f"{2 * s + k:06d}", "synthetic", s, k, {"input": 10}) for k in range(2)]
        tensors = merge_specs(tensors, writer.spec) if tensors else writer.spec
    Manifest("0.1.0", {"dataset": "fuzz"}, {}, ["range"], {"ids": {"Car": 1}}, tensors, {}, shards, frames).write(root)
    originals = {p.name: p.read_bytes() for p in root.iterdir()}
    return root, samples, originals


def same(a: Sample, b: Sample) -> bool:
    return (sorted(a.tensors) == sorted(b.tensors) and a.meta == b.meta
            and all(a[n].dtype == b[n].dtype and np.array_equal(a[n], b[n]) for n in a.tensors))


def check_shard_bytes(data: bytes) -> str:
    """Read a (changed) copy of shard 0: ``"error"`` for an InputError, ``"ok"`` when both frames read back right."""
    root, samples, _ = corpus()
    path = root.parent / (root.name + "-case.mcap")
    path.write_bytes(data)
    try:
        reader = ShardReader(path)
        frames = [reader[k] for k in range(len(reader))]
    except InputError:
        return "error"
    assert len(frames) == 2 and reader.frame_ids == ["000000", "000001"], reader.frame_ids
    assert all(same(got, want) for got, want in zip(frames, samples)), "other data read back without an error"
    return "ok"


def structure_offsets(data: bytes) -> list[int]:
    """Byte offsets of a shard's structure: its first and last 300 bytes, and the head of every chunk."""
    root, _, _ = corpus()
    reader = ShardReader(root / "shard-00000.mcap")
    heads = [offset + i for offset, _ in reader._chunks for i in range(64)]
    return sorted({*range(300), *range(len(data) - 300, len(data)), *heads})


def shard_flips():
    _, _, originals = corpus()
    data = originals["shard-00000.mcap"]
    anywhere = st.integers(0, len(data) - 1)
    position = st.one_of(anywhere, st.sampled_from(structure_offsets(data)))
    return st.lists(st.tuples(position, st.integers(1, 255)), min_size=1, max_size=3)


def flipped(data: bytes, flips) -> bytes:
    out = bytearray(data)
    for position, mask in flips:
        out[position] ^= mask
    return bytes(out)


@FUZZ
@given(shard_flips())
def test_flipped_shard_bytes_give_an_input_error_or_the_frames(flips):
    _, _, originals = corpus()
    check_shard_bytes(flipped(originals["shard-00000.mcap"], flips))


@settings(FUZZ, max_examples=60)
@given(st.floats(0, 1, exclude_max=True))
def test_truncated_shard_gives_an_input_error(fraction):
    _, _, originals = corpus()
    data = originals["shard-00000.mcap"]
    assert check_shard_bytes(data[: int(fraction * len(data))]) == "error"


JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False) | st.text(max_size=5),
                    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
                    max_leaves=6)


@functools.cache
def frame_blob() -> bytes:
    root, _, _ = corpus()
    return bytes(ShardReader(root / "shard-00000.mcap").read_blob(1))


def header_mutations():
    header = blob_header(frame_blob())
    names = sorted(header)
    fields = st.sampled_from(["dtype", "shape", "data_offsets"])
    small = st.one_of(JSON, st.sampled_from(["F32", "I32", "U8", "BOOL", "F16", "I64"]),
                      st.lists(st.integers(-3, 300), max_size=4))
    set_field = st.tuples(st.just("set"), st.sampled_from(names), fields, small)
    drop = st.tuples(st.just("drop"), st.sampled_from(names), st.none(), st.none())
    replace = st.tuples(st.just("replace"), st.none(), st.none(), JSON)
    shift = st.tuples(st.just("shift"), st.sampled_from(names), st.none(), st.integers(-64, 64))
    return st.lists(st.one_of(set_field, drop, replace, shift), min_size=1, max_size=3)


def mutated_blob(mutations) -> bytes:
    blob = frame_blob()
    length = int.from_bytes(blob[:8], "little")
    header = blob_header(blob)
    for op, name, field, value in mutations:
        if op == "replace":
            header = value
        elif not isinstance(header, dict) or name not in header:
            continue
        elif op == "drop":
            del header[name]
        elif op == "set" and isinstance(header[name], dict):
            header[name][field] = value
        elif op == "shift" and isinstance(header[name], dict) and isinstance(header[name].get("data_offsets"), list):
            header[name]["data_offsets"] = [o + value if isinstance(o, int) else o for o in header[name]["data_offsets"]]
    raw = json.dumps(header).encode()
    return len(raw).to_bytes(8, "little") + raw + blob[8 + length :]


def check_blob(blob: bytes) -> str:
    root, samples, _ = corpus()
    spec = ShardReader(root / "shard-00000.mcap").tensors
    try:
        sample = decode_sample(blob, "fuzz", spec)
    except InputError:
        return "error"
    assert same(sample, samples[1]), "a changed header decoded to other data without an error"
    return "ok"


@FUZZ
@given(header_mutations())
def test_mutated_safetensors_header_gives_an_input_error_or_the_frame(mutations):
    check_blob(mutated_blob(mutations))


def manifest_mutations():
    _, _, originals = corpus()
    data = json.loads(originals["manifest.json"])
    top = st.sampled_from(sorted(data))
    entry = st.tuples(st.sampled_from(["shards", "frames", "skipped"]), st.integers(-1, 4),
                      st.sampled_from(["file", "frames", "bytes", "first_frame", "frame_id", "shard", "position", "stats",
                                       "source", "sha256", "extra"]))
    value = st.one_of(JSON, st.integers(-2, 5), st.sampled_from(["shard-00000.mcap", "shard-00001.mcap", "../x.mcap",
                                                                  "/dev/zero", "000001", "."]))
    return st.lists(st.one_of(
        st.tuples(st.just("top"), top, value),
        st.tuples(st.just("entry"), entry, value),
        st.tuples(st.just("duplicate"), st.sampled_from(["shards", "frames"]), st.integers(2, 50)),
        st.tuples(st.just("drop"), st.sampled_from(["shards", "frames"]), st.integers(0, 3)),
        st.tuples(st.just("swap"), st.sampled_from(["shards", "frames"]), st.none()),
    ), min_size=1, max_size=3)


def mutated_manifest(mutations):
    _, _, originals = corpus()
    data = json.loads(originals["manifest.json"])
    for op, target, value in mutations:
        if op == "top":
            data[target] = copy.deepcopy(value)
            continue
        if op == "entry":
            (key, index, field) = target
            items = data.get(key)
            if isinstance(items, list) and -len(items) <= index < len(items) and isinstance(items[index], dict):
                items[index][field] = copy.deepcopy(value)
            continue
        items = data.get(target)
        if not isinstance(items, list) or not items:
            continue
        if op == "duplicate":
            data[target] = items * value
        elif op == "drop":
            del items[value % len(items)]
        elif op == "swap":
            items[0], items[-1] = items[-1], items[0]
    return data


def check_manifest(data) -> str:
    """Open the folder under a changed manifest: ``"error"`` for an InputError, ``"ok"`` when every frame is right."""
    root, samples, originals = corpus()
    (root / "manifest.json").write_text(json.dumps(data))
    try:
        ds = ShardDataset(root)
        items = [ds[i] for i in range(len(ds))]
    except InputError:
        return "error"
    finally:
        (root / "manifest.json").write_bytes(originals["manifest.json"])
    assert len(items) == len(samples), f"{len(items)} frames accepted, 4 written"
    for item, want in zip(items, samples):
        assert item["meta"]["frame_id"] == want.meta["frame_id"]
        assert all(np.array_equal(item[n], want[n]) for n in want.tensors), "other data read back without an error"
    return "ok"


@FUZZ
@given(manifest_mutations())
def test_mutated_manifest_gives_an_input_error_or_the_frames(mutations):
    check_manifest(mutated_manifest(mutations))
