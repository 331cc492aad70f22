"""Conversion frame sources: a dataset split as numbered frames -> Samples, from its adapter.

A source is rebuilt from the (plain-data) conversion config in every worker,
so a task is a pure function of (config, sensor description, frame indices).
``sensor()`` runs once in the driver (KITTI: estimate or load the
``LaserIntrinsics``; Waymo: the segments' calibrations) and its result is
passed to every task and stored in the manifest, with the inputs it was
made from (``InputSpan``s, fingerprinted by the conversion);
``sensor_stage()`` names that step for progress displays when it takes a
while. ``frame_inputs(index)`` names the bytes a frame is made from, so a
resumed conversion can tell which shards' inputs changed. ``threads`` is
how many threads one frame's decoding may use (0: as many as there are
cores); it never changes the output. Each dataset's source class is its
adapter's ``source`` (``rangekit/datasets/``).
"""
from __future__ import annotations

from typing import Any

from .. import datasets
from ..errors import InputError
from ..sample import Sample
from .config import ConvertConfig


def open_source(config: ConvertConfig, sensor: dict[str, Any] | None = None, threads: int = 0):
    """The frame source of the config's dataset; in a task, ``sensor`` (from the driver) spares rescanning inputs."""
    return datasets.get(config.dataset).source(config, sensor, threads)


def read_sample(source, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
    """``source.sample`` with any failure turned into an ``InputError`` naming the file and frame."""
    try:
        return source.sample(index, sensor)
    except InputError as exc:
        raise InputError(exc.reason, exc.path or source.source_path(index), exc.record or source.frame_id(index)) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", source.source_path(index), source.frame_id(index)) from None
