"""``ShardDataset``: converted shards as a map-style and a streaming dataset.

``ds[i]`` reads frame ``i`` (manifest order) by random access and returns a
dict of numpy arrays plus ``"meta"``; ``ds.stream()`` iterates shard by
shard, split across DataLoader workers and distributed ranks. Both work with
PyTorch's ``DataLoader``; ``import rangekit`` never imports torch (``stream()``
does, where it is installed, to make the stream a torch ``IterableDataset``).
"""
from __future__ import annotations

import functools
import importlib.util
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from ..errors import InputError
from ..sample import Sample
from .manifest import MANIFEST_NAME, Manifest
from .reader import ShardReader
from .writer import sha256_file

Augment = Callable[..., Sample]
"""An augmentation policy: ``policy(sample, index=k) -> Sample``, drawing from (its seed, k) alone."""


def _open_shard(folder: Path, manifest: Manifest, s: int, start: int, verify: bool) -> ShardReader:
    """A reader of shard ``s`` (frames ``start ...`` of the manifest).

    Its file, frame count, frame ids, first frame and tensor table must agree
    with the manifest, and with ``verify`` its sha256 too.
    """
    where = folder / MANIFEST_NAME
    entry = manifest.shards[s]
    path = manifest.shard_file(folder, s, where)
    if verify and sha256_file(path) != entry.sha256:
        raise InputError("sha256 does not match the manifest's: the shard is corrupt or was replaced", path)
    reader = ShardReader(path)
    if len(reader) != entry.frames:
        raise InputError(f"shard holds {len(reader)} frames, the manifest says {entry.frames}", path)
    frames = manifest.frames[start : start + entry.frames]
    if reader.frame_indices[0] != entry.first_frame:
        raise InputError(f"shard starts at input frame {reader.frame_indices[0]}, the manifest says {entry.first_frame}", path)
    for k, frame in enumerate(frames):
        if reader.frame_ids[k] != frame.frame_id:
            raise InputError(f"frame {k} is {reader.frame_ids[k]!r}, the manifest lists {frame.frame_id!r}",
                             path, reader.frame_ids[k])
    _check_table(reader.tensors, manifest.tensors, path)
    return reader


def _check_table(shard: dict[str, dict], table: dict[str, dict], path: Path) -> None:
    """A shard's tensor table must name the manifest's tensors, with their dtypes, ranks and fixed axes."""
    if shard.keys() != table.keys():
        raise InputError(f"shard's tensors differ from the manifest's: missing {sorted(table.keys() - shard.keys())}, "
                         f"unlisted {sorted(shard.keys() - table.keys())}", path)
    for name, want in table.items():
        got = shard[name]
        if (got["dtype"] != want["dtype"] or len(got["shape"]) != len(want["shape"])
                or any(w is not None and w != g for w, g in zip(want["shape"], got["shape"]))):
            raise InputError(f"shard's tensor {name!r} is {got['dtype']} {got['shape']}, the manifest says "
                             f"{want['dtype']} {want['shape']}", path)


def _as_item(sample: Sample, index: int) -> dict[str, Any]:
    item: dict[str, Any] = dict(sample.tensors)
    item["meta"] = {**sample.meta, "index": index}
    return item


class ShardDataset:
    """The frames of a shard folder written by ``rangekit convert``.

    ``augment`` is one augmentation policy or a sequence of them (e.g.
    ``rangekit.augment.AugmentPolicy``), each called as ``policy(sample,
    index=epoch * len(ds) + i)`` and returning a new sample: a policy that
    draws from (its seed, index) alone gives each frame the same draw in any
    worker and order, and a new draw each epoch (``set_epoch``). ``seed``
    orders ``stream(shuffle=True)``. Items are ``{tensor name: np.ndarray,
    ..., "meta": dict}``; the arrays are writable and not shared.
    """

    def __init__(self, root: str | Path, augment: Augment | Sequence[Augment] | None = None, seed: int = 0,
                 verify: bool = False):
        self.root = Path(root)
        self.manifest = Manifest.load(self.root)
        folder = self.root.parent if self.root.is_file() else self.root
        starts = np.cumsum([0] + [e.frames for e in self.manifest.shards])
        self.readers = [_open_shard(folder, self.manifest, s, int(starts[s]), verify)
                        for s in range(len(self.manifest.shards))]
        self._locations = [(f.shard, f.position) for f in self.manifest.frames]
        self.augment: list[Augment] = [] if augment is None else [augment] if callable(augment) else list(augment)
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self._locations)

    @property
    def frame_ids(self) -> list[str]:
        return [f.frame_id for f in self.manifest.frames]

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws and the shuffle order (call once per epoch, like a DistributedSampler)."""
        self.epoch = int(epoch)

    def sample(self, index: int) -> Sample:
        """Frame ``index`` as a :class:`Sample`, before augmentation."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        shard, position = self._locations[index]
        return self.readers[shard][position]

    def _finish(self, sample: Sample, index: int) -> dict[str, Any]:
        key = self.epoch * len(self) + index
        for policy in self.augment:
            sample = policy(sample, index=key)
        return _as_item(sample, index)

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = index + len(self) if index < 0 else index
        return self._finish(self.sample(index), index)

    def stream(self, shuffle: bool = False, rank: int | None = None, world_size: int | None = None) -> "ShardStream":
        """An iterable over the frames, shard by shard, split across workers and ranks.

        Where torch is installed it is also a ``torch.utils.data.IterableDataset``
        (torch is imported by this call, never by ``import rangekit``), so
        ``DataLoader(ds.stream(shuffle=True), ...)`` works as it reads.
        """
        stream_class = _torch_stream_class() if _torch_installed() else ShardStream
        return stream_class(self, shuffle, rank, world_size)

    def __repr__(self) -> str:
        return f"ShardDataset({str(self.root)!r}, {len(self)} frames in {len(self.readers)} shards)"


def _worker() -> tuple[int, int]:
    """(worker id, number of workers) of the current torch DataLoader worker, else (0, 1)."""
    torch = sys.modules.get("torch")
    if torch is None:
        return 0, 1
    info = torch.utils.data.get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


def _rank() -> tuple[int, int]:
    """(rank, world size) from an initialised torch.distributed, else RANK / WORLD_SIZE, else (0, 1)."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class ShardStream:
    """Iterate a :class:`ShardDataset` shard by shard, each consumer taking its own part.

    Consumers are (rank, DataLoader worker) pairs. With at least as many
    shards as consumers each takes whole shards (round robin), which reads
    each file sequentially; otherwise each takes every n-th frame. With
    ``shuffle`` the shard order and the frame order inside each shard are
    permuted from (seed, epoch). Every frame is yielded by exactly one consumer.
    """

    def __init__(self, dataset: ShardDataset, shuffle: bool = False, rank: int | None = None, world_size: int | None = None):
        self.dataset = dataset
        self.shuffle = shuffle
        self.rank = rank
        self.world_size = world_size

    def consumer(self) -> tuple[int, int]:
        """(this consumer's id, number of consumers)."""
        rank, world = _rank()
        rank = rank if self.rank is None else self.rank
        world = world if self.world_size is None else self.world_size
        worker, workers = _worker()
        return rank * workers + worker, world * workers

    def indices(self) -> list[int]:
        """The frame indices this consumer yields, in order."""
        ds = self.dataset
        rng = np.random.default_rng([ds.seed, ds.epoch])
        starts = np.cumsum([0] + [e.frames for e in ds.manifest.shards])
        shard_order = rng.permutation(len(ds.readers)) if self.shuffle else np.arange(len(ds.readers))
        per_shard = []
        for s in shard_order:
            frames = np.arange(starts[s], starts[s + 1])
            per_shard.append(rng.permutation(frames) if self.shuffle else frames)
        me, consumers = self.consumer()
        if len(per_shard) >= consumers:
            mine = per_shard[me::consumers]
            return [int(i) for part in mine for i in part]
        flat = np.concatenate(per_shard) if per_shard else np.zeros(0, dtype=np.int64)
        return [int(i) for i in flat[me::consumers]]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for index in self.indices():
            yield self.dataset[index]

    def __len__(self) -> int:
        return len(self.indices())

    def as_torch(self) -> "ShardStream":
        """This stream as a ``torch.utils.data.IterableDataset`` (``stream()`` already gives one where torch is installed)."""
        return _torch_stream_class()(self.dataset, self.shuffle, self.rank, self.world_size)


@functools.cache
def _torch_installed() -> bool:
    return importlib.util.find_spec("torch") is not None


@functools.cache
def _torch_stream_class() -> type:
    """``TorchShardStream``: a :class:`ShardStream` that is a torch ``IterableDataset`` (imports torch)."""
    from torch.utils.data import IterableDataset

    class TorchShardStream(ShardStream, IterableDataset):
        """A :class:`ShardStream` that torch's ``DataLoader`` takes as an iterable-style dataset.

        torch's default collate cannot batch ``None``, so meta keys whose
        value is None (``fov`` of a full sweep) are left out of its items:
        ``DataLoader(ds.stream(shuffle=True))`` then works as written. Frames
        hold different numbers of boxes, so batches of several frames need
        ``collate_fn=rangekit.shards.collate`` (or ``batch_size=None``).
        """

        def __iter__(self) -> Iterator[dict[str, Any]]:
            for item in super().__iter__():
                yield {**item, "meta": _without_none(item["meta"])}

    TorchShardStream.__qualname__ = TorchShardStream.__name__  # found by pickle through the module __getattr__
    return TorchShardStream


def _without_none(value: Any) -> Any:
    """``value`` with every ``None`` left out of its dicts and lists (what torch's default collate refuses)."""
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_none(v) for v in value if v is not None]
    return value


def __getattr__(name: str):
    """``TorchShardStream`` made on first use, so that pickle (spawned DataLoader workers) finds it by name."""
    if name == "TorchShardStream":
        return _torch_stream_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch items: tensors of equal shape are stacked, others (box lists) kept as lists; meta as a list."""
    out: dict[str, Any] = {}
    for name in items[0]:
        values = [item[name] for item in items]
        if name != "meta" and all(isinstance(v, np.ndarray) and v.shape == values[0].shape for v in values):
            out[name] = np.stack(values)
        else:
            out[name] = values
    return out
