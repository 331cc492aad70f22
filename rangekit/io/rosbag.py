"""ROS 2 bags in MCAP (``.mcap``): topics, and the messages of one topic by index, read without trusting the file.

:class:`RosBag` opens a finished bag through its summary (checked as
:mod:`rangekit.shards.mcapread` checks a shard's: both magics, the footer,
the summary CRC, every record's length, every chunk inside the data section
and apart) and indexes a topic's messages from the chunks' message index
records (a chunk written without them is read once to index it). Messages
come in log-time order (file order among equal times); message ``i`` is
read from its chunk, which is inflated and checked
(:func:`~rangekit.shards.mcapread.inflate_chunk`) and kept while the next
message comes from it too. :class:`PointCloudTopic` decodes a
``sensor_msgs/msg/PointCloud2`` topic through mcap-ros2-support into
:class:`~rangekit.io.pointcloud2.CloudMessage` frames.

A frame's input span (what a resumed conversion fingerprints) is the chunk
record its message lies in: the smallest byte range of the bag that fixes
the message (compressed chunks hold messages only as a whole). Every problem
is an ``InputError`` naming the bag and, for a message, the topic, its index
and its log time.
"""
from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Schema, Statistics
from mcap_ros2.decoder import DecoderFactory

from ..errors import InputError
from ..fingerprints import InputSpan
from ..shards.mcapio import MAGIC
from ..shards.mcapread import COMPRESSIONS, inflate_chunk, iter_records, parse_record, pread_exactly
from .pointcloud2 import CloudMessage, decode_pointcloud2

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
_FOOTER = struct.Struct("<BQQQI")
_TAIL = _FOOTER.size + len(MAGIC)
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries' byte length
_SUMMARY_RECORDS = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.CHUNK_INDEX: ChunkIndex,
                    Opcode.STATISTICS: Statistics}
RECOVER_HINT = "`mcap recover BAG.mcap -o fixed.mcap` (the mcap CLI) rewrites a bag with its index"


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: its message type (schema name), message encoding and message count."""

    topic: str
    schema_name: str
    message_encoding: str
    message_count: int


@dataclass(frozen=True)
class MessageLocation:
    """Where one message lies: ``chunk`` (its place in the bag's chunks in file order), ``offset`` in the
    chunk's uncompressed records, its ``channel`` and ``log_time`` (ns)."""

    chunk: int
    offset: int
    channel: int
    log_time: int


class RosBag:
    """A finished ROS 2 bag (``.mcap``) opened for random access; use as a context manager or ``close()``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self._fd = os.open(self.path, os.O_RDONLY)
        except OSError as exc:
            raise InputError(f"cannot open the bag: {exc.strerror}", self.path) from None
        try:
            self._read_summary()
        except BaseException:
            self.close()
            raise
        self._zstd = zstandard.ZstdDecompressor()
        self._inflated: tuple[int, np.ndarray] | None = None

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> "RosBag":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        raise TypeError("a RosBag holds an open file; open the bag again in each process")

    def _read_summary(self) -> None:
        fd, path = self._fd, self.path
        size = os.fstat(fd).st_size
        if size < 2 * len(MAGIC) + _FOOTER.size or pread_exactly(fd, len(MAGIC), 0, path) != MAGIC:
            raise InputError("not an MCAP file (no MCAP magic at the start, or too short); a ROS 2 bag here is "
                             "the .mcap file (rosbag2 with the mcap storage)", path)
        tail = pread_exactly(fd, _TAIL, size - _TAIL, path)
        opcode, length, summary_start, _, crc = _FOOTER.unpack_from(tail)
        if tail[-len(MAGIC):] != MAGIC or opcode != Opcode.FOOTER or length != _FOOTER.size - 9:
            raise InputError(f"the bag is truncated or was not closed (no footer at its end); {RECOVER_HINT}", path)
        footer_start = size - _TAIL
        if summary_start == 0:
            raise InputError(f"the bag has no summary (its index); {RECOVER_HINT}", path)
        if not len(MAGIC) < summary_start <= footer_start:
            raise InputError(f"the footer puts the summary at offset {summary_start}, outside the file", path)
        summary = pread_exactly(fd, footer_start - summary_start, summary_start, path)
        if crc and zlib.crc32(tail[: 1 + 8 + 8 + 8], zlib.crc32(summary)) != crc:
            raise InputError("summary CRC mismatch: the bag's index is corrupt", path)
        found: dict[int, list] = {opcode: [] for opcode in _SUMMARY_RECORDS}
        for opcode, body in iter_records(summary, path, "summary"):
            if opcode in _SUMMARY_RECORDS:
                found[opcode].append(parse_record(_SUMMARY_RECORDS[opcode], bytes(body), path, Opcode(opcode).name.lower()))
        self.schemas: dict[int, Schema] = {schema.id: schema for schema in found[Opcode.SCHEMA]}
        self.channels: dict[int, Channel] = {channel.id: channel for channel in found[Opcode.CHANNEL]}
        self.statistics: Statistics | None = found[Opcode.STATISTICS][0] if found[Opcode.STATISTICS] else None
        self.chunks: list[ChunkIndex] = sorted(found[Opcode.CHUNK_INDEX], key=lambda c: c.chunk_start_offset)
        self._summary_start = summary_start
        self._check_chunks()
        # Messages outside chunks (or chunks without index entries) cannot be found; with no statistics to say
        # whether there are any, channels without a chunk index are taken for such messages.
        if not self.chunks and (self.statistics.message_count if self.statistics else self.channels):
            raise InputError(f"the bag's messages are not in indexed chunks, so it has no message index; {RECOVER_HINT}",
                             path)

    def _check_chunks(self) -> None:
        previous_end = len(MAGIC)
        for k, chunk in enumerate(self.chunks):
            where = f"chunk {k}"
            if chunk.compression not in COMPRESSIONS:
                raise InputError(f"unsupported chunk compression {chunk.compression!r} (rangekit reads "
                                 f"{', '.join(map(repr, COMPRESSIONS))})", self.path, where)
            if chunk.chunk_start_offset < previous_end or chunk.chunk_length > self._summary_start - chunk.chunk_start_offset:
                raise InputError(f"chunk at offset {chunk.chunk_start_offset} (+{chunk.chunk_length} bytes) overlaps "
                                 f"another or lies outside the data section", self.path, where)
            previous_end = chunk.chunk_start_offset + chunk.chunk_length
            for channel, offset in chunk.message_index_offsets.items():
                if channel not in self.channels or not previous_end <= offset < self._summary_start:
                    raise InputError(f"message index of channel {channel} at offset {offset} is outside the data "
                                     "section or names no channel of the summary", self.path, where)

    def schema_name(self, channel: Channel) -> str:
        schema = self.schemas.get(channel.schema_id)
        return schema.name if schema is not None else "(no schema)"

    def topics(self) -> list[TopicInfo]:
        """Every topic, sorted by name, with its message count (from the summary's statistics, else counted)."""
        counts = dict(self.statistics.channel_message_counts) if self.statistics else None
        totals: dict[str, list] = {}
        for channel in self.channels.values():
            count = counts.get(channel.id, 0) if counts is not None else len(self._locations([channel.id]))
            entry = totals.setdefault(channel.topic, [self.schema_name(channel), channel.message_encoding, 0])
            entry[2] += count
        return [TopicInfo(topic, *totals[topic]) for topic in sorted(totals)]

    def topics_text(self) -> str:
        """The bag's topics as ``/topic (type, N messages)``, for error messages."""
        listed = ", ".join(f"{t.topic} ({t.schema_name}, {t.message_count} message{'' if t.message_count == 1 else 's'})"
                           for t in self.topics())
        return listed or "none"

    def topic_channels(self, topic: str, schema_name: str | None = None) -> list[Channel]:
        """The channels of ``topic``; an ``InputError`` listing the bag's topics when there is none, or when
        ``schema_name`` is given and the topic carries another type."""
        channels = [c for c in self.channels.values() if c.topic == topic]
        if not channels:
            raise InputError(f"no topic {topic!r} in the bag; its topics: {self.topics_text()}", self.path)
        if schema_name is not None:
            other = sorted({self.schema_name(c) for c in channels} - {schema_name})
            if other:
                matching = [t.topic for t in self.topics() if t.schema_name == schema_name]
                raise InputError(f"topic {topic!r} carries {', '.join(other)}, not {schema_name}; the bag's "
                                 f"{schema_name} topics: {', '.join(matching) or 'none'}", self.path)
        return sorted(channels, key=lambda c: c.id)

    def locations(self, topic: str, schema_name: str | None = None) -> list[MessageLocation]:
        """Every message of ``topic`` (see :meth:`topic_channels`), in log-time order.

        The message indexes lie outside the summary's CRC: where the
        statistics count the topic's messages, the indexes must list as many.
        """
        channels = self.topic_channels(topic, schema_name)
        found = self._locations([c.id for c in channels])
        counts = self.statistics.channel_message_counts if self.statistics else {}
        if all(c.id in counts for c in channels) and sum(counts[c.id] for c in channels) != len(found):
            raise InputError(f"the message indexes list {len(found)} messages of {topic!r}, the summary's statistics "
                             f"count {sum(counts[c.id] for c in channels)}: the bag's index is corrupt; "
                             f"{RECOVER_HINT}", self.path)
        return found

    def _locations(self, channel_ids: list[int]) -> list[MessageLocation]:
        found: list[MessageLocation] = []
        for k, chunk in enumerate(self.chunks):
            if not chunk.message_index_offsets:
                found.extend(self._scan_chunk(k, channel_ids))
                continue
            for channel in channel_ids:
                if channel in chunk.message_index_offsets:
                    found.extend(self._message_index(k, channel))
        found.sort(key=lambda m: (m.log_time, m.chunk, m.offset))
        return found

    def _message_index(self, k: int, channel: int) -> list[MessageLocation]:
        """The entries of chunk ``k``'s message index record for ``channel``, each checked against the chunk."""
        chunk, where = self.chunks[k], f"chunk {k}"
        offset = chunk.message_index_offsets[channel]
        head = pread_exactly(self._fd, _INDEX_HEAD.size, offset, self.path, where)
        opcode, length, got_channel, entries_length = _INDEX_HEAD.unpack(head)
        if (opcode != Opcode.MESSAGE_INDEX or got_channel != channel or entries_length % 16
                or length != 2 + 4 + entries_length or entries_length > self._summary_start - offset):
            raise InputError(f"no message index record of channel {channel} at offset {offset}", self.path, where)
        entries = np.frombuffer(pread_exactly(self._fd, entries_length, offset + _INDEX_HEAD.size, self.path, where),
                                dtype="<u8").reshape(-1, 2)
        times, offsets = entries[:, 0], entries[:, 1]
        if len(entries) and (offsets.max() >= chunk.uncompressed_size or times.min() < chunk.message_start_time
                             or times.max() > chunk.message_end_time):
            raise InputError(f"message index of channel {channel} points outside its chunk (offsets up to "
                             f"{int(offsets.max())} of {chunk.uncompressed_size} bytes, times "
                             f"{int(times.min())}..{int(times.max())})", self.path, where)
        return [MessageLocation(k, int(o), channel, int(t)) for t, o in zip(times.tolist(), offsets.tolist())]

    def _scan_chunk(self, k: int, channel_ids: list[int]) -> list[MessageLocation]:
        """The messages of ``channel_ids`` in chunk ``k``, found by reading it (a chunk without message indexes)."""
        data = memoryview(self._chunk_data(k, f"chunk {k}", k))
        found, offset = [], 0
        for opcode, body in iter_records(data, self.path, f"chunk {k}"):
            if opcode == Opcode.MESSAGE and len(body) >= _MESSAGE_HEAD.size:
                channel, _, log_time, _ = _MESSAGE_HEAD.unpack_from(body)
                if channel in channel_ids:
                    found.append(MessageLocation(k, offset, channel, log_time))
            offset += 9 + len(body)
        return found

    def _chunk_data(self, k: int, record: str, position: int) -> np.ndarray:
        """Chunk ``k``'s uncompressed records, checked; the last chunk read is kept."""
        if self._inflated is not None and self._inflated[0] == k:
            return self._inflated[1]
        chunk = self.chunks[k]
        raw = pread_exactly(self._fd, chunk.chunk_length, chunk.chunk_start_offset, self.path, record)
        data = inflate_chunk(raw, chunk, self._zstd, self.path, record, position)
        self._inflated = (k, data)
        return data

    def message_data(self, location: MessageLocation, record: str, position: int) -> bytes:
        """The serialised payload of the message at ``location``; ``record`` names it in errors."""
        data = self._chunk_data(location.chunk, record, position)
        start = location.offset
        if start + _RECORD_HEAD.size + _MESSAGE_HEAD.size > len(data):
            raise InputError(f"message index points past the end of its chunk (offset {start})", self.path, record)
        opcode, length = _RECORD_HEAD.unpack_from(data, start)
        body = start + _RECORD_HEAD.size
        if opcode != Opcode.MESSAGE or not _MESSAGE_HEAD.size <= length <= len(data) - body:
            raise InputError(f"no message record where the message index points (offset {start} of chunk "
                             f"{location.chunk})", self.path, record)
        channel, _, log_time, _ = _MESSAGE_HEAD.unpack_from(data, body)
        if (channel, log_time) != (location.channel, location.log_time):
            raise InputError(f"message record on channel {channel} at log time {log_time}, its index says channel "
                             f"{location.channel} at {location.log_time}", self.path, record)
        return data[body + _MESSAGE_HEAD.size : body + length].tobytes()

    def chunk_span(self, location: MessageLocation) -> InputSpan:
        """The bytes of the bag that fix the message at ``location``: its chunk record."""
        chunk = self.chunks[location.chunk]
        return InputSpan(str(self.path), chunk.chunk_start_offset, chunk.chunk_length)


class PointCloudTopic:
    """The ``sensor_msgs/msg/PointCloud2`` messages of one topic of a bag, as point clouds by index.

    ``len(topic)`` messages in log-time order; ``topic[i]`` the decoded
    :class:`CloudMessage` (see :func:`decode_pointcloud2` for
    ``drop_nonfinite``); ``log_time(i)`` (ns) and ``input_span(i)``.
    """

    def __init__(self, path: str | Path, topic: str, drop_nonfinite: bool = False):
        self.bag = RosBag(path)
        try:
            channels = self.bag.topic_channels(topic, POINTCLOUD2)
            self._decoders = {c.id: self._decoder(c) for c in channels}
            self.locations = self.bag.locations(topic, POINTCLOUD2)
        except BaseException:
            self.bag.close()
            raise
        self.path, self.topic, self.drop_nonfinite = self.bag.path, topic, drop_nonfinite

    def _decoder(self, channel: Channel):
        schema = self.bag.schemas.get(channel.schema_id)
        if schema is None or schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
            got = f"{channel.message_encoding} messages, {schema.encoding if schema else 'no'} schema"
            raise InputError(f"topic {channel.topic!r}: rangekit reads ROS 2 messages as cdr with a ros2msg schema, "
                             f"got {got}", self.bag.path)
        try:
            decoder = DecoderFactory().decoder_for("cdr", schema)
        except Exception as exc:  # the vendored rosidl parser raises its own classes (InvalidSpecification, ...)
            raise InputError(f"topic {channel.topic!r}: its {schema.name} schema does not parse: {exc}",
                             self.bag.path) from None
        return decoder

    def close(self) -> None:
        self.bag.close()

    def __enter__(self) -> "PointCloudTopic":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self.locations)

    def record(self, index: int) -> str:
        """How errors name message ``index``: the topic, the index and the log time."""
        return f"{self.topic} message {index}, log time {self.locations[index].log_time} ns"

    def log_time(self, index: int) -> int:
        return self.locations[index].log_time

    def input_span(self, index: int) -> InputSpan:
        return self.bag.chunk_span(self.locations[index])

    def message(self, index: int):
        """Message ``index`` decoded by mcap-ros2-support (the ROS fields as attributes)."""
        location, record = self.locations[index], self.record(index)
        data = self.bag.message_data(location, record, index)
        try:
            return self._decoders[location.channel](data)
        except (McapError, struct.error, ValueError, IndexError, KeyError, UnicodeDecodeError, RuntimeError,
                NotImplementedError) as exc:
            raise InputError(f"the message does not decode as {POINTCLOUD2}: {exc!r}", self.path, record) from None

    def __getitem__(self, index: int) -> CloudMessage:
        if not 0 <= index < len(self):
            raise IndexError(f"message {index} of {len(self)}")
        return decode_pointcloud2(self.message(index), self.path, self.record(index), self.drop_nonfinite)
