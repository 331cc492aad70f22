"""TFRecord files: length-prefixed records with masked CRC-32C checks.

Each record is ``uint64 length | uint32 masked_crc(length) | data |
uint32 masked_crc(data)``, little-endian, where ``masked_crc(x) =
rotate_right(crc32c(x), 15) + 0xa282ead8``. Records are read with positional
reads (``os.pread``), so a file is never loaded whole, one reader can serve
several threads, and a reader survives ``fork`` (data-loader workers).
"""
from __future__ import annotations

import os
import struct
import threading
from collections.abc import Iterator
from pathlib import Path

import crc32c

from ...errors import InputError

_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_MASK_DELTA = 0xA282EAD8


def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's masked CRC-32C of ``data``."""
    crc = crc32c.crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


class TFRecordFile:
    """Random and streaming access to the records of one TFRecord file.

    ``offsets()`` scans only the 12-byte record headers (checking each length
    CRC) and caches (offset, length) of every record; ``read(i)`` then reads
    one record and checks its payload CRC. A file whose framing breaks
    (truncated record, length CRC mismatch) cannot be read past that point:
    with ``stop_at_bad_framing=True`` the scan keeps the records before it and
    reports the break in ``framing_error``, otherwise it raises ``InputError``.
    """

    def __init__(self, path: str | Path, stop_at_bad_framing: bool = False):
        self._fd: int | None = None
        self._pid: int | None = None
        self._buffers = threading.local()
        self.path = Path(path)
        if not self.path.is_file():
            if not self.path.exists():
                reason = "file not found"
            elif self.path.is_dir():
                reason = "is a folder; expected a .tfrecord segment file (WaymoDataset reads a folder of them)"
            else:
                reason = "not a regular file; expected a .tfrecord segment file"
            raise InputError(reason, self.path)
        self.stop_at_bad_framing = stop_at_bad_framing
        self.framing_error: InputError | None = None
        self._offsets: list[tuple[int, int]] | None = None

    # -- low level -----------------------------------------------------------------
    def _descriptor(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            self._fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_BINARY", 0))
            self._pid = os.getpid()
        return self._fd

    def close(self) -> None:
        self._release(os.getpid, os.close)

    def _release(self, getpid, close) -> None:
        if self._fd is not None and self._pid == getpid():
            close(self._fd)
        self._fd = None

    def __del__(self, _getpid=os.getpid, _close=os.close) -> None:
        # At interpreter exit module globals (``os`` here or its attributes) may already be None:
        # use the functions bound when the class was defined.
        try:
            self._release(_getpid, _close)
        except OSError:
            pass

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_fd"] = None
        state["_pid"] = None
        del state["_buffers"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._buffers = threading.local()

    def _pread(self, size: int, offset: int, reuse: bool = False) -> bytes | memoryview:
        """``size`` bytes from ``offset``; with ``reuse``, into this thread's buffer (valid until its next reuse)."""
        if not reuse:
            return os.pread(self._descriptor(), size, offset)
        buffer = getattr(self._buffers, "data", None)
        if buffer is None or len(buffer) < size:
            buffer = self._buffers.data = bytearray(size)  # views of an old one keep it alive
        view = memoryview(buffer)[:size]
        return view[: os.preadv(self._descriptor(), [view], offset)]

    def _header(self, index: int, offset: int, file_size: int) -> int:
        """Length of the record whose header starts at ``offset``; raises on broken framing."""
        header = self._pread(_HEADER.size, offset)
        if len(header) < _HEADER.size:
            raise InputError(
                f"truncated record: {len(header)} of 12 header bytes at byte {offset}", self.path, f"record {index}"
            )
        length, length_crc = _HEADER.unpack(header)
        if masked_crc32c(header[:8]) != length_crc:
            raise InputError(
                f"CRC mismatch in the record length at byte {offset} (not a TFRecord file, or corrupt)",
                self.path,
                f"record {index}",
            )
        end = offset + _HEADER.size + length + _FOOTER.size
        if end > file_size:
            raise InputError(
                f"truncated record: needs {length + 16} bytes from byte {offset}, the file ends after "
                f"{file_size - offset}",
                self.path,
                f"record {index}",
            )
        return length

    # -- index -------------------------------------------------------------------
    def offsets(self) -> list[tuple[int, int]]:
        """(payload offset, payload length) of every record, from one pass over the headers."""
        if self._offsets is None:
            file_size = os.fstat(self._descriptor()).st_size
            offsets: list[tuple[int, int]] = []
            offset = 0
            while offset < file_size:
                try:
                    length = self._header(len(offsets), offset, file_size)
                except InputError as exc:
                    if not self.stop_at_bad_framing:
                        raise
                    self.framing_error = exc
                    break
                offsets.append((offset + _HEADER.size, length))
                offset += _HEADER.size + length + _FOOTER.size
            self._offsets = offsets
        return self._offsets

    def __len__(self) -> int:
        return len(self.offsets())

    def read(self, index: int, reuse: bool = False) -> memoryview:
        """Payload of record ``index`` after checking its CRC.

        ``reuse`` reads into a buffer of the calling thread that the next
        ``reuse`` read overwrites (no fresh memory per record): only for a
        payload that is done with before then.
        """
        offsets = self.offsets()
        if not -len(offsets) <= index < len(offsets):
            raise IndexError(f"record {index} out of range ({len(offsets)} records in {self.path})")
        offset, length = offsets[index]
        blob = self._pread(length + _FOOTER.size, offset, reuse=reuse)
        if len(blob) != length + _FOOTER.size:
            raise InputError("truncated record: the file changed while reading it", self.path, f"record {index}")
        return self._check_payload(index % len(offsets), blob, length)

    def _check_payload(self, index: int, blob: bytes | memoryview, length: int) -> memoryview:
        data = memoryview(blob)[:length]
        (expected,) = _FOOTER.unpack_from(blob, length)
        if masked_crc32c(data) != expected:
            raise InputError(f"CRC mismatch in the record data ({length} bytes)", self.path, f"record {index}")
        return data

    def __iter__(self) -> Iterator[memoryview | InputError]:
        return self.stream()

    def stream(self, reuse: bool = False) -> Iterator[memoryview | InputError]:
        """Stream every record in file order (one read per record); also ``iter(file)``.

        A record whose payload CRC fails comes out as its ``InputError`` (so a
        caller can skip it); broken framing ends the stream as ``offsets()``
        does. ``reuse`` as for ``read``: each payload is valid only until the
        next one is read.
        """
        for index, (offset, length) in enumerate(self.offsets()):
            blob = self._pread(length + _FOOTER.size, offset, reuse=reuse)
            try:
                yield self._check_payload(index, blob, length)
            except InputError as exc:
                yield exc
