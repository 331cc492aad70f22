"""Convert a dataset split into shards: plan, resume, run tasks on an engine, write the manifest.

A task is ``(shard number, frame range)``: it reads, assembles and targets
those frames and writes one shard (atomically), then a small record of what
it wrote under ``OUT/.rangekit/``. Tasks are pure functions of the config,
the sensor description and the frame range, so a local pool and Ray give the
same bytes, and a re-run skips every shard whose record matches the task and
whose file's sha256 matches the record. ``manifest.json`` is written last.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from . import __version__
from .conventions import CHANNELS
from .errors import ConfigError, InputError
from .shards.codec import STORE_DTYPES
from .shards.engines import frame_done, run_local, run_ray
from .shards.manifest import FORMAT_VERSION, MANIFEST_NAME, FrameEntry, Manifest, ShardEntry, SkippedFrame
from .shards.sources import class_map, open_source, read_sample
from .shards.writer import PARTIAL_SUFFIX, ShardWriter, merge_specs, sha256_file

STATE_DIR = ".rangekit"
FOVS = ("full", "front90")
ENGINES = ("local", "ray")


@dataclass
class ConvertConfig:
    """Everything that decides a conversion's output (stored whole in the manifest).

    ``width``: columns of the full sweep, or ``"native"`` (the sensor's own
    shots per revolution); ``fov``: ``"full"`` (360 degrees) or ``"front90"``
    (the 90 degrees straight ahead); ``intrinsics``: a ``LaserIntrinsics``
    JSON file, or ``"auto"`` to estimate them from the first
    ``intrinsics_frames`` frames; ``dtype``: storage dtype of per-pixel float
    tensors; ``layers``: cap on collision layers per pixel (None: all);
    ``limit``: convert at most this many frames (0: all);
    ``class_map``: ``{"ids": {name: id}, "unknown": id}`` as
    ``rangekit.targets.ClassMap.to_dict`` writes it (None: the dataset's default).
    """

    dataset: str
    inputs: list[str]
    split: str = "training"
    width: int | str = 2048
    fov: str = "full"
    intrinsics: str = "auto"
    intrinsics_frames: int = 10
    frames_per_shard: int = 64
    dtype: str = "float32"
    layers: int | None = None
    skip_bad: bool = False
    limit: int = 0
    class_map: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        self.inputs = [str(p) for p in self.inputs]
        if isinstance(self.width, str) and self.width != "native":
            if not self.width.isdigit():
                raise ConfigError(f"width must be a positive number of columns or 'native', got {self.width!r}")
            self.width = int(self.width)
        if isinstance(self.width, int) and self.width <= 0:
            raise ConfigError(f"width must be positive, got {self.width}")
        if self.fov not in FOVS:
            raise ConfigError(f"fov must be one of {', '.join(FOVS)}, got {self.fov!r}")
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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ConvertConfig":
        return cls(**data)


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
        if self.workers <= 0:
            self.workers = os.cpu_count() or 1


@dataclass
class ShardTask:
    """Write shard ``shard`` from frames ``start`` .. ``stop - 1`` into ``out``.

    ``threads``: how many threads a frame's decoding may use (0: all cores),
    so that worker processes side by side do not oversubscribe the cores.
    """

    shard: int
    start: int
    stop: int
    config: dict[str, Any]
    sensor: dict[str, Any]
    out: str
    threads: int = 0

    @property
    def file(self) -> str:
        return f"shard-{self.shard:05d}.mcap"

    @property
    def fingerprint(self) -> str:
        return _digest({"config": self.config, "sensor": self.sensor, "shard": self.shard, "frames": [self.start, self.stop],
                        "format_version": FORMAT_VERSION,
                        "rangekit_version": __version__})


@dataclass
class ConvertResult:
    """What a run did: the manifest, shards written and reused, frames written, seconds."""

    manifest: Manifest
    out: Path
    written: int
    reused: int
    frames_written: int
    seconds: float
    shard_records: list[dict] = field(default_factory=list)


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _digest(obj: Any) -> str:
    return hashlib.sha256(_canonical(obj).encode()).hexdigest()


def _write_json(path: Path, obj: Any) -> None:
    partial = path.with_name(path.name + PARTIAL_SUFFIX)
    with open(partial, "w") as f:
        f.write(json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, path)


def run_task(task: ShardTask) -> dict:
    """Convert one shard's frames and write the shard and its record; failures come back as data.

    Returns the record (also written to ``OUT/.rangekit/shard-NNNNN.json``),
    or ``{"error": {...}}`` naming the file and frame of a bad input when
    ``skip_bad`` is off.
    """
    config = ConvertConfig.from_dict(task.config)
    source = open_source(config, task.sensor, task.threads)
    out = Path(task.out)
    frames, skipped = [], []
    writer = ShardWriter(out / task.file, dtype=config.dtype,
                         channel_metadata={"dataset": config.dataset, "channels": _canonical(list(CHANNELS))})
    try:
        with writer:  # an exception leaving the block discards the partial shard
            for index in range(task.start, task.stop):
                try:
                    sample, stats = read_sample(source, index, task.sensor)
                except InputError as exc:
                    if not config.skip_bad:
                        raise
                    skipped.append({"frame_id": source.frame_id(index), "source": source.source_path(index),
                                    "reason": exc.reason})
                    frame_done()
                    continue
                writer.add(sample, index)
                frame_id = str(sample.meta.get("frame_id") or source.frame_id(index))
                frames.append({"index": index, "frame_id": frame_id, "source": source.source_path(index), "stats": stats})
                frame_done()
    except InputError as exc:
        return {"error": {"message": exc.reason, "path": exc.path, "record": exc.record}, "shard": task.shard}
    record = {
        "fingerprint": task.fingerprint,
        "shard": task.shard,
        "file": task.file if frames else None,
        "sha256": writer.sha256 if frames else None,
        "bytes": writer.size if frames else 0,
        "frames": frames,
        "skipped": skipped,
        "tensors": writer.spec,
    }
    _write_json(out / STATE_DIR / f"shard-{task.shard:05d}.json", record)
    return record


def _reusable(task: ShardTask, out: Path) -> dict | None:
    """The stored record of ``task`` when it matches the task and the shard's bytes, else None."""
    path = out / STATE_DIR / f"shard-{task.shard:05d}.json"
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if record.get("fingerprint") != task.fingerprint:
        return None
    if record["file"] is None:
        return record
    shard = out / record["file"]
    if not shard.is_file() or shard.stat().st_size != record["bytes"] or sha256_file(shard) != record["sha256"]:
        return None
    return record


def _prepare_out(out: Path, config: ConvertConfig, overwrite: bool) -> None:
    """Create ``out`` and its state folder; refuse a folder holding work of another config.

    A stored config without any shard or manifest (a run that failed before
    converting anything) is simply replaced.
    """
    state = out / STATE_DIR
    stored = state / "config.json"
    work = list(out.glob("shard-*.mcap")) + list(state.glob("shard-*.json")) + [p for p in [out / MANIFEST_NAME] if p.is_file()]
    same = stored.is_file() and json.loads(stored.read_text()) == config.to_dict()
    if work and not same:
        if not overwrite:
            raise ConfigError(f"{out} holds a conversion with a different config; "
                              "choose a new --out folder or pass --overwrite")
        for path in work:
            path.unlink()
    if not same:
        (state / "sensor.json").unlink(missing_ok=True)
    state.mkdir(parents=True, exist_ok=True)
    for leftover in list(out.glob(f"*{PARTIAL_SUFFIX}")) + list(state.glob(f"*{PARTIAL_SUFFIX}")):
        leftover.unlink()
    _write_json(stored, config.to_dict())


def _sensor(source, out: Path) -> dict[str, Any]:
    """The sensor description, computed once per output folder and config."""
    path = out / STATE_DIR / "sensor.json"
    if path.is_file():
        return json.loads(path.read_text())
    sensor = source.sensor()
    _write_json(path, sensor)
    return json.loads(path.read_text())  # exactly what a resumed run reads back


def plan(config: ConvertConfig, sensor: dict[str, Any], out: Path, count: int) -> list[ShardTask]:
    """Shard tasks covering frames 0 .. count - 1, ``frames_per_shard`` each."""
    step = config.frames_per_shard
    return [ShardTask(k, start, min(start + step, count), config.to_dict(), sensor, str(out))
            for k, start in enumerate(range(0, count, step))]


def decode_threads(options: RunOptions, tasks: int) -> int:
    """Threads per frame's decoding: the cores left to each of the processes that run side by side.

    A Ray task holds one CPU of its node, so it decodes on one thread.
    """
    if options.engine == "ray":
        return 1
    side_by_side = max(1, min(options.workers, tasks))
    return max(1, (os.cpu_count() or 1) // side_by_side)


def build_manifest(config: ConvertConfig, source, sensor: dict[str, Any], records: list[dict]) -> Manifest:
    """The manifest of a finished conversion from its shard records (in shard order)."""
    shards, frames, tensors = [], [], {}
    skipped = [SkippedFrame(**s) for s in source.skipped()]
    for record in records:
        skipped += [SkippedFrame(**s) for s in record["skipped"]]
        if record["file"] is None:
            continue
        first = record["frames"][0]["index"]
        shards.append(ShardEntry(record["file"], len(record["frames"]), record["bytes"], record["sha256"], first))
        for position, frame in enumerate(record["frames"]):
            frames.append(FrameEntry(frame["frame_id"], frame["source"], len(shards) - 1, position, frame["stats"]))
        tensors = merge_specs(tensors, record["tensors"]) if tensors else record["tensors"]
    return Manifest(
        rangekit_version=__version__,
        source={"dataset": config.dataset, "split": source.split, "inputs": config.inputs, "frames": len(source)},
        sensor=sensor,
        channels=list(CHANNELS),
        class_map=class_map(config).to_dict(),
        tensors=tensors,
        config=config.to_dict(),
        shards=shards,
        frames=frames,
        skipped=skipped,
    )


def convert(config: ConvertConfig, out: str | Path, options: RunOptions | None = None,
            on_plan: Callable[[int], None] | None = None,
            on_progress: Callable[[int, bool], None] | None = None) -> ConvertResult:
    """Convert ``config``'s dataset into shards under ``out``, resuming whatever is already done.

    For progress displays: ``on_plan(frames)`` gets the number of frames to
    convert, then ``on_progress(n, converted)`` reports ``n`` more frames
    done: ``converted=False`` for frames of shards kept from an earlier run
    (reported first), True for frames converted now (one by one on the
    local engine, per shard on Ray). A bad frame raises ``InputError``
    naming its file and frame unless ``config.skip_bad``.
    """
    options = options or RunOptions()
    began = time.perf_counter()
    out = Path(out)
    source = open_source(config)
    if len(source) == 0:
        raise InputError("no frames to convert", config.inputs[0])
    _prepare_out(out, config, options.overwrite)
    sensor = _sensor(source, out)
    tasks = plan(config, sensor, out, len(source))
    if on_plan:
        on_plan(len(source))
    records, pending = [], []
    for task in tasks:
        record = _reusable(task, out)
        if record is None:
            pending.append(task)
        else:
            records.append(record)
            if on_progress:
                on_progress(len(record["frames"]) + len(record["skipped"]), False)
    reused = len(records)
    threads = decode_threads(options, len(pending))
    pending = [replace(task, threads=threads) for task in pending]
    if options.engine == "ray":
        results = run_ray(run_task, pending, options.workers, options.address)
    else:
        on_frame = (lambda: on_progress(1, True)) if on_progress else None
        results = run_local(run_task, pending, options.workers, on_frame=on_frame)
    written_frames = 0
    try:
        for record in results:
            if "error" in record:
                error = record["error"]
                raise InputError(error["message"] + " (pass --skip-bad to skip bad frames)", error["path"], error["record"])
            records.append(record)
            written_frames += len(record["frames"])
            if on_progress and options.engine == "ray":
                on_progress(len(record["frames"]) + len(record["skipped"]), True)
    finally:
        results.close()
    records.sort(key=lambda r: r["shard"])
    manifest = build_manifest(config, source, sensor, records)
    manifest.write(out)
    return ConvertResult(manifest, out, len(pending), reused, written_frames, time.perf_counter() - began, records)
