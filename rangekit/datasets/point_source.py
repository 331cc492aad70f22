"""The machinery every point-cloud dataset shares, given its :class:`~rangekit.datasets.point_frames.PointFrames`.

* :func:`laser_model`: rows from the ring column through
  :mod:`rangekit.calibration.ring_fit` when every frame it reads has one,
  else the Hough estimator (or intrinsics loaded from a file);
* :func:`frame_sample`: the one frame -> Sample step (rows from the ring
  column where the laser model maps rings to rows);
* :class:`PointCloudSource`: the conversion frame source; a dataset's source
  is a subclass whose ``open_frames(config)`` returns its frames;
* :func:`view_point_frame`: one frame as the viewer shows it.

The sensor description a conversion stores is ``{"intrinsics", "origin"}``
plus ``rings`` (the ring number of each row) when rows come from a ring column.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..assembly import assemble
from ..boxes import Boxes
from ..calibration.hough import HoughAccumulator
from ..calibration.ring_fit import fit_rings, ring_order
from ..errors import EstimationError, InputError
from ..fingerprints import InputSpan
from ..io.points import MAX_RINGS
from ..quality import max_row_points
from ..sample import Sample
from ..sensor import LaserIntrinsics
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
    read_first_scans,
    stats_text,
)
from .point_frames import PointFrame, PointFrames

if TYPE_CHECKING:
    from ..convert.config import ConvertConfig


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


def ring_rows(ring: np.ndarray, rings: list[int] | np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
    """Each point's row from its ring number, ``rings[row]`` being each row's ring; an ``InputError`` for a ring
    the laser model did not see. Given the (N, >=3) ``points``, a "no return" point at the origin (Ouster's, of
    a laser that saw only sky) of such a ring takes row 0: the assembly places no zero-range point."""
    lookup = np.full(MAX_RINGS, -1, dtype=np.int64)
    lookup[np.asarray(rings, dtype=np.int64)] = np.arange(len(rings))
    rows = lookup[ring]
    unseen = rows < 0
    if unseen.any() and points is not None:
        no_return = unseen & ~np.asarray(points)[:, :3].any(axis=1)
        rows[no_return] = 0
        unseen &= ~no_return
    if unseen.any():
        missing = np.unique(ring[unseen])
        raise InputError(f"{int(unseen.sum())} points carry ring{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(map(str, missing[:8]))}, which the laser model's frames did not hold (it has "
                         f"{len(rings)} rings); estimate it from more frames (--intrinsics-frames) or pass --intrinsics")
    return rows


# -------------------------------------------------------- frame -> Sample
def frame_sample(frame: PointFrame, intrinsics: LaserIntrinsics, rings: list[int] | None, options: SampleOptions,
                 source: str, dataset: str) -> tuple[Sample, dict[str, int]]:
    """Frame -> (training Sample, stats): assembled into a range image (rows from the ring column where the
    laser model has ``rings``), with box targets; ``source`` and ``dataset`` go into the metadata.

    The stats are the assembly's point counts, the ``boxes/<class>`` counts
    and ``max_row_points`` (the quality gates' row fill).
    """
    rows = None
    if rings is not None and frame.cloud.ring is not None:
        rows = ring_rows(frame.cloud.ring, rings, frame.cloud.points)
    image = assemble(frame.cloud.points, intrinsics, width=options.width, fov=options.fov, layers=options.layers,
                     rows=rows)
    boxes = frame.boxes if frame.boxes is not None else Boxes.empty()
    meta = {"frame_id": frame.frame_id, "dataset": dataset, "split": options.split, "source": source}
    sample = build_sample(image, boxes, options.class_map, meta, keep_difficulty)
    return sample, {**frame_stats(image, boxes.class_names), "max_row_points": max_row_points(image)}


# ------------------------------------------------------- conversion source
class PointCloudSource(EstimatedSensorSource):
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

    @classmethod
    def open_frames(cls, config: "ConvertConfig") -> PointFrames:
        """The dataset's frames from the config (``inputs``, ``input_options``, ``drop_nonfinite``)."""
        raise NotImplementedError(f"{cls.__name__} must define open_frames(config)")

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
        return ring_rows(frame.cloud.ring, rings, frame.cloud.points)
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
