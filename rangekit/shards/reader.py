"""Random access to the frames of one shard through its MCAP chunk index.

A shard keeps one frame per chunk (zstd, lz4 or uncompressed), so frame ``k``
is one ``pread`` of its chunk (offset from the summary's chunk index) and one
decompression into a fresh buffer whose slices become the frame's arrays (no
further copy). Reads use ``os.pread`` on a per-process descriptor, so a
reader is safe to share with forked DataLoader workers and to pickle. What
is checked on opening and on each read: ``docs/format.md``.
"""
from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import zstandard

from ..errors import InputError
from ..sample import Sample
from .codec import decode_sample, frame_bytes_bound
from .manifest import check_tensor_spec
from .mcapread import ALIGN, inflate_chunk, message_payload, pread_exactly, read_layout
from .writer import SHARD_METADATA, TOPIC


def _aligned_copy(data: memoryview) -> np.ndarray:
    """A copy of ``data`` in a fresh 64-byte aligned buffer."""
    buffer = np.empty(len(data) + ALIGN, dtype=np.uint8)
    start = -buffer.ctypes.data % ALIGN
    out = buffer[start : start + len(data)]
    out[:] = np.frombuffer(data, np.uint8)
    return out


def _open_regular(path: Path) -> int:
    """A read-only descriptor of ``path``, which must be a regular file (never blocks on a FIFO)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise InputError("shard file not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot open shard file: {exc.strerror}", path) from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise InputError("not a regular file", path)
    return fd


def _json_field(metadata: dict[str, str], key: str, path) -> object:
    try:
        return json.loads(metadata[key])
    except KeyError:
        raise InputError(f"shard metadata {SHARD_METADATA!r} has no {key!r}", path) from None
    except (ValueError, RecursionError) as exc:
        raise InputError(f"shard metadata {key!r} is not JSON: {exc}", path) from None


class ShardReader:
    """The frames of one shard file, in the order they were written.

    Opening checks the file's MCAP structure and summary CRC and reads its
    frame ids, frame indices and tensor table (:mod:`.mcapread`); each read
    checks its chunk (record fields, size bound, zstd checksum or CRC) and
    its safetensors header against the tensor table (:func:`.codec.decode_sample`).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        fd = _open_regular(self.path)
        try:
            layout = read_layout(fd, self.path, TOPIC, SHARD_METADATA)
        finally:
            os.close(fd)
        self.file_size = layout.file_size
        self.channel_id = layout.channel.id
        self.channel_metadata: dict[str, str] = dict(layout.channel.metadata)
        if SHARD_METADATA not in layout.metadata:
            raise InputError(f"shard has no {SHARD_METADATA!r} metadata (frame ids, tensor table)", self.path)
        shard_meta = layout.metadata[SHARD_METADATA]
        self.tensors: dict[str, dict] = check_tensor_spec(_json_field(shard_meta, "tensors", self.path), self.path)
        self._index = layout.chunks
        self._chunks = [(c.chunk_start_offset, c.chunk_length) for c in self._index]
        self.frame_indices: list[int] = [c.message_start_time for c in self._index]
        self.frame_ids: list[str] = _json_field(shard_meta, "frame_ids", self.path)
        if not isinstance(self.frame_ids, list) or not all(isinstance(i, str) for i in self.frame_ids):
            raise InputError("shard metadata 'frame_ids' must be a list of strings", self.path)
        if len(self.frame_ids) != len(self._chunks):
            raise InputError(f"{len(self._chunks)} chunks but {len(self.frame_ids)} frame ids", self.path)
        if _json_field(shard_meta, "frame_indices", self.path) != self.frame_indices:
            raise InputError(f"shard metadata 'frame_indices' disagree with the chunk index {self.frame_indices[:5]}...",
                             self.path)
        self._max_chunk = frame_bytes_bound(self.tensors)
        for k, chunk in enumerate(self._index):
            if chunk.uncompressed_size > self._max_chunk:
                raise InputError(f"chunk of frame {k} claims {chunk.uncompressed_size} bytes uncompressed, more than "
                                 f"a frame of this tensor table can take ({self._max_chunk})", self.path, self.frame_ids[k])
        self._fd: int | None = None
        self._pid = -1
        self._zstd = zstandard.ZstdDecompressor()

    def __len__(self) -> int:
        return len(self._chunks)

    def _descriptor(self) -> int:
        if self._pid != os.getpid():
            self._fd = _open_regular(self.path)
            self._pid = os.getpid()
        return self._fd

    def _frame(self, k: int) -> int:
        """``k`` as a frame position, which must be in range (no negative positions)."""
        if not 0 <= k < len(self._chunks):
            raise IndexError(f"frame {k} out of range for shard {self.path} with {len(self._chunks)} frames")
        return k

    def read_blob(self, k: int) -> memoryview:
        """The raw safetensors payload of frame ``k`` of this shard (a view of a fresh, writable buffer)."""
        chunk = self._index[self._frame(k)]
        frame = self.frame_ids[k]
        record = pread_exactly(self._descriptor(), chunk.chunk_length, chunk.chunk_start_offset, self.path, frame)
        data = inflate_chunk(record, chunk, self._zstd, self.path, frame, k)
        payload = message_payload(data, self.channel_id, chunk.message_start_time, self.path, frame)
        if np.frombuffer(payload, np.uint8).ctypes.data % ALIGN:
            payload = memoryview(_aligned_copy(payload))
        return payload

    def __getitem__(self, k: int) -> Sample:
        frame = self.frame_ids[self._frame(k)]
        where = f"{self.path} [{frame}]"
        sample = decode_sample(self.read_blob(k), where, self.tensors)
        if str(sample.meta.get("frame_id", self.frame_indices[k])) != frame:
            raise InputError(f"frame's meta names frame {sample.meta.get('frame_id')!r}, the shard lists {frame!r}",
                             self.path, frame)
        return sample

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
