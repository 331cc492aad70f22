"""The shard reader trusts nothing it reads: corrupt, crafted or inconsistent shards and manifests are clear errors."""
from __future__ import annotations

import json
import os
import shutil
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer
from typer.testing import CliRunner

import rangekit
from rangekit.cli.main import app
from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.errors import InputError
from rangekit.sample import Sample
from rangekit.shards import Manifest, ShardDataset, ShardReader, ShardWriter
from rangekit.shards.codec import blob_header, decode_sample, encode_sample, encode_tensors
from rangekit.shards.files import plain_file_inside
from rangekit.shards.writer import SHARD_METADATA, TOPIC

from conftest import FIXTURES
from test_shards import assert_same

H, W = 16, 128
runner = CliRunner()


def make_sample(i: int, rng: np.random.Generator) -> Sample:
    """A small frame with the pipeline's tensor kinds: image, mask, instance ids, foreground box targets, a box list."""
    mask = rng.random((H, W)) > 0.3
    instance = np.where(rng.random((H, W)) < 0.1, rng.integers(0, 3, (H, W)), -1).astype(np.int32)
    box = np.where(instance >= 0, rng.normal(0, 1, (7, H, W)), 0).astype(np.float32)
    tensors = {
        "range_image": rng.normal(10, 3, (8, H, W)).astype(np.float32),
        "mask": mask,
        "point_index": np.where(mask, rng.integers(0, 10_000, (H, W)), -1).astype(np.int32),
        "target/instance": instance,
        "target/box": box,
        "boxes": rng.normal(0, 5, (i % 3 + 1, 7)).astype(np.float32),
    }
    return Sample(tensors, {"frame_id": f"{i:06d}", "dataset": "test"})


@pytest.fixture
def samples():
    rng = np.random.default_rng(11)
    return [make_sample(i, rng) for i in range(3)]


def write_shard(path: Path, samples, hack=None) -> ShardWriter:
    """A shard of ``samples``; ``hack(writer)`` may change what the summary will say before it is written."""
    with ShardWriter(path) as writer:
        for k, sample in enumerate(samples):
            writer.add(sample, k)
        if hack is not None:
            hack(writer)
    return writer


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> Path:
    """Real shards: the KITTI fixtures converted, one frame per shard."""
    out = tmp_path_factory.mktemp("converted") / "shards"
    config = ConvertConfig("kitti", [str(FIXTURES / "kitti")], intrinsics=str(FIXTURES / "kitti" / "intrinsics_true.json"),
                           frames_per_shard=1)
    convert(config, out, RunOptions(workers=1))
    return out


@pytest.fixture
def folder(converted, tmp_path) -> Path:
    """A private copy of the converted shards."""
    copy = tmp_path / "shards"
    shutil.copytree(converted, copy)
    return copy


def edit_manifest(folder: Path, edit) -> None:
    data = json.loads((folder / "manifest.json").read_text())
    data = edit(data) or data
    (folder / "manifest.json").write_text(json.dumps(data))


def info(*args) -> tuple[int, str]:
    result = runner.invoke(app, ["info", *map(str, args)], env={"COLUMNS": "1000"})
    return result.exit_code, " ".join(result.output.split())


# --- checksums and verification


def test_every_flipped_summary_byte_is_a_clear_error_on_open(tmp_path, samples):
    write_shard(tmp_path / "s.mcap", samples)
    data = (tmp_path / "s.mcap").read_bytes()
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)
    for pos in range(summary_start, len(data) - 8, 7):  # summary, summary offsets and footer
        flipped = bytearray(data)
        flipped[pos] ^= 0x04
        (tmp_path / "f.mcap").write_bytes(bytes(flipped))
        with pytest.raises(InputError, match="f.mcap"):
            ShardReader(tmp_path / "f.mcap")


def test_verify_checks_each_shards_sha256(folder):
    shard = folder / "shard-00001.mcap"
    data = bytearray(shard.read_bytes())
    at = data.index(b"rangekit/")  # the header record's library name: read by no reader, covered by sha256 only
    data[at] ^= 0x01
    shard.write_bytes(bytes(data))
    assert len(ShardDataset(folder)) == 2  # the structure is sound: without verify nothing notices
    with pytest.raises(InputError, match=r"shard-00001.mcap: sha256 does not match"):
        ShardDataset(folder, verify=True)
    code, text = info(folder, "--verify")
    assert code == 1 and "shard-00001.mcap: checksum mismatch" in text


def test_info_says_it_did_not_verify(folder):
    code, text = info(folder)
    assert code == 0 and "not verified" in text and "--verify" in text
    code, text = info(folder, "--verify")
    assert code == 0 and "all 2 shard checksums match" in text and "not verified" not in text


def test_info_verify_names_a_missing_shard(folder):
    (folder / "shard-00001.mcap").unlink()
    code, text = info(folder, "--verify")
    assert code == 1 and "'shard-00001.mcap' named here does not exist" in text and "Traceback" not in text


def test_a_shard_of_another_size_than_listed_is_refused(folder):
    shard = folder / "shard-00000.mcap"
    shard.write_bytes(shard.read_bytes() + b"\0")
    with pytest.raises(InputError, match=r"shard-00000.mcap: shard is \d+ bytes, the manifest says"):
        ShardDataset(folder)


# --- path containment


def test_shard_names_outside_the_folder_are_refused(folder, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(folder, other)
    edit_manifest(folder, lambda m: m["shards"][0].update(file="../other/shard-00000.mcap"))
    with pytest.raises(InputError, match=r"manifest.json \[shards\[0\]\]: .*points outside the folder"):
        ShardDataset(folder)
    code, text = info(folder, "--verify")
    assert code == 1 and "points outside the folder" in text and "checksums match" not in text


def test_device_and_escaping_link_names_are_never_read(folder):
    edit_manifest(folder, lambda m: m["shards"][0].update(file="/dev/zero"))
    with pytest.raises(InputError, match="absolute path"):
        ShardDataset(folder)
    code, text = info(folder, "--verify")
    assert code == 1 and "absolute path" in text
    os.symlink("/dev/zero", folder / "zero.mcap")
    edit_manifest(folder, lambda m: m["shards"][0].update(file="zero.mcap"))
    with pytest.raises(InputError, match="points outside the folder"):
        ShardDataset(folder)


def test_plain_file_inside(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.mcap").write_bytes(b"x")
    os.symlink(tmp_path / "a.mcap", tmp_path / "link.mcap")
    assert plain_file_inside(tmp_path, "sub/../a.mcap", "m.json") == tmp_path / "sub/../a.mcap"
    assert plain_file_inside(tmp_path, "link.mcap", "m.json") == tmp_path / "link.mcap"
    for name, reason in [("", "non-empty string"), (3, "non-empty string"), ("sub", "not a regular file"),
                         (".", "outside"), ("b.mcap", "does not exist"), ("a\0.mcap", "non-empty string")]:
        with pytest.raises(InputError, match=reason):
            plain_file_inside(tmp_path, name, "m.json", "shards[0]")
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(InputError, match="not a regular file"):
        plain_file_inside(tmp_path, "fifo", "m.json")


# --- safetensors headers


def raw_shard(path: Path, blobs: list[bytes], spec: dict, frame_ids: list[str],
              compression: CompressionType = CompressionType.ZSTD) -> Path:
    """A shard whose messages are ``blobs`` as given, written with the mcap package's own writer
    (chunk CRCs on, one message per chunk)."""
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=1, compression=compression)
        writer.start("rangekit", "test")
        schema = writer.register_schema("rangekit.Frame", "rangekit-tensors+json", b"{}")
        channel = writer.register_channel(TOPIC, "safetensors", schema, {"tensors": json.dumps(spec)})
        for k, blob in enumerate(blobs):
            writer.add_message(channel, log_time=k, data=blob, publish_time=k, sequence=k)
        writer.add_metadata(SHARD_METADATA, {"frame_ids": json.dumps(frame_ids), "frame_indices": json.dumps(list(range(len(blobs)))),
                                             "tensors": json.dumps(spec)})
        writer.finish()
    return path


def reblob(blob: bytes, edit) -> bytes:
    """``blob`` with its JSON header replaced by ``edit(header)`` (the data bytes kept)."""
    header = blob_header(blob)
    (length,) = struct.unpack_from("<Q", blob)
    new = edit(header)
    raw = (new if isinstance(new, bytes) else json.dumps(header if new is None else new).encode())
    return struct.pack("<Q", len(raw)) + raw + blob[8 + length :]


def _set(name, key, value):
    def edit(header):
        header[name][key] = value
    return edit


def _swap_offsets(header):
    header["mask"]["data_offsets"], header["range_image"]["data_offsets"] = (
        header["range_image"]["data_offsets"], header["mask"]["data_offsets"])


HEADER_EDITS = {
    "range_image declared I32": (_set("range_image", "dtype", "I32"), "is int32 .* the tensor table says float32"),
    "transposed range_image": (_set("range_image", "shape", [8, W, H]), "the tensor table says float32 \\[8, 16, 128\\]"),
    "overlapping offsets": (lambda h: h["mask"].update(data_offsets=[0, H * W]), "overlap"),
    "negative offset": (lambda h: h["mask"].update(data_offsets=[-8, H * W - 8]), "header entry must be"),
    "begin > end, shape [-50]": (lambda h: h["mask"].update(data_offsets=[100, 50], shape=[-50]), "header entry must be"),
    "swapped offsets": (_swap_offsets, "do not hold"),
    "header a list": (lambda h: [1, 2], "header is a JSON list"),
    "header a string": (lambda h: "text", "header is a JSON str"),
    "header not UTF-8": (lambda h: b'{"\xff": 1}', "not JSON text"),
    "bad meta JSON": (lambda h: h["__metadata__"].update(meta="{frame"), "frame meta is not JSON"),
    "__metadata__ a string": (lambda h: h.update(__metadata__="meta"), "__metadata__ must be an object"),
    "22-byte F32 span": (lambda h: h["boxes"].update(data_offsets=[h["boxes"]["data_offsets"][0],
                                                                   h["boxes"]["data_offsets"][0] + 22]), "do not hold"),
}


@pytest.mark.parametrize("case", sorted(HEADER_EDITS))
def test_bad_safetensors_header_is_a_clear_error(tmp_path, samples, case):
    edit, reason = HEADER_EDITS[case]
    write_shard(tmp_path / "s.mcap", samples[:1])
    reader = ShardReader(tmp_path / "s.mcap")
    blob, spec = bytes(reader.read_blob(0)), reader.tensors
    raw_shard(tmp_path / "bad.mcap", [reblob(blob, edit)], spec, ["000000"])
    with pytest.raises(InputError, match=r"bad.mcap \[000000\]: .*" + reason):
        ShardReader(tmp_path / "bad.mcap")[0]


def test_frame_without_a_listed_tensor_is_refused(tmp_path, samples):
    write_shard(tmp_path / "s.mcap", samples[:1])
    spec = ShardReader(tmp_path / "s.mcap").tensors
    without_mask = Sample({k: v for k, v in samples[0].tensors.items() if k != "mask"}, samples[0].meta)
    raw_shard(tmp_path / "bad.mcap", [encode_sample(without_mask)], spec, ["000000"])
    with pytest.raises(InputError, match=r"bad.mcap \[000000\]: frame's tensors differ .* missing \['mask'\]"):
        ShardReader(tmp_path / "bad.mcap")[0]


def test_mask_of_another_image_and_foreground_errors(samples):
    spec_free = dict(samples[0].tensors)
    spec_free["mask"] = spec_free["mask"][:, :64]
    with pytest.raises(InputError, match="does not match the mask's image"):
        decode_sample(encode_tensors(spec_free, {}), "x")
    stored = {k: v for k, v in samples[0].tensors.items() if k != "target/box"}
    stored["foreground/target/box"] = np.zeros((3, 7), np.float32)  # not one row per box pixel
    with pytest.raises(InputError, match=r"x: tensor 'foreground/target/box' has shape \[3, 7\], expected \(\d+, C\)"):
        decode_sample(encode_tensors(stored, {}), "x")
    del stored["target/instance"]
    with pytest.raises(InputError, match="need the integer 'target/instance'"):
        decode_sample(encode_tensors(stored, {}), "x")


# --- MCAP structure


def _index(field, value):
    def hack(writer):
        for index in writer._writer.chunk_indexes:
            setattr(index, field, value)
    return hack


def _flip_at(path: Path, offset: int, value: bytes) -> None:
    data = bytearray(path.read_bytes())
    data[offset : offset + len(value)] = value
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("size", [1 << 40, (1 << 64) - 1])
def test_absurd_uncompressed_size_is_refused_before_allocating(tmp_path, samples, size):
    writer = write_shard(tmp_path / "s.mcap", samples, _index("uncompressed_size", size))
    chunk = writer._writer.chunk_indexes[1]
    _flip_at(tmp_path / "s.mcap", chunk.chunk_start_offset + 9 + 16, struct.pack("<Q", size))  # the record agrees
    with pytest.raises(InputError, match=rf"s.mcap \[000000\]: chunk of frame 0 claims {size} bytes uncompressed"):
        ShardReader(tmp_path / "s.mcap")


def test_chunk_record_disagreeing_with_its_index_is_a_clear_error(tmp_path, samples):
    writer = write_shard(tmp_path / "s.mcap", samples)
    chunk = writer._writer.chunk_indexes[2]
    _flip_at(tmp_path / "s.mcap", chunk.chunk_start_offset + 9 + 28 + 4, b"zsTd")  # the compression name
    reader = ShardReader(tmp_path / "s.mcap")
    assert_same(reader[1], samples[1])
    with pytest.raises(InputError, match=r"s.mcap \[000002\]: chunk record .*'zsTd'.* disagrees with its index"):
        reader[2]
    _flip_at(tmp_path / "s.mcap", chunk.chunk_start_offset + 9 + 28 + 4, b"\xff\xfe\xfd\xfc")
    with pytest.raises(InputError, match=r"s.mcap \[000002\]: chunk compression name .* is not text"):
        ShardReader(tmp_path / "s.mcap")[2]


READER_ERRORS = {
    "unsupported compression": (_index("compression", "brotli"), "unsupported chunk compression 'brotli'"),
    "chunk past the data section": (lambda w: setattr(w._writer.chunk_indexes[-1], "chunk_length", 10**9),
                                    "lies outside the data section"),
    "frame ids and chunks disagree": (lambda w: w.frame_ids.append("extra"), "3 chunks but 4 frame ids"),
    "frame indices and chunks disagree": (lambda w: w.frame_indices.reverse(), "'frame_indices' disagree"),
}


@pytest.mark.parametrize("case", sorted(READER_ERRORS))
def test_inconsistent_shard_is_a_clear_error_naming_the_file(tmp_path, samples, case):
    hack, reason = READER_ERRORS[case]
    write_shard(tmp_path / "s.mcap", samples, hack)
    with pytest.raises(InputError, match="s.mcap.*" + reason):
        ShardReader(tmp_path / "s.mcap")


def test_missing_summary_and_truncations_are_clear_errors(tmp_path, samples):
    write_shard(tmp_path / "s.mcap", samples)
    data = (tmp_path / "s.mcap").read_bytes()
    footer = len(data) - 8 - 29
    no_summary = data[: footer + 9] + bytes(16) + data[footer + 25 :]
    (tmp_path / "n.mcap").write_bytes(no_summary)
    with pytest.raises(InputError, match="n.mcap: MCAP file has no summary"):
        ShardReader(tmp_path / "n.mcap")
    for size in (1, 8, 40, len(data) // 2, len(data) - 1):
        (tmp_path / "t.mcap").write_bytes(data[:size])
        with pytest.raises(InputError, match="t.mcap: "):
            ShardReader(tmp_path / "t.mcap")


def test_flipped_metadata_and_frame_ids_are_clear_errors(folder):
    shard = folder / "shard-00000.mcap"
    data = shard.read_bytes()
    at = data.index(b'["000000"]')
    _flip_at(shard, at, b'{"00000"]')
    with pytest.raises(InputError, match=r"shard-00000.mcap: shard metadata 'frame_ids' is not JSON"):
        ShardReader(shard)
    _flip_at(shard, at, b'["000001"]')  # a valid id, but not the frame's
    with pytest.raises(InputError, match=r"shard-00000.mcap \[000001\]: frame's meta names frame '000000'"):
        ShardReader(shard)[0]
    with pytest.raises(InputError, match=r"shard-00000.mcap \[000001\]: frame 0 is '000001', the manifest lists '000000'"):
        ShardDataset(folder)


@pytest.mark.parametrize("compression", [CompressionType.LZ4, CompressionType.NONE])
def test_lz4_and_uncompressed_chunks_read_back_and_their_crc_is_checked(tmp_path, samples, compression):
    pytest.importorskip("lz4.frame")
    write_shard(tmp_path / "s.mcap", samples)
    reader = ShardReader(tmp_path / "s.mcap")
    blobs = [bytes(reader.read_blob(k)) for k in range(len(reader))]
    path = raw_shard(tmp_path / "other.mcap", blobs, reader.tensors, reader.frame_ids, compression)
    other = ShardReader(path)
    for k, sample in enumerate(samples):
        assert_same(other[k], sample)
    assert other[1]["range_image"].flags.writeable
    if compression == CompressionType.NONE:  # no compressor checksum: the chunk CRC catches a flip
        data = bytearray(path.read_bytes())
        offset, length = other._chunks[1]
        data[offset + length - 50] ^= 0x01
        path.write_bytes(bytes(data))
        with pytest.raises(InputError, match=r"other.mcap \[000001\]: chunk CRC mismatch"):
            ShardReader(path)[1]


# --- manifests


def _dup_frames(m):
    m["frames"] = m["frames"] * 1000


MANIFEST_EDITS = {
    "shard index out of range": (lambda m: m["frames"][1].update(shard=7), "frames\\[1\\]"),
    "shard index -1": (lambda m: m["frames"][1].update(shard=-1), "frames\\[1\\]"),
    "position -1": (lambda m: m["frames"][1].update(position=-1), "frames\\[1\\]"),
    "non-string file": (lambda m: m["shards"][0].update(file=3), "field 'file' must be str"),
    "class_map a string": (lambda m: m.update(class_map="Car"), "'class_map' must be an object"),
    "class id a string": (lambda m: m["class_map"]["ids"].update(Car="1"), "integer ids"),
    "frames duplicated x1000": (_dup_frames, "the shards hold 2 frames but 2000 frames are listed"),
    "frames empty": (lambda m: m.update(frames=[]), "the shards hold 2 frames but 0 frames are listed"),
    "stats not counts": (lambda m: m["frames"][0].update(stats={"input": "many"}), "integer counts"),
    "stats a list": (lambda m: m["frames"][0].update(stats=[1]), "field 'stats' must be dict"),
    "tensor spec without shape": (lambda m: m["tensors"].update(mask={"dtype": "bool"}), "tensor spec of 'mask'"),
    "tensor spec a list": (lambda m: m.update(tensors=[]), "tensor spec must be an object"),
    "source a list": (lambda m: m.update(source=["kitti"]), "'source' must be an object"),
    "source dataset a number": (lambda m: m["source"].update(dataset=3), "field 'dataset' must be str"),
    "sha256 not hex": (lambda m: m["shards"][0].update(sha256="x" * 64), "not 64 lowercase hex"),
    "shard listed twice": (lambda m: m["shards"][1].update(file=m["shards"][0]["file"]), "listed twice"),
    "num_frames wrong": (lambda m: m.update(num_frames=5), "num_frames says 5"),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_EDITS))
def test_malformed_manifest_is_a_clear_error(folder, case):
    edit, reason = MANIFEST_EDITS[case]
    edit_manifest(folder, edit)
    with pytest.raises(InputError, match=r"manifest.json.*" + reason):
        Manifest.load(folder)
    code, text = info(folder)
    assert code == 2 and "manifest.json" in text.replace(" ", "") and "Traceback" not in text


@pytest.mark.parametrize("text,reason", [("[]", "got list"), ("null", "got NoneType"), ('"shards"', "got str")])
def test_manifest_that_is_not_an_object_is_a_clear_error(folder, text, reason):
    (folder / "manifest.json").write_text(text)
    with pytest.raises(InputError, match="manifest.json: manifest must be a JSON object, " + reason):
        Manifest.load(folder)


def test_manifest_that_is_not_utf8_is_a_clear_error(folder):
    (folder / "manifest.json").write_bytes(b'{"format": "\xff"}')
    with pytest.raises(InputError, match="manifest.json: not UTF-8 text"):
        Manifest.load(folder)


# --- the library's surface


def test_dataloader_takes_the_stream_as_written(folder):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    ds = ShardDataset(folder)
    stream = ds.stream(shuffle=True)
    assert isinstance(stream, torch.utils.data.IterableDataset)
    ids = sorted(item["meta"]["frame_id"] for item in DataLoader(stream, batch_size=None, num_workers=2))
    assert ids == ["000000", "000001"]


def test_dataloader_batches_the_stream_with_its_default_collate(folder):
    pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    ds = ShardDataset(folder)
    assert ds[0]["meta"]["fov"] is None  # what torch's default collate refuses
    batches = list(DataLoader(ds.stream(shuffle=True), num_workers=2))
    assert sorted(b["meta"]["frame_id"][0] for b in batches) == ["000000", "000001"]
    first = next(b for b in batches if b["meta"]["frame_id"][0] == "000000")
    np.testing.assert_array_equal(first["range_image"][0].numpy(), ds[0]["range_image"])
    assert "fov" not in first["meta"]


def test_sample_is_mapping_like_as_dataset_items(folder):
    ds = ShardDataset(folder)
    sample, item = ds.sample(1), ds[1]
    assert sample.keys() == list(item.keys())
    assert "meta" in sample and sample["meta"]["frame_id"] == item["meta"]["frame_id"] == "000001"
    for name, value in sample.items():
        if name != "meta":
            np.testing.assert_array_equal(value, item[name], err_msg=name)
    assert dict(sample).keys() == item.keys()


def test_package_names_hide_sys():
    assert "sys" not in dir(rangekit)


def test_lz4_chunk_without_the_lz4_package_says_what_to_install(tmp_path, samples, monkeypatch):
    pytest.importorskip("lz4.frame")
    write_shard(tmp_path / "s.mcap", samples[:1])
    reader = ShardReader(tmp_path / "s.mcap")
    raw_shard(tmp_path / "l.mcap", [bytes(reader.read_blob(0))], reader.tensors, reader.frame_ids, CompressionType.LZ4)
    monkeypatch.setitem(sys.modules, "lz4.frame", None)  # as if lz4 were not installed
    with pytest.raises(InputError, match=r"l.mcap \[000000\]: .*lz4-compressed; install the lz4 package"):
        ShardReader(tmp_path / "l.mcap")[0]
