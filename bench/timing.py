"""Timing helpers the bench scripts share (run them as ``python bench/NAME.py``, which puts this folder on the path)."""
from __future__ import annotations

import time
from typing import Callable


def best_of(repeat: int, fn: Callable[[], object]) -> float:
    """The fastest of ``repeat`` calls of ``fn``, in seconds (the least disturbed by other jobs on the machine)."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)
