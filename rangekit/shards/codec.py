"""One frame <-> one safetensors blob: the payload of every shard message.

A blob holds the sample's tensors by name and, in the safetensors header's
``__metadata__``, the sample's ``meta`` as canonical JSON (sorted keys) under
``"meta"``. Nothing needs pickle; any safetensors reader can open it.

The per-pixel box targets (``target/box``, ``target/box_relative``) are 0 on
every pixel outside a box (~95% of a KITTI image), so a blob stores only
their foreground pixels: ``foreground/target/box`` (F, 7), the values of the
F pixels with ``target/instance >= 0`` in row-major order. Decoding expands
them back to the dense (7, H, W) tensors.
"""
from __future__ import annotations

import json
import struct

import numpy as np

from ..errors import ConfigError, InputError
from ..sample import Sample

STORE_DTYPES = ("float32", "float16")


def _contiguous(array: np.ndarray) -> np.ndarray:
    """C-contiguous ``array`` (a copy only when needed; 0-d stays 0-d)."""
    return array if array.flags.c_contiguous else np.array(array, order="C")


POINT_LIST_PREFIX = "layers/"
"""Tensors under this prefix are per-point lists (the extra layers), never per-pixel images."""
FOREGROUND_PREFIX = "foreground/"
FOREGROUND_TARGETS = ("target/box", "target/box_relative")
"""(C, H, W) targets that are 0 off the boxes' pixels: stored as ``foreground/<name>`` (F, C)."""
INSTANCE = "target/instance"
HALF_PRECISION_LISTS = ("layers/points", *(FOREGROUND_PREFIX + name for name in FOREGROUND_TARGETS))
"""Float lists that ``dtype="float16"`` stores as float16, like the per-pixel floats they stand for."""


def is_per_pixel(name: str, array: np.ndarray, image_shape: tuple[int, int] | None) -> bool:
    """True when tensor ``name``'s last two axes are the (H, W) of the frame's image."""
    return (image_shape is not None and array.ndim >= 2 and tuple(array.shape[-2:]) == tuple(image_shape)
            and not name.startswith(POINT_LIST_PREFIX))


def image_shape_of(sample: Sample) -> tuple[int, int] | None:
    """(H, W) of the sample's image, taken from its ``mask`` tensor (or None without one)."""
    return tuple(sample.tensors["mask"].shape[-2:]) if "mask" in sample.tensors else None


def _foreground(instance: np.ndarray) -> np.ndarray:
    """Row-major flat indices of the pixels that belong to a box."""
    return np.flatnonzero(instance.reshape(-1) >= 0)


def pack_foreground(tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``tensors`` with each :data:`FOREGROUND_TARGETS` tensor as its (F, C) foreground values.

    Needs ``target/instance`` (without it nothing changes). Raises
    ``ValueError`` when a box target is non-zero off the foreground, where
    the stored form could not give it back.
    """
    names = [name for name in FOREGROUND_TARGETS if name in tensors]
    if INSTANCE not in tensors or not names:
        return tensors
    foreground = _foreground(np.asarray(tensors[INSTANCE]))
    out = dict(tensors)
    for name in names:
        dense = np.asarray(out.pop(name))
        flat = dense.reshape(dense.shape[0], -1)
        values = np.ascontiguousarray(flat[:, foreground].T)
        bits = f"u{dense.itemsize}"  # bit patterns: a -0.0 counts as non-zero, and integer counting is fast
        if np.count_nonzero(flat.view(bits)) != np.count_nonzero(values.view(bits)):
            raise ValueError(f"tensor {name!r} is non-zero on pixels without a box ({INSTANCE} < 0); "
                             "it cannot be stored foreground-only")
        out[FOREGROUND_PREFIX + name] = values
    return out


def unpack_foreground(tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The inverse of :func:`pack_foreground`: dense (C, H, W) targets, 0 off the foreground."""
    packed = [name for name in tensors if name.startswith(FOREGROUND_PREFIX)]
    if not packed:
        return tensors
    instance = tensors[INSTANCE]
    foreground = _foreground(instance)
    out = {}
    for name, values in tensors.items():
        if name in packed:
            dense = np.zeros((values.shape[1], instance.size), dtype=values.dtype)
            dense[:, foreground] = values.T
            out[name.removeprefix(FOREGROUND_PREFIX)] = dense.reshape(values.shape[1], *instance.shape)
        else:
            out[name] = values
    return out


def cast_for_storage(sample: Sample, dtype: str) -> dict[str, np.ndarray]:
    """The tensors to store, C-contiguous and box targets foreground-only; ``dtype="float16"`` casts floats.

    Per-pixel float32 tensors (last two axes = the image's H, W: the channels,
    float targets), the extra layers' channel values (``layers/points``) and
    the foreground box targets become float16. Integer and bool tensors and
    the box list keep their dtype.
    """
    if dtype not in STORE_DTYPES:
        raise ConfigError(f"dtype must be one of {STORE_DTYPES}, got {dtype!r}")
    shape = image_shape_of(sample)
    out = {}
    for name, array in pack_foreground(sample.tensors).items():
        array = np.asarray(array)
        if dtype == "float16" and array.dtype == np.float32 and (is_per_pixel(name, array, shape) or name in HALF_PRECISION_LISTS):
            array = array.astype(np.float16)
        out[name] = _contiguous(array)
    return out


_CODES = {"bool": "BOOL", "uint8": "U8", "int8": "I8", "int16": "I16", "uint16": "U16", "float16": "F16",
          "int32": "I32", "uint32": "U32", "float32": "F32", "float64": "F64", "int64": "I64", "uint64": "U64"}
_ORDER = ("U64", "I64", "F64", "F32", "U32", "I32", "F16", "U16", "I16", "I8", "U8", "BOOL")
"""The safetensors writer's data order: dtypes in this order, names ascending within one."""


def encode_pieces(tensors: dict[str, np.ndarray], meta: dict) -> list[memoryview]:
    """A safetensors blob of ``tensors`` (``meta`` as canonical JSON) as pieces to write one after another.

    The first piece is the length-prefixed JSON header, the others are the
    arrays' own memory (no copy). Joined, the pieces are byte for byte what
    ``safetensors.numpy.save(tensors, metadata={"meta": ...})`` returns.
    """
    rank = {code: i for i, code in enumerate(_ORDER)}
    arrays = {}
    for name, array in tensors.items():
        array = _contiguous(array)
        if array.dtype.byteorder == ">":
            array = array.astype(array.dtype.newbyteorder("<"))
        if array.dtype.name not in _CODES:
            raise ValueError(f"tensor {name!r}: dtype {array.dtype} cannot be stored in safetensors")
        arrays[name] = array
    names = sorted(arrays, key=lambda n: (rank[_CODES[arrays[n].dtype.name]], n))
    text = json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False)
    header: dict = {"__metadata__": {"meta": text}}
    offset = 0
    for name in names:
        array = arrays[name]
        header[name] = {"dtype": _CODES[array.dtype.name], "shape": list(array.shape),
                        "data_offsets": [offset, offset + array.nbytes]}
        offset += array.nbytes
    raw = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    raw += b" " * (-(8 + len(raw)) % 8)
    pieces = [memoryview(struct.pack("<Q", len(raw)) + raw)]
    pieces += [memoryview(arrays[n].reshape(-1).view(np.uint8)) for n in names if arrays[n].nbytes]
    return pieces


def encode_tensors(tensors: dict[str, np.ndarray], meta: dict) -> bytes:
    """Safetensors bytes of ``tensors`` with ``meta`` as canonical JSON (same input, same bytes)."""
    return b"".join(encode_pieces(tensors, meta))


def encode_sample(sample: Sample, dtype: str = "float32") -> bytes:
    """Serialise a sample, per-pixel floats stored as ``dtype``."""
    return encode_tensors(cast_for_storage(sample, dtype), sample.meta)


def blob_header(blob: bytes | memoryview) -> dict:
    """The JSON header of a safetensors blob (tensor dtypes, shapes, offsets, ``__metadata__``)."""
    (length,) = struct.unpack_from("<Q", blob, 0)
    return json.loads(bytes(blob[8 : 8 + length]))


_DTYPES = {"BOOL": "|b1", "U8": "|u1", "I8": "|i1", "U16": "<u2", "I16": "<i2", "F16": "<f2",
           "U32": "<u4", "I32": "<i4", "F32": "<f4", "U64": "<u8", "I64": "<i8", "F64": "<f8"}
"""safetensors dtype codes -> numpy dtypes (safetensors stores little-endian)."""


def decode_sample(blob: bytes | memoryview, where: str = "<blob>") -> Sample:
    """Parse a blob written by :func:`encode_sample` back into a :class:`Sample`.

    The arrays are views of ``blob`` (writable when ``blob`` is), not copies,
    except the box targets, expanded from their foreground values.
    """
    try:
        header = blob_header(blob)
        (length,) = struct.unpack_from("<Q", blob, 0)
        start = 8 + length
        tensors = {}
        for name, entry in header.items():
            if name == "__metadata__":
                continue
            dtype = np.dtype(_DTYPES[entry["dtype"]])
            begin, end = entry["data_offsets"]
            count = (end - begin) // dtype.itemsize
            if start + end > len(blob) or count != int(np.prod(entry["shape"], dtype=np.int64)):
                raise ValueError(f"tensor {name!r} does not fit the blob")
            tensors[name] = np.frombuffer(blob, dtype=dtype, count=count, offset=start + begin).reshape(entry["shape"])
    except (ValueError, KeyError, TypeError, struct.error, json.JSONDecodeError) as exc:
        raise InputError(f"not a safetensors frame blob: {exc}", where) from None
    meta = json.loads(header.get("__metadata__", {}).get("meta", "{}"))
    return Sample(unpack_foreground(tensors), meta)
