"""One frame <-> one safetensors blob: the payload of every shard message.

A blob holds the sample's tensors by name and, in the safetensors header's
``__metadata__``, the sample's ``meta`` as canonical JSON (sorted keys) under
``"meta"``. Nothing needs pickle; any safetensors reader can open it.
"""
from __future__ import annotations

import json
import struct

import numpy as np
from safetensors.numpy import save

from ..errors import InputError
from ..sample import Sample

STORE_DTYPES = ("float32", "float16")


def is_per_pixel(array: np.ndarray, image_shape: tuple[int, int] | None) -> bool:
    """True when ``array``'s last two axes are the (H, W) of the frame's image."""
    return image_shape is not None and array.ndim >= 2 and tuple(array.shape[-2:]) == tuple(image_shape)


def image_shape_of(sample: Sample) -> tuple[int, int] | None:
    """(H, W) of the sample's image, taken from its ``mask`` tensor (or None without one)."""
    for name in ("mask", "layers/mask"):
        if name in sample.tensors:
            return tuple(sample.tensors[name].shape[-2:])
    return None


def cast_for_storage(sample: Sample, dtype: str) -> dict[str, np.ndarray]:
    """The tensors to store, C-contiguous; ``dtype="float16"`` casts per-pixel float32 tensors.

    Per-pixel float32 tensors (last two axes = the image's H, W: the channels,
    extra-layer channels, float targets) become float16. Integer and bool
    tensors and every non-image tensor (the box list) keep their dtype.
    """
    if dtype not in STORE_DTYPES:
        raise ValueError(f"dtype must be one of {STORE_DTYPES}, got {dtype!r}")
    shape = image_shape_of(sample)
    out = {}
    for name, array in sample.tensors.items():
        array = np.asarray(array)
        if dtype == "float16" and array.dtype == np.float32 and is_per_pixel(array, shape):
            array = array.astype(np.float16)
        out[name] = np.ascontiguousarray(array)
    return out


def encode_tensors(tensors: dict[str, np.ndarray], meta: dict) -> bytes:
    """Safetensors bytes of ``tensors`` with ``meta`` as canonical JSON (same input, same bytes)."""
    text = json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return save(tensors, metadata={"meta": text})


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

    The arrays are views of ``blob`` (writable when ``blob`` is), not copies.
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
    return Sample(tensors, meta)
