"""What decides a conversion's output (:class:`ConvertConfig`) and how it runs (:class:`RunOptions`).

A config is checked whole when it is built: the generic options here, the
dataset's own through its adapter's ``check_options`` (so a bad option fails
before any frame is read).
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from .. import datasets
from ..assembly import fov_columns
from ..datasets.base import SampleOptions, parse_width
from ..errors import ConfigError
from ..quality import QualityGates
from ..shards.codec import STORE_DTYPES
from ..shards.mcapio import COMPRESSIONS
from ..class_map import ClassMap

FOVS = ("full", "front90")
"""The named crops; ``frontNN`` (NN degrees centred straight ahead) is taken too, as by ``assemble``."""
ENGINES = ("local", "ray")


@dataclass
class ConvertConfig:
    """Everything that decides a conversion's output (stored whole in the manifest).

    ``width``: columns of the full sweep, or ``"native"`` (the sensor's own
    shots per revolution; None: the dataset's default, KITTI 2048, Waymo native; Waymo also takes
    ``"LIDAR=N,..."`` per lidar, see ``rangekit.datasets.waymo_width.parse_widths``); ``fov``: ``"full"`` (360 degrees), ``"front90"``
    (the 90 degrees straight ahead) or ``"frontNN"`` (NN degrees); ``intrinsics``: a ``LaserIntrinsics``
    JSON file, or ``"auto"`` to estimate them from the first
    ``intrinsics_frames`` frames; ``dtype``: storage dtype of per-pixel float
    tensors; ``layers``: cap on collision layers per pixel (None: all);
    ``limit``: convert at most this many frames (0: all);
    ``class_map``: ``{"ids": {name: id}, "unknown": id}`` as
    ``rangekit.targets.ClassMap.to_dict`` writes it (None: the dataset's default);
    ``num_lasers``: the lasers the sensor has (None: the estimate finds the
    count), estimated for and checked by the quality gates; ``gates``:
    ``QualityGates`` thresholds to change (None: the defaults);
    ``accept_low_quality``: write frames and estimates that fail a gate
    (their failures are recorded in the manifest) instead of failing;
    ``compression``: each shard chunk's compression (``zstd``, ``lz4`` or
    ``none``); ``drop_nonfinite``: drop a KITTI scan's non-finite points and
    points beyond ``rangekit.point_checks.MAX_RANGE_M`` (counted) instead of
    refusing the frame; ``lidars``: the lidars to convert, each its own image in the
    sample (Waymo: names among TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR, TOP among them;
    None: TOP alone); ``input_options``: the dataset's own input options
    (points: ``columns``, ``point_dtype``, ``labels``, ``calib``; checked and
    completed by its adapter; None for datasets that take none, and then left
    out of the stored config). Input paths are stored absolute and resolved, so two
    spellings of one folder are one config.
    """

    dataset: str
    inputs: list[str]
    split: str = "training"
    width: int | str | None = None
    fov: str = "full"
    intrinsics: str = "auto"
    intrinsics_frames: int = 10
    frames_per_shard: int = 64
    dtype: str = "float32"
    layers: int | None = None
    skip_bad: bool = False
    limit: int = 0
    class_map: dict[str, Any] | None = None
    num_lasers: int | None = None
    gates: dict[str, Any] | None = None
    accept_low_quality: bool = False
    compression: str = "zstd"
    drop_nonfinite: bool = False
    lidars: list[str] | None = None
    input_options: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        self.inputs = [str(Path(p).expanduser().resolve()) for p in self.inputs]
        if self.intrinsics != "auto":
            self.intrinsics = str(Path(self.intrinsics).expanduser().resolve())
        if self.compression not in COMPRESSIONS:
            raise ConfigError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {self.compression!r}")
        self.quality_gates()  # refuses bad thresholds now, not in the first task
        adapter = datasets.get(self.dataset)
        self.width = (adapter.width_parser or parse_width)(adapter.default_width if self.width is None else self.width)
        if not isinstance(self.fov, str):
            raise ConfigError(f"fov must be a name ({', '.join(FOVS)}, or frontNN for NN degrees ahead), got {self.fov!r}")
        fov_columns(self.fov, 360)  # a ConfigError for any crop assemble does not take
        if self.dtype not in STORE_DTYPES:
            raise ConfigError(f"dtype must be one of {', '.join(STORE_DTYPES)}, got {self.dtype!r}")
        if self.frames_per_shard <= 0:
            raise ConfigError(f"frames_per_shard must be positive, got {self.frames_per_shard}")
        if self.layers is not None and self.layers <= 0:
            raise ConfigError(f"layers must be positive or None, got {self.layers}")
        if self.intrinsics_frames <= 0:
            raise ConfigError(f"intrinsics_frames must be positive, got {self.intrinsics_frames}")
        if not self.inputs:
            raise ConfigError("no inputs given")
        if self.lidars is not None and not adapter.lidars:
            raise ConfigError(f"lidars picks among a dataset's several lidars; {self.dataset} has one sensor")
        self.input_options = adapter.input_options(self.input_options)
        adapter.check_options(self)

    def target_class_map(self) -> ClassMap:
        """The ``class_map`` given (its ``{"ids", "unknown"}`` dict), else the dataset's default."""
        return datasets.get(self.dataset).class_map if self.class_map is None else ClassMap.from_dict(self.class_map)

    def sample_options(self, split: str) -> SampleOptions:
        """How this conversion turns a frame of ``split`` into a Sample."""
        return SampleOptions(self.target_class_map(), split, self.width, self.fov, self.layers)

    def quality_gates(self) -> QualityGates:
        """The gates this conversion applies: ``gates`` over the defaults, with ``num_lasers`` expected."""
        gates = dict(self.gates or {})
        known = {f.name for f in fields(QualityGates)} - {"num_lasers"}
        unknown = sorted(set(gates) - known)
        if unknown:
            raise ConfigError(f"unknown quality gates {unknown} (known: {', '.join(sorted(known))}; "
                              "the expected laser count is num_lasers)")
        return QualityGates(**{**gates, "num_lasers": self.num_lasers})

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        if data["input_options"] is None:  # a dataset without input options stores the config it always did
            del data["input_options"]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ConvertConfig":
        return cls(**data)


def config_differences(stored: dict[str, Any], config: dict[str, Any]) -> list[str]:
    """``key: stored -> now`` for every config key whose value differs (missing keys count as differing)."""
    missing = object()
    out = []
    for key in sorted(set(stored) | set(config)):
        before, now = stored.get(key, missing), config.get(key, missing)
        if before != now:
            show = lambda v: "(absent)" if v is missing else json.dumps(v)  # noqa: E731
            out.append(f"{key}: {show(before)} -> {show(now)}")
    return out


@dataclass
class RunOptions:
    """How to run (never changes the output): engine, worker processes, Ray address, overwrite."""

    engine: str = "local"
    workers: int = 0
    address: str | None = None
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ConfigError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if not isinstance(self.workers, int) or self.workers < 0:
            raise ConfigError(f"workers must be a positive number of processes, or 0 for one per core; got {self.workers!r}")
        if self.workers == 0:
            self.workers = os.cpu_count() or 1
