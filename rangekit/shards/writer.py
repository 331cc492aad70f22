"""Write one shard: an MCAP file, one compressed chunk per frame, atomically.

Each frame is one message on the ``/rangekit/frame`` channel whose payload is
a safetensors blob (:mod:`rangekit.shards.codec`), in its own chunk
(:mod:`rangekit.shards.mcapio`: zstd by default, or lz4 or none). A message's log and
publish time are the frame's index in the whole dataset, so nothing in a
shard depends on the wall clock. The file is written under a ``.partial``
name, flushed to disk and renamed only when complete.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from .._version import __version__
from ..atomic import partial_path
from ..errors import ConfigError
from ..sample import Sample
from .codec import cast_for_storage, encode_pieces, image_shape_of, is_per_pixel
from .mcapio import McapChunkWriter

TOPIC = "/rangekit/frame"
SCHEMA_NAME = "rangekit.Frame"
SCHEMA_ENCODING = "rangekit-tensors+json"
MESSAGE_ENCODING = "safetensors"
SHARD_METADATA = "rangekit.shard"


def tensor_spec(tensors: dict[str, np.ndarray], image_shape: tuple[int, int] | None) -> dict[str, dict]:
    """Name -> {dtype, shape} for a frame; ``None`` marks an axis that varies between frames.

    Varying: the leading axis of every tensor that is not a per-pixel image
    (box lists, the extra layers' point lists).
    """
    spec = {}
    for name in sorted(tensors):
        array = tensors[name]
        shape: list[int | None] = list(array.shape)
        if array.ndim and not is_per_pixel(name, array, image_shape):
            shape[0] = None
        spec[name] = {"dtype": str(array.dtype), "shape": shape}
    return spec


def merge_specs(a: dict[str, dict], b: dict[str, dict]) -> dict[str, dict]:
    """Union of two specs; axes that differ become ``None``, dtypes must agree."""
    out = dict(a)
    for name, entry in b.items():
        if name not in out:
            out[name] = entry
            continue
        old = out[name]
        if old["dtype"] != entry["dtype"] or len(old["shape"]) != len(entry["shape"]):
            raise ConfigError(f"tensor {name!r} changes dtype or rank between frames: {old} vs {entry}")
        out[name] = {"dtype": old["dtype"], "shape": [x if x == y else None for x, y in zip(old["shape"], entry["shape"])]}
    return dict(sorted(out.items()))


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def sha256_file(path: str | Path, block: int = 1 << 22) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def _drop_cached(fd: int) -> None:
    """Let the kernel drop a synced file's pages from the page cache (Linux; a no-op elsewhere).

    A conversion writes far more than it will read back soon; the freed pages
    serve the next shard's writes instead of crowding out other cached files.
    """
    if hasattr(os, "posix_fadvise"):
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        except OSError:  # only a hint: a file system may not take it, and the shard is written all the same
            pass


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _HashingFile:
    """A binary file that hashes (sha256) everything written to it."""

    def __init__(self, path: Path):
        self.file = open(path, "wb")
        self.digest = hashlib.sha256()

    def write(self, data) -> int:
        self.digest.update(data)
        return self.file.write(data)

    def tell(self) -> int:
        return self.file.tell()


class ShardWriter:
    """Context manager writing frames to ``path`` (an ``.mcap`` file), atomically.

    ``add(sample, frame_index)`` appends a frame; leaving the ``with`` block
    normally finishes the file and renames it into place (``sha256`` and
    ``size`` are then set); an exception, or no frame at all, removes the
    partial file and writes nothing.
    ``dtype`` is the storage dtype of per-pixel float tensors (``codec``).
    ``channel_metadata`` is extra key/value text stored on the channel;
    ``compression`` each chunk's (``mcapio.COMPRESSIONS``).
    """

    def __init__(self, path: str | Path, dtype: str = "float32", channel_metadata: dict[str, str] | None = None,
                 compression: str = "zstd"):
        self.path = Path(path)
        self.compression = compression
        self.partial = partial_path(self.path)
        self.dtype = dtype
        self.channel_metadata = dict(channel_metadata or {})
        self.frame_ids: list[str] = []
        self.frame_indices: list[int] = []
        self.spec: dict[str, dict] = {}
        self.sha256: str | None = None
        self.size: int | None = None
        self._file = None
        self._writer: McapChunkWriter | None = None
        self._channel_id = 0

    def __enter__(self) -> "ShardWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = _HashingFile(self.partial)
        try:
            self._writer = McapChunkWriter(self._file, profile="rangekit", library=f"rangekit/{__version__}",
                                           compression=self.compression)
            self._writer.start()
        except BaseException:  # e.g. a full disk: leave no empty partial file behind
            self._file.file.close()
            self.partial.unlink(missing_ok=True)
            raise
        return self

    def _register(self, spec: dict[str, dict]) -> None:
        schema = _canonical({"encoding": MESSAGE_ENCODING, "tensors": spec, "meta": "JSON in __metadata__['meta']"})
        schema_id = self._writer.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, schema.encode())
        metadata = {"tensors": _canonical(spec), "storage_dtype": self.dtype, **self.channel_metadata}
        self._channel_id = self._writer.register_channel(TOPIC, MESSAGE_ENCODING, schema_id, dict(sorted(metadata.items())))

    def add(self, sample: Sample, frame_index: int) -> None:
        """Append one frame; ``frame_index`` is its position in the whole dataset."""
        stored = cast_for_storage(sample, self.dtype)
        pieces = encode_pieces(stored, sample.meta)
        spec = tensor_spec(stored, image_shape_of(sample))
        if not self._channel_id:
            self._register(spec)
        self.spec = merge_specs(self.spec, spec) if self.spec else spec
        self._writer.add_message(self._channel_id, log_time=frame_index, pieces=pieces, sequence=len(self.frame_ids))
        self.frame_ids.append(str(sample.meta.get("frame_id", frame_index)))
        self.frame_indices.append(int(frame_index))

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._writer.add_metadata(SHARD_METADATA, {
                    "frame_ids": _canonical(self.frame_ids),
                    "frame_indices": _canonical(self.frame_indices),
                    "tensors": _canonical(self.spec),
                })
                self._writer.finish()
                self._file.file.flush()
                os.fsync(self._file.file.fileno())
                _drop_cached(self._file.file.fileno())
            self._file.file.close()
        except BaseException:
            self._file.file.close()
            self.partial.unlink(missing_ok=True)
            raise
        if exc_type is not None or not self.frame_ids:
            self.partial.unlink(missing_ok=True)
            return
        self.sha256 = self._file.digest.hexdigest()
        self.size = self.partial.stat().st_size
        os.replace(self.partial, self.path)
        _fsync_dir(self.path.parent)
