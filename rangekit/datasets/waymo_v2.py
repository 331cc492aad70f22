"""The Waymo adapter, extended to WOD v2 split folders (parquet components).

The dataset stays ``waymo``: a v2 split folder (``training/`` holding
``lidar/``, ``lidar_box/``, ...) gives the same frames as the v1 segments
it was extracted from (``rangekit.io.waymo_v2``), and they become samples
through the v1 adapter's own ``frame_sample``, so ``rangekit convert waymo
FOLDER`` writes the shard bytes converting the ``.tfrecord`` writes (the
samples' ``source`` names the context instead of the file). :data:`ADAPTER`
is the v1 adapter with detection, conversion source, reader and viewer
taking either form; the registry holds it under ``waymo``. A folder above
the split folders (a download's top folder holding ``training/``, ...) is
refused, naming them: a conversion is one split.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from ..errors import ConfigError
from ..fingerprints import InputSpan
from ..io.waymo_v2.layout import is_split_folder, split_contexts, split_folders
from . import waymo
from .base import ViewFrame, ViewRequest

if TYPE_CHECKING:
    from ..convert.config import ConvertConfig
    from ..io.waymo_v2 import WaymoV2Segment


def detect(path: Path) -> bool:
    """A v1 ``.tfrecord`` segment, a v2 split folder, or a v2 download's top folder (refused by the reader, naming
    its split folders)."""
    return waymo.detect(path) or is_split_folder(path) or bool(split_folders(path))


def is_v2(inputs: Sequence[str | Path]) -> bool:
    """Whether the inputs are v2 split folders (True) or v1 segments (False); a ``ConfigError`` for a mix."""
    folders = [Path(p).is_dir() for p in inputs]
    if any(folders) and not all(folders):
        raise ConfigError("pass either Waymo .tfrecord segments or v2 split folders, not both in one conversion")
    return bool(folders) and all(folders)


def check_options(config: "ConvertConfig") -> None:
    """The v1 adapter's option checks, and inputs of one form (all segments or all split folders)."""
    is_v2(config.inputs)
    waymo.ADAPTER.check_options(config)


def default_split(inputs: Sequence[Path]) -> str:
    """The split a conversion names: a v2 split folder's own name (``training``), a v1 segment's folder name."""
    first = Path(inputs[0]).resolve()
    return first.name if first.is_dir() else waymo.ADAPTER.default_split(inputs)


class WaymoV2Source(waymo.WaymoSource):
    """Every context of the v2 split folders ``config.inputs`` for conversion, as ``WaymoSource`` converts segments.

    A context is the counterpart of a v1 segment file: contexts are taken in
    order (folders as given, contexts sorted by name), frames in timestamp
    order. A task takes the contexts from the driver's sensor description
    instead of listing the folders again.
    """

    def __init__(self, config: "ConvertConfig", sensor: dict[str, Any] | None = None, threads: int = 0):
        self.config = config
        self.lidars = waymo.lidars_of(config)
        self.threads = threads
        self.split = config.split
        self.options = config.sample_options(self.split)
        self._segments: dict[int, "WaymoV2Segment"] = {}
        if sensor is None:  # the driver: list the contexts and read their key columns once
            self.contexts = [(Path(folder), name) for folder in config.inputs for name in split_contexts(folder)]
            counts = [len(self.segment(c).timestamps) for c in range(len(self.contexts))]
        else:
            self.contexts = [(Path(entry["path"]).parent, entry["context_name"]) for entry in sensor["segments"]]
            counts = [entry["frames"] for entry in sensor["segments"]]
        self.frames = [(c, r) for c, n in enumerate(counts) for r in range(n)]
        if config.limit > 0:
            self.frames = self.frames[: config.limit]

    def segment(self, c: int) -> "WaymoV2Segment":
        """The ``WaymoV2Segment`` of context ``c``, opened on first use."""
        if c not in self._segments:
            from ..io.waymo_v2 import WaymoV2Segment  # pyarrow loads only for v2 input

            folder, name = self.contexts[c]
            self._segments[c] = WaymoV2Segment(folder, name, skip_bad=self.config.skip_bad, lasers=self.lidars,
                                               workers=self.threads or None)
        return self._segments[c]

    def frame_id(self, index: int) -> str:
        c, r = self.frames[index]
        return f"{self.contexts[c][1]}:{r}"

    def source_path(self, index: int) -> str:
        """The context's ``lidar`` component file (errors about another component name theirs)."""
        folder, name = self.contexts[self.frames[index][0]]
        return str(folder / "lidar" / f"{name}.parquet")

    def skipped(self) -> list[dict[str, str]]:
        """None beyond the frames: a v2 file is readable whole or refused on opening."""
        return []

    def frame_inputs(self, index: int) -> list[InputSpan]:
        """The row groups the frame is read from, per component file, and the context's calibration file."""
        c, r = self.frames[index]
        return self.segment(c).frame_spans(r)

    def sensor_layout(self, tried: int) -> list[list]:
        """(context, frame count) of each context, and "unlabelled" for a context without ``lidar_box``: a context
        added, removed or grown, or boxes added to an unlabelled split, change it."""
        return [[str(folder / name), len(self.segment(c).timestamps),
                 *([] if self.segment(c).labelled else ["unlabelled"])] for c, (folder, name) in enumerate(self.contexts)]

    def sensor(self) -> tuple[dict[str, Any], list[InputSpan]]:
        """``{"laser", "segments": [{path, frames, context_name, calibrations}]}`` as ``WaymoSource`` describes
        segments (``path``: the split folder joined with the context name; ``"labels": False`` for a context of a
        split without ``lidar_box``, WOD's testing split; ``lidars`` beside TOP's as ``WaymoSource`` lists them), and
        the calibration files read."""
        out, spans = [], []
        for c, (folder, name) in enumerate(self.contexts):
            segment = self.segment(c)
            calibrations = segment.calibrations()
            out.append({"path": str(segment.path), "frames": len(segment.timestamps), "context_name": name,
                        "calibrations": {laser: waymo._calibration_dict(calibration)
                                         for laser, calibration in sorted(calibrations.items())},
                        **({} if segment.labelled else {"labels": False})})
            spans.append(InputSpan(str(segment.files["lidar_calibration"].path)))
        described = {"laser": self.laser, "segments": out}
        if self.lidars != (self.laser,):
            described["lidars"] = list(self.lidars)
        return described, spans


def source(config: "ConvertConfig", sensor: dict[str, Any] | None = None, threads: int = 0):
    """The conversion source of the inputs' form: ``WaymoV2Source`` for split folders, else ``WaymoSource``."""
    return (WaymoV2Source if is_v2(config.inputs) else waymo.WaymoSource)(config, sensor, threads)


def reader(path: Path, split: str, drop_nonfinite: bool):
    """The frames of one input: a v1 segment, or every context of a v2 split folder."""
    if not Path(path).is_dir():
        return waymo.ADAPTER.reader(path, split, drop_nonfinite)
    from ..io.waymo_v2 import WaymoV2Split  # pyarrow loads only for v2 input

    return WaymoV2Split(path)


def view(path: Path, index: int, request: ViewRequest) -> ViewFrame:
    """Frame ``index`` (numbered through the contexts of a split folder) as the v1 adapter shows a segment's."""
    split = request.split if request.split is not None else default_split([path])
    return waymo.view_frames(reader(path, "", False), path, index, dataclasses.replace(request, split=split))


ADAPTER = dataclasses.replace(
    waymo.ADAPTER,
    description="a Waymo .tfrecord segment or v2 split folder",
    detect=detect,
    check_options=check_options,
    source=source,
    reader=reader,
    default_split=default_split,
    view=view,
)
