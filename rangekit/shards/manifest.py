"""``manifest.json``: what a shard folder holds, written last and atomically.

The manifest names every shard with its frame count and sha256, every frame
with its shard, position and point statistics, the skipped frames, the
sensor intrinsics or calibrations, the channel order, the class map, the
tensor names / dtypes / shapes, and the whole conversion config. It holds no
timestamps: the same input and config give the same bytes.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError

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

    def to_json(self) -> str:
        data = asdict(self)
        data["num_frames"] = self.num_frames
        data["totals"] = self.totals()
        return json.dumps(data, indent=1, sort_keys=True, allow_nan=False) + "\n"

    def write(self, root: str | Path) -> Path:
        """Write ``root/manifest.json`` atomically (temporary file, fsync, rename)."""
        path = Path(root) / MANIFEST_NAME
        partial = path.with_name(path.name + ".partial")
        with open(partial, "w") as f:
            f.write(self.to_json())
            f.flush()
            os.fsync(f.fileno())
        os.replace(partial, path)
        return path

    @classmethod
    def from_dict(cls, data: dict, where: str = "<manifest>") -> "Manifest":
        if data.get("format") != FORMAT_NAME:
            raise InputError(f"not a rangekit shard manifest (format {data.get('format')!r})", where)
        if data.get("format_version") != FORMAT_VERSION:
            raise InputError(f"manifest format version {data.get('format_version')} is not supported "
                             f"(this rangekit reads version {FORMAT_VERSION})", where)
        try:
            return cls(
                rangekit_version=data["rangekit_version"],
                source=data["source"],
                sensor=data["sensor"],
                channels=list(data["channels"]),
                class_map=dict(data["class_map"]),
                tensors=dict(data["tensors"]),
                config=dict(data["config"]),
                shards=[ShardEntry(**s) for s in data["shards"]],
                frames=[FrameEntry(**f) for f in data["frames"]],
                skipped=[SkippedFrame(**s) for s in data.get("skipped", [])],
                quality=dict(data.get("quality", {})),
            )
        except (KeyError, TypeError) as exc:
            raise InputError(f"manifest is missing or has a malformed field: {exc}", where) from None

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
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"invalid JSON: {exc}", path) from None
        return cls.from_dict(data, str(path))
