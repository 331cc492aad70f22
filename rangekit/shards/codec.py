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
import math
import struct

import numpy as np

from .. import tensors
from ..tensors import image_tags, tagged, untagged
from ..errors import ConfigError, InputError
from ..sample import Sample

STORE_DTYPES = ("float32", "float16")


def _contiguous(array: np.ndarray) -> np.ndarray:
    """C-contiguous ``array`` (a copy only when needed; 0-d stays 0-d)."""
    return array if array.flags.c_contiguous else np.array(array, order="C")


POINT_LIST_PREFIX = "layers/"
"""Tensors under this prefix are per-point lists (the extra layers), never per-pixel images."""
FOREGROUND_PREFIX = "foreground/"
FOREGROUND_TARGETS = tensors.names_where(storage="foreground")
"""(C, H, W) targets that are 0 off the boxes' pixels: stored as ``foreground/<name>`` (F, C)."""
INSTANCE = tensors.TARGET_INSTANCE
HALF_PRECISION_LISTS = (*tensors.names_where(kind="points", float16=True),
                        *(FOREGROUND_PREFIX + name for name in tensors.names_where(storage="foreground", float16=True)))
"""Float lists that ``dtype="float16"`` stores as float16, like the per-pixel floats they stand for."""


def is_per_pixel(name: str, array: np.ndarray, image_shapes) -> bool:
    """True when tensor ``name``'s last two axes are the (H, W) of one of the frame's images (``image_shapes``)."""
    return (array.ndim >= 2 and tuple(array.shape[-2:]) in image_shapes and not name.startswith(POINT_LIST_PREFIX))


def image_shape_of(sample: Sample) -> set[tuple[int, int]]:
    """The (H, W) of each of the sample's images (``mask`` and every ``mask/<lidar>``; none without a mask)."""
    return {tuple(sample.tensors[tagged("mask", tag)].shape[-2:]) for tag in image_tags(sample.tensors)}


def _foreground(instance: np.ndarray) -> np.ndarray:
    """Row-major flat indices of the pixels that belong to a box."""
    return np.flatnonzero(instance.reshape(-1) >= 0)


def pack_foreground(tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``tensors`` with each :data:`FOREGROUND_TARGETS` tensor as its (F, C) foreground values.

    Needs ``target/instance`` (without it nothing changes). Raises
    ``ValueError`` when a box target is non-zero off the foreground, where
    the stored form could not give it back.
    """
    out = dict(tensors)
    for tag in _tags(tensors):
        _pack_image(out, tensors.get(tagged(INSTANCE, tag)),
                    [name for name in (tagged(n, tag) for n in FOREGROUND_TARGETS) if name in out])
    return out


def _tags(named) -> list[str | None]:
    """The images of a frame (:func:`rangekit.tensors.image_tags`); the main one also without a mask."""
    return image_tags(named) or [None]


def _pack_image(out: dict[str, np.ndarray], instance: np.ndarray | None, names: list[str]) -> None:
    """One image's box targets ``names`` in ``out`` replaced by their foreground values (see :func:`pack_foreground`)."""
    if instance is None or not names:
        return
    foreground = _foreground(np.asarray(instance))
    for name in names:
        dense = np.asarray(out.pop(name))
        flat = dense.reshape(dense.shape[0], -1)
        values = np.ascontiguousarray(flat[:, foreground].T)
        bits = f"u{dense.itemsize}"  # bit patterns: a -0.0 counts as non-zero, and integer counting is fast
        if np.count_nonzero(flat.view(bits)) != np.count_nonzero(values.view(bits)):
            raise ConfigError(f"tensor {name!r} is non-zero on pixels without a box ({INSTANCE} < 0); "
                             "it cannot be stored foreground-only")
        out[FOREGROUND_PREFIX + name] = values


def unpack_foreground(tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The inverse of :func:`pack_foreground`: dense (C, H, W) targets, 0 off the foreground."""
    packed = [name for name in tensors if name.startswith(FOREGROUND_PREFIX)]
    if not packed:
        return tensors
    tags = _tags(tensors)
    foregrounds: dict[str | None, np.ndarray] = {}
    out = {}
    for name, values in tensors.items():
        if name in packed:
            target = name.removeprefix(FOREGROUND_PREFIX)
            tag = untagged(target, tags)[1]
            instance = tensors[tagged(INSTANCE, tag)]
            if tag not in foregrounds:
                foregrounds[tag] = _foreground(instance)
            foreground = foregrounds[tag]
            dense = np.zeros((values.shape[1], instance.size), dtype=values.dtype)
            dense[:, foreground] = values.T
            out[target] = dense.reshape(values.shape[1], *instance.shape)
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
    tags = _tags(sample.tensors)
    out = {}
    for name, array in pack_foreground(sample.tensors).items():
        array = np.asarray(array)
        if dtype == "float16" and array.dtype == np.float32 and (is_per_pixel(name, array, shape)
                                                                 or _half_precision_list(name, tags)):
            array = array.astype(np.float16)
        out[name] = _contiguous(array)
    return out


def _half_precision_list(name: str, tags) -> bool:
    """Whether ``name`` is one of :data:`HALF_PRECISION_LISTS`, of any of the frame's images ``tags``."""
    prefix = FOREGROUND_PREFIX if name.startswith(FOREGROUND_PREFIX) else ""
    return prefix + untagged(name.removeprefix(prefix), tags)[0] in HALF_PRECISION_LISTS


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
            raise ConfigError(f"tensor {name!r}: dtype {array.dtype} cannot be stored in safetensors")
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


def blob_header(blob: bytes | memoryview, where: str = "<blob>") -> dict:
    """The JSON header of a safetensors blob (tensor dtypes, shapes, offsets, ``__metadata__``); ``InputError`` if unreadable."""
    if len(blob) < 8:
        raise InputError(f"not a safetensors frame blob: {len(blob)} bytes, too short for a header", where)
    (length,) = struct.unpack_from("<Q", blob, 0)
    if length > len(blob) - 8:
        raise InputError(f"not a safetensors frame blob: header of {length} bytes in a {len(blob)}-byte blob", where)
    try:
        header = json.loads(bytes(blob[8 : 8 + length]).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(f"not a safetensors frame blob: header is not JSON text ({exc})", where) from None
    if not isinstance(header, dict):
        raise InputError(f"not a safetensors frame blob: header is a JSON {type(header).__name__}, not an object", where)
    return header


_DTYPES = {"BOOL": "|b1", "U8": "|u1", "I8": "|i1", "U16": "<u2", "I16": "<i2", "F16": "<f2",
           "U32": "<u4", "I32": "<i4", "F32": "<f4", "U64": "<u8", "I64": "<i8", "F64": "<f8"}
"""safetensors dtype codes -> numpy dtypes (safetensors stores little-endian)."""


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _tensor_layout(header: dict, data_size: int, where: str) -> dict[str, tuple[np.dtype, list[int], int]]:
    """Name -> (dtype, shape, offset in the data) for each tensor of a header, checked against the data's size.

    The spans must tile the data exactly (from 0, in offset order, no gap,
    no overlap, to its end), as safetensors requires, and each must hold
    exactly shape-product x item-size bytes.
    """
    layout, spans = {}, []
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        if (not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}
                or not isinstance(entry["dtype"], str) or entry["dtype"] not in _DTYPES or not isinstance(entry["shape"], list)
                or not all(_is_count(d) for d in entry["shape"]) or not isinstance(entry["data_offsets"], list)
                or len(entry["data_offsets"]) != 2 or not all(_is_count(o) for o in entry["data_offsets"])):
            raise InputError(f"tensor {name!r}: header entry must be {{dtype, shape: [int >= 0, ...], "
                             f"data_offsets: [begin, end]}}, got {str(entry)[:100]}", where)
        dtype = np.dtype(_DTYPES[entry["dtype"]])
        begin, end = entry["data_offsets"]
        size = math.prod(entry["shape"]) * dtype.itemsize
        if end - begin != size:
            raise InputError(f"tensor {name!r}: bytes {begin}..{end} do not hold {entry['dtype']} {entry['shape']} "
                             f"({size} bytes)", where)
        layout[name] = (dtype, entry["shape"], begin)
        spans.append((begin, end, name))
    position = 0
    for begin, end, name in sorted(spans):
        if begin != position:
            raise InputError(f"tensor {name!r}: bytes {begin}..{end} {'overlap' if begin < position else 'leave a gap after'}"
                             f" the tensor before (which ends at {position})", where)
        position = end
    if position != data_size:
        raise InputError(f"tensors take {position} bytes, the blob holds {data_size} after its header", where)
    return layout


def _meta(header: dict, where: str) -> dict:
    metadata = header.get("__metadata__")
    if not isinstance(metadata, dict) or not isinstance(metadata.get("meta"), str):
        raise InputError(f"__metadata__ must be an object whose 'meta' is the frame's JSON text, got {str(metadata)[:80]}",
                         where)
    try:
        meta = json.loads(metadata["meta"])
    except (ValueError, RecursionError) as exc:
        raise InputError(f"frame meta is not JSON: {exc}", where) from None
    if not isinstance(meta, dict):
        raise InputError(f"frame meta must be a JSON object, got {type(meta).__name__}", where)
    return meta


def check_against_spec(tensors: dict[str, np.ndarray], spec: dict[str, dict], where: str) -> None:
    """The frame must hold exactly the tensors of ``spec``, each of its dtype, rank and fixed axes (``None`` varies)."""
    if tensors.keys() != spec.keys():
        missing, extra = sorted(spec.keys() - tensors.keys()), sorted(tensors.keys() - spec.keys())
        raise InputError(f"frame's tensors differ from the shard's tensor table: missing {missing}, unlisted {extra}", where)
    for name, array in tensors.items():
        want = spec[name]
        if (array.dtype.name != want["dtype"] or array.ndim != len(want["shape"])
                or any(w is not None and w != d for w, d in zip(want["shape"], array.shape))):
            raise InputError(f"tensor {name!r} is {array.dtype.name} {list(array.shape)}, the tensor table says "
                             f"{want['dtype']} {want['shape']}", where)


def _check_image(named: dict[str, np.ndarray], where: str) -> None:
    """Per-pixel tensors agree on (H, W) with their image's mask; foreground targets hold one row per box pixel."""
    tags = _tags(named)
    for tag in tags:
        mask_name = tagged("mask", tag)
        if mask_name in named:
            mask = named[mask_name]
            if mask.ndim != 2:
                raise InputError(f"{mask_name} has shape {list(mask.shape)}, expected (H, W)", where)
            for name in (tagged(n, tag) for n in ("range_image", "point_index", INSTANCE)):
                if name in named and tuple(named[name].shape[-2:]) != mask.shape:
                    raise InputError(f"tensor {name!r} of shape {list(named[name].shape)} does not match the mask's "
                                     f"image {list(mask.shape)}", where)
    packed: dict[str | None, list[str]] = {}
    for name in named:
        if name.startswith(FOREGROUND_PREFIX):
            packed.setdefault(untagged(name.removeprefix(FOREGROUND_PREFIX), tags)[1], []).append(name)
    for tag, names in packed.items():
        instance = tagged(INSTANCE, tag)
        if instance not in named or named[instance].dtype.kind != "i":
            raise InputError(f"foreground tensors {names} need the integer {instance!r} to expand", where)
        count = int(np.count_nonzero(named[instance] >= 0))
        for name in names:
            if named[name].ndim != 2 or named[name].shape[0] != count:
                raise InputError(f"tensor {name!r} has shape {list(named[name].shape)}, expected ({count}, C): "
                                 f"one row per pixel with {instance} >= 0", where)


def decode_sample(blob: bytes | memoryview, where: str = "<blob>", spec: dict[str, dict] | None = None) -> Sample:
    """Parse a blob written by :func:`encode_sample` back into a :class:`Sample`, every header field checked.

    With ``spec`` (a tensor table: name -> {dtype, shape}) the frame must
    match it too. The arrays are views of ``blob`` (writable when ``blob``
    is), not copies, except the box targets, expanded from their foreground
    values. Anything malformed is an ``InputError`` naming ``where``.
    """
    header = blob_header(blob, where)
    (length,) = struct.unpack_from("<Q", blob, 0)
    start = 8 + length
    layout = _tensor_layout(header, len(blob) - start, where)
    meta = _meta(header, where)
    tensors = {name: np.frombuffer(blob, dtype=dtype, count=math.prod(shape), offset=start + begin).reshape(shape)
               for name, (dtype, shape, begin) in layout.items()}
    if spec is not None:
        check_against_spec(tensors, spec, where)
    _check_image(tensors, where)
    return Sample(unpack_foreground(tensors), meta)


VARYING_BYTES_FACTOR = 16
"""Varying-length tensors may take up to this many times the fixed-shape tensors' bytes. A float32 KITTI frame
holds 48 B per pixel in fixed-shape tensors; a box pixel's two foreground rows take 56 B and an extra-layer point
48 B, so 16x leaves room for every pixel in a box and ~14 extra-layer points per pixel."""
HEADER_ALLOWANCE = 64 << 20
"""Bytes allowed for the safetensors header (meta JSON included) and for frames whose tensors all vary."""


def frame_bytes_bound(spec: dict[str, dict]) -> int:
    """Most bytes a blob of a frame of ``spec`` may take: the basis of the reader's refusal of absurd chunk sizes.

    Fixed-shape tensors take their exact size; the varying lists (boxes,
    extra-layer points, box pixels) are allowed up to
    :data:`VARYING_BYTES_FACTOR` times that in all, plus
    :data:`HEADER_ALLOWANCE` for the JSON header and a margin.
    """
    fixed = sum(math.prod(entry["shape"]) * np.dtype(entry["dtype"]).itemsize
                for entry in spec.values() if None not in entry["shape"])
    return (1 + VARYING_BYTES_FACTOR) * fixed + HEADER_ALLOWANCE

