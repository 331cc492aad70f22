"""Shards: MCAP + safetensors writer and reader, manifest, ShardDataset, streaming split."""
from __future__ import annotations

import json
import pickle
import struct
import zlib

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.numpy import load, save

from rangekit.errors import InputError
from rangekit.sample import Sample
from rangekit.shards import (
    FrameEntry,
    Manifest,
    ShardDataset,
    ShardEntry,
    ShardReader,
    ShardWriter,
    collate,
    sha256_file,
)
from rangekit.shards.codec import blob_header, decode_sample, encode_tensors
from rangekit.shards.writer import TOPIC, merge_specs

H, W = 16, 128


def make_sample(i: int, rng: np.random.Generator) -> Sample:
    """A frame shaped like the pipeline's: channels, mask, point index, targets, a box list."""
    mask = rng.random((H, W)) > 0.3
    tensors = {
        "range_image": rng.normal(10, 3, (8, H, W)).astype(np.float32),
        "mask": mask,
        "point_index": np.where(mask, rng.integers(0, 10_000, (H, W)), -1).astype(np.int32),
        "target/class": rng.integers(0, 4, (H, W)).astype(np.uint8),
        "target/box": rng.normal(0, 1, (7, H, W)).astype(np.float32),
        "boxes": rng.normal(0, 5, (i % 3 + 1, 7)).astype(np.float32),
    }
    return Sample(tensors, {"frame_id": f"{i:06d}", "dataset": "test", "boxes_classes": ["Car"] * (i % 3 + 1)})


def write_shard(path, samples, first=0, dtype="float32"):
    with ShardWriter(path, dtype=dtype) as writer:
        for k, s in enumerate(samples):
            writer.add(s, first + k)
    return writer


def assert_same(a: Sample, b: Sample) -> None:
    assert sorted(a.tensors) == sorted(b.tensors)
    for name in a.tensors:
        assert a[name].dtype == b[name].dtype, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert a.meta == b.meta


@pytest.fixture
def samples():
    rng = np.random.default_rng(7)
    return [make_sample(i, rng) for i in range(5)]


def test_roundtrip_random_access(tmp_path, samples):
    writer = write_shard(tmp_path / "s.mcap", samples, first=40)
    assert writer.sha256 == sha256_file(tmp_path / "s.mcap")
    reader = ShardReader(tmp_path / "s.mcap")
    assert len(reader) == 5
    assert reader.frame_ids == [f"{i:06d}" for i in range(5)]
    assert reader.frame_indices == [40, 41, 42, 43, 44]
    for k in (3, 0, 4, 1, 2):  # out of order: random access
        assert_same(reader[k], samples[k])
    assert reader.tensors["boxes"] == {"dtype": "float32", "shape": [None, 7]}
    assert reader.tensors["range_image"] == {"dtype": "float32", "shape": [8, H, W]}
    with pytest.raises(IndexError):
        reader[5]


def test_plain_mcap_reader_sees_one_zstd_message_per_frame(tmp_path, samples):
    write_shard(tmp_path / "s.mcap", samples, first=10)
    reader = ShardReader(tmp_path / "s.mcap")
    with open(tmp_path / "s.mcap", "rb") as f:
        streamed = [m.data for _, _, m in NonSeekingReader(f, validate_crcs=True).iter_messages()]
    assert streamed == [reader.read_blob(k) for k in range(5)]
    with open(tmp_path / "s.mcap", "rb") as f:
        mcap = make_reader(f, validate_crcs=True)
        summary = mcap.get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert len(summary.chunk_indexes) == 5
        channel = next(iter(summary.channels.values()))
        assert channel.topic == TOPIC and channel.message_encoding == "safetensors"
        spec = json.loads(channel.metadata["tensors"])
        assert spec["mask"] == {"dtype": "bool", "shape": [H, W]}
        schema = summary.schemas[channel.schema_id]
        assert json.loads(schema.data)["tensors"]["point_index"]["dtype"] == "int32"
        messages = list(mcap.iter_messages())
    assert [m.log_time for _, _, m in messages] == [10, 11, 12, 13, 14]
    for k, (_, _, message) in enumerate(messages):
        assert message.data == reader.read_blob(k)
        np.testing.assert_array_equal(load(message.data)["range_image"], samples[k]["range_image"])


def test_summary_crc_covers_summary_and_footer_fields(tmp_path, samples):
    write_shard(tmp_path / "s.mcap", samples)
    data = (tmp_path / "s.mcap").read_bytes()
    assert data[:8] == data[-8:] == b"\x89MCAP0\r\n"
    footer = data[-8 - 29 : -8]  # opcode, length, summary start, summary offset start, summary crc
    opcode, length, summary_start, offsets_start, crc = struct.unpack("<BQQQI", footer)
    assert (opcode, length) == (0x02, 20) and summary_start < offsets_start < len(data)
    assert zlib.crc32(data[summary_start : len(data) - 8 - 4]) == crc


def test_same_samples_same_bytes(tmp_path, samples):
    a = write_shard(tmp_path / "a.mcap", samples)
    b = write_shard(tmp_path / "b.mcap", [s.copy() for s in samples])
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    assert a.sha256 == b.sha256
    other = samples[:2] + [samples[3], samples[2]] + samples[4:]
    write_shard(tmp_path / "c.mcap", other)
    assert sha256_file(tmp_path / "c.mcap") != a.sha256


def test_a_refused_page_cache_hint_loses_nothing(tmp_path, samples, monkeypatch):
    """posix_fadvise is only a hint: a file system refusing it must not cost the synced shard."""
    import os

    def refuse(*args):
        raise OSError(22, "Invalid argument")

    monkeypatch.setattr(os, "posix_fadvise", refuse, raising=False)
    writer = write_shard(tmp_path / "s.mcap", samples)
    assert writer.sha256 == sha256_file(tmp_path / "s.mcap")
    assert len(ShardReader(tmp_path / "s.mcap")) == len(samples)


def test_gathered_pieces_are_their_bytes_joined():
    from rangekit.shards.mcapio import _GatherBuffer

    pieces = [b"head", memoryview(np.arange(6, dtype=np.float32)), memoryview(np.arange(4, dtype=np.uint8).reshape(2, 2)), b""]
    buffer = _GatherBuffer()
    with buffer.gather(pieces) as joined:
        assert bytes(joined) == b"".join(bytes(p) for p in pieces)
    with buffer.gather([b"ab"]) as again:  # the buffer is reused, and only the new bytes show
        assert bytes(again) == b"ab"


DTYPES = ["bool", "uint8", "int8", "int16", "uint16", "float16", "int32", "uint32", "float32", "float64", "int64", "uint64"]


@settings(max_examples=150, deadline=None)
@given(st.dictionaries(
    st.text(alphabet="abXY/_é0", min_size=1, max_size=6),
    st.tuples(st.sampled_from(DTYPES), st.lists(st.integers(0, 4), max_size=3), st.integers(0, 2**31)),
    min_size=1, max_size=7,
))
def test_encoder_writes_exactly_what_safetensors_writes(spec):
    tensors = {}
    for name, (dtype, shape, seed) in spec.items():
        tensors[name] = np.asarray(np.random.default_rng(seed).random(shape) * 200 - 100).astype(dtype)
    meta = {"frame_id": "é\n\"x\\", "n": [1, 2.5]}
    text = json.dumps(meta, sort_keys=True, separators=(",", ":"))
    assert encode_tensors(tensors, meta) == save(tensors, metadata={"meta": text})
    back = decode_sample(encode_tensors(tensors, meta))
    assert back.meta == meta
    for name, array in tensors.items():
        assert back[name].dtype == array.dtype and back[name].shape == array.shape
        np.testing.assert_array_equal(back[name], array)


def test_float16_casts_per_pixel_floats_only(tmp_path, samples):
    write_shard(tmp_path / "h.mcap", samples, dtype="float16")
    back = ShardReader(tmp_path / "h.mcap")[1]
    assert back["range_image"].dtype == np.float16
    assert back["target/box"].dtype == np.float16
    np.testing.assert_array_equal(back["range_image"], samples[1]["range_image"].astype(np.float16))
    for name in ("mask", "point_index", "target/class", "boxes"):
        assert back[name].dtype == samples[1][name].dtype, name
        np.testing.assert_array_equal(back[name], samples[1][name])
    full = (tmp_path / "f.mcap")
    write_shard(full, samples)
    assert (tmp_path / "h.mcap").stat().st_size < 0.75 * full.stat().st_size


def test_failed_write_leaves_nothing(tmp_path, samples):
    with pytest.raises(RuntimeError):
        with ShardWriter(tmp_path / "s.mcap") as writer:
            writer.add(samples[0], 0)
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with ShardWriter(tmp_path / "empty.mcap") as writer:
        pass
    assert list(tmp_path.iterdir()) == [] and writer.sha256 is None


def test_truncated_shard_is_a_clear_error(tmp_path, samples):
    write_shard(tmp_path / "s.mcap", samples)
    data = (tmp_path / "s.mcap").read_bytes()
    (tmp_path / "t.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="t.mcap"):
        ShardReader(tmp_path / "t.mcap")
    with pytest.raises(InputError, match="not found"):
        ShardReader(tmp_path / "missing.mcap")


def test_corrupt_chunk_is_a_clear_error(tmp_path, samples):
    write_shard(tmp_path / "s.mcap", samples)
    reader = ShardReader(tmp_path / "s.mcap")
    offset, length = reader._chunks[3]
    data = bytearray((tmp_path / "s.mcap").read_bytes())
    data[offset + length - 100] ^= 0x10  # inside frame 3's compressed data
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    bad = ShardReader(tmp_path / "bad.mcap")
    assert_same(bad[2], samples[2])
    with pytest.raises(InputError, match=r"bad.mcap \[000003\]: corrupt chunk of frame 3"):
        bad[3]


def make_folder(root, samples, per_shard=2) -> Manifest:
    """Shards plus a manifest as ``rangekit convert`` lays them out."""
    shards, frames, tensors = [], [], {}
    for s, start in enumerate(range(0, len(samples), per_shard)):
        part = samples[start : start + per_shard]
        name = f"shard-{s:05d}.mcap"
        w = write_shard(root / name, part, first=start)
        shards.append(ShardEntry(name, len(part), w.size, w.sha256, start))
        frames += [FrameEntry(p.meta["frame_id"], "synthetic", s, k, {"layer0": 1}) for k, p in enumerate(part)]
        tensors = merge_specs(tensors, w.spec) if tensors else w.spec
    manifest = Manifest("0.1.0", {"dataset": "test"}, {}, ["range"], {"Car": 1}, tensors, {}, shards, frames)
    manifest.write(root)
    return manifest


def test_manifest_roundtrip_and_errors(tmp_path, samples):
    manifest = make_folder(tmp_path, samples)
    again = Manifest.load(tmp_path)
    assert again == manifest
    assert again.to_json() == (tmp_path / "manifest.json").read_text()
    assert json.loads(again.to_json())["totals"] == {"layer0": 5}
    data = json.loads((tmp_path / "manifest.json").read_text())
    data["format_version"] = 99
    (tmp_path / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="format version 99"):
        Manifest.load(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no manifest.json"):
        Manifest.load(tmp_path / "empty")
    with pytest.raises(InputError, match="no such file or folder"):
        Manifest.load(tmp_path / "nowhere")


def test_dataset_map_style(tmp_path, samples):
    make_folder(tmp_path, samples)
    ds = ShardDataset(tmp_path)
    assert len(ds) == 5
    assert ds.frame_ids == [f"{i:06d}" for i in range(5)]
    for i in (4, 0, 2, -1):
        item = ds[i]
        want = samples[i]
        for name in want.tensors:
            np.testing.assert_array_equal(item[name], want[name])
        assert item["meta"]["frame_id"] == want.meta["frame_id"]
        assert item["meta"]["index"] == i % 5
    with pytest.raises(IndexError):
        ds[5]


def test_dataset_pickles_for_spawned_workers(tmp_path, samples):
    make_folder(tmp_path, samples)
    ds = ShardDataset(tmp_path)
    ds[3]  # opens a descriptor, which must not travel
    copy = pickle.loads(pickle.dumps(ds))
    for i in (3, 0):
        np.testing.assert_array_equal(copy[i]["range_image"], samples[i]["range_image"])


def test_dataset_augment_hook_is_seeded(tmp_path, samples):
    make_folder(tmp_path, samples)

    def jitter(sample, index):
        out = sample.copy()
        out.tensors["range_image"] = out["range_image"] + np.float32(np.random.default_rng([3, index]).normal())
        return out

    ds = ShardDataset(tmp_path, augment=[jitter], seed=3)
    first = ds[1]["range_image"] - samples[1]["range_image"]
    assert np.ptp(first) < 1e-4 and abs(first.mean()) > 0  # one shift for the whole frame
    np.testing.assert_array_equal(ds[1]["range_image"], ShardDataset(tmp_path, augment=jitter, seed=3)[1]["range_image"])
    ds.set_epoch(1)
    assert not np.array_equal(ds[1]["range_image"], samples[1]["range_image"] + first)
    np.testing.assert_array_equal(ShardDataset(tmp_path)[1]["range_image"], samples[1]["range_image"])


@pytest.mark.parametrize("world,workers", [(1, 1), (2, 1), (1, 3), (2, 2), (3, 4)])
def test_stream_splits_every_frame_exactly_once(tmp_path, samples, world, workers, monkeypatch):
    make_folder(tmp_path, samples)
    ds = ShardDataset(tmp_path)
    seen = []
    for rank in range(world):
        for worker in range(workers):
            stream = ds.stream(rank=rank, world_size=world)
            monkeypatch.setattr("rangekit.shards.dataset._worker", lambda w=worker: (w, workers))
            seen.append([item["meta"]["index"] for item in stream])
    flat = [i for part in seen for i in part]
    assert sorted(flat) == list(range(5))
    if world * workers <= 3:  # three shards: whole shards per consumer, read in order
        for part in seen:
            assert part == sorted(part)
            assert {i // 2 for i in part}.isdisjoint({i // 2 for other in seen if other is not part for i in other})


def test_stream_shuffle_is_a_seeded_permutation(tmp_path, samples):
    make_folder(tmp_path, samples)
    ds = ShardDataset(tmp_path, seed=5)
    a = ds.stream(shuffle=True).indices()
    assert sorted(a) == list(range(5))
    assert a == ShardDataset(tmp_path, seed=5).stream(shuffle=True).indices()
    orders = set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        orders.add(tuple(ds.stream(shuffle=True).indices()))
    assert len(orders) > 1
    assert ds.stream().indices() == list(range(5))


def test_collate_stacks_fixed_shapes(tmp_path, samples):
    make_folder(tmp_path, samples)
    ds = ShardDataset(tmp_path)
    batch = collate([ds[0], ds[1], ds[2]])
    assert batch["range_image"].shape == (3, 8, H, W)
    assert isinstance(batch["boxes"], list) and [b.shape[0] for b in batch["boxes"]] == [1, 2, 3]
    assert [m["frame_id"] for m in batch["meta"]] == ["000000", "000001", "000002"]


def test_torch_dataloader(tmp_path, samples):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    make_folder(tmp_path, samples)
    ds = ShardDataset(tmp_path)
    loader = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate)
    ids = [m["frame_id"] for batch in loader for m in batch["meta"]]
    assert ids == ds.frame_ids
    streamed = DataLoader(ds.stream().as_torch(), batch_size=None, num_workers=2)
    assert sorted(int(item["meta"]["index"]) for item in streamed) == list(range(5))
    assert torch.is_tensor(next(iter(DataLoader(ds, batch_size=None)))["range_image"])


def test_box_targets_are_stored_foreground_only_and_read_back_dense(tmp_path, samples):
    rng = np.random.default_rng(3)
    sample = samples[0].copy()
    instance = np.where(rng.random((H, W)) < 0.05, rng.integers(0, 3, (H, W)), -1).astype(np.int32)
    box = np.where(instance >= 0, rng.normal(0, 1, (7, H, W)), 0).astype(np.float32)
    sample.tensors.update({"target/instance": instance, "target/box": box, "target/box_relative": 2 * box})
    write_shard(tmp_path / "b.mcap", [sample])
    reader = ShardReader(tmp_path / "b.mcap")
    header = blob_header(reader.read_blob(0))
    foreground = int((instance >= 0).sum())
    assert 0 < foreground < H * W // 10
    assert "target/box" not in header and header["foreground/target/box"]["shape"] == [foreground, 7]
    assert header["foreground/target/box_relative"]["shape"] == [foreground, 7]
    assert reader.tensors["foreground/target/box"]["shape"] == [None, 7]
    back = reader[0]
    assert_same(back, sample)
    assert back["target/box"].flags.writeable and back["target/box"].flags.c_contiguous
    sample.tensors["target/box"] = box + (instance < 0)  # non-zero where no box is: not storable foreground-only
    with pytest.raises(ValueError, match="non-zero on pixels without a box"):
        write_shard(tmp_path / "c.mcap", [sample])
    assert not (tmp_path / "c.mcap").exists()
