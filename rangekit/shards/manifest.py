"""``manifest.json``: what a shard folder holds, written last and atomically.

The manifest names every shard with its frame count and sha256, every frame
with its shard, position and point statistics, the skipped frames, the
sensor intrinsics or calibrations, the channel order, the class map, the
tensor names / dtypes / shapes, and the whole conversion config. It holds no
timestamps: the same input and config give the same bytes.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..atomic import write_atomic
from ..errors import InputError
from .files import plain_file_inside

MANIFEST_NAME = "manifest.json"
FORMAT_NAME = "rangekit-shards"
FORMAT_VERSION = 2


@dataclass
class ShardEntry:
    """One shard file: its name relative to the root, frame count, size and sha256."""

    file: str
    frames: int
    bytes: int
    sha256: str
    first_frame: int


@dataclass
class FrameEntry:
    """One stored frame: id, source file, shard number, position in the shard, point stats, and the
    fingerprints of the inputs it was made from (``rangekit.fingerprints``)."""

    frame_id: str
    source: str
    shard: int
    position: int
    stats: dict[str, int] = field(default_factory=dict)
    inputs: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class SkippedFrame:
    """A frame left out under ``--skip-bad``: id, source file and the reason."""

    frame_id: str
    source: str
    reason: str


@dataclass
class Manifest:
    """The contents of ``manifest.json`` (see ``docs/format.md``)."""

    rangekit_version: str
    source: dict[str, Any]
    sensor: dict[str, Any]
    channels: list[str]
    class_map: dict[str, Any]
    tensors: dict[str, dict]
    config: dict[str, Any]
    shards: list[ShardEntry]
    frames: list[FrameEntry]
    skipped: list[SkippedFrame] = field(default_factory=list)
    quality: dict[str, Any] = field(default_factory=dict)
    format: str = FORMAT_NAME
    format_version: int = FORMAT_VERSION

    @property
    def num_frames(self) -> int:
        return len(self.frames)

    def totals(self) -> dict[str, int]:
        """Sum of every per-frame count over the frames (per-frame maxima such as ``max_row_points`` are not summed)."""
        out: dict[str, int] = {}
        for frame in self.frames:
            for key, value in frame.stats.items():
                if key.startswith("max_"):
                    continue
                out[key] = out.get(key, 0) + int(value)
        return dict(sorted(out.items()))

    def point_counts(self) -> dict[str, int]:
        """Where the input points went, summed over frames: the assembly's own categories.

        ``layer0`` / ``extra_layers`` kept, ``dropped`` over a ``--layers`` cap,
        ``outside_crop`` outside the ``--fov`` crop, ``invalid`` non-finite,
        zero-range or outside the lasers' vertical field of view.
        """
        totals = self.totals()
        invalid = sum(totals.get(k, 0) for k in ("nonfinite", "zero_range", "outside_vertical_fov"))
        keys = ("input", "layer0", "extra_layers", "dropped", "outside_crop")
        return {**{k: totals.get(k, 0) for k in keys}, "invalid": invalid}

    def shard_file(self, folder: str | Path, s: int, where: str | Path) -> Path:
        """Path of shard ``s`` in ``folder``: a regular file inside it, of the size listed; ``InputError`` otherwise.

        ``where`` is the manifest file, for the error messages.
        """
        entry = self.shards[s]
        path = plain_file_inside(folder, entry.file, where, f"shards[{s}]")
        size = path.stat().st_size
        if size != entry.bytes:
            raise InputError(f"shard is {size} bytes, the manifest says {entry.bytes} (a truncated or replaced file)", path)
        return path

    def to_json(self) -> str:
        data = asdict(self)
        data["num_frames"] = self.num_frames
        data["totals"] = self.totals()
        return json.dumps(data, indent=1, sort_keys=True, allow_nan=False) + "\n"

    def write(self, root: str | Path) -> Path:
        """Write ``root/manifest.json`` atomically (``rangekit.atomic``)."""
        return write_atomic(Path(root) / MANIFEST_NAME, self.to_json())

    @classmethod
    def from_dict(cls, data: Any, where: str = "<manifest>") -> "Manifest":
        """A manifest from its parsed JSON, every field checked (type, range, consistency); ``InputError`` otherwise."""
        if not isinstance(data, dict):
            raise InputError(f"manifest must be a JSON object, got {type(data).__name__}", where)
        if data.get("format") != FORMAT_NAME:
            raise InputError(f"not a rangekit shard manifest (format {data.get('format')!r})", where)
        if data.get("format_version") != FORMAT_VERSION:
            raise InputError(f"manifest format version {data.get('format_version')} is not supported "
                             f"(this rangekit reads version {FORMAT_VERSION})", where)
        missing = [key for key in _REQUIRED if key not in data]
        if missing:
            raise InputError(f"manifest is missing the field(s) {', '.join(missing)}", where)
        manifest = cls(
            rangekit_version=_typed(data, "rangekit_version", str, where),
            source=_source(data["source"], where),
            sensor=_typed(data, "sensor", dict, where),
            channels=_strings(data["channels"], "channels", where),
            class_map=_class_map(data["class_map"], where),
            tensors=check_tensor_spec(data["tensors"], where),
            config=_typed(data, "config", dict, where),
            shards=[_shard(s, i, where) for i, s in enumerate(_typed(data, "shards", list, where))],
            frames=[_frame(f, i, where) for i, f in enumerate(_typed(data, "frames", list, where))],
            skipped=[_skipped(s, i, where) for i, s in enumerate(_typed(data, "skipped", list, where, []))],
            quality=_typed(data, "quality", dict, where, {}),
        )
        _check_layout(manifest, where)
        if "num_frames" in data and data["num_frames"] != manifest.num_frames:
            raise InputError(f"num_frames says {data['num_frames']!r} but {manifest.num_frames} frames are listed", where)
        return manifest

    @classmethod
    def load(cls, root: str | Path) -> "Manifest":
        """Read ``root/manifest.json`` (``root`` may also be the manifest file itself)."""
        root = Path(root)
        path = root if root.is_file() else root / MANIFEST_NAME
        if not root.exists():
            raise InputError("no such file or folder; pass a shard folder written by `rangekit convert`", root)
        if not path.is_file():
            raise InputError(
                f"no {MANIFEST_NAME} here: not a shard folder, or its conversion has not finished "
                "(pass a folder written by `rangekit convert`; rerun it to finish)",
                root,
            )
        try:
            data = json.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise InputError(f"not UTF-8 text: {exc}", path) from None
        except ValueError as exc:  # JSONDecodeError, or an integer of over 4300 digits
            raise InputError(f"invalid JSON: {exc}", path) from None
        except RecursionError:
            raise InputError("invalid JSON: nested too deeply", path) from None
        return cls.from_dict(data, str(path))


_REQUIRED = ("rangekit_version", "source", "sensor", "channels", "class_map", "tensors", "config", "shards", "frames")
TENSOR_DTYPES = ("bool", "uint8", "int8", "int16", "uint16", "float16", "int32", "uint32", "float32", "float64",
                 "int64", "uint64")
"""The numpy dtype names a tensor spec may give (those safetensors stores)."""
_SHA256_DIGITS = frozenset("0123456789abcdef")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _typed(data: dict, key: str, kind: type, where: str, default: Any = None, record: str | None = None) -> Any:
    """``data[key]`` (``default`` when absent and a default is given), which must be a ``kind``."""
    if key not in data and default is not None:
        return default
    value = data.get(key)
    if kind is int:
        ok = _is_int(value)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise InputError(f"field {key!r} must be {kind.__name__}, got {type(value).__name__} {str(value)[:60]!r}",
                         where, record)
    return value


def _strings(value: Any, key: str, where: str) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise InputError(f"field {key!r} must be a list of strings", where)
    return list(value)


def _fields(data: Any, kind: str, index: int, names: tuple[str, ...], where: str, optional: tuple[str, ...] = ()) -> str:
    """Check that entry ``index`` of ``kind`` is an object with exactly ``names`` (and maybe ``optional``); its label."""
    record = f"{kind}[{index}]"
    if not isinstance(data, dict):
        raise InputError(f"entry must be an object, got {type(data).__name__}", where, record)
    missing = [n for n in names if n not in data]
    extra = [n for n in data if n not in names and n not in optional]
    if missing or extra:
        raise InputError(f"entry has missing fields {missing} / unknown fields {extra}", where, record)
    return record


def _source(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise InputError(f"field 'source' must be an object, got {type(value).__name__}", where)
    for key, kind in (("dataset", str), ("split", str), ("frames", int), ("inputs", list), ("sensor_inputs", list)):
        if key in value:
            _typed(value, key, kind, where, record="source")
    return value


def _class_map(value: Any, where: str) -> dict[str, Any]:
    """``{"ids": {name: int id}, "unknown": int id or null}`` (either key may be absent)."""
    if not isinstance(value, dict):
        raise InputError(f"field 'class_map' must be an object, got {type(value).__name__}", where)
    ids = value.get("ids", {})
    if not isinstance(ids, dict) or not all(_is_int(i) for i in ids.values()):
        raise InputError("class_map 'ids' must map class names to integer ids", where)
    if value.get("unknown") is not None and not _is_int(value["unknown"]):
        raise InputError(f"class_map 'unknown' must be an integer id or null, got {value['unknown']!r}", where)
    return dict(value)


def check_tensor_spec(value: Any, where: str | Path) -> dict[str, dict]:
    """A tensor spec (name -> {dtype, shape}, ``null`` for a varying axis) checked for types; ``InputError`` otherwise."""
    if not isinstance(value, dict):
        raise InputError(f"tensor spec must be an object, got {type(value).__name__}", where)
    for name, entry in value.items():
        if (not isinstance(entry, dict) or set(entry) != {"dtype", "shape"} or entry["dtype"] not in TENSOR_DTYPES
                or not isinstance(entry["shape"], list)
                or not all(d is None or (_is_int(d) and d >= 0) for d in entry["shape"])):
            raise InputError(f"tensor spec of {name!r} must be {{dtype: one of {', '.join(TENSOR_DTYPES)}, "
                             f"shape: [non-negative int or null, ...]}}, got {str(entry)[:80]}", where)
    return dict(value)


def _shard(data: Any, index: int, where: str) -> ShardEntry:
    record = _fields(data, "shards", index, ("file", "frames", "bytes", "sha256", "first_frame"), where)
    for key in ("frames", "bytes", "first_frame"):
        if _typed(data, key, int, where, record=record) < 0:
            raise InputError(f"field {key!r} is negative", where, record)
    _typed(data, "file", str, where, record=record)
    digest = _typed(data, "sha256", str, where, record=record)
    if len(digest) != 64 or not set(digest) <= _SHA256_DIGITS:
        raise InputError(f"sha256 {digest[:80]!r} is not 64 lowercase hex digits", where, record)
    return ShardEntry(**data)


def _frame(data: Any, index: int, where: str) -> FrameEntry:
    record = _fields(data, "frames", index, ("frame_id", "source", "shard", "position"), where, ("stats", "inputs"))
    for key in ("frame_id", "source"):
        _typed(data, key, str, where, record=record)
    for key in ("shard", "position"):
        _typed(data, key, int, where, record=record)
    stats = _typed(data, "stats", dict, where, {}, record)
    if not all(_is_int(v) for v in stats.values()):
        raise InputError("frame stats must be integer counts", where, record)
    inputs = _typed(data, "inputs", list, where, [], record)
    if not all(isinstance(i, dict) for i in inputs):
        raise InputError("frame inputs must be fingerprint objects", where, record)
    return FrameEntry(**data)


def _skipped(data: Any, index: int, where: str) -> SkippedFrame:
    record = _fields(data, "skipped", index, ("frame_id", "source", "reason"), where)
    for key in ("frame_id", "source", "reason"):
        _typed(data, key, str, where, record=record)
    return SkippedFrame(**data)


def _check_layout(manifest: Manifest, where: str) -> None:
    """Unique shard names; shards in dataset order (a shard's ``first_frame``, its first frame's index in the
    input, past the frames of the shard before); frames listed shard by shard, each at its shard's next position."""
    names = [s.file for s in manifest.shards]
    if len(set(names)) != len(names):
        raise InputError("a shard file is listed twice", where)
    listed, next_index = 0, 0
    for s, shard in enumerate(manifest.shards):
        if shard.first_frame < next_index or shard.frames == 0:
            raise InputError(f"shard starts at input frame {shard.first_frame} with {shard.frames} frames, but the "
                             f"shard before ends before input frame {next_index}", where, f"shards[{s}]")
        next_index = shard.first_frame + shard.frames
        listed += shard.frames
    if listed != len(manifest.frames):
        raise InputError(f"the shards hold {listed} frames but {len(manifest.frames)} frames are listed", where)
    shard, start = 0, 0
    for i, frame in enumerate(manifest.frames):
        while i - start >= manifest.shards[shard].frames:
            start += manifest.shards[shard].frames
            shard += 1
        if (frame.shard, frame.position) != (shard, i - start):
            raise InputError(f"frame is said to be at position {frame.position} of shard {frame.shard}; listed in order "
                             f"it is at position {i - start} of shard {shard}", where, f"frames[{i}]")
