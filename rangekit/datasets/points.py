"""Generic point-cloud datasets: frames that are each a sensor-frame cloud, optionally with rings and boxes.

Two layers:

* :class:`PointFrames`, what a point-cloud dataset supplies. A subclass
  gives only ``len``, ``frame_id(i)``, ``read(i)`` -> :class:`PointFrame`
  (the cloud, its ring column or None, its boxes or None) and ``spans(i)``
  (the bytes frame ``i`` is made from, for resumes). :class:`FileFrames`
  reads folders or lists of ``.bin`` / ``.npy`` / ``.pcd`` / ``.ply`` files
  (:mod:`rangekit.io.points`) with optional per-frame labels; a ROS 2 bag
  reader is another subclass.
* Everything else, shared by every such dataset: the laser model
  (:func:`laser_model`: rows from the ring column through
  :mod:`rangekit.calibration.ring_fit` when every frame it reads has one,
  else the Hough estimator), :func:`frame_sample` (the one frame -> Sample
  step), the conversion source :class:`PointCloudSource` (a dataset's source
  is a subclass whose ``open_frames(config)`` returns its frames) and
  :func:`view_point_frame` for the viewer.

The ``points`` adapter (``rangekit convert points DIR|FILES --columns ...``)
is :class:`FileFrames` under this machinery; its input options (``columns``,
``point_dtype``, ``labels``, ``calib``) live in the conversion config's
``input_options``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from ..assembly import assemble
from ..boxes import Boxes
from ..calibration.hough import HoughAccumulator
from ..calibration.ring_fit import fit_rings, ring_order
from ..class_map import IGNORE, ClassMap
from ..errors import ConfigError, EstimationError, InputError
from ..fingerprints import InputSpan
from ..frame import Frame
from ..io.box_json import read_box_json
from ..io.kitti import read_calib, read_labels
from ..io.points import MAX_RINGS, SUFFIXES, PointCloud, PointLayout, read_points
from ..quality import max_row_points, measured_shot_grid
from ..sample import Sample
from ..sensor import LaserIntrinsics
from ..targets import build_sample, keep_difficulty
from .base import (
    DatasetAdapter,
    SampleOptions,
    ViewFrame,
    ViewRequest,
    check_index,
    estimate_from_scans,
    frame_stats,
    read_first_scans,
    stats_text,
)

if TYPE_CHECKING:
    from ..convert.config import ConvertConfig

NAME = "points"
CLASS_MAP = ClassMap({"Car": 1, "Pedestrian": 2, "Cyclist": 3}, unknown=IGNORE)
"""Default: Car 1, Pedestrian 2, Cyclist 3 (KITTI's names); every other class ignored (-1)."""


# ------------------------------------------------------------------ frames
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
        return read_labels(label, read_calib(calib))[0]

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


# ------------------------------------------------------------- laser model
@dataclass
class LaserModel:
    """The intrinsics, ``rings[row]`` (the ring number of each row, None: rows from the geometry), the
    Hough accumulator (None for a ring fit or a file), the frames tried and how many were used."""

    intrinsics: LaserIntrinsics
    rings: np.ndarray | None
    accumulator: HoughAccumulator | None
    tried: list[int]
    used: int

    def sensor(self, origin: str) -> dict[str, Any]:
        """The conversion's sensor description: ``intrinsics``, ``origin`` and, from a ring column, ``rings``."""
        out: dict[str, Any] = {"intrinsics": self.intrinsics.to_dict(), "origin": origin}
        if self.rings is not None:
            out["rings"] = [int(v) for v in self.rings]
        return out


def laser_model(frames: PointFrames, count: int, num_frames: int, num_lasers: int | None = None,
                skip_bad: bool = False, intrinsics: LaserIntrinsics | None = None) -> LaserModel:
    """The laser model from the first ``num_frames`` readable of ``count`` frames (or ``intrinsics`` given).

    When every frame read carries a ring column, rows come from it: the ring
    fit gives the lines and shot grid (with ``intrinsics`` given, the rings
    are only ordered by their measured inclination, and their count must be
    the file's laser count). Otherwise the Hough estimator finds the lasers.
    A frame that raises ``InputError`` fails the estimate, or with
    ``skip_bad`` is passed over.
    """
    clouds, tried = read_first_scans(lambda i: frames.read(i).cloud, count, num_frames, skip_bad, frames.root)
    used = len(clouds)
    rings_known = all(c.ring is not None for c in clouds)
    if intrinsics is not None:
        rings = None
        if rings_known:
            rings = ring_order([(c.points, c.ring) for c in clouds])
            if len(rings) != intrinsics.num_lasers:
                raise InputError(f"the ring column holds {len(rings)} rings, the intrinsics file {intrinsics.num_lasers} "
                                 "lasers", frames.root)
        return LaserModel(intrinsics, rings, None, tried, used)
    if rings_known:
        fit = fit_rings([(c.points, c.ring) for c in clouds], num_lasers)
        return LaserModel(fit.intrinsics, fit.rings, None, tried, used)
    hough = estimate_from_scans(lambda i: clouds[i].points, len(clouds), len(clouds), num_lasers)[0]
    return LaserModel(hough.intrinsics, None, hough.accumulator, tried, used)


def ring_rows(ring: np.ndarray, rings: list[int] | np.ndarray) -> np.ndarray:
    """Each point's row from its ring number, ``rings[row]`` being each row's ring; an ``InputError`` for a ring
    the laser model did not see."""
    lookup = np.full(MAX_RINGS, -1, dtype=np.int64)
    lookup[np.asarray(rings, dtype=np.int64)] = np.arange(len(rings))
    rows = lookup[ring]
    unseen = rows < 0
    if unseen.any():
        missing = np.unique(ring[unseen])
        raise InputError(f"{int(unseen.sum())} points carry ring{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(map(str, missing[:8]))}, which the laser model's frames did not hold (it has "
                         f"{len(rings)} rings); estimate it from more frames (--intrinsics-frames) or pass --intrinsics")
    return rows


# -------------------------------------------------------- frame -> Sample
def frame_sample(frame: PointFrame, intrinsics: LaserIntrinsics, rings: list[int] | None, options: SampleOptions,
                 source: str, dataset: str = NAME) -> tuple[Sample, dict[str, int]]:
    """Frame -> (training Sample, stats): assembled into a range image (rows from the ring column where the
    laser model has ``rings``), with box targets; ``source`` and ``dataset`` go into the metadata.

    The stats are the assembly's point counts, the ``boxes/<class>`` counts
    and ``max_row_points`` (the quality gates' row fill).
    """
    rows = None
    if rings is not None and frame.cloud.ring is not None:
        rows = ring_rows(frame.cloud.ring, rings)
    image = assemble(frame.cloud.points, intrinsics, width=options.width, fov=options.fov, layers=options.layers,
                     rows=rows)
    boxes = frame.boxes if frame.boxes is not None else Boxes.empty()
    meta = {"frame_id": frame.frame_id, "dataset": dataset, "split": options.split, "source": source}
    sample = build_sample(image, boxes, options.class_map, meta, keep_difficulty)
    return sample, {**frame_stats(image, boxes.class_names), "max_row_points": max_row_points(image)}


# ------------------------------------------------------- conversion source
class PointCloudSource:
    """The conversion frame source of a point-cloud dataset; subclasses override :meth:`open_frames` only.

    The sensor description is ``{"intrinsics", "origin"}`` plus ``rings``
    when rows come from a ring column (see :func:`laser_model`).
    """

    def __init__(self, config: "ConvertConfig", sensor: dict[str, Any] | None = None, threads: int = 0):
        self.config = config
        self.frames = self.open_frames(config)
        self.split = config.split
        self.options = config.sample_options(self.split)
        n = len(self.frames)
        self.count = n if config.limit <= 0 else min(config.limit, n)
        self._intrinsics: tuple[dict[str, Any], LaserIntrinsics] | None = None

    @classmethod
    def open_frames(cls, config: "ConvertConfig") -> PointFrames:
        """The dataset's frames from the config (``inputs``, ``input_options``, ``drop_nonfinite``)."""
        options = points_options(config.input_options)
        return FileFrames(config.inputs, PointLayout.parse(options["columns"], options["point_dtype"]),
                          options["labels"], options["calib"], config.drop_nonfinite)

    def __len__(self) -> int:
        return self.count

    def frame_id(self, index: int) -> str:
        return self.frames.frame_id(index)

    def source_path(self, index: int) -> str:
        return self.frames.source_path(index)

    def skipped(self) -> list[dict[str, str]]:
        return []

    def frame_inputs(self, index: int) -> list[InputSpan]:
        return self.frames.spans(index)

    def sensor_stage(self) -> str | None:
        first = min(self.config.intrinsics_frames, len(self))
        if self.config.intrinsics != "auto":
            return None
        return f"estimating the laser intrinsics from the first {first} frames"

    def sensor(self) -> tuple[dict[str, Any], list[InputSpan]]:
        """The laser model (:func:`laser_model`) and the inputs it came from (the file, and every frame tried)."""
        choice = self.config.intrinsics
        given = None if choice == "auto" else LaserIntrinsics.from_json(Path(choice))
        first = min(self.config.intrinsics_frames, len(self))
        try:
            model = laser_model(self.frames, len(self), first, self.config.num_lasers, self.config.skip_bad, given)
        except EstimationError as exc:
            raise EstimationError(f"{self.frames.root}: the laser intrinsics cannot be estimated from the first {first} "
                                  f"frames: {exc}; pass --intrinsics FILE with this sensor's calibration, or check "
                                  "that these are scans of a spinning lidar") from None
        spans = [span for i in model.tried for span in self.frames.spans(i)[:1]]
        origin = f"loaded from {choice}" if given is not None else f"estimated from the first {model.used} frames"
        if model.rings is not None:
            origin += f"; rows from the ring column ({len(model.rings)} rings)"
        if given is not None:
            spans = [InputSpan(choice)] + (spans if model.rings is not None else [])
        return model.sensor(origin), spans

    def sensor_layout(self, tried: int) -> list[str]:
        """What decides which inputs ``sensor()`` reads: the intrinsics file and the ids of the first frames."""
        count = max(0, tried - (self.config.intrinsics != "auto"))
        ids = [self.frames.frame_id(i) for i in range(min(count, len(self)))]
        return ([self.config.intrinsics] if self.config.intrinsics != "auto" else []) + ids

    def shots_per_revolution(self, sensor: dict[str, Any]) -> int | None:
        return measured_shot_grid(self.intrinsics(sensor))

    def intrinsics(self, sensor: dict[str, Any]) -> LaserIntrinsics:
        """``sensor``'s LaserIntrinsics, kept between frames (its row lookup table costs more than a frame)."""
        if self._intrinsics is None or self._intrinsics[0] != sensor["intrinsics"]:
            self._intrinsics = (sensor["intrinsics"], LaserIntrinsics.from_dict(sensor["intrinsics"]))
        return self._intrinsics[1]

    def sample(self, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
        """Frame ``index`` read and made a training sample by :func:`frame_sample`."""
        frame = self.frames.read(index)
        return frame_sample(frame, self.intrinsics(sensor), sensor.get("rings"), self.options,
                            self.frames.source_name(index), self.config.dataset)


# -------------------------------------------------------------------- view
def view_point_frame(frames: PointFrames, index: int, request: ViewRequest, adapter: DatasetAdapter) -> ViewFrame:
    """Frame ``index`` of ``frames`` as conversion makes it; the laser model loaded from ``request.intrinsics``
    or fitted to this frame alone (rows from its ring column where it has one)."""
    check_index(index, len(frames), frames.root)
    frame = frames.read(index)
    given = None if request.intrinsics is None else LaserIntrinsics.from_json(request.intrinsics)
    model = laser_model(_One(frames, index, frame), 1, 1, intrinsics=given)
    where = f"loaded from {request.intrinsics}" if given is not None else "estimated from this frame alone"
    if model.rings is not None:
        where += f"; rows from the ring column ({len(model.rings)} rings)"
    split = request.split if request.split is not None else frames.split
    options = adapter.sample_options(split=split, width=request.width, fov=request.fov, layers=request.layers)
    rings = None if model.rings is None else [int(v) for v in model.rings]
    sample, _ = frame_sample(frame, model.intrinsics, rings, options, frames.source_name(index), adapter.name)
    rows = sample_rows(frame, model.intrinsics, rings, sample.meta["full_width"])
    boxes = frame.boxes if frame.boxes is not None else Boxes.empty()
    return ViewFrame(sample, frame.cloud.points, rows, boxes.params, boxes.class_names, frame.source,
                     {"frame id": frame.frame_id, "intrinsics": where, "assembly": stats_text(sample.meta["stats"])},
                     model.intrinsics, model.accumulator)


def sample_rows(frame: PointFrame, intrinsics: LaserIntrinsics, rings, width: int) -> np.ndarray:
    """Each point's laser row as :func:`frame_sample` assigns it."""
    if rings is not None and frame.cloud.ring is not None:
        return ring_rows(frame.cloud.ring, rings)
    return intrinsics.assign(frame.cloud.points, width)[0]


class _One(PointFrames):
    """One frame already read, as a one-frame dataset (the viewer fits its laser model to it alone)."""

    def __init__(self, frames: PointFrames, index: int, frame: PointFrame):
        self.root, self.split, self._frame, self._spans = frames.root, frames.split, frame, frames.spans(index)

    def __len__(self) -> int:
        return 1

    def frame_id(self, index: int) -> str:
        return self._frame.frame_id

    def read(self, index: int) -> PointFrame:
        return self._frame

    def spans(self, index: int) -> list[InputSpan]:
        return self._spans


# --------------------------------------------------------------- options
POINTS_OPTIONS: dict[str, Any] = {"columns": ["x", "y", "z", "intensity"], "point_dtype": "float32", "labels": None,
                                  "calib": None}
"""The ``points`` dataset's input options and their defaults (KITTI's 4 float32 columns, no labels)."""


def points_options(given: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``points`` input options, complete and normalised (columns a list, paths absolute); a
    ``ConfigError`` for an unknown option or a bad layout."""
    given = dict(given or {})
    unknown = sorted(set(given) - set(POINTS_OPTIONS))
    if unknown:
        raise ConfigError(f"the points dataset takes no option {', '.join(unknown)} (it takes: "
                          f"{', '.join(POINTS_OPTIONS)})")
    options = {**POINTS_OPTIONS, **{k: v for k, v in given.items() if v is not None}}
    layout = PointLayout.parse(options["columns"], options["point_dtype"])
    options["columns"], options["point_dtype"] = list(layout.columns), layout.dtype
    for key in ("labels", "calib"):
        if options[key] is not None:
            options[key] = str(Path(options[key]).expanduser().resolve())
    return options


def detect(path: Path) -> bool:
    """A ``.npy``, ``.pcd`` or ``.ply`` file, or a folder of point-cloud files (a KITTI ``.bin`` is KITTI's)."""
    if path.is_file():
        return path.suffix.lower() in (".npy", ".pcd", ".ply")
    return path.is_dir() and any(p.suffix.lower() in SUFFIXES for p in path.iterdir())


def check_options(config: "ConvertConfig") -> None:
    """Nothing beyond the input options (``points_options``, run by the config): any number of inputs."""


def view(path: Path, index: int, request: ViewRequest) -> ViewFrame:
    options = points_options(request.input_options)
    frames = FileFrames([path], PointLayout.parse(options["columns"], options["point_dtype"]), options["labels"],
                        options["calib"])
    return view_point_frame(frames, index, request, ADAPTER)


def open_scans(inputs: list[Path], options: Mapping[str, Any] | None, drop_nonfinite: bool) -> FileFrames:
    """The inputs as frames with these input options (``rangekit calibrate``, the library)."""
    options = points_options(options)
    return FileFrames(list(inputs), PointLayout.parse(options["columns"], options["point_dtype"]), options["labels"],
                      options["calib"], drop_nonfinite)


ADAPTER = DatasetAdapter(
    name=NAME,
    description="point-cloud files (.bin with --columns, .npy, .pcd, .ply) or folders of them",
    class_map=CLASS_MAP,
    difficulty=keep_difficulty,
    detect=detect,
    check_options=check_options,
    source=PointCloudSource,
    reader=lambda path, split, drop_nonfinite: open_scans([path], None, drop_nonfinite),
    default_split=lambda inputs: (inputs[0] if Path(inputs[0]).is_dir() else Path(inputs[0]).parent).name,
    difficulty_names={-1: "unknown"},
    view=view,
    open_scans=open_scans,
    input_options=points_options,
)
