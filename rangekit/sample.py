"""Sample: the unit that targets, augmentation, shards and data loaders share.

A sample is a flat mapping of names to numpy arrays plus JSON-serialisable
metadata. Names group with ``/`` (``target/class``, ``layers/points``). The
names and their meaning are listed in ``docs/targets.md``; shards store the
arrays as one safetensors blob and ``meta`` as JSON, so nothing here may be a
Python object that needs pickle.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Sample:
    """Named numpy arrays (``tensors``) and JSON-serialisable ``meta`` for one frame."""

    tensors: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray | dict[str, Any]:
        """Tensor ``name``, or ``meta`` for ``"meta"``: the same keys as a ``ShardDataset`` item."""
        return self.meta if name == "meta" else self.tensors[name]

    def __contains__(self, name: str) -> bool:
        return name == "meta" or name in self.tensors

    def keys(self) -> list[str]:
        """The tensor names, then ``"meta"`` (as in a ``ShardDataset`` item)."""
        return [*self.tensors, "meta"]

    def values(self) -> list[np.ndarray | dict[str, Any]]:
        return [self[name] for name in self.keys()]

    def items(self) -> list[tuple[str, np.ndarray | dict[str, Any]]]:
        return [(name, self[name]) for name in self.keys()]

    def __iter__(self):
        return iter(self.keys())

    def copy(self) -> "Sample":
        """A deep copy: arrays copied, metadata copied through JSON."""
        return Sample({k: v.copy() for k, v in self.tensors.items()}, json.loads(json.dumps(self.meta)))

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}: {v.dtype}{list(v.shape)}" for k, v in sorted(self.tensors.items()))
        return f"Sample({self.meta.get('frame_id', '?')!r}; {inner})"
