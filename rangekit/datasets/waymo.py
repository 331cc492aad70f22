"""The Waymo Open Dataset (v1 perception ``.tfrecord`` segments) adapter.

Waymo frames come as the lidars' own range images: the sample is the
chosen laser's first return (the sensor's native columns, vehicle frame)
with the second return as its extra layer, cropped to the field of view;
at another width both returns are re-assembled (``waymo_width``).
:func:`frame_sample` is the one frame -> Sample step of conversion, the
viewer and the library (``WaymoFrame.sample``); :func:`lidars_sample` joins
several lidars' samples into one (``--lidars``, ``rangekit.multi_image``).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..assembly import crop_columns, fov_columns
from ..boxes import Boxes
from ..errors import ConfigError, InputError
from ..fingerprints import InputSpan
from ..io.waymo import WaymoFrame, WaymoSegment
from ..io.waymo.frame import LASER_IDS
from ..io.waymo.segment import waymo_difficulty
from ..multi_image import join_images
from ..range_image import RangeImage
from ..sample import Sample
from ..class_map import IGNORE, ClassMap
from ..targets import build_sample
from .base import DatasetAdapter, SampleOptions, ViewFrame, ViewRequest, check_index, frame_stats
from .waymo_width import parse_widths, reassemble, width_of

if TYPE_CHECKING:
    from ..convert.config import ConvertConfig

NAME = "waymo"
LASER = "TOP"
TOP_COLUMNS = 2650
"""The TOP lidar's shots per revolution in WOD v1: the only width its range images come at."""
CLASS_MAP = ClassMap({"Vehicle": 1, "Pedestrian": 2, "Cyclist": 3, "Sign": 4, "Unknown": IGNORE})
"""Waymo default: Vehicle 1, Pedestrian 2, Cyclist 3, Sign 4; Unknown ignored (-1)."""


def difficulty(boxes: Boxes, box_points: np.ndarray) -> np.ndarray:
    """WOD LEVEL_1 / LEVEL_2 (1 / 2): a labelled LEVEL_2, and every box with at most 5 lidar points, is LEVEL_2.

    The points are the label's ``num_lidar_points_in_box`` where the boxes
    carry it, else the points found inside each box (``box_points``).
    """
    return waymo_difficulty(boxes.difficulty, boxes.attrs.get("num_lidar_points_in_box", box_points))


def detect(path: Path) -> bool:
    """A ``.tfrecord`` (or ``.tfrecord.gz``) segment file."""
    return path.is_file() and (path.suffix.lower() == ".tfrecord" or path.name.endswith(".tfrecord.gz"))


def parse_lidars(lidars) -> tuple[str, ...] | None:
    """``--lidars``: names (a list, or one comma-separated text) in laser order, TOP among them; None for TOP alone.

    A ``ConfigError`` for an unknown name, a name given twice, or a list
    without TOP (its image is the sample's main one).
    """
    if lidars is None:
        return None
    names = [n.strip().upper() for n in (lidars.split(",") if isinstance(lidars, str) else lidars)]
    unknown = [n for n in names if n not in LASER_IDS]
    if unknown:
        raise ConfigError(f"unknown lidar(s) {', '.join(map(repr, unknown))}: the lidars are {', '.join(LASER_IDS)}")
    if len(set(names)) < len(names):
        raise ConfigError(f"lidars {','.join(names)} names a lidar twice")
    if LASER not in names:
        raise ConfigError(f"lidars {','.join(names)} lack {LASER}: the TOP lidar's image is the sample's main one "
                          "(the others are tagged with their names, see docs/format.md)")
    ordered = tuple(sorted(names, key=LASER_IDS.__getitem__))
    return None if ordered == (LASER,) else ordered


def lidars_of(config: "ConvertConfig") -> tuple[str, ...]:
    """The lidars a conversion turns into images: ``config.lidars``, by default the TOP lidar alone."""
    return (LASER,) if config.lidars is None else tuple(config.lidars)


def check_widths(width: int | str, lidars: tuple[str, ...]) -> None:
    """A ``ConfigError`` when a canonical ``LIDAR=N,...`` width sets a lidar that is not among ``lidars``."""
    if isinstance(width, str) and "=" in width:
        unused = [pair.split("=")[0] for pair in width.split(",") if pair.split("=")[0] not in lidars]
        if unused:
            raise ConfigError(f"width {width} sets the {', '.join(unused)} lidar's width, but --lidars "
                              f"converts {','.join(lidars)}")


def check_options(config: "ConvertConfig") -> None:
    """Waymo segments carry their own calibration and beams: the options for raw KITTI scans are refused.

    ``config.lidars`` is put in its one spelling (see :func:`parse_lidars`);
    a ``width`` naming a lidar not converted is refused.
    """
    lidars = parse_lidars(config.lidars)
    config.lidars = None if lidars is None else list(lidars)
    check_widths(config.width, lidars_of(config))
    if config.intrinsics != "auto":
        raise ConfigError("Waymo segments carry their own lidar calibration: intrinsics files are for KITTI scans")
    if config.num_lasers is not None or config.drop_nonfinite:
        raise ConfigError("num_lasers (--num-lasers / --sensor) and drop_nonfinite (--drop-nonfinite) are for raw "
                          "KITTI scans; Waymo range images come checked, at the lidar's own beams")


def frame_sample(frame: WaymoFrame, options: SampleOptions, laser: str = LASER) -> tuple[Sample, dict[str, int]]:
    """Frame -> (training Sample, stats): ``laser``'s returns 1 (image) and 2 (layer), cropped to the fov.

    At another width than the lidar's own (``options.width``, see
    :func:`~rangekit.datasets.waymo_width.parse_widths`) both returns' points
    are re-assembled (:func:`~rangekit.datasets.waymo_width.reassemble`):
    collisions in extra layers by range, capped at ``options.layers``.
    The stats count the points of both returns: ``input``, ``layer0``,
    ``extra_layers``, ``outside_crop``, ``layers`` (re-assembled: the
    assembly's keys), and ``boxes/<class>``.
    """
    first = frame.range_images[(laser, 1)]
    second = frame.range_images.get((laser, 2))
    returns = [first] if second is None or not second.mask.any() else [first, second]
    columns = width_of(options.width, laser)
    if columns not in ("native", first.width):
        cropped = reassemble(returns, frame.calibrations[laser], int(columns), options.fov, options.layers)
    else:
        cropped = native_sample_image(returns, options.fov)
    meta = {"frame_id": frame.frame_id, "dataset": NAME, "split": options.split, "source": Path(frame.source).name,
            "record": frame.record, "context_name": frame.context_name,
            "timestamp_micros": int(frame.timestamp_micros), "pose": np.asarray(frame.pose, dtype=float).tolist()}
    sample = build_sample(cropped, frame.boxes, options.class_map, meta, difficulty)
    return sample, frame_stats(cropped, frame.boxes.class_names)


def lidars_sample(frame: WaymoFrame, options: SampleOptions, lidars: tuple[str, ...] = (LASER,)) -> tuple[Sample, dict[str, int]]:
    """Frame -> (Sample, stats) of several lidars: each one's :func:`frame_sample`, joined (``rangekit.multi_image``).

    TOP's image keeps the plain names; each other lidar's tensors are tagged
    with its name (``range_image/FRONT``, ``target/FRONT/class``) and its
    geometry is in ``meta["lidars"]``; the box list is TOP's. Its stats are
    TOP's and ``<LIDAR>/<key>`` for the others. TOP alone is :func:`frame_sample`.
    """
    if tuple(lidars) == (LASER,):
        return frame_sample(frame, options)
    parts, stats = {}, {}
    for laser in lidars:
        sample, laser_stats = frame_sample(frame, options, laser)
        tag = None if laser == LASER else laser
        parts[tag] = sample
        stats.update(laser_stats if tag is None else
                     {f"{laser}/{key}": value for key, value in laser_stats.items() if not key.startswith("boxes/")})
    return join_images(parts), dict(sorted(stats.items()))


def native_sample_image(returns: list[RangeImage], fov) -> RangeImage:
    """A lidar's returns as WOD gives them: return 1 the image, return 2 (when it holds points) its layer, cropped."""
    first = returns[0]
    image = RangeImage(first.tensor, first.mask, first.point_index, fields=dict(first.fields), layers=returns[1:])
    offset, width = fov_columns(fov, first.width)
    cropped = crop_columns(image, offset, width) if width < first.width else image
    layer0 = int(cropped.mask.sum())
    extra = int(sum(int(layer.mask.sum()) for layer in cropped.layers))
    total = int(sum(int(ret.mask.sum()) for ret in returns))
    cropped.stats = {"input": total, "layer0": layer0, "extra_layers": extra, "outside_crop": total - layer0 - extra,
                     "layers": 1 + len(cropped.layers)}
    return cropped


def view(path: Path, index: int, request: ViewRequest) -> ViewFrame:
    """Frame ``index`` of a segment: the sample of ``request.lidars`` (default TOP) as conversion makes it, every
    laser's points in 3D."""
    return view_frames(WaymoSegment(path), path, index, request)


def view_frames(segment, path: Path, index: int, request: ViewRequest) -> ViewFrame:
    """Frame ``index`` of ``segment`` (a sequence of ``WaymoFrame`` read from ``path``) as ``view`` shows it."""
    lidars = parse_lidars(request.lidars) or (LASER,)
    check_widths(request.width, lidars)
    check_index(index, len(segment), path)
    frame = segment[index]
    missing = [name for name in lidars if (name, 1) not in frame.range_images]
    if missing:
        raise InputError(f"frame has no {', '.join(missing)} lidar range image", path, f"frame {index}")
    split = request.split if request.split is not None else ADAPTER.default_split([path])
    options = ADAPTER.sample_options(split=split, width=request.width, fov=request.fov, layers=request.layers)
    sample, _ = lidars_sample(frame, options, lidars)
    lasers = ", ".join(f"{n}/{r}" for n, r in sorted(frame.range_images))
    return ViewFrame(sample, frame.points[:, :3], None, None, frame.boxes.class_names, f"{path}[{index}]",
                     {"frame id": frame.frame_id, "lasers": lasers})  # five lasers: rows None, coloured by range


def _calibration_dict(calibration) -> dict[str, Any]:
    beams = calibration.beam_inclinations
    return {
        "extrinsic": np.asarray(calibration.extrinsic, dtype=float).tolist(),
        "beam_inclinations": None if beams is None else np.asarray(beams, dtype=float).tolist(),
        "beam_inclination_min": float(calibration.beam_inclination_min),
        "beam_inclination_max": float(calibration.beam_inclination_max),
    }


class WaymoSource:
    """Waymo segments (``config.inputs``, in the order given) for conversion: the range images of ``config.lidars``.

    Frames are numbered through the segments in order, records in file order.
    """

    laser = LASER

    def __init__(self, config: "ConvertConfig", sensor: dict[str, Any] | None = None, threads: int = 0):
        self.config = config
        self.lidars = lidars_of(config)
        self.threads = threads
        self.split = config.split
        self.options = config.sample_options(self.split)
        self._segments: dict[int, WaymoSegment] = {}
        if sensor is None:  # the driver: scan every segment's record headers once
            counts = [len(self.segment(s).records) for s in range(len(config.inputs))]
        else:  # a task: the counts the driver stored, and only the segments it reads get opened
            counts = [entry["frames"] for entry in sensor["segments"]]
        self.frames = [(s, r) for s, n in enumerate(counts) for r in range(n)]
        if config.limit > 0:
            self.frames = self.frames[: config.limit]

    def segment(self, s: int) -> WaymoSegment:
        """The ``WaymoSegment`` of input ``s``, opened on first use."""
        if s not in self._segments:
            self._segments[s] = WaymoSegment(self.config.inputs[s], skip_bad=self.config.skip_bad, lasers=self.lidars,
                                             workers=self.threads or None)
        return self._segments[s]

    def __len__(self) -> int:
        return len(self.frames)

    def frame_id(self, index: int) -> str:
        s, r = self.frames[index]
        return f"{Path(self.config.inputs[s]).name}:{r}"

    def source_path(self, index: int) -> str:
        return self.config.inputs[self.frames[index][0]]

    def skipped(self) -> list[dict[str, str]]:
        """Unreadable tails of segments whose record framing breaks (``skip_bad`` only)."""
        out = []
        for s, path in enumerate(self.config.inputs):
            error = self.segment(s).records.framing_error
            if error is not None:
                out.append({"frame_id": f"{Path(path).name}:{error.record}..", "source": path,
                            "reason": error.reason + " (the rest of the segment is unreadable)"})
        return out

    def record_span(self, s: int, r: int) -> InputSpan:
        """The bytes of record ``r`` of segment ``s`` (its payload, inside the TFRecord framing)."""
        offset, length = self.segment(s).records.offsets()[r]
        return InputSpan(self.config.inputs[s], offset, length)

    def frame_inputs(self, index: int) -> list[InputSpan]:
        """The frame's own record in its segment."""
        return [self.record_span(*self.frames[index])]

    def sensor_layout(self, tried: int) -> list[int]:
        """The record count of each segment (the sensor description lists them; a segment that grew changes it)."""
        return [len(self.segment(s).records) for s in range(len(self.config.inputs))]

    def shots_per_revolution(self, sensor: dict[str, Any]) -> int | None:
        """None: Waymo range images come as the lidar's own grid, one row per beam."""
        return None

    def sensor_stage(self) -> str | None:
        """None: reading the calibrations is quick."""
        return None

    def sensor(self) -> tuple[dict[str, Any], list[InputSpan]]:
        """``{"segments": [{path, context_name, calibrations: {laser: ...}}]}`` from each segment's first record's
        context (checked: ``InputError`` fails the segment, see ``WaymoSegment.context``), and the records read
        for it."""
        out, spans = [], []
        for s, path in enumerate(self.config.inputs):
            seg = self.segment(s)
            entry: dict[str, Any] = {"path": path, "frames": len(seg.records)}
            if len(seg.records):
                used, context_name, calibrations = seg.context()
                entry["context_name"] = context_name
                entry["calibrations"] = {name: _calibration_dict(c) for name, c in sorted(calibrations.items())}
                spans += [self.record_span(s, r) for r in range(used + 1)]
            out.append(entry)
        described = {"laser": self.laser, "segments": out}
        if self.lidars != (self.laser,):
            described["lidars"] = list(self.lidars)
        return described, spans

    def sample(self, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
        """Frame ``index`` decoded and made a training sample by :func:`lidars_sample`."""
        s, r = self.frames[index]
        return lidars_sample(self.segment(s).decode(r), self.options, self.lidars)


ADAPTER = DatasetAdapter(
    name=NAME,
    description="a Waymo .tfrecord segment",
    class_map=CLASS_MAP,
    difficulty=difficulty,
    detect=detect,
    check_options=check_options,
    source=WaymoSource,
    reader=lambda path, split, drop_nonfinite: WaymoSegment(path),
    default_split=lambda inputs: Path(inputs[0]).resolve().parent.name,
    difficulty_names={1: "LEVEL_1", 2: "LEVEL_2"},
    view=view,
    has_scans=False,
    default_width="native",
    width_parser=parse_widths,
    lidars=tuple(LASER_IDS),
)
