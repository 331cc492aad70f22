"""Random access to the frames of one shard through its MCAP chunk index.

A shard keeps one frame per zstd chunk, so frame ``k`` is one ``pread`` of
its chunk (offset from the summary's chunk index) and one decompression into
a fresh buffer whose slices become the frame's arrays (no further copy). Reads use ``os.pread`` on a per-process descriptor, so a
reader is safe to share with forked DataLoader workers and to pickle.
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader

from ..errors import InputError
from ..sample import Sample
from .codec import decode_sample
from .writer import SHARD_METADATA, TOPIC

_MESSAGE_OPCODE = 0x05
_CHUNK_FIXED = 8 + 8 + 8 + 4  # start, end, uncompressed size, crc
_PAYLOAD_IN_CHUNK = 1 + 8 + 2 + 4 + 8 + 8  # message opcode, length, channel, sequence, log and publish time
_ALIGN = 64


def _aligned_copy(data: memoryview) -> np.ndarray:
    """A copy of ``data`` in a fresh 64-byte aligned buffer."""
    buffer = np.empty(len(data) + _ALIGN, dtype=np.uint8)
    start = -buffer.ctypes.data % _ALIGN
    out = buffer[start : start + len(data)]
    out[:] = np.frombuffer(data, np.uint8)
    return out


class ShardReader:
    """The frames of one shard file, in the order they were written."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("shard file not found", self.path)
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        except (McapError, OSError, ValueError, EOFError) as exc:
            raise InputError(f"not a readable MCAP shard: {exc}", self.path) from None
        if summary is None:
            raise InputError("MCAP file has no summary (not finished, or not a rangekit shard)", self.path)
        channels = [c for c in summary.channels.values() if c.topic == TOPIC]
        if len(channels) != 1:
            raise InputError(f"expected one {TOPIC} channel, found {len(channels)}", self.path)
        self.channel_metadata: dict[str, str] = dict(channels[0].metadata)
        self.tensors: dict[str, dict] = json.loads(self.channel_metadata.get("tensors", "{}"))
        shard_meta = metadata.get(SHARD_METADATA, {})
        self.tensors = json.loads(shard_meta.get("tensors", "{}")) or self.tensors
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self._chunks = [(c.chunk_start_offset, c.chunk_length) for c in chunks]
        self.frame_indices: list[int] = [c.message_start_time for c in chunks]
        self.frame_ids: list[str] = json.loads(shard_meta.get("frame_ids", "null")) or [str(i) for i in self.frame_indices]
        if len(self.frame_ids) != len(self._chunks):
            raise InputError(f"{len(self._chunks)} chunks but {len(self.frame_ids)} frame ids", self.path)
        self._fd: int | None = None
        self._pid = -1
        self._zstd = zstandard.ZstdDecompressor()

    def __len__(self) -> int:
        return len(self._chunks)

    def _descriptor(self) -> int:
        if self._pid != os.getpid():
            self._fd = os.open(self.path, os.O_RDONLY)
            self._pid = os.getpid()
        return self._fd

    def read_blob(self, k: int) -> memoryview:
        """The raw safetensors payload of frame ``k`` of this shard (a view of a fresh, writable buffer)."""
        if not 0 <= k < len(self._chunks):
            raise IndexError(f"frame {k} out of range for shard {self.path} with {len(self._chunks)} frames")
        offset, length = self._chunks[k]
        record = os.pread(self._descriptor(), length, offset)
        if len(record) != length:
            raise InputError(f"truncated chunk for frame {k}", self.path, self.frame_ids[k])
        pos = 1 + 8  # opcode, record length
        (uncompressed_size,) = struct.unpack_from("<Q", record, pos + 16)
        pos += _CHUNK_FIXED
        (name_len,) = struct.unpack_from("<I", record, pos)
        compression = record[pos + 4 : pos + 4 + name_len].decode()
        pos += 4 + name_len
        (data_len,) = struct.unpack_from("<Q", record, pos)
        pos += 8
        compressed = memoryview(record)[pos : pos + data_len]
        if compression == "zstd":
            # Decompress straight into one numpy buffer placed so that the payload of a chunk that
            # holds just the message starts 64-byte aligned: the arrays become aligned views of it.
            buffer = np.empty(uncompressed_size + _ALIGN, dtype=np.uint8)
            start = -(buffer.ctypes.data + _PAYLOAD_IN_CHUNK) % _ALIGN
            data = buffer[start : start + uncompressed_size]
            try:
                with self._zstd.stream_reader(compressed) as stream:
                    got = stream.readinto(data)
            except zstandard.ZstdError as exc:
                raise InputError(f"corrupt chunk of frame {k}: {exc}", self.path, self.frame_ids[k]) from None
            if got != uncompressed_size:
                raise InputError(f"chunk of frame {k} inflates to {got} bytes, expected {uncompressed_size}",
                                 self.path, self.frame_ids[k])
            data = memoryview(data)
        elif not compression:
            data = memoryview(bytearray(compressed))
        else:
            raise InputError(f"unsupported chunk compression {compression!r}", self.path, self.frame_ids[k])
        pos = 0
        while pos < len(data):
            opcode = data[pos]
            (rec_len,) = struct.unpack_from("<Q", data, pos + 1)
            body = pos + 9
            if opcode == _MESSAGE_OPCODE:
                # channel id u16, sequence u32, log time u64, publish time u64, then the payload
                payload = data[body + 22 : body + rec_len]
                if np.frombuffer(payload, np.uint8).ctypes.data % _ALIGN:
                    payload = memoryview(_aligned_copy(payload))
                return payload
            pos = body + rec_len
        raise InputError(f"chunk of frame {k} holds no message", self.path, self.frame_ids[k])

    def __getitem__(self, k: int) -> Sample:
        return decode_sample(self.read_blob(k), f"{self.path} [{self.frame_ids[k]}]")

    def __iter__(self):
        for k in range(len(self)):
            yield self[k]

    def close(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)
        self._fd, self._pid = None, -1

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.update(_fd=None, _pid=-1, _zstd=None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._zstd = zstandard.ZstdDecompressor()

    def __repr__(self) -> str:
        return f"ShardReader({str(self.path)!r}, {len(self)} frames)"
