"""Convert a dataset split into shards (``rangekit convert``).

``config`` holds :class:`ConvertConfig` (what decides the output) and
:class:`RunOptions` (how it runs); ``pipeline`` plans, resumes, runs the
shard tasks and writes the manifest; ``sources`` opens a dataset's frame
source through its adapter; ``engines`` runs tasks on a local process pool
or Ray.
"""
from __future__ import annotations

from .config import ENGINES, FOVS, ConvertConfig, RunOptions, config_differences
from .pipeline import ConvertResult, ShardTask, build_manifest, convert, decode_threads, plan, run_task

__all__ = [
    "ENGINES",
    "FOVS",
    "ConvertConfig",
    "ConvertResult",
    "RunOptions",
    "ShardTask",
    "build_manifest",
    "config_differences",
    "convert",
    "decode_threads",
    "plan",
    "run_task",
]
