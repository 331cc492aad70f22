"""The conversion pipeline: plan, resume, run tasks on an engine, write the manifest.

A task is ``(shard number, frame range)``: it reads, assembles and targets
those frames, checks each against the frame quality gates
(:mod:`rangekit.quality`), writes one shard (atomically), then a small record
of what it wrote, with the fingerprints of the inputs it read
(:mod:`rangekit.fingerprints`), under ``OUT/.rangekit/``. Tasks are pure
functions of the config, the sensor description and the frame range, so a
local pool and Ray give the same bytes, and a re-run skips every shard whose
record matches the task, whose inputs are unchanged and whose file's sha256
matches the record. ``manifest.json`` is written last.

One run at a time holds ``OUT/.rangekit/lock``; a second fails at once.
Only files rangekit's own records name are ever deleted or replaced.
"""
from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

from .._version import __version__
from ..atomic import PARTIAL_SUFFIX, write_atomic
from ..conventions import CHANNELS
from ..errors import ConfigError, InputError, OutputError
from ..fingerprints import all_unchanged, fingerprint, recorded_span
from ..quality import GateFailure, QualityError, QualityGates, check_estimate, check_frame
from ..sensor import LaserIntrinsics
from ..shards.files import plain_file_inside
from ..shards.manifest import FORMAT_NAME, FORMAT_VERSION, MANIFEST_NAME, FrameEntry, Manifest, ShardEntry, SkippedFrame
from ..shards.writer import ShardWriter, merge_specs, sha256_file
from .config import ConvertConfig, RunOptions, config_differences
from .engines import frame_done, run_local, run_ray
from .sources import open_source, read_sample

STATE_DIR = ".rangekit"
LOCK_NAME = "lock"
_SHARD_FILE = re.compile(r"shard-\d{5}\.mcap")
_RECORD_FILE = re.compile(r"shard-\d{5}\.json")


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
    """What a run did: the manifest, shards written and reused, frames written, seconds.

    ``sensor_seconds``: of ``seconds``, the time spent estimating (or
    loading) the sensor description.
    """

    manifest: Manifest
    out: Path
    written: int
    reused: int
    frames_written: int
    seconds: float
    shard_records: list[dict] = field(default_factory=list)
    sensor_seconds: float = 0.0


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _digest(obj: Any) -> str:
    return hashlib.sha256(_canonical(obj).encode()).hexdigest()


def _json_text(obj: Any) -> str:
    return json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n"


def _write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON atomically (no partial file left on failure)."""
    write_atomic(path, _json_text(obj))


def _frame_gate(source, index: int, stats: dict[str, int], gates: QualityGates, sensor: dict[str, Any]) -> list[dict]:
    """The frame's gate failures as dicts; a ``QualityError`` unless the config accepts low quality."""
    failures = check_frame(stats, gates, source.shots_per_revolution(sensor))
    if failures and not source.config.accept_low_quality:
        raise QualityError("frame", failures, source.source_path(index), source.frame_id(index))
    return [f.to_dict() for f in failures]


def _fingerprints(source, index: int, missing_ok: bool = False) -> list[dict]:
    """The fingerprints of frame ``index``'s inputs; an unreadable input is an ``InputError`` (``missing_ok``:
    recorded as it is instead, for a skipped frame)."""
    out = []
    for span in source.frame_inputs(index):
        try:
            out.append(fingerprint(span, shared=True))  # frames sharing a span hash it once
        except OSError as exc:
            if not missing_ok:
                raise InputError(f"cannot read: {exc.strerror or exc}", span.path, source.frame_id(index)) from None
            out.append({"path": span.path, "offset": span.offset, "length": span.length, "unreadable": True})
    return out


def _reason(exc: InputError, source, index: int) -> str:
    """Why a frame was skipped, naming the file (and line) at fault when it is not the frame's own source."""
    if exc.path and exc.path != source.source_path(index):
        return str(exc)
    return exc.reason


def run_task(task: ShardTask) -> dict:
    """Convert one shard's frames and write the shard and its record; failures come back as data.

    Returns the record (also written to ``OUT/.rangekit/shard-NNNNN.json``),
    or ``{"error": {...}}`` naming the file and frame of a bad input when
    ``skip_bad`` is off.
    """
    config = ConvertConfig.from_dict(task.config)
    gates = config.quality_gates()
    source = open_source(config, task.sensor, task.threads)
    out = Path(task.out)
    frames, skipped = [], []
    writer = ShardWriter(out / task.file, dtype=config.dtype, compression=config.compression,
                         channel_metadata={"dataset": config.dataset, "channels": _canonical(list(CHANNELS))})
    try:
        with writer:  # an exception leaving the block discards the partial shard
            for index in range(task.start, task.stop):
                try:
                    inputs = _fingerprints(source, index)
                    sample, stats = read_sample(source, index, task.sensor)
                    failed = _frame_gate(source, index, stats, gates, task.sensor)
                except InputError as exc:
                    if not config.skip_bad:
                        raise
                    skipped.append({"index": index, "frame_id": source.frame_id(index),
                                    "source": source.source_path(index), "reason": _reason(exc, source, index),
                                    "inputs": _fingerprints(source, index, missing_ok=True)})
                    frame_done()
                    continue
                writer.add(sample, index)
                frame_id = str(sample.meta.get("frame_id") or source.frame_id(index))
                frames.append({"index": index, "frame_id": frame_id, "source": source.source_path(index), "stats": stats,
                               "inputs": inputs, "gate_failures": failed})
                frame_done()
    except QualityError as exc:
        return {"error": {"subject": exc.subject, "failures": [f.to_dict() for f in exc.failures], "path": exc.path,
                          "record": exc.record}, "shard": task.shard}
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


def _reusable(task: ShardTask, out: Path, source) -> dict | None:
    """The stored record of ``task`` when it matches the task, its inputs and the shard's bytes, else None."""
    record = _load_json(out / STATE_DIR / f"shard-{task.shard:05d}.json")
    if not isinstance(record, dict) or record.get("fingerprint") != task.fingerprint:
        return None
    if not _inputs_unchanged(record, source, task):
        return None
    if record.get("file") is None:
        return record
    if record["file"] != task.file:  # a record names only its own shard: nothing outside OUT is ever read
        return None
    try:
        shard = plain_file_inside(out, task.file, out)
    except InputError:
        return None
    if shard.stat().st_size != record.get("bytes") or sha256_file(shard) != record.get("sha256"):
        return None
    return record


def _inputs_unchanged(record: dict, source, task: ShardTask) -> bool:
    """Whether every frame's inputs still hold the bytes the record's fingerprints describe."""
    entries = [e for e in record.get("frames", []) + record.get("skipped", []) if isinstance(e, dict)]
    by_frame = {entry.get("index"): entry.get("inputs") for entry in entries}
    frames = range(task.start, task.stop)
    if set(by_frame) != set(frames) or len(entries) != len(frames):
        return False
    return all(all_unchanged(by_frame[index], source.frame_inputs(index)) for index in frames)


def _ours(out: Path) -> list[Path]:
    """The files a conversion in ``out`` wrote, by name: shard records, the shards they name, the state."""
    state = out / STATE_DIR
    found = [p for p in state.glob("shard-*.json") if _RECORD_FILE.fullmatch(p.name)]
    named = set()
    for record in found:
        stored = _load_json(record)
        name = stored.get("file") if isinstance(stored, dict) else None
        if isinstance(name, str) and _SHARD_FILE.fullmatch(name):
            named.add(name)
    manifest = _read_manifest(out)
    if manifest is not None:
        named.update(s["file"] for s in manifest.get("shards", [])
                     if isinstance(s, dict) and isinstance(s.get("file"), str) and _SHARD_FILE.fullmatch(s["file"]))
    shards = [out / name for name in sorted(named) if (out / name).is_file()]
    state_files = [p for p in (state / "config.json", state / "sensor.json") if p.is_file()]
    return found + shards + state_files + ([out / MANIFEST_NAME] if manifest is not None else [])


def _read_manifest(out: Path) -> dict | None:
    """``out/manifest.json`` when it is a rangekit manifest, None when there is none; foreign ones raise."""
    path = out / MANIFEST_NAME
    if not path.exists():
        return None
    data = _load_json(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        raise ConfigError(f"{path} is not a rangekit shard manifest: this folder holds another tool's data; "
                          "choose an empty --out folder (rangekit replaces only files it wrote)")
    return data


def _partials(out: Path) -> list[Path]:
    """Leftover temporary files of rangekit's own writes (a killed run's), by their exact names."""
    names = [(out, _SHARD_FILE), (out, re.compile(re.escape(MANIFEST_NAME))),
             (out / STATE_DIR, re.compile(r"(config|sensor|shard-\d{5})\.json"))]
    return [p for folder, pattern in names for p in folder.glob(f"*{PARTIAL_SUFFIX}")
            if pattern.fullmatch(p.name[: -len(PARTIAL_SUFFIX)])]


def _prepare_out(out: Path, config: ConvertConfig, overwrite: bool) -> None:
    """Check ``out`` and its state folder; refuse work of another config and files rangekit did not write.

    A stored config without any shard or manifest (a run that failed before
    converting anything) is simply replaced. Nothing is written when the
    folder already holds this config (a finished run re-runs read-only).
    """
    state = out / STATE_DIR
    stored_path = state / "config.json"
    work = _ours(out)
    stored = _load_json(stored_path)
    same = stored == config.to_dict()
    shards_or_manifest = [p for p in work if p.parent == out or _RECORD_FILE.fullmatch(p.name)]
    if shards_or_manifest and not same:
        if not overwrite:
            if isinstance(stored, dict):
                listed = "; ".join(config_differences(stored, config.to_dict()))
                raise ConfigError(f"{out} holds a conversion with a different config ({listed}); "
                                  "choose a new --out folder or pass --overwrite")
            raise ConfigError(f"{out} holds a conversion whose config is lost ({STATE_DIR}/config.json is missing "
                              "or unreadable); choose a new --out folder or pass --overwrite")
        for path in work:
            path.unlink()
    stray = sorted(p.name for p in out.glob("shard-*.mcap") if p not in work) if not same else []
    if stray and not overwrite:
        shown = ", ".join(stray[:4]) + (", ..." if len(stray) > 4 else "")
        raise ConfigError(f"{out} holds shard files that no rangekit record names ({shown}): another tool's or a "
                          "copy; choose an empty --out folder, or pass --overwrite to replace those this run writes")
    for leftover in _partials(out):
        leftover.unlink()
    if not same:
        (state / "sensor.json").unlink(missing_ok=True)
        _write_json(stored_path, config.to_dict())


def _load_json(path: Path) -> Any:
    """A state file's JSON, or None when it is missing, unreadable, or not a plain file inside its folder."""
    try:
        return json.loads(plain_file_inside(path.parent, path.name, path).read_text())
    except (InputError, OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def _sensor(source, out: Path, config: ConvertConfig,
            on_sensor: Callable[[dict[str, Any], list[dict]], None] | None) -> tuple[dict[str, Any], list[dict], list[dict]]:
    """The sensor description, its inputs' fingerprints and its estimate's gate failures.

    Computed once per output folder and config, and again whenever one of
    the inputs it was made from changed, or the inputs it would read now
    (``source.sensor_layout``) differ. An estimate that fails a gate raises
    a ``QualityError`` unless the config accepts low quality; ``on_sensor``
    sees the description first (so its warnings show either way).
    """
    path = out / STATE_DIR / "sensor.json"
    stored = _load_json(path)
    if isinstance(stored, dict) and {"sensor", "inputs", "layout", "gate_failures"} <= set(stored):
        spans = [recorded_span(fp) for fp in stored["inputs"]] if isinstance(stored["inputs"], list) else [None]
        if None not in spans and stored["layout"] == source.sensor_layout(len(spans)) and all_unchanged(stored["inputs"], spans):
            if on_sensor:
                on_sensor(stored["sensor"], stored["gate_failures"])
            return stored["sensor"], stored["inputs"], stored["gate_failures"]
    sensor, spans = source.sensor()
    found, where = [], config.intrinsics if config.intrinsics != "auto" else config.inputs[0]
    if "intrinsics" in sensor:
        try:
            found = check_estimate(LaserIntrinsics.from_dict(sensor["intrinsics"]), config.quality_gates())
        except InputError as exc:
            raise InputError(exc.reason, where) from None
    failures = [f.to_dict() for f in found] if config.accept_low_quality else []
    if on_sensor:
        on_sensor(sensor, failures)
    if found and not config.accept_low_quality:
        raise QualityError(f"the laser intrinsics ({sensor.get('origin', 'estimated')})", found, where)
    stored = {"sensor": sensor, "inputs": [fingerprint(span) for span in spans],
              "layout": source.sensor_layout(len(spans)), "gate_failures": failures}
    _write_json(path, stored)
    stored = json.loads(path.read_text())  # exactly what a resumed run reads back
    return stored["sensor"], stored["inputs"], stored["gate_failures"]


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


def build_manifest(config: ConvertConfig, source, sensor: dict[str, Any], records: list[dict],
                   sensor_inputs: list[dict] | None = None, estimate_failures: list[dict] | None = None) -> Manifest:
    """The manifest of a finished conversion from its shard records (in shard order)."""
    shards, frames, tensors = [], [], {}
    skipped = [SkippedFrame(**s) for s in source.skipped()]
    frame_failures = {}
    for record in records:
        skipped += [SkippedFrame(s["frame_id"], s["source"], s["reason"]) for s in record["skipped"]]
        if record["file"] is None:
            continue
        first = record["frames"][0]["index"]
        shards.append(ShardEntry(record["file"], len(record["frames"]), record["bytes"], record["sha256"], first))
        for position, frame in enumerate(record["frames"]):
            frames.append(FrameEntry(frame["frame_id"], frame["source"], len(shards) - 1, position, frame["stats"],
                                     frame.get("inputs", [])))
            if frame.get("gate_failures"):
                frame_failures[frame["frame_id"]] = frame["gate_failures"]
        tensors = merge_specs(tensors, record["tensors"]) if tensors else record["tensors"]
    quality = {"gates": config.quality_gates().to_dict(), "accept_low_quality": config.accept_low_quality,
               "estimate_failures": list(estimate_failures or []), "frame_failures": frame_failures}
    return Manifest(
        rangekit_version=__version__,
        source={"dataset": config.dataset, "split": source.split, "inputs": config.inputs, "frames": len(source),
                "sensor_inputs": list(sensor_inputs or [])},
        sensor=sensor,
        channels=list(CHANNELS),
        class_map=config.target_class_map().to_dict(),
        tensors=tensors,
        config=config.to_dict(),
        shards=shards,
        frames=frames,
        skipped=skipped,
        quality=quality,
    )


@contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold ``OUT/.rangekit/lock`` exclusively for the block; another run holding it fails at once.

    On a read-only file system where the lock cannot be created, nobody can
    write either, so the run goes on unlocked (and will only read).
    """
    lock = out / STATE_DIR / LOCK_NAME
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        if exc.errno != errno.EROFS or not lock.parent.is_dir():
            raise
        fd = os.open(lock, os.O_RDONLY) if lock.exists() else None
    try:
        if fd is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise ConfigError(f"{out} is in use by another rangekit conversion (it holds {lock}); wait for it "
                                  "to finish, or choose another --out folder") from None
        yield
    finally:
        if fd is not None:
            os.close(fd)


_OS_ADVICE = {
    errno.ENOSPC: "the disk is full: free some space (finished shards are kept; run again to resume) or choose "
                  "another --out",
    errno.EDQUOT: "the disk quota is exhausted: free some space (finished shards are kept; run again to resume)",
    errno.EROFS: "the file system is read-only: choose a writable --out folder",
    errno.EACCES: "permission denied: choose an --out folder you can write",
    errno.EPERM: "permission denied: choose an --out folder you can write",
    errno.ENOTDIR: "a path component is a file, not a folder: --out must name a folder",
    errno.EEXIST: "a path component is a file, not a folder: --out must name a folder",
}


def _output_error(exc: OSError, out: Path) -> OutputError:
    advice = _OS_ADVICE.get(exc.errno, "the output folder cannot be written")
    where = exc.filename or out
    return OutputError(f"cannot write {where}: {exc.strerror or exc}; {advice}")


def convert(config: ConvertConfig, out: str | Path, options: RunOptions | None = None,
            on_plan: Callable[[int], None] | None = None,
            on_progress: Callable[[int, bool], None] | None = None,
            on_stage: Callable[[str], None] | None = None,
            on_sensor: Callable[[dict[str, Any], list[dict]], None] | None = None) -> ConvertResult:
    """Convert ``config``'s dataset into shards under ``out``, resuming whatever is already done.

    For progress displays: ``on_stage(text)`` names a step before the frames
    (estimating the laser intrinsics); ``on_sensor(sensor, gate_failures)``
    gets the sensor description once known (the estimate's warnings and
    flagged lasers are in its diagnostics); ``on_plan(frames)`` gets the
    number of frames to convert, then ``on_progress(n, converted)`` reports
    ``n`` more frames done: ``converted=False`` for frames of shards kept
    from an earlier run (reported first), True for frames converted now (one
    by one on the local engine, per shard on Ray). A bad frame raises
    ``InputError`` naming its file and frame unless ``config.skip_bad``; a
    frame or estimate below a quality gate raises ``QualityError`` unless
    ``config.accept_low_quality``. A failure of the output folder (disk full,
    read-only) raises ``OutputError`` saying what to do. A run that fails
    before writing any shard leaves nothing of itself behind in ``out``.
    """
    options = options or RunOptions()
    began = time.perf_counter()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; name a folder (it is created when missing)")
    source = open_source(config)
    if len(source) == 0:
        raise InputError("no frames to convert", config.inputs[0])
    created = [p for p in (out, out / STATE_DIR) if not p.exists()]
    try:
        with _locked(out):
            try:
                return _convert_locked(config, out, options, source, began, on_plan, on_progress, on_stage, on_sensor)
            except BaseException:
                _remove_if_empty_run(out, created)  # only while this run holds the folder
                raise
    except OSError as exc:
        if exc.filename and not _inside(Path(str(exc.filename)), out):
            raise InputError(f"cannot read: {exc.strerror or exc}", exc.filename) from None
        raise _output_error(exc, out) from None


def _inside(path: Path, folder: Path) -> bool:
    resolved, root = path.resolve(), folder.resolve()
    return resolved == root or root in resolved.parents


def _remove_if_empty_run(out: Path, created: list[Path]) -> None:
    """After a failed run: remove the folders it created, when it finished no shard there (no shard record)."""
    if not created or any(p for p in (out / STATE_DIR).glob("shard-*.json") if _RECORD_FILE.fullmatch(p.name)):
        return
    shutil.rmtree(created[0], ignore_errors=True)


def _convert_locked(config, out, options, source, began, on_plan, on_progress, on_stage, on_sensor) -> ConvertResult:
    _prepare_out(out, config, options.overwrite)
    stage = source.sensor_stage()
    if on_stage and stage:
        on_stage(stage)
    sensor, sensor_inputs, estimate_failures = _sensor(source, out, config, on_sensor)
    sensor_seconds = time.perf_counter() - began
    tasks = plan(config, sensor, out, len(source))
    _drop_unplanned(out, len(tasks))
    if on_plan:
        on_plan(len(source))
    records, pending = [], []
    for task in tasks:
        record = _reusable(task, out, source)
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
                raise _task_error(record["error"])
            records.append(record)
            written_frames += len(record["frames"])
            if on_progress and options.engine == "ray":
                on_progress(len(record["frames"]) + len(record["skipped"]), True)
    finally:
        results.close()
    records.sort(key=lambda r: r["shard"])
    if not any(record["frames"] for record in records):
        skipped = [s for record in records for s in record["skipped"]] + source.skipped()
        first = skipped[0] if skipped else {"reason": "none read", "source": config.inputs[0], "frame_id": None}
        raise InputError(f"all {len(source)} frames were skipped, nothing to write; the first: {first['reason']}",
                         first["source"], first["frame_id"])
    manifest = build_manifest(config, source, sensor, records, sensor_inputs, estimate_failures)
    path = out / MANIFEST_NAME
    if not (path.is_file() and path.read_text() == manifest.to_json()):
        manifest.write(out)
    return ConvertResult(manifest, out, len(pending), reused, written_frames, time.perf_counter() - began, records,
                         sensor_seconds)


def _task_error(error: dict) -> InputError:
    """The error a task reported as data, raised again in the driver with its type."""
    if "failures" in error:
        return QualityError(error["subject"], [GateFailure.from_dict(f) for f in error["failures"]], error["path"],
                            error["record"], hint="; --skip-bad leaves such frames out (listed in the manifest)")
    return InputError(error["message"] + " (pass --skip-bad to skip bad frames)", error["path"], error["record"])


def _drop_unplanned(out: Path, planned: int) -> None:
    """Remove the records, and the shards they name, of shard numbers past this run's plan (fewer frames now)."""
    for record in (out / STATE_DIR).glob("shard-*.json"):
        if not _RECORD_FILE.fullmatch(record.name) or int(record.stem[6:]) < planned:
            continue
        stored = _load_json(record)
        name = stored.get("file") if isinstance(stored, dict) else None
        if isinstance(name, str) and _SHARD_FILE.fullmatch(name):
            (out / name).unlink(missing_ok=True)
        record.unlink()
