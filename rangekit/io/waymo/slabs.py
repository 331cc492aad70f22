"""Output memory reused between frames: a slab goes back into service once no array views it.

A decoded WOD frame is some 50 MB of new arrays. Fresh memory costs a page
fault and a kernel zero-fill per page on first write, about a tenth of a
frame's decode time; a data loader drops each frame before long, so the next
frame can fill the same memory instead. Every output array of an image is a
view of one slab (``images.output_arrays``); the views keep the slab's
reference count up for as long as any of them, or any array derived from
them, lives. Once the caller has let go of all of them the count is back to
the pool's own, and ``take`` hands the slab out again. CPython's reference
counts make this exact: a slab is never reused while anything still views it.
"""
from __future__ import annotations

import os
import sys
import threading

import numpy as np


def _references(slabs: list[np.ndarray], i: int) -> int:
    return sys.getrefcount(slabs[i])


class SlabPool:
    """Byte slabs of a few sizes, reused once idle; ``keep`` caps the slabs remembered per size.

    A slab comes back with its old bytes: callers write every byte they
    expose. Beyond ``keep`` busy slabs of one size, ``take`` gives plain
    new memory that the pool forgets, so holding many frames never pins
    memory after they are dropped. Thread-safe.
    """

    def __init__(self, keep: int = 8):
        self.keep = keep
        self._slabs: dict[int, list[np.ndarray]] = {}
        self._lock = threading.Lock()
        self._pid = os.getpid()
        self._idle = _references([np.empty(1, np.uint8)], 0)  # the count of a slab nothing else refers to

    def _after_fork(self) -> None:
        """In a forked child, start empty with a new lock: the old one may be held by a thread that is not here."""
        if self._pid != os.getpid():
            self._lock, self._slabs, self._pid = threading.Lock(), {}, os.getpid()

    def take(self, nbytes: int) -> np.ndarray:
        """A uint8 array of ``nbytes`` (uninitialised or stale bytes): an idle slab of that size, or new memory."""
        self._after_fork()
        with self._lock:
            slabs = self._slabs.setdefault(nbytes, [])
            for i in range(len(slabs)):
                if _references(slabs, i) == self._idle:
                    return slabs[i]
            slab = np.empty(nbytes, dtype=np.uint8)
            if len(slabs) < self.keep:
                slabs.append(slab)
            return slab

    def __reduce__(self):
        return SlabPool, (self.keep,)  # a copy elsewhere starts empty: memory is per process

    @property
    def nbytes(self) -> int:
        """Bytes of the slabs the pool remembers (busy or idle)."""
        self._after_fork()
        with self._lock:
            return sum(size * len(slabs) for size, slabs in self._slabs.items())

    def clear(self) -> None:
        """Forget every slab (memory is freed once the arrays viewing it are gone)."""
        self._after_fork()
        with self._lock:
            self._slabs.clear()
