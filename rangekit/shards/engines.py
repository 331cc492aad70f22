"""Engines that run conversion tasks: a local process pool, or a Ray cluster.

Both take the same list of tasks and the same pure task function and yield
each task's result as it completes; the caller orders the results, so the
engine never changes the output. Leaving the iteration early (an error, a
KeyboardInterrupt) stops the remaining work.
"""
from __future__ import annotations

import multiprocessing
import signal
import sys
from typing import Any, Callable, Iterator, Sequence

from ..errors import ConfigError

Task = Any
TaskFn = Callable[[Task], dict]


def _ignore_sigint() -> None:
    """Pool workers leave Ctrl-C to the parent, which stops them (their partial shards stay ``.partial``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_local(fn: TaskFn, tasks: Sequence[Task], workers: int) -> Iterator[dict]:
    """Run ``fn`` over ``tasks`` in this process (``workers <= 1``) or a pool of ``workers`` processes."""
    if workers <= 1 or len(tasks) <= 1:
        for task in tasks:
            yield fn(task)
        return
    # fork on Linux: workers start in milliseconds with everything imported; elsewhere spawn.
    context = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
    pool = context.Pool(min(workers, len(tasks)), initializer=_ignore_sigint)
    try:
        yield from pool.imap_unordered(fn, tasks)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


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
