"""WaymoSegment: one WOD ``.tfrecord`` segment as a sequence of decoded frames."""
from __future__ import annotations

import abc
import functools
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from ...boxes import Boxes
from ...conventions import CHANNEL_INDEX
from ...errors import ConfigError, InputError
from ...frame import Frame
from ...range_image import RangeImage
from . import f32math
from .frame import (
    LABEL_TYPES,
    LASER_IDS,
    LASER_NAMES,
    FrameDecodeError,
    FrameRecord,
    LaserCalibration,
    parse_context,
    parse_frame,
)
from .images import check_same_shapes, inflate_checked, return_range_image, top_pixel_poses
from .slabs import SlabPool
from .tfrecord import TFRecordFile

RETURNS: tuple[int, int] = (1, 2)

POINT_FIELDS: tuple[str, ...] = ("x", "y", "z", "intensity", "range", "elongation", "laser", "return", "no_label_zone")
"""Columns of ``WaymoFrame.points``: vehicle frame metres, laser id 1..5, return 1 or 2, 1.0 in a no label zone."""


class WaymoFrame(Frame):
    """One decoded WOD frame (a ``rangekit.Frame``).

    ``range_images[(laser, r)]`` is the ``RangeImage`` of laser ``"TOP"``,
    ``"FRONT"``, ``"SIDE_LEFT"``, ``"SIDE_RIGHT"`` or ``"REAR"`` and return
    r = 1, 2 (channels ``CHANNELS``, x, y, z in the vehicle frame, metres;
    ``fields["no_label_zone"]``). ``pose`` (4, 4) float64 vehicle to global;
    ``calibrations`` the context's ``LaserCalibration`` by laser name (also
    ``calib``); ``boxes`` the 3D laser labels in the vehicle frame.
    ``points`` (N, 9) float32 with ``POINT_FIELDS``, all lasers and returns,
    built on first access.
    """

    def __init__(
        self,
        frame_id: str,
        range_images: dict[tuple[str, int], RangeImage],
        boxes: Boxes,
        pose: np.ndarray,
        calibrations: dict[str, LaserCalibration],
        timestamp_micros: int,
        context_name: str,
        source: str = "",
        record: int = 0,
    ):
        self.frame_id = frame_id
        self.range_images = range_images
        self.boxes = boxes
        self.pose = pose
        self.calibrations = calibrations
        self.calib = calibrations
        self.timestamp_micros = timestamp_micros
        self.context_name = context_name
        self.source = source
        self.record = record
        self.point_fields = POINT_FIELDS
        self.extras = {}
        self._points: np.ndarray | None = None

    @property
    def points(self) -> np.ndarray:
        if self._points is None:
            parts = []
            for (laser, ret), image in sorted(self.range_images.items(), key=lambda kv: (LASER_IDS[kv[0][0]], kv[0][1])):
                t = image.tensor[:, image.mask]
                part = np.empty((t.shape[1], len(POINT_FIELDS)), dtype=np.float32)
                for j, name in enumerate(POINT_FIELDS[:6]):
                    part[:, j] = t[CHANNEL_INDEX[name]]
                part[:, 6] = LASER_IDS[laser]
                part[:, 7] = ret
                part[:, 8] = image.fields["no_label_zone"][image.mask]
                parts.append(part)
            self._points = np.concatenate(parts) if parts else np.zeros((0, len(POINT_FIELDS)), np.float32)
        return self._points

    def sample(self, laser: str = "TOP", class_map=None, split: str | None = None):
        """A ``rangekit.Sample``: ``laser``'s return-1 image (return 2 as the extra layer) with box targets.

        Exactly the sample ``rangekit convert waymo`` stores for this frame
        (native width, full sweep; ``rangekit.datasets.waymo.frame_sample``),
        with the Waymo class map unless ``class_map`` is given and ``split``
        (default: the segment's folder name) in its metadata. Its
        ``InputError`` names this frame's file and record.
        """
        from ...datasets import waymo as adapter  # the adapter builds on this reader: imported when used

        split = split or adapter.ADAPTER.default_split([self.source])
        options = adapter.ADAPTER.sample_options(class_map=class_map, split=split, width="native")
        try:
            return adapter.frame_sample(self, options, laser)[0]
        except InputError as exc:
            raise InputError(exc.reason, exc.path or self.source or None, f"record {self.record}") from None

    def __repr__(self) -> str:
        images = ", ".join(f"{name}/{r}: {ri.height}x{ri.width}" for (name, r), ri in self.range_images.items())
        return f"WaymoFrame({self.frame_id!r}, {images}, {self.boxes!r})"


LEVEL_2_MAX_POINTS = 5
"""WOD's rule: a box with at most this many lidar points is LEVEL_2 (hard)."""


def waymo_difficulty(detection_level: np.ndarray, num_points: np.ndarray) -> np.ndarray:
    """WOD detection difficulty per box: 2 (LEVEL_2) or 1 (LEVEL_1).

    LEVEL_2 are the boxes annotated LEVEL_2 and every box with at most
    ``LEVEL_2_MAX_POINTS`` lidar points (the WOD paper's definition);
    the rest are LEVEL_1. WOD's metrics tool applies the point rule only to
    boxes without an annotated level; the two differ only for a box
    annotated LEVEL_1 with at most 5 points.
    """
    level2 = (np.asarray(detection_level) == 2) | (np.asarray(num_points) <= LEVEL_2_MAX_POINTS)
    return np.where(level2, 2, 1).astype(np.int8)


def frame_boxes(labels: dict[str, np.ndarray]) -> Boxes:
    """``Boxes`` (vehicle frame) from the label columns of a ``FrameRecord``."""
    names = np.array([LABEL_TYPES.get(int(t), "Unknown") for t in labels["type"]], dtype=str)
    return Boxes(
        labels["box"],
        names if len(names) else np.zeros(0, dtype=str),
        waymo_difficulty(labels["detection_difficulty_level"], labels["num_lidar_points_in_box"]),
        {
            "id": labels["id"],
            "num_lidar_points_in_box": labels["num_lidar_points_in_box"],
            "num_top_lidar_points_in_box": labels["num_top_lidar_points_in_box"],
            "detection_difficulty_level": labels["detection_difficulty_level"],
            "tracking_difficulty_level": labels["tracking_difficulty_level"],
            "speed": labels["speed"],
        },
    )


class ImageScheduler(abc.ABC):
    """Decodes a frame's range images, one job per laser and return, on a thread pool; the base of the segments.

    ``lasers`` and ``returns`` restrict what is decoded. ``workers`` threads
    decode a frame's images concurrently (inflating and numpy release the
    GIL); ``workers=1`` decodes in the calling thread. The output does not
    depend on ``workers``. A frame's arrays fill memory that frames dropped
    earlier filled (``slabs.SlabPool``; never while anything still views
    it): up to two frames' worth of it is kept, freed by ``close()``.
    Subclasses say where a frame's TOP pixel poses and boxes come from
    (``_pixel_poses``, ``_boxes``).
    """

    def __init__(self, lasers: Sequence[str], returns: Sequence[int], workers: int | None):
        unknown = [name for name in lasers if name not in LASER_IDS]
        if unknown or not returns or not set(returns) <= set(RETURNS):
            raise ConfigError(f"lasers must be among {tuple(LASER_IDS)} and returns a non-empty subset of {RETURNS}")
        # TOP first: it is the largest job, so it starts while the others queue.
        self.lasers = tuple(sorted(dict.fromkeys(lasers), key=lambda name: LASER_IDS[name]))
        self.returns = tuple(sorted(set(returns)))
        jobs = len(self.lasers) * len(self.returns) + ("TOP" in self.lasers)  # one per image, and the TOP pixel poses
        self.workers = max(1, min(jobs, workers if workers is not None else (os.cpu_count() or 1)))
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid: int | None = None
        self._slabs = SlabPool(keep=2 * len(self.lasers) * len(self.returns))  # two frames' worth of images of one size

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_pool"] = None
        state["_pool_pid"] = None
        return state

    def _executor(self) -> ThreadPoolExecutor | None:
        if self.workers == 1:
            return None
        if self._pool is None or self._pool_pid != os.getpid():  # threads do not survive fork
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="rangekit-waymo")
            self._pool_pid = os.getpid()
        return self._pool

    def _close_pool(self) -> None:
        """Stop the decoding threads and forget the output memory."""
        if self._pool is not None and self._pool_pid == os.getpid():
            self._pool.shutdown()
        self._pool = None
        self._slabs.clear()

    @abc.abstractmethod
    def _pixel_poses(self, parsed: Any) -> Any:
        """The TOP pixel poses (``images.PixelPoses``) of a parsed frame."""

    @abc.abstractmethod
    def _boxes(self, parsed: Any) -> Boxes:
        """The boxes of a parsed frame."""

    def _images(self, parsed: Any, job: Callable) -> tuple[dict[tuple[str, int], Any], Boxes]:
        """``job(parsed, laser, return, pixel_pose)`` for every image of the frame, and the frame's boxes.

        ``pixel_pose`` is a function giving the TOP pixel poses (inflated
        once). On the thread pool the poses inflate in a job of their own,
        submitted first so that it has started before a TOP job waits for it,
        and the boxes are decoded meanwhile in this thread. Errors come in one
        order on every path: the labels', then the images' in job order, then
        a laser's returns of different shapes.
        """
        jobs = self._jobs()
        pool = self._executor()
        if pool is None:
            boxes = self._boxes(parsed)
            poses = functools.cache(lambda: self._pixel_poses(parsed))  # once, for both TOP returns
            results = {key: job(parsed, *key, poses) for key in jobs}
        else:
            poses = pool.submit(self._pixel_poses, parsed) if "TOP" in self.lasers else None
            futures = {key: pool.submit(job, parsed, *key, poses and poses.result) for key in jobs}
            try:
                boxes = self._boxes(parsed)
            finally:
                wait([*futures.values(), *([poses] if poses else [])])  # no job may still read the payload
            results = {key: future.result() for key, future in futures.items()}
        for name in self.lasers:
            check_same_shapes(name, {ret: results[(name, ret)] for ret in self.returns})
        return {(name, ret): results[(name, ret)] for name in self.lasers for ret in self.returns}, boxes

    def _jobs(self) -> list[tuple[str, int]]:
        """A frame's images in decoding order: first returns first, TOP (the largest) leading, so that
        threads working through them finish close together."""
        return [(name, ret) for ret in self.returns for name in self.lasers]


class WaymoSegment(ImageScheduler):
    """A WOD perception segment (``.tfrecord`` of ``Frame`` protos): ``len(seg)``, ``seg[i]``, iteration.

    The file is streamed: ``len()`` reads only the record headers (an offset
    index built once), ``seg[i]`` reads and decodes one record. ``lasers``,
    ``returns`` and ``workers`` as in ``ImageScheduler``: a frame's images
    decode on threads, and the segment keeps up to two frames' worth of
    output memory, freed by ``close()``.

    Bad records (truncated, CRC mismatch, corrupt zlib data, a range image
    whose shape does not match its calibration, a record that is not a
    Frame) raise ``InputError`` naming the file, the record and the problem.
    With ``skip_bad=True`` they are skipped and listed in ``skipped`` as
    (record, reason): ``len()`` and indexing then first check every record
    (one inflate pass, no geometry) so that indices cover good frames only,
    while iteration checks as it goes.
    """

    def __init__(
        self,
        path: str | Path,
        skip_bad: bool = False,
        lasers: Sequence[str] = tuple(LASER_NAMES.values()),
        returns: Sequence[int] = RETURNS,
        workers: int | None = None,
    ):
        self.path = Path(path)
        self.skip_bad = skip_bad
        super().__init__(lasers, returns, workers)
        self.records = TFRecordFile(self.path, stop_at_bad_framing=skip_bad)
        self.skipped: list[tuple[int, str]] = []
        self._good: list[int] | None = None

    def close(self) -> None:
        """Stop the decoding threads and close the file."""
        self._close_pool()
        self.records.close()

    def _pixel_poses(self, parsed: FrameRecord):
        return top_pixel_poses(parsed)

    def _boxes(self, parsed: FrameRecord) -> Boxes:
        return frame_boxes(parsed.labels)

    # -- record level --------------------------------------------------------------
    def _error(self, record: int, exc: Exception) -> InputError:
        if isinstance(exc, InputError):
            return exc
        return InputError(str(exc), self.path, f"record {record}")

    def read_record(self, record: int) -> FrameRecord:
        """Parse record ``record`` (file order) without inflating its range images."""
        try:
            return parse_frame(self.records.read(record))
        except FrameDecodeError as exc:
            raise self._error(record, exc) from None

    def context(self) -> tuple[int, str, dict[str, LaserCalibration]]:
        """(record, context name, laser calibrations) of the segment, from its first record.

        The calibrations are checked (``limits``): bad ones would corrupt
        every frame. Record 0's problem is an ``InputError``; with
        ``skip_bad`` the first record whose context reads serves instead,
        and only a segment without one fails.
        """
        if not len(self.records):
            raise InputError("segment holds no records", self.path)
        first_error = None
        for record in range(len(self.records) if self.skip_bad else 1):
            try:
                return (record, *parse_context(self.records.read(record)))
            except (FrameDecodeError, InputError) as exc:
                first_error = first_error or self._error(record, exc)
                if not self.skip_bad:
                    raise first_error from None
        raise InputError(f"no record has a usable context (record 0: {first_error.reason})", self.path)

    def decode(self, record: int, payload: bytes | memoryview | None = None) -> WaymoFrame:
        """Fully decode record ``record`` (file order) into a ``WaymoFrame``."""
        try:
            # the payload is done with when this returns: read it into the thread's reused buffer
            parsed = parse_frame(self.records.read(record, reuse=True) if payload is None else payload)
            world_to_vehicle = f32math.inverse(parsed.pose) if "TOP" in self.lasers else None

            def build(frame_record, name, ret, poses):
                return return_range_image(frame_record, name, ret, world_to_vehicle, poses, self._slabs)

            images, boxes = self._images(parsed, build)
        except (FrameDecodeError, np.linalg.LinAlgError) as exc:
            raise self._error(record, exc) from None
        return WaymoFrame(
            frame_id=f"{parsed.context_name}_{parsed.timestamp_micros}",
            range_images=images,
            boxes=boxes,
            pose=parsed.pose,
            calibrations=parsed.calibrations,
            timestamp_micros=parsed.timestamp_micros,
            context_name=parsed.context_name,
            source=str(self.path),
            record=record,
        )

    def check(self, record: int, payload: bytes | memoryview | None = None) -> None:
        """Raise ``InputError`` if record ``record`` would not decode: everything ``decode`` checks, no geometry.

        Inflates on the same threads and in the same order as ``decode``, so
        that both report the same problem of a record with several.
        """
        try:
            parsed = parse_frame(self.records.read(record, reuse=True) if payload is None else payload)
            self._images(parsed, inflate_checked)
        except FrameDecodeError as exc:
            raise self._error(record, exc) from None

    def _good_records(self) -> list[int]:
        if self._good is None:
            if not self.skip_bad:
                self._good = list(range(len(self.records)))
            else:
                good = []
                self.skipped = []
                for record, payload in enumerate(self.records.stream(reuse=True)):  # each payload is done with before the next
                    try:
                        if isinstance(payload, InputError):
                            raise payload
                        self.check(record, payload)
                    except InputError as exc:
                        self.skipped.append((record, exc.reason))
                        continue
                    good.append(record)
                self._note_framing()
                self._good = good
        return self._good

    def _note_framing(self) -> None:
        error = self.records.framing_error
        if error is not None:
            self.skipped.append((len(self.records), error.reason + " (the rest of the file cannot be read)"))

    # -- sequence protocol ------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._good_records())

    def __getitem__(self, index: int) -> WaymoFrame:
        good = self._good_records()
        if not -len(good) <= index < len(good):
            raise IndexError(f"frame {index} out of range ({len(good)} frames in {self.path})")
        return self.decode(good[index])

    def __iter__(self) -> Iterator[WaymoFrame]:
        """Decode every frame in file order, streaming (skipping bad records when ``skip_bad``)."""
        if self._good is not None:
            for record in self._good:
                yield self.decode(record)
            return
        self.skipped = []
        for record, payload in enumerate(self.records.stream(reuse=True)):  # each payload is done with before the next
            try:
                if isinstance(payload, InputError):
                    raise payload
                frame = self.decode(record, payload)
            except InputError as exc:
                if not self.skip_bad:
                    raise
                self.skipped.append((record, exc.reason))
                continue
            yield frame
        if self.skip_bad:
            self._note_framing()

    def __repr__(self) -> str:
        return f"WaymoSegment({str(self.path)!r}, records={len(self.records)})"
