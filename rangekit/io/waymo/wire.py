"""Protocol-buffer wire format, decoded by hand: just what WOD's protos need.

A message is a run of (tag, value) pairs; the tag is a varint holding
``field_number << 3 | wire_type``. Wire types used here: 0 varint, 1 fixed64,
2 length-delimited (bytes, strings, sub-messages, packed arrays), 5 fixed32.
Packed float/double arrays become numpy arrays with one ``np.frombuffer``,
never per-element Python work.
"""
from __future__ import annotations

import struct
from collections.abc import Iterator

import numpy as np

VARINT, FIXED64, LENGTH, FIXED32 = 0, 1, 2, 5

_DOUBLE = struct.Struct("<d")


class WireError(ValueError):
    """The bytes are not a well-formed protocol-buffer message."""


def read_varint(buf: memoryview, pos: int) -> tuple[int, int]:
    """Decode the varint at ``buf[pos]``; return (value, position after it)."""
    result = 0
    shift = 0
    end = len(buf)
    while True:
        if pos >= end:
            raise WireError("varint runs past the end of the message")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise WireError("varint longer than 10 bytes")


def iter_fields(buf: memoryview) -> Iterator[tuple[int, int, int | memoryview]]:
    """Yield (field number, wire type, value) for each field of a message.

    Varints come out as ``int``; fixed32 / fixed64 / length-delimited values as
    ``memoryview`` slices of ``buf`` (no copy).
    """
    pos = 0
    end = len(buf)
    while pos < end:
        tag = buf[pos]
        if tag < 0x80:
            pos += 1
        else:
            tag, pos = read_varint(buf, pos)
        field, wire_type = tag >> 3, tag & 7
        if field == 0:
            raise WireError("field number 0")
        if wire_type == VARINT:
            value, pos = read_varint(buf, pos)
            yield field, wire_type, value
            continue
        if wire_type == LENGTH:
            size, pos = read_varint(buf, pos)
        elif wire_type == FIXED64:
            size = 8
        elif wire_type == FIXED32:
            size = 4
        else:
            raise WireError(f"unsupported wire type {wire_type} (field {field})")
        if pos + size > end:
            raise WireError(f"field {field} runs past the end of the message ({size} bytes at {pos} of {end})")
        yield field, wire_type, buf[pos : pos + size]
        pos += size


def group_fields(buf: memoryview) -> dict[int, list[tuple[int, int | memoryview]]]:
    """All fields of a message grouped by field number: {field: [(wire type, value), ...]}."""
    out: dict[int, list[tuple[int, int | memoryview]]] = {}
    for field, wire_type, value in iter_fields(buf):
        out.setdefault(field, []).append((wire_type, value))
    return out


def _expect(wire_type: int, allowed: tuple[int, ...], field: int, what: str) -> None:
    if wire_type not in allowed:
        raise WireError(f"field {field} ({what}) has wire type {wire_type}, expected {' or '.join(map(str, allowed))}")


def as_double(wire_type: int, value, field: int) -> float:
    _expect(wire_type, (FIXED64,), field, "double")
    return _DOUBLE.unpack(value)[0]


def as_int(wire_type: int, value, field: int) -> int:
    """An int32 / int64 / enum varint (negative numbers are 10-byte two's complement)."""
    _expect(wire_type, (VARINT,), field, "integer")
    return value - (1 << 64) if value >= 1 << 63 else value


def as_bytes(wire_type: int, value, field: int) -> memoryview:
    _expect(wire_type, (LENGTH,), field, "bytes / message")
    return value


def as_str(wire_type: int, value, field: int) -> str:
    try:
        return bytes(as_bytes(wire_type, value, field)).decode("utf-8")
    except UnicodeDecodeError:
        raise WireError(f"field {field} is not valid UTF-8") from None


def repeated_doubles(entries: list[tuple[int, int | memoryview]], field: int) -> np.ndarray:
    """A ``repeated double`` field, packed or not, as float64 array."""
    return _repeated_fixed(entries, field, "<f8", FIXED64)


def repeated_floats(entries: list[tuple[int, int | memoryview]], field: int) -> np.ndarray:
    """A ``repeated float`` field, packed or not, as float32 array."""
    return _repeated_fixed(entries, field, "<f4", FIXED32)


def _repeated_fixed(entries, field: int, dtype: str, scalar_type: int) -> np.ndarray:
    itemsize = np.dtype(dtype).itemsize
    if len(entries) == 1 and entries[0][0] == LENGTH:
        blob = entries[0][1]
        if len(blob) % itemsize:
            raise WireError(f"packed field {field} has {len(blob)} bytes, not a multiple of {itemsize}")
        return np.frombuffer(blob, dtype=dtype)
    parts = []
    for wire_type, value in entries:
        _expect(wire_type, (LENGTH, scalar_type), field, f"repeated {dtype}")
        if len(value) % itemsize:
            raise WireError(f"packed field {field} has {len(value)} bytes, not a multiple of {itemsize}")
        parts.append(bytes(value))
    return np.frombuffer(b"".join(parts), dtype=dtype)


def repeated_ints(entries: list[tuple[int, int | memoryview]], field: int) -> list[int]:
    """A ``repeated int32`` field, packed or not, as a list of ints."""
    out: list[int] = []
    for wire_type, value in entries:
        if wire_type == VARINT:
            out.append(as_int(wire_type, value, field))
        elif wire_type == LENGTH:
            pos = 0
            while pos < len(value):
                v, pos = read_varint(value, pos)
                out.append(v - (1 << 64) if v >= 1 << 63 else v)
        else:
            raise WireError(f"field {field} (repeated int) has wire type {wire_type}")
    return out
