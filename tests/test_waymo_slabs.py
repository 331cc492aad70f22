"""SlabPool: output memory is reused only once nothing views it, and decoded frames never change afterwards."""
from __future__ import annotations

import gc
import threading

import numpy as np

from rangekit.io.waymo import WaymoSegment
from rangekit.io.waymo.slabs import SlabPool


def test_idle_slab_is_reused_and_busy_one_is_not():
    pool = SlabPool(keep=4)
    first = pool.take(1000)
    address = first.ctypes.data
    derived = first[10:20].view(np.uint16).reshape(5, 1)  # a view of a view: its base is the slab itself
    del first
    second = pool.take(1000)
    assert second.ctypes.data != address  # ``derived`` still views the first slab
    del derived
    gc.collect()
    third = pool.take(1000)
    assert third.ctypes.data == address  # nothing views the first slab any more
    assert pool.take(999).nbytes == 999 and pool.nbytes == 2 * 1000 + 999  # the first slab and the second


def test_pool_forgets_slabs_beyond_keep():
    pool = SlabPool(keep=2)
    held = [pool.take(64) for _ in range(5)]
    assert pool.nbytes == 2 * 64
    del held
    again = [pool.take(64) for _ in range(2)]
    assert len({a.ctypes.data for a in again}) == 2
    pool.clear()
    assert pool.nbytes == 0


def test_held_frames_are_untouched_by_later_decodes(waymo_dir):
    """A frame kept while others are decoded (and dropped) keeps its values: its memory is never handed out again."""
    for workers in (1, 2):
        segment = WaymoSegment(waymo_dir / "segment.tfrecord", workers=workers)
        kept = segment[0]
        snapshot = {key: image.tensor.copy() for key, image in kept.range_images.items()}
        for _ in range(3):
            segment[1]  # decoded into memory, dropped, decoded again into the same memory
        later = segment[0]
        for key, image in kept.range_images.items():
            assert np.array_equal(image.tensor, snapshot[key]), key
            assert np.array_equal(later.range_images[key].tensor, snapshot[key]), key
            assert not np.shares_memory(later.range_images[key].tensor, image.tensor)


def test_dropped_frames_memory_is_reused(waymo_dir):
    segment = WaymoSegment(waymo_dir / "segment.tfrecord", workers=1)
    address = segment[0].range_images[("TOP", 1)].tensor.ctypes.data  # the frame is dropped at once
    assert segment[1].range_images[("TOP", 1)].tensor.ctypes.data == address
    segment.close()
    assert segment._slabs.nbytes == 0


def test_a_forked_child_never_waits_on_the_parents_lock():
    """As after a fork while another thread held the lock: the child's pool starts afresh instead of hanging."""
    pool = SlabPool()
    pool.take(64)
    pool._lock.acquire()  # held for good, as by a thread that does not exist in the child
    pool._pid = -1  # as seen from the child
    worker = threading.Thread(target=pool.clear, daemon=True)
    worker.start()
    worker.join(timeout=10)
    assert not worker.is_alive(), "clear() waited on a lock no thread will release"
    assert pool.nbytes == 0 and pool.take(64).nbytes == 64
