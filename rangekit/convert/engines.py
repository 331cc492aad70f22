"""Engines that run conversion tasks: a local process pool, or a Ray cluster.

Both take the same list of tasks and the same pure task function and yield
each task's result as it completes; the caller orders the results, so the
engine never changes the output. Leaving the iteration early (an error, a
KeyboardInterrupt) stops the remaining work.
"""
from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
from typing import Any, Callable, Iterator, Sequence

from ..errors import ConfigError

Task = Any
TaskFn = Callable[[Task], dict]
_fn: TaskFn | None = None


_PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal this process gets when its parent thread exits."""
_tick: Callable[[], None] | None = None
_counts = None  # in pool workers: a shared array of frames done per task
_slot = 0


def frame_done() -> None:
    """Tell the driver's progress display that a task finished one frame (no-op when nobody listens)."""
    if _tick is not None:
        _tick()


def _count_frame() -> None:
    _counts[_slot] += 1  # each task owns its slot: no lock, so a killed worker cannot block anyone


def _die_with_parent(parent: int) -> None:
    """Have the kernel kill this worker when its parent dies (Linux ``PR_SET_PDEATHSIG``).

    Without it a killed driver leaves workers writing and renaming shards.
    The parent may already be gone between the fork and this call, so that
    is checked once afterwards.
    """
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:
        os._exit(1)


def _init_worker(fn: TaskFn, counts, parent: int) -> None:
    """Pool workers leave Ctrl-C to the parent, which stops them (their partial shards stay ``.partial``),
    and die with it."""
    global _fn, _counts, _tick
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _fn, _counts = fn, counts
    _tick = None if counts is None else _count_frame


def _run_slot(item: tuple[int, Task]) -> dict:
    global _slot
    _slot, task = item
    return _fn(task)


def _relay(counts, on_frame: Callable[[], None], stop: threading.Event) -> None:
    """Driver thread: turn the workers' frame counts into ``on_frame`` calls, ten times a second."""
    seen = 0
    while True:
        stopping = stop.wait(0.1)
        total = sum(counts)
        for _ in range(total - seen):
            on_frame()
        seen = total
        if stopping:
            return


def run_local(fn: TaskFn, tasks: Sequence[Task], workers: int,
              on_frame: Callable[[], None] | None = None) -> Iterator[dict]:
    """Run ``fn`` over ``tasks`` in this process (``workers <= 1``) or a pool of ``workers`` processes.

    ``on_frame()`` is called (in the driver) once for every ``frame_done()`` a task reports.
    """
    global _tick
    if workers <= 1 or len(tasks) <= 1:
        _tick = on_frame
        try:
            for task in tasks:
                yield fn(task)
        finally:
            _tick = None
        return
    # fork on Linux: workers start in milliseconds with everything imported; elsewhere spawn.
    context = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
    counts = context.RawArray("q", len(tasks)) if on_frame else None
    pool = context.Pool(min(workers, len(tasks)), initializer=_init_worker, initargs=(fn, counts, os.getpid()))
    stop = threading.Event()
    relay = threading.Thread(target=_relay, args=(counts, on_frame, stop), daemon=True) if on_frame else None
    if relay:
        relay.start()
    try:
        yield from pool.imap_unordered(_run_slot, list(enumerate(tasks)))
        pool.close()
    finally:
        pool.terminate()
        pool.join()
        if relay:
            stop.set()
            relay.join()


def run_ray(fn: TaskFn, tasks: Sequence[Task], workers: int, address: str | None = None) -> Iterator[dict]:
    """Run ``fn`` over ``tasks`` as Ray tasks, on the cluster at ``address`` or a local runtime.

    Tasks write their shards themselves, so on a multi-node cluster the
    output folder must be on storage every node shares.
    """
    try:
        import ray
    except ImportError:
        raise ConfigError("the ray engine needs Ray: pip install 'rangekit[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_retries=0)(fn)
    pending = [remote.remote(task) for task in tasks]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()
