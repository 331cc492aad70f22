"""Reading a shard's MCAP structure without trusting it: the summary, the metadata, one chunk.

Everything read is checked against the MCAP layout (https://mcap.dev/spec)
and against what else the file says before it is used: the footer and both
magics, the summary CRC (on every open: the summary is a few kB), record
lengths within their section, chunk index entries inside the data section
and apart, and each chunk record's own fields equal to its (CRC-covered)
chunk index entry. A chunk's bytes are covered by the zstd frame checksum,
the chunk's ``uncompressed_crc`` where it is not 0, or an lz4 frame's
content checksum where the writer stored one. Any violation is an
``InputError`` naming the shard file (and the frame).
"""
from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Metadata, MetadataIndex, Statistics

from ..errors import InputError
from .mcapio import MAGIC

COMPRESSIONS = ("zstd", "lz4", "")
"""The chunk compressions a shard may use: MCAP's names ("" is none)."""
ALIGN = 64
PAYLOAD_IN_CHUNK = 1 + 8 + 2 + 4 + 8 + 8
"""Bytes before the payload in a chunk that holds one message: opcode, length, channel, sequence, log and publish time."""
_FOOTER = struct.Struct("<BQQQI")
_TAIL = _FOOTER.size + len(MAGIC)
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, start time, end time, uncompressed size, crc
_SUMMARY_RECORDS = {Opcode.CHANNEL: Channel, Opcode.CHUNK_INDEX: ChunkIndex, Opcode.STATISTICS: Statistics,
                    Opcode.METADATA_INDEX: MetadataIndex}


@dataclass
class ShardLayout:
    """What a shard's summary and metadata records say: its one channel, its chunks in file order, its metadata."""

    channel: Channel
    chunks: list[ChunkIndex]
    metadata: dict[str, dict[str, str]]
    file_size: int


def parse_record(record_type, body: bytes, path, what: str):
    """``record_type.read`` of exactly ``body`` (a record's bytes after opcode and length)."""
    stream = ReadDataStream(io.BytesIO(body))
    try:
        record = record_type.read(stream)
    except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"malformed {what} record: {exc!r}", path) from None
    if stream.count != len(body):
        raise InputError(f"malformed {what} record: {len(body)} bytes, its fields take {stream.count}", path)
    return record


def iter_records(data: bytes, path, what: str):
    """(opcode, body) of each record of a section, every length checked to stay inside it."""
    pos = 0
    while pos < len(data):
        if pos + 9 > len(data):
            raise InputError(f"{what} ends inside a record header", path)
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if length > len(data) - pos - 9:
            raise InputError(f"a record of the {what} (opcode {opcode:#x}) runs {length} bytes past its end", path)
        yield opcode, data[pos + 9 : pos + 9 + length]
        pos += 9 + length


def pread_exactly(fd: int, length: int, offset: int, path, record: str | None = None) -> bytes:
    data = os.pread(fd, length, offset)
    if len(data) != length:
        raise InputError(f"file ends early: {length} bytes at offset {offset}, got {len(data)}", path, record)
    return data


def read_layout(fd: int, path, topic: str, metadata_name: str) -> ShardLayout:
    """Parse and check the summary, the ``topic`` channel and the ``metadata_name`` metadata of an open shard."""
    size = os.fstat(fd).st_size
    if size < 2 * len(MAGIC) + _FOOTER.size:
        raise InputError(f"not an MCAP shard: {size} bytes, too short to hold a footer", path)
    if pread_exactly(fd, len(MAGIC), 0, path) != MAGIC:
        raise InputError("not an MCAP file (no MCAP magic at the start)", path)
    tail = pread_exactly(fd, _TAIL, size - _TAIL, path)
    if tail[-len(MAGIC):] != MAGIC:
        raise InputError("MCAP file is truncated or not finished (no closing magic)", path)
    opcode, length, summary_start, offsets_start, crc = _FOOTER.unpack_from(tail)
    footer_start = size - _TAIL
    if opcode != Opcode.FOOTER or length != 20:
        raise InputError("MCAP file is truncated or not finished (no footer before the closing magic)", path)
    if summary_start == 0:
        raise InputError("MCAP file has no summary (not finished, or not a rangekit shard)", path)
    if not len(MAGIC) < summary_start <= footer_start or not (offsets_start == 0 or summary_start <= offsets_start <= footer_start):
        raise InputError(f"footer's summary offsets {summary_start}, {offsets_start} lie outside the file", path)
    summary = pread_exactly(fd, footer_start - summary_start, summary_start, path)
    # The writer always stores the CRC; 0 ("not available" in the spec) is refused rather than trusted.
    if crc == 0 or zlib.crc32(tail[: 1 + 8 + 8 + 8], zlib.crc32(summary)) != crc:
        raise InputError("summary CRC mismatch: the shard's index or footer is corrupt", path)
    found: dict[int, list] = {opcode: [] for opcode in _SUMMARY_RECORDS}
    for opcode, body in iter_records(summary[: (offsets_start or footer_start) - summary_start], path, "summary"):
        if opcode in _SUMMARY_RECORDS:
            found[opcode].append(parse_record(_SUMMARY_RECORDS[opcode], body, path, Opcode(opcode).name.lower()))
    channels = [c for c in found[Opcode.CHANNEL] if c.topic == topic]
    if len(channels) != 1:
        raise InputError(f"expected one {topic} channel, found {len(channels)}", path)
    chunks = sorted(found[Opcode.CHUNK_INDEX], key=lambda c: c.chunk_start_offset)
    _check_chunks(chunks, summary_start, path)
    for stats in found[Opcode.STATISTICS]:
        if stats.message_count != len(chunks) or stats.chunk_count != len(chunks):
            raise InputError(f"statistics count {stats.message_count} messages in {stats.chunk_count} chunks, "
                             f"the chunk index lists {len(chunks)}", path)
    metadata = {}
    for index in found[Opcode.METADATA_INDEX]:
        if index.name == metadata_name:
            metadata[index.name] = _metadata(fd, index, summary_start, path).metadata
    return ShardLayout(channels[0], chunks, metadata, size)


def _check_chunks(chunks: list[ChunkIndex], data_end: int, path) -> None:
    """Chunk index entries: known compression, inside the data section, apart, one message time each, times increasing."""
    previous_end, previous_time = len(MAGIC), -1
    for k, chunk in enumerate(chunks):
        if chunk.compression not in COMPRESSIONS:
            raise InputError(f"unsupported chunk compression {chunk.compression!r} "
                             f"(a shard uses one of {', '.join(map(repr, COMPRESSIONS))})", path, f"chunk {k}")
        if chunk.chunk_start_offset < previous_end or chunk.chunk_length > data_end - chunk.chunk_start_offset:
            raise InputError(f"chunk at offset {chunk.chunk_start_offset} (+{chunk.chunk_length} bytes) overlaps another "
                             f"or lies outside the data section (which ends at {data_end})", path, f"chunk {k}")
        if chunk.compressed_size > chunk.chunk_length:
            raise InputError(f"chunk's compressed size {chunk.compressed_size} exceeds its length {chunk.chunk_length}",
                             path, f"chunk {k}")
        if chunk.message_start_time != chunk.message_end_time or chunk.message_start_time <= previous_time:
            raise InputError("a chunk must hold one frame, frames in increasing index order", path, f"chunk {k}")
        previous_end, previous_time = chunk.chunk_start_offset + chunk.chunk_length, chunk.message_start_time


def _metadata(fd: int, index: MetadataIndex, data_end: int, path) -> Metadata:
    if index.length < 9 or not len(MAGIC) <= index.offset <= data_end - index.length:
        raise InputError(f"metadata {index.name!r} at offset {index.offset} (+{index.length}) lies outside the data section", path)
    record = pread_exactly(fd, index.length, index.offset, path)
    opcode, length = struct.unpack_from("<BQ", record)
    if opcode != Opcode.METADATA or length != index.length - 9:
        raise InputError(f"no metadata record where the index puts {index.name!r}", path)
    metadata = parse_record(Metadata, record[9:], path, "metadata")
    if metadata.name != index.name:
        raise InputError(f"metadata record is named {metadata.name!r}, its index says {index.name!r}", path)
    return metadata


def _aligned_empty(size: int) -> np.ndarray:
    """An uninitialised uint8 array of ``size`` bytes placed so that byte ``PAYLOAD_IN_CHUNK`` is 64-byte aligned."""
    buffer = np.empty(size + ALIGN, dtype=np.uint8)
    start = -(buffer.ctypes.data + PAYLOAD_IN_CHUNK) % ALIGN
    return buffer[start : start + size]


def _lz4_decompress(compressed: memoryview, size: int, path, frame: str) -> bytes:
    try:
        import lz4.frame
    except ImportError:
        raise InputError("this shard's chunks are lz4-compressed; install the lz4 package (pip install lz4) to read it",
                         path, frame) from None
    decompressor = lz4.frame.LZ4FrameDecompressor()
    try:
        data = decompressor.decompress(bytes(compressed), max_length=size + 1)
    except RuntimeError as exc:  # what lz4.frame raises on a corrupt frame
        raise InputError(f"corrupt lz4 chunk: {exc}", path, frame) from None
    if not decompressor.eof:
        raise InputError(f"lz4 chunk does not end after its {size} bytes", path, frame)
    return data


def inflate_chunk(record: bytes, index: ChunkIndex, zstd: zstandard.ZstdDecompressor, path, frame: str,
                  position: int) -> np.ndarray:
    """The uncompressed content of a chunk ``record`` (``index.chunk_length`` bytes read at its offset), checked.

    The record's fields must equal its chunk index entry; the content comes
    back in a fresh writable buffer placed so that the payload of a chunk
    that holds just one message starts 64-byte aligned. ``frame`` (the frame
    id) and ``position`` (its place in the shard) name it in errors.
    """
    if len(record) < _CHUNK_HEAD.size + 4:
        raise InputError("chunk record too short", path, frame)
    opcode, length, start, end, size, crc = _CHUNK_HEAD.unpack_from(record)
    pos = _CHUNK_HEAD.size
    (name_length,) = struct.unpack_from("<I", record, pos)
    if opcode != Opcode.CHUNK or length != len(record) - 9 or name_length > len(record) - pos - 4 - 8:
        raise InputError(f"no chunk record at offset {index.chunk_start_offset}", path, frame)
    try:
        compression = record[pos + 4 : pos + 4 + name_length].decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"chunk compression name {record[pos + 4 : pos + 4 + name_length]!r} is not text", path, frame) from None
    pos += 4 + name_length
    (compressed_size,) = struct.unpack_from("<Q", record, pos)
    pos += 8
    said = (index.message_start_time, index.message_end_time, index.uncompressed_size, index.compression, index.compressed_size)
    if (start, end, size, compression, compressed_size) != said or pos + compressed_size != len(record):
        raise InputError(f"chunk record (times {start}-{end}, {compression!r}, {compressed_size} -> {size} bytes) "
                         f"disagrees with its index entry (times {said[0]}-{said[1]}, {said[3]!r}, {said[4]} -> {said[2]} bytes)",
                         path, frame)
    compressed = memoryview(record)[pos:]
    if compression == "zstd":
        try:
            declared = zstandard.frame_content_size(compressed)
        except zstandard.ZstdError as exc:
            raise InputError(f"corrupt chunk of frame {position}: {exc}", path, frame) from None
        if declared != size:
            raise InputError(f"zstd frame holds {declared} bytes, the index says {size}", path, frame)
        data = _aligned_empty(size)
        try:
            with zstd.stream_reader(compressed, read_across_frames=False) as stream:
                got = stream.readinto(data)
                left = stream.read(1)  # reads to the frame's end, which checks its content checksum
        except zstandard.ZstdError as exc:
            raise InputError(f"corrupt chunk of frame {position}: {exc}", path, frame) from None
        if got != size or left:
            raise InputError(f"zstd chunk inflates to {'more than ' if left else ''}{got} bytes, its frame says {size}",
                             path, frame)
    elif compression == "lz4":
        inflated = _lz4_decompress(compressed, size, path, frame)
        if len(inflated) != size:
            raise InputError(f"lz4 chunk inflates to {len(inflated)} bytes, the index says {size}", path, frame)
        data = _aligned_empty(size)
        data[:] = np.frombuffer(inflated, np.uint8)
    else:
        if compressed_size != size:
            raise InputError(f"uncompressed chunk holds {compressed_size} bytes, the index says {size}", path, frame)
        data = _aligned_empty(size)
        data[:] = np.frombuffer(compressed, np.uint8)
    if crc and zlib.crc32(data) != crc:
        raise InputError("chunk CRC mismatch: the frame's bytes are corrupt", path, frame)
    return data


def message_payload(data: np.ndarray, channel_id: int, log_time: int, path, frame: str) -> memoryview:
    """The data of the one message in an inflated chunk, which must be on ``channel_id`` at ``log_time``."""
    found = None
    view = memoryview(data)
    for opcode, body in iter_records(view, path, f"chunk of frame {frame}"):
        if opcode != Opcode.MESSAGE:
            continue
        if found is not None:
            raise InputError("chunk holds more than one message (a shard stores one frame per chunk)", path, frame)
        if len(body) < 22:
            raise InputError("message record too short", path, frame)
        channel, _, time = struct.unpack_from("<HIQ", body)
        if channel != channel_id or time != log_time:
            raise InputError(f"message on channel {channel} at time {time}, expected channel {channel_id} "
                             f"at time {log_time}", path, frame)
        found = body[22:]
    if found is None:
        raise InputError("chunk holds no message", path, frame)
    return found
