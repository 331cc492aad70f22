"""What a point-cloud dataset supplies: numbered frames, each a sensor-frame cloud with optional ring and boxes.

:class:`PointFrames` is the base: a subclass gives only ``len``,
``frame_id(i)``, ``read(i)`` -> :class:`PointFrame` (the cloud, its ring
column or None, its boxes or None) and ``spans(i)`` (the bytes frame ``i``
is made from, for resumes), and sets ``root`` and ``split``.
:class:`FileFrames` reads folders or lists of ``.bin`` / ``.npy`` / ``.pcd``
/ ``.ply`` files (:mod:`rangekit.io.points`) with optional per-frame labels;
a ROS 2 bag reader is another subclass. Everything made from frames (the
laser model, samples, the conversion source, the viewer) is in
:mod:`rangekit.datasets.point_source`.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..boxes import Boxes
from ..errors import ConfigError, InputError
from ..fingerprints import InputSpan
from ..frame import Frame
from ..io.box_json import read_box_json
from ..io.kitti import read_calib, read_labels
from ..io.points import SUFFIXES, PointCloud, PointLayout, read_points


@dataclass
class PointFrame:
    """One frame: ``cloud`` (sensor-frame points and their ring numbers or None), ``boxes`` in the sensor
    frame (None: the dataset has no labels), ``frame_id`` and ``source`` (the file or message it came from)."""

    frame_id: str
    cloud: PointCloud
    boxes: Boxes | None
    source: str


class PointFrames(ABC):
    """A point-cloud dataset as numbered frames (see the module docstring).

    Subclasses set ``root`` (the path errors name when no frame is at fault)
    and ``split`` (named in the samples' metadata) and implement the four
    abstract methods. Indexing gives :class:`~rangekit.frame.Frame` and
    ``scan(i)`` the points alone, as ``rangekit inspect`` and
    ``rangekit calibrate`` read datasets.
    """

    root: Path
    split: str = ""

    @abstractmethod
    def __len__(self) -> int:
        """How many frames."""

    @abstractmethod
    def frame_id(self, index: int) -> str:
        """Frame ``index``'s id (unique within the dataset)."""

    @abstractmethod
    def read(self, index: int) -> PointFrame:
        """Frame ``index``: its checked cloud and ring, and its boxes; ``InputError`` naming the file on bad input."""

    @abstractmethod
    def spans(self, index: int) -> list[InputSpan]:
        """The bytes frame ``index`` is made from (its cloud first), for resumed conversions."""

    def source_path(self, index: int) -> str:
        """The file (or message) frame ``index`` comes from, for error messages and the manifest."""
        return self.spans(index)[0].path

    def source_name(self, index: int) -> str:
        """Frame ``index``'s source in the samples' metadata: where the data sits never changes a shard."""
        return Path(self.source_path(index)).name

    def scan(self, index: int) -> np.ndarray:
        """Frame ``index``'s points alone, (N, 4) float32 x, y, z, intensity in the sensor frame."""
        return self.read(index).cloud.points

    def __getitem__(self, index: int) -> Frame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        frame = self.read(index % len(self))
        return Frame(frame_id=frame.frame_id, points=frame.cloud.points,
                     boxes=frame.boxes if frame.boxes is not None else Boxes.empty(), source=frame.source,
                     extras={} if frame.cloud.ring is None else {"ring": frame.cloud.ring})


def frame_id_of(path: Path) -> str:
    """A file's frame id: its name without the point-cloud suffix (and nuScenes' ``.pcd`` before ``.bin``)."""
    name = path.name
    for suffix in SUFFIXES:
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
            break
    return name[:-4] if name.lower().endswith(".pcd") else name


class FileFrames(PointFrames):
    """Point-cloud files as frames: each input a folder (its point-cloud files, sorted by name) or a file.

    ``layout`` names raw ``.bin`` / 2-D ``.npy`` columns; ``labels`` a folder
    holding ``FRAME_ID.json`` (:mod:`rangekit.io.box_json`) or
    ``FRAME_ID.txt`` (KITTI ``label_2`` rows, which need ``calib``: one KITTI
    calibration file, or a folder of ``FRAME_ID.txt``); None: no labels.
    """

    def __init__(self, inputs: list[str | Path], layout: PointLayout | None = None, labels: str | Path | None = None,
                 calib: str | Path | None = None, drop_nonfinite: bool = False):
        if not inputs:
            raise ConfigError("no inputs given")
        self.layout = layout or PointLayout()
        self.drop_nonfinite = drop_nonfinite
        self.files: list[Path] = []
        self._names: list[str] = []
        for given in map(Path, inputs):
            found = _point_files(given)
            self.files += found
            self._names += [f"{given.name}/{f.name}" if given.is_dir() else f.name for f in found]
        first = Path(inputs[0])
        self.root = first if first.is_dir() else first.parent
        self.split = self.root.name
        self.ids = [frame_id_of(f) for f in self.files]
        seen: dict[str, Path] = {}
        for frame_id, path in zip(self.ids, self.files):
            if frame_id in seen:
                raise InputError(f"two inputs have the frame id {frame_id!r} ({seen[frame_id]} and {path}); frame ids "
                                 "(file names without the suffix) must be unique", path)
            seen[frame_id] = path
        self.labels = None if labels is None else Path(labels)
        self.calib = None if calib is None else Path(calib)
        if self.labels is not None and not self.labels.is_dir():
            raise InputError("the labels folder does not exist" if not self.labels.exists() else "labels must be a folder "
                             "of FRAME_ID.json or FRAME_ID.txt files", self.labels)
        if self.calib is not None and not self.calib.exists():
            raise InputError("the calibration file or folder does not exist", self.calib)

    def __len__(self) -> int:
        return len(self.files)

    def frame_id(self, index: int) -> str:
        return self.ids[index]

    def source_path(self, index: int) -> str:
        return str(self.files[index])

    def source_name(self, index: int) -> str:
        return self._names[index]

    def label_path(self, index: int) -> Path | None:
        """Frame ``index``'s label file: ``FRAME_ID.json`` where it exists, else ``FRAME_ID.txt``; None without labels."""
        if self.labels is None:
            return None
        json_path = self.labels / f"{self.ids[index]}.json"
        return json_path if json_path.exists() else self.labels / f"{self.ids[index]}.txt"

    def calib_path(self, index: int) -> Path | None:
        """The calibration KITTI-format labels of frame ``index`` need (None: none given)."""
        if self.calib is None:
            return None
        return self.calib / f"{self.ids[index]}.txt" if self.calib.is_dir() else self.calib

    def spans(self, index: int) -> list[InputSpan]:
        """The cloud, and the label file (present or not) and its calibration where labels are given."""
        spans = [InputSpan(str(self.files[index]))]
        label = self.label_path(index)
        if label is not None:
            spans.append(InputSpan(str(label)))
            calib = self.calib_path(index)
            if label.suffix == ".txt" and calib is not None:
                spans.append(InputSpan(str(calib)))
        return spans

    def read(self, index: int) -> PointFrame:
        cloud = read_points(self.files[index], self.layout, self.drop_nonfinite)
        return PointFrame(self.ids[index], cloud, self._boxes(index), str(self.files[index]))

    def _boxes(self, index: int) -> Boxes | None:
        label = self.label_path(index)
        if label is None:
            return None
        if label.suffix == ".json":
            return read_box_json(label)
        if not label.is_file():
            raise InputError(f"no label file for frame {self.ids[index]!r}: expected {label.stem}.json or "
                             f"{label.name} in the labels folder", label)
        calib = self.calib_path(index)
        if calib is None:
            raise InputError("KITTI-format labels need a calibration (--calib FILE or FOLDER): their boxes are in "
                             "camera coordinates", label)
        return read_labels(label, read_calib(calib))[0]  # which refuses sizes and locations beyond 1000 m

    def __repr__(self) -> str:
        return f"FileFrames({str(self.root)!r}, {len(self)} frames, {self.layout.describe()})"


def _point_files(path: Path) -> list[Path]:
    """A folder's point-cloud files sorted by name, or the file itself; an ``InputError`` when there are none."""
    if path.is_dir():
        found = sorted(p for p in path.iterdir() if p.suffix.lower() in SUFFIXES and p.is_file())
        if not found:
            raise InputError(f"the folder holds no point-cloud files ({', '.join(SUFFIXES)})", path)
        return found
    if not path.exists():
        raise InputError("no such file or folder", path)
    if path.suffix.lower() not in SUFFIXES:
        raise InputError(f"unsupported point-cloud file {path.suffix or '(no extension)'!r} (expected "
                         f"{', '.join(SUFFIXES)})", path)
    return [path]
