"""WaymoSegment: one WOD ``.tfrecord`` segment as a sequence of decoded frames."""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...boxes import Boxes
from ...conventions import CHANNEL_INDEX, CHANNELS
from ...errors import InputError
from ...frame import Frame
from ...range_image import RangeImage
from . import f32math, geometry
from .frame import (
    LABEL_TYPES,
    LASER_IDS,
    LASER_NAMES,
    FrameDecodeError,
    FrameRecord,
    LaserCalibration,
    inflate_matrix,
    label_difficulty,
    parse_frame,
)
from .tfrecord import TFRecordFile

RETURNS: tuple[int, int] = (1, 2)

POINT_FIELDS: tuple[str, ...] = ("x", "y", "z", "intensity", "range", "elongation", "laser", "return")
"""Columns of ``WaymoFrame.points``: vehicle frame metres, laser id 1..5, return 1 or 2."""


class WaymoFrame(Frame):
    """One decoded WOD frame (a ``rangekit.Frame``).

    ``range_images[(laser, r)]`` is the ``RangeImage`` of laser ``"TOP"``,
    ``"FRONT"``, ``"SIDE_LEFT"``, ``"SIDE_RIGHT"`` or ``"REAR"`` and return
    r = 1, 2 (channels ``CHANNELS``, x, y, z in the vehicle frame, metres;
    ``fields["no_label_zone"]``). ``pose`` (4, 4) float64 vehicle to global;
    ``calibrations`` the context's ``LaserCalibration`` by laser name (also
    ``calib``); ``boxes`` the 3D laser labels in the vehicle frame.
    ``points`` (N, 8) float32 with ``POINT_FIELDS``, all lasers and returns,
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
                parts.append(part)
            self._points = np.concatenate(parts) if parts else np.zeros((0, len(POINT_FIELDS)), np.float32)
        return self._points

    def laser_points(self, laser: str = "TOP", ret: int = 1) -> np.ndarray:
        """(K, 8) float32 points of one laser and return, channels ``CHANNELS``, row-major pixel order."""
        return self.range_images[(laser, ret)].unproject()

    def __repr__(self) -> str:
        images = ", ".join(f"{name}/{r}: {ri.height}x{ri.width}" for (name, r), ri in self.range_images.items())
        return f"WaymoFrame({self.frame_id!r}, {images}, {self.boxes!r})"


def frame_boxes(labels: dict[str, np.ndarray]) -> Boxes:
    """``Boxes`` (vehicle frame) from the label columns of a ``FrameRecord``."""
    names = np.array([LABEL_TYPES.get(int(t), "Unknown") for t in labels["type"]], dtype=str)
    return Boxes(
        labels["box"],
        names if len(names) else np.zeros(0, dtype=str),
        label_difficulty(labels["detection_difficulty_level"], labels["num_lidar_points_in_box"]),
        {
            "id": labels["id"],
            "num_lidar_points_in_box": labels["num_lidar_points_in_box"],
            "num_top_lidar_points_in_box": labels["num_top_lidar_points_in_box"],
            "detection_difficulty_level": labels["detection_difficulty_level"],
            "tracking_difficulty_level": labels["tracking_difficulty_level"],
            "speed": labels["speed"],
        },
    )


@dataclass
class _RawImages:
    """Inflated arrays of one frame: range images [H, W, 4] and the TOP pixel pose [H, W, 6]."""

    images: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    pixel_pose: np.ndarray | None = None


def inflate_frame(record: FrameRecord, lasers: Sequence[str], returns: Sequence[int]) -> _RawImages:
    """Inflate and shape-check the range images (and TOP pixel pose) of ``record``."""
    raw = _RawImages()
    for name in lasers:
        if name not in record.lasers:
            raise FrameDecodeError(f"frame has no {name} laser (has: {', '.join(record.lasers)})")
        if name not in record.calibrations:
            raise FrameDecodeError(f"context has no calibration for the {name} laser")
        laser = record.lasers[name]
        calibration = record.calibrations[name]
        for ret in returns:
            if ret not in laser.range_images:
                raise FrameDecodeError(f"{name} laser has no return {ret} range image")
            image = inflate_matrix(laser.range_images[ret], 4, f"{name} return {ret} range image")
            expected = raw.images[(name, 1)].shape if (name, 1) in raw.images else None
            if expected is not None and image.shape != expected:
                raise FrameDecodeError(f"{name} return {ret} range image is {image.shape[:2]}, return 1 is {expected[:2]}")
            if calibration.beam_inclinations is not None and len(calibration.beam_inclinations) != image.shape[0]:
                raise FrameDecodeError(
                    f"{name} return {ret} range image has {image.shape[0]} rows but the {name} calibration has "
                    f"{len(calibration.beam_inclinations)} beam inclinations"
                )
            raw.images[(name, ret)] = image
        if name == "TOP":
            if laser.pixel_pose is None:
                raise FrameDecodeError("TOP laser has no range_image_pose_compressed (per-pixel pose)")
            pose = inflate_matrix(laser.pixel_pose, 6, "TOP range image pose")
            shape = next(raw.images[(name, r)].shape for r in returns) if returns else None
            if shape is not None and pose.shape[:2] != shape[:2]:
                raise FrameDecodeError(f"TOP pixel pose is {pose.shape[:2]}, its range image is {shape[:2]}")
            raw.pixel_pose = pose
    return raw


def build_range_image(
    image: np.ndarray,
    calibration: LaserCalibration,
    pixel_pose: np.ndarray | None = None,
    world_to_vehicle: np.ndarray | None = None,
) -> RangeImage:
    """``RangeImage`` from an inflated [H, W, 4] WOD range image.

    Pixels with range > 0 are valid (``mask``); their range, intensity,
    elongation and x, y, z (vehicle frame) fill the tensor, zeros elsewhere.
    The inclination and azimuth channels hold every row's and column's angle
    (laser frame, radians) at all pixels. ``pixel_pose`` / ``world_to_vehicle``
    (TOP only) apply the rolling-shutter correction.
    """
    height, width = image.shape[:2]
    inclinations = calibration.row_inclinations(height)
    azimuths = calibration.column_azimuths(width)
    flat = image.reshape(-1, 4)
    ranges_all = flat[:, 0]
    index = np.flatnonzero(ranges_all > 0)
    rows, cols = np.divmod(index, width)
    ranges = ranges_all[index]
    xyz = geometry.laser_frame_points(ranges, rows, cols, inclinations, azimuths)
    if pixel_pose is not None:
        vehicle = geometry.to_vehicle_exact(xyz, calibration.extrinsic)
        points = geometry.motion_compensate(vehicle, pixel_pose.reshape(-1, 6)[index], world_to_vehicle)
    else:
        points = geometry.to_vehicle_fast(xyz, calibration.extrinsic)

    tensor = np.zeros((len(CHANNELS), height * width), dtype=np.float32)
    tensor[0:3, index] = flat[index, 0:3].T
    tensor[5:8, index] = points.T
    tensor = tensor.reshape(len(CHANNELS), height, width)
    tensor[CHANNEL_INDEX["inclination"]] = inclinations[:, None]
    tensor[CHANNEL_INDEX["azimuth"]] = azimuths[None, :]
    mask = np.zeros(height * width, dtype=bool)
    mask[index] = True
    point_index = np.full(height * width, -1, dtype=np.int32)
    point_index[index] = np.arange(len(index), dtype=np.int32)
    return RangeImage(
        tensor,
        mask.reshape(height, width),
        point_index.reshape(height, width),
        fields={"no_label_zone": image[..., 3] != 0},
        stats={"valid": int(len(index))},
    )


class WaymoSegment:
    """A WOD perception segment (``.tfrecord`` of ``Frame`` protos): ``len(seg)``, ``seg[i]``, iteration.

    The file is streamed: ``len()`` reads only the record headers (an offset
    index built once), ``seg[i]`` reads and decodes one record. ``lasers`` and
    ``returns`` restrict what is decoded.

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
    ):
        self.path = Path(path)
        self.skip_bad = skip_bad
        unknown = [name for name in lasers if name not in LASER_IDS]
        if unknown or not set(returns) <= set(RETURNS):
            raise ValueError(f"lasers must be among {tuple(LASER_IDS)} and returns among {RETURNS}")
        self.lasers = tuple(lasers)
        self.returns = tuple(returns)
        self.records = TFRecordFile(self.path, stop_at_bad_framing=skip_bad)
        self.skipped: list[tuple[int, str]] = []
        self._good: list[int] | None = None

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

    def decode(self, record: int, payload: bytes | memoryview | None = None) -> WaymoFrame:
        """Fully decode record ``record`` (file order) into a ``WaymoFrame``."""
        try:
            parsed = parse_frame(self.records.read(record) if payload is None else payload)
            raw = inflate_frame(parsed, self.lasers, self.returns)
        except FrameDecodeError as exc:
            raise self._error(record, exc) from None
        return self._assemble(record, parsed, raw)

    def _assemble(self, record: int, parsed: FrameRecord, raw: _RawImages) -> WaymoFrame:
        world_to_vehicle = f32math.inverse(parsed.pose) if raw.pixel_pose is not None else None
        images: dict[tuple[str, int], RangeImage] = {}
        for (name, ret), image in raw.images.items():
            calibration = parsed.calibrations[name]
            if name == "TOP":
                images[(name, ret)] = build_range_image(image, calibration, raw.pixel_pose, world_to_vehicle)
            else:
                images[(name, ret)] = build_range_image(image, calibration)
        return WaymoFrame(
            frame_id=f"{parsed.context_name}_{parsed.timestamp_micros}",
            range_images=images,
            boxes=frame_boxes(parsed.labels),
            pose=parsed.pose,
            calibrations=parsed.calibrations,
            timestamp_micros=parsed.timestamp_micros,
            context_name=parsed.context_name,
            source=str(self.path),
            record=record,
        )

    def _check(self, record: int, payload: bytes | memoryview) -> None:
        parsed = parse_frame(payload)
        inflate_frame(parsed, self.lasers, self.returns)

    def _good_records(self) -> list[int]:
        if self._good is None:
            if not self.skip_bad:
                self._good = list(range(len(self.records)))
            else:
                self._good = []
                self.skipped = []
                for record, payload in enumerate(self.records):
                    try:
                        if isinstance(payload, InputError):
                            raise payload
                        self._check(record, payload)
                    except (InputError, FrameDecodeError) as exc:
                        self.skipped.append((record, self._error(record, exc).reason))
                        continue
                    self._good.append(record)
                self._note_framing()
        return self._good

    def _note_framing(self) -> None:
        error = self.records.framing_error
        if error is not None and all(r != error.record for r, _ in self.skipped):
            self.skipped.append((len(self.records), error.reason + " (the rest of the file is unreadable)"))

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
        for record, payload in enumerate(self.records):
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
