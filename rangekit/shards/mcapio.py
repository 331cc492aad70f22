"""A minimal MCAP writer for shards: one schema, one channel, one compressed chunk per message.

The record layouts are those of the MCAP specification (https://mcap.dev/spec);
small records are serialised by the ``mcap`` package's record classes. What
this adds over ``mcap.writer.Writer`` is control of the zstd level and a
single-shot compression of each message: its header and payload pieces are
gathered into one buffer reused between frames and compressed in one call
(on a KITTI 64 x 2048 frame, 6.4 ms against 7.4 ms streaming the pieces
through the compressor). Summary: schema, channel,
statistics, chunk indexes and metadata indexes, each group with a summary
offset, and the footer's summary CRC; each chunk's integrity is the zstd
frame checksum (lz4: the LZ4 frame's content checksum; uncompressed: the
chunk's CRC-32 field); no timestamps beyond the caller's log times.
"""
from __future__ import annotations

import struct
import zlib
from typing import BinaryIO, Sequence

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from ..errors import ConfigError

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "none")
"""Chunk compressions a shard may use (``--compression``); MCAP spells ``none`` as an empty name."""
ZSTD_LEVEL = -5
"""zstd level of every chunk, a fast one. On a KITTI 64 x 2048 frame (a 6.7 MB blob), single shot:
level -5 compresses in 5.5 ms to 3.43 MB; -3: 6.1 ms, 3.39 MB; -1: 8.2 ms, 3.25 MB; 1: 10.8 ms, 2.85 MB;
-10: 4.4 ms, 3.58 MB (past -5 each ms saved costs more in bytes to hash and write than it saves)."""


class _GatherBuffer:
    """A byte buffer kept between messages, into which a message's pieces are copied one after another.

    Filling the same memory each frame spares the page faults of a fresh
    multi-MB allocation per frame.
    """

    def __init__(self) -> None:
        self.data = bytearray()

    def gather(self, pieces: Sequence[bytes | memoryview]) -> memoryview:
        """The pieces (any C-contiguous buffers) joined byte for byte, as a view of the buffer.

        Release the view before the next ``gather``.
        """
        pieces = [memoryview(p).cast("B") for p in pieces]
        size = sum(len(p) for p in pieces)
        if size > len(self.data):
            self.data.extend(bytes(size - len(self.data)))
        view = memoryview(self.data)
        offset = 0
        for piece in pieces:
            view[offset : offset + len(piece)] = piece
            offset += len(piece)
        view.release()
        return memoryview(self.data)[:size]


def _serialise(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class McapChunkWriter:
    """Write an MCAP file to ``stream``: ``start`` once, ``add_message`` per frame, ``finish`` once."""

    def __init__(self, stream: BinaryIO, profile: str, library: str, compression: str = "zstd"):
        if compression not in COMPRESSIONS:
            raise ConfigError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        self.stream = stream
        self.compression = "" if compression == "none" else compression
        self.profile = profile
        self.library = library
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.message_count = 0
        self.start_time: int | None = None
        self.end_time = 0
        self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL, write_content_size=True, write_checksum=True)
        self._message = _GatherBuffer()

    def _write(self, data: bytes) -> int:
        offset = self.stream.tell()
        self.stream.write(data)
        return offset

    def start(self) -> None:
        self.stream.write(MAGIC)
        self._write(_serialise(Header(self.profile, self.library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self.schemas) + 1, name=name, encoding=encoding, data=data)
        self.schemas.append(schema)
        self._write(_serialise(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        channel = Channel(id=len(self.channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata))
        self.channels.append(channel)
        self._write(_serialise(channel))
        return channel.id

    def _compress(self, message: memoryview) -> tuple[bytes | memoryview, int]:
        """The chunk's stored bytes and its CRC field for one gathered message.

        Compressed chunks leave the CRC field 0 ("not available" in the MCAP
        spec): the zstd frame carries its own content checksum (XXH64) and the
        LZ4 frame its XXH32, which their decompressors verify, at a fraction
        of the cost of a CRC32 pass. An uncompressed chunk carries its CRC-32.
        """
        if self.compression == "zstd":
            return self._zstd.compress(message), 0
        if self.compression == "lz4":
            return lz4.frame.compress(message, compression_level=0, content_checksum=True, store_size=True), 0
        return bytes(message), zlib.crc32(message)

    def add_message(self, channel_id: int, log_time: int, pieces: Sequence[bytes | memoryview], sequence: int = 0) -> None:
        """One message (payload: ``pieces`` joined) in its own chunk, then the chunk's message index."""
        length = sum(len(p) for p in pieces)
        head = struct.pack("<BQHIQQ", Opcode.MESSAGE, 2 + 4 + 8 + 8 + length, channel_id, sequence, log_time, log_time)
        size = len(head) + length
        with self._message.gather((head, *pieces)) as message:
            compressed, crc = self._compress(message)
        name = self.compression.encode()
        body = struct.pack("<QQQI", log_time, log_time, size, crc) + struct.pack("<I", len(name)) + name
        body += struct.pack("<Q", len(compressed))
        chunk_start = self._write(struct.pack("<BQ", Opcode.CHUNK, len(body) + len(compressed)) + body)
        self.stream.write(compressed)
        compressed_size = len(compressed)
        chunk_length = self.stream.tell() - chunk_start
        index_offset = self._write(_serialise(MessageIndex(channel_id, [(log_time, 0)])))
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=log_time, message_end_time=log_time, chunk_start_offset=chunk_start,
            chunk_length=chunk_length, message_index_offsets={channel_id: index_offset},
            message_index_length=self.stream.tell() - index_offset, compression=self.compression,
            compressed_size=compressed_size, uncompressed_size=size,
        ))
        self.message_count += 1
        self.start_time = log_time if self.start_time is None else min(self.start_time, log_time)
        self.end_time = max(self.end_time, log_time)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        record = _serialise(Metadata(name=name, metadata=dict(data)))
        offset = self._write(record)
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))

    def finish(self) -> None:
        """Data end, the summary section with its offsets, the footer and the closing magic."""
        self._write(_serialise(DataEnd(0)))
        summary_start = self.stream.tell()
        summary = bytearray()
        offsets = []
        channel_counts = {c.id: 0 for c in self.channels}
        for index in self.chunk_indexes:
            for channel_id in index.message_index_offsets:
                channel_counts[channel_id] += 1
        statistics = Statistics(
            message_count=self.message_count, schema_count=len(self.schemas), channel_count=len(self.channels),
            attachment_count=0, metadata_count=len(self.metadata_indexes), chunk_count=len(self.chunk_indexes),
            message_start_time=self.start_time or 0, message_end_time=self.end_time,
            channel_message_counts=channel_counts,
        )
        groups = ((Opcode.SCHEMA, self.schemas), (Opcode.CHANNEL, self.channels), (Opcode.STATISTICS, [statistics]),
                  (Opcode.CHUNK_INDEX, self.chunk_indexes), (Opcode.METADATA_INDEX, self.metadata_indexes))
        for opcode, records in groups:
            if not records:
                continue
            group_start = len(summary)
            for record in records:
                summary += _serialise(record)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=len(summary) - group_start))
        summary_offset_start = summary_start + len(summary)
        for offset in offsets:
            summary += _serialise(offset)
        footer_prefix = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(footer_prefix, zlib.crc32(summary))
        self.stream.write(bytes(summary))
        self.stream.write(_serialise(Footer(summary_start, summary_offset_start, summary_crc)))
        self.stream.write(MAGIC)
