"""The KITTI object dataset's adapter: ``velodyne/*.bin`` scans, ``label_2`` boxes, ``calib`` files.

A KITTI scan is a raw point cloud: its frames become range images through
the laser intrinsics (loaded from a file or estimated from the first scans)
and :func:`rangekit.assembly.assemble`. :func:`frame_sample` is the one
frame -> Sample step of conversion, the viewer and the library.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..assembly import assemble
from ..errors import ConfigError, EstimationError
from ..fingerprints import InputSpan
from ..frame import Frame
from ..boxes import Boxes
from ..io.kitti import DIFFICULTY_NAMES, KittiDataset, read_velodyne
from ..quality import max_row_points
from ..sample import Sample
from ..sensor import LaserIntrinsics
from ..class_map import IGNORE, ClassMap
from ..targets import build_sample, keep_difficulty
from .base import (
    DatasetAdapter,
    EstimatedSensorSource,
    SampleOptions,
    ViewFrame,
    ViewRequest,
    check_index,
    estimate_from_scans,
    frame_stats,
    stats_text,
)

if TYPE_CHECKING:
    from ..convert.config import ConvertConfig

NAME = "kitti"
CLASS_MAP = ClassMap(
    {"Car": 1, "Pedestrian": 2, "Cyclist": 3, "Van": IGNORE, "Truck": IGNORE, "Person_sitting": IGNORE, "Tram": IGNORE, "Misc": IGNORE}
)
"""KITTI default: Car 1, Pedestrian 2, Cyclist 3; Van, Truck, Person_sitting, Tram, Misc ignored (-1)."""


def detect(path: Path) -> bool:
    """A ``.bin`` scan, or a KITTI object root or split folder (holding ``velodyne/``)."""
    if path.is_file():
        return path.suffix.lower() == ".bin"
    return any((path / sub / "velodyne").is_dir() for sub in (".", "training", "testing"))


def check_options(config: "ConvertConfig") -> None:
    """A KITTI conversion reads one dataset root."""
    if len(config.inputs) != 1:
        raise ConfigError(f"kitti conversion takes one dataset root, got {len(config.inputs)} inputs")


def source_name(frame: Frame, split_root: Path) -> str:
    """The frame's scan relative to the folder above its split (``training/velodyne/000000.bin``).

    Where the data sits never changes a shard.
    """
    return Path(frame.source).relative_to(split_root.parent).as_posix()


def frame_sample(frame: Frame, intrinsics: LaserIntrinsics, options: SampleOptions,
                 source: str) -> tuple[Sample, dict[str, int]]:
    """Frame -> (training Sample, stats): assembled with ``intrinsics`` into a range image, with box targets.

    ``source`` is the scan's name in the metadata (:func:`source_name`).
    The stats are the assembly's point counts, the ``boxes/<class>`` counts
    and ``max_row_points`` (the quality gates' row fill).
    """
    image = assemble(frame.points, intrinsics, width=options.width, fov=options.fov, layers=options.layers)
    meta = {"frame_id": frame.frame_id, "dataset": NAME, "split": options.split, "source": source}
    sample = build_sample(image, frame.boxes, options.class_map, meta, keep_difficulty)
    return sample, {**frame_stats(image, frame.boxes.class_names), "max_row_points": max_row_points(image)}


def _view_frame(path: Path, index: int) -> tuple[Frame, KittiDataset | None]:
    """The frame to view, and the dataset it belongs to (None for a lone scan outside a KITTI layout)."""
    if path.is_dir():
        ds = KittiDataset(path)
        check_index(index, len(ds), path)
        return ds[index], ds
    # A .bin inside a KITTI layout (.../velodyne/NNNNNN.bin) gets its labels and calibration.
    split = path.parent.parent
    if path.parent.name == "velodyne" and (split / "calib" / f"{path.stem}.txt").is_file():
        ds = KittiDataset(split)
        if path.stem in ds.frame_ids:
            return ds[ds.frame_ids.index(path.stem)], ds
    return Frame(frame_id=path.stem, points=read_velodyne(path), boxes=Boxes.empty(), source=str(path)), None


def view(path: Path, index: int, request: ViewRequest) -> ViewFrame:
    """Frame ``index`` of a KITTI root (or the scan ``path``), assembled as conversion assembles it.

    The laser intrinsics are loaded from ``request.intrinsics`` or estimated
    from this frame alone (with the Hough accumulator, for the viewer).
    """
    frame, ds = _view_frame(path, index)
    if request.intrinsics is not None:
        intrinsics, accumulator = LaserIntrinsics.from_json(request.intrinsics), None
        where = f"loaded from {request.intrinsics}"
    else:
        result = estimate_from_scans(lambda _: frame.points, 1, 1, where=frame.source)[0]
        intrinsics, accumulator, where = result.intrinsics, result.accumulator, "estimated from this frame alone"
    split = request.split if request.split is not None else (ds.split if ds else "")
    options = ADAPTER.sample_options(split=split, width=request.width, fov=request.fov, layers=request.layers)
    name = source_name(frame, ds.root) if ds else Path(frame.source).name
    sample, _ = frame_sample(frame, intrinsics, options, name)
    return ViewFrame(sample, frame.points, intrinsics.assign(frame.points, sample.meta["full_width"])[0],
                     frame.boxes.params, frame.boxes.class_names, frame.source,
                     {"frame id": frame.frame_id, "intrinsics": where, "assembly": stats_text(sample.meta["stats"])},
                     intrinsics, accumulator)


class KittiSource(EstimatedSensorSource):
    """A KITTI object split (``config.inputs[0]``) for conversion; frames in sorted frame-id order."""

    def __init__(self, config: "ConvertConfig", sensor: dict[str, Any] | None = None, threads: int = 0):
        self.config = config
        self.ds = KittiDataset(config.inputs[0], split=config.split, drop_nonfinite=config.drop_nonfinite)
        self.split = self.ds.split
        self.options = config.sample_options(self.split)
        n = len(self.ds)
        self.count = n if config.limit <= 0 else min(config.limit, n)

    def __len__(self) -> int:
        return self.count

    def frame_id(self, index: int) -> str:
        return self.ds.frame_ids[index]

    def source_path(self, index: int) -> str:
        return str(self.ds.velodyne_path(index))

    def skipped(self) -> list[dict[str, str]]:
        return []

    def frame_inputs(self, index: int) -> list[InputSpan]:
        """The scan, and the calibration and label files (present or not) of frame ``index``."""
        frame_id = self.ds.frame_ids[index]
        spans = [InputSpan(str(self.ds.velodyne_path(index))), InputSpan(str(self.ds.root / "calib" / f"{frame_id}.txt"))]
        if self.ds.has_labels:
            spans.append(InputSpan(str(self.ds.root / "label_2" / f"{frame_id}.txt")))
        return spans

    def sensor_stage(self) -> str | None:
        """What ``sensor()`` is about to do when it takes a while (estimating), for progress displays."""
        if self.config.intrinsics != "auto":
            return None
        return f"estimating the laser intrinsics from the first {min(self.config.intrinsics_frames, len(self))} frames"

    def sensor(self) -> tuple[dict[str, Any], list[InputSpan]]:
        """``{"intrinsics": LaserIntrinsics dict}`` loaded from a file or estimated from the first frames,
        and the files it came from (the intrinsics file, or every scan tried for the estimate)."""
        choice = self.config.intrinsics
        if choice != "auto":
            return {"intrinsics": LaserIntrinsics.from_json(Path(choice)).to_dict(), "origin": str(choice)}, [InputSpan(choice)]
        try:
            result, tried, used = estimate_from_scans(self.ds.scan, len(self), self.config.intrinsics_frames,
                                                      self.config.num_lasers, self.config.skip_bad, self.ds.root)
        except EstimationError as exc:
            raise EstimationError(f"{self.ds.root}: the laser intrinsics cannot be estimated from the first "
                                  f"{min(self.config.intrinsics_frames, len(self))} scans: {exc}; pass --intrinsics "
                                  "FILE with this sensor's calibration, or check that these are scans of a spinning "
                                  "lidar") from None
        spans = [InputSpan(str(self.ds.velodyne_path(i))) for i in tried]
        return {"intrinsics": result.intrinsics.to_dict(), "origin": f"estimated from the first {used} frames"}, spans

    def sensor_layout(self, tried: int) -> list[str]:
        """What decides which inputs ``sensor()`` reads: the intrinsics file, or the ids of the first ``tried``
        frames (a frame added among them changes the estimate)."""
        if self.config.intrinsics != "auto":
            return [self.config.intrinsics]
        return list(self.ds.frame_ids[:tried])


    def sample(self, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
        """Frame ``index`` read and made a training sample by :func:`frame_sample`."""
        frame = self.ds[index]
        return frame_sample(frame, self.intrinsics(sensor), self.options, source_name(frame, self.ds.root))


ADAPTER = DatasetAdapter(
    name=NAME,
    description="a KITTI object root (holding training/velodyne/NNNNNN.bin) or a KITTI .bin scan",
    class_map=CLASS_MAP,
    difficulty=keep_difficulty,
    detect=detect,
    check_options=check_options,
    source=KittiSource,
    reader=lambda path, split, drop_nonfinite: KittiDataset(path, split=split, drop_nonfinite=drop_nonfinite),
    default_split=lambda inputs: "training",
    difficulty_names=DIFFICULTY_NAMES,
    view=view,
)
