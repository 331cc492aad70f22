"""WaymoV2Segment: one context of a WOD v2 split folder as a sequence of ``WaymoFrame``.

A context's frames are spread over its component files: range images in
``lidar``, the TOP lidar's per-pixel poses in ``lidar_pose``, the frame
pose in ``vehicle_pose``, the boxes in ``lidar_box`` and the laser
calibrations in ``lidar_calibration``. The arrays are those of the v1
``Frame`` protos (the official v1-to-v2 extractors copy them), so they go
through the v1 reader's checks and geometry (``rangekit.io.waymo.images``)
and give the same frames, bit for bit.
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...boxes import Boxes
from ...errors import InputError
from ...fingerprints import InputSpan
from ..waymo import f32math, limits
from ..waymo.frame import LASER_IDS, LASER_NAMES, FrameDecodeError, LaserCalibration, check_calibration, shaped_matrix
from ..waymo.images import PixelPoses, check_pose_shape, checked_pixel_poses, checked_return, laser_range_image
from ..waymo.segment import RETURNS, ImageScheduler, WaymoFrame, frame_boxes
from .components import (
    BOX,
    LIDAR,
    LIDAR_BOX,
    LIDAR_CALIBRATION,
    LIDAR_POSE,
    POSE_COLUMN,
    RETURN_COLUMNS,
    UNSET_AS_ZERO,
    VEHICLE_POSE,
    WORLD_FROM_VEHICLE,
    ComponentFile,
    list_values,
    scalar_values,
)
from .layout import split_contexts

PER_FRAME = (LIDAR, VEHICLE_POSE, LIDAR_POSE, LIDAR_BOX)
"""Components with rows per frame; a frame is every timestamp any of them holds (``lidar_pose`` when TOP is read)."""


@dataclass
class V2FrameRecord:
    """One frame's arrays as read from the component files, checked for shape but not yet for values.

    ``images[(laser, r)]`` [H, W, 4] float32 (read-only views of the
    parquet data), ``pixel_pose`` the TOP pose image [H, W, 6] or None,
    ``labels`` the box columns as ``rangekit.io.waymo.frame.decode_labels``
    gives them, ``pose`` (4, 4) vehicle to global.
    """

    index: int
    timestamp_micros: int
    pose: np.ndarray
    calibrations: dict[str, LaserCalibration]
    images: dict[tuple[str, int], np.ndarray]
    pixel_pose: np.ndarray | None
    labels: dict[str, np.ndarray]


class WaymoV2Segment(ImageScheduler):
    """Context ``context_name`` of a WOD v2 split folder: ``len(seg)``, ``seg[i]`` -> ``WaymoFrame``, iteration.

    ``context_name`` may be left out when the folder holds one context.
    Frames are the context's timestamps in increasing order. Opening reads
    the component files' footers and key columns; ``seg[i]`` reads the row
    groups holding frame i's rows (only the columns used) and decodes them
    as ``WaymoSegment`` decodes a record: the same ``WaymoFrame``, its
    ``source`` the split folder joined with the context name and its
    ``record`` the frame's index. ``lasers``, ``returns`` and ``workers``
    as in ``ImageScheduler``.

    A problem of one frame (missing from a component that others have it
    in, a range image whose values do not fit its shape, a value outside
    ``limits``) is an ``InputError`` naming the component file and the
    frame (``frame I, timestamp T``); with ``skip_bad`` such frames are
    skipped and listed in ``skipped`` as (index, message), as
    ``WaymoSegment`` does. Problems of a whole file (missing, not parquet, a
    column of another type than the official schema's) fail on opening.

    A split folder without a ``lidar_box/`` folder at all (WOD's testing
    split, which ships no labels) reads as unlabelled: every frame has no
    boxes and ``labelled`` is False. A ``lidar_box/`` folder without the
    context's file is a missing component file, as for the others.
    """

    def __init__(
        self,
        split_folder: str | Path,
        context_name: str | None = None,
        skip_bad: bool = False,
        lasers: Sequence[str] = tuple(LASER_NAMES.values()),
        returns: Sequence[int] = RETURNS,
        workers: int | None = None,
    ):
        self.folder = Path(split_folder)
        contexts = split_contexts(self.folder)
        if context_name is None:
            if len(contexts) != 1:
                raise InputError(f"holds {len(contexts)} contexts; pass context_name, one of: {', '.join(contexts)}",
                                 self.folder)
            context_name = contexts[0]
        elif context_name not in contexts:
            raise InputError(f"has no context {context_name!r} (it holds: {', '.join(contexts)})", self.folder)
        super().__init__(lasers, returns, workers)
        self.context_name = context_name
        self.path = self.folder / context_name
        self.skip_bad = skip_bad
        self.labelled = (self.folder / LIDAR_BOX.name).is_dir()
        needed = [c for c in (*PER_FRAME, LIDAR_CALIBRATION) if (c is not LIDAR_POSE or "TOP" in self.lasers)
                  and (c is not LIDAR_BOX or self.labelled)]
        self.files = {c.name: ComponentFile(self.folder, c, context_name) for c in needed}
        self.timestamps = sorted({key[0] for c in PER_FRAME if c.name in self.files for key in self.files[c.name].rows})
        self.skipped: list[tuple[int, str]] = []
        self._good: list[int] | None = None
        self._calibrations: dict[str, LaserCalibration] | None = None

    def close(self) -> None:
        """Stop the decoding threads and close the files."""
        self._close_pool()
        for file in self.files.values():
            file.close()

    def where(self, index: int) -> str:
        """How errors name frame ``index``."""
        return f"frame {index}, timestamp {self.timestamps[index]}"

    # -- reading -----------------------------------------------------------------------
    def calibrations(self) -> dict[str, LaserCalibration]:
        """The context's laser calibrations (read once, checked against ``limits``), in file order."""
        if self._calibrations is None:
            file = self.files[LIDAR_CALIBRATION.name]
            calibrations: dict[str, LaserCalibration] = {}
            try:
                for (laser_id,), locations in file.rows.items():
                    if laser_id not in LASER_NAMES:
                        raise FrameDecodeError(f"unknown laser name {laser_id} (expected 1..5)")
                    if len(locations) > 1:
                        raise FrameDecodeError(f"{len(locations)} rows for the {LASER_NAMES[laser_id]} laser")
                    calibrations[LASER_NAMES[laser_id]] = self._calibration(file, LASER_NAMES[laser_id], locations[0])
            except FrameDecodeError as exc:
                raise InputError(str(exc), file.path) from None
            self._calibrations = calibrations
        return self._calibrations

    def _calibration(self, file: ComponentFile, name: str, location) -> LaserCalibration:
        columns = tuple(LIDAR_CALIBRATION.columns)
        table = file.table(location.group, columns)
        row = location.row
        extrinsic = list_values(table.column(columns[0]), row, f"{name} extrinsic")
        if extrinsic is None:
            raise FrameDecodeError(f"{name} calibration has no extrinsic")
        lo, hi = (float(scalar_values(table.column(c), [row], c, null=0.0)[0]) for c in columns[1:3])
        beams = list_values(table.column(columns[3]), row, f"{name} beam inclinations")
        beams = None if beams is None or beams.size == 0 else beams.copy()
        extrinsic = extrinsic.reshape(4, 4).copy()
        check_calibration(name, extrinsic, beams, lo, hi)
        return LaserCalibration(name, extrinsic, beams, lo, hi)

    def _single_row(self, file: ComponentFile, key: tuple[int, ...], index: int, what: str):
        """The one row of ``key`` in ``file``; an ``InputError`` naming the file and frame when there is none or several."""
        locations = file.rows.get(key)
        if not locations:
            raise InputError(f"frame has no {what} in the {file.component.name} component "
                             f"({self._present(key[0])})", file.path, self.where(index))
        if len(locations) > 1:
            raise InputError(f"{len(locations)} rows hold the {what}", file.path, self.where(index))
        return locations[0]

    def _present(self, timestamp: int) -> str:
        """Which components hold rows of frame ``timestamp``."""
        have = [name for name, file in self.files.items() if file.component in PER_FRAME
                and any(key[0] == timestamp for key in file.rows)]
        return f"the frame is in {', '.join(have)}" if have else "no component holds the frame"

    def _matrix(self, file: ComponentFile, location, prefix: str, columns: tuple[str, ...], channels: int,
                what: str, index: int) -> np.ndarray:
        table = file.table(location.group, columns, self.where(index))
        try:
            values = list_values(table.column(f"{prefix}.values"), location.row, what)
            dims = list_values(table.column(f"{prefix}.shape"), location.row, f"{what} shape")
            if values is None or dims is None:
                raise FrameDecodeError(f"{what} is null ({'values' if values is None else 'shape'})")
            return shaped_matrix(values, dims, channels, what)
        except FrameDecodeError as exc:
            raise InputError(str(exc), file.path, self.where(index)) from None

    def _pose(self, index: int) -> np.ndarray:
        file = self.files[VEHICLE_POSE.name]
        location = self._single_row(file, (self.timestamps[index],), index, "vehicle pose")
        table = file.table(location.group, (WORLD_FROM_VEHICLE,), self.where(index))
        try:
            values = list_values(table.column(WORLD_FROM_VEHICLE), location.row, "frame pose")
        except FrameDecodeError as exc:
            raise InputError(str(exc), file.path, self.where(index)) from None
        if values is None:
            raise InputError("frame pose is null", file.path, self.where(index))
        pose = values.reshape(4, 4).copy()
        problem = limits.rigid_transform_problem(pose, limits.MAX_POSE_TRANSLATION_M)
        if problem:
            raise InputError(f"frame pose: {problem}", file.path, self.where(index))
        return pose

    def _labels(self, index: int) -> dict[str, np.ndarray]:
        """The frame's box columns (a frame without rows in ``lidar_box``, or of an unlabelled split, has no boxes),
        checked against ``limits``."""
        file = self.files.get(LIDAR_BOX.name)
        locations = file.rows.get((self.timestamps[index],), []) if file is not None else []
        columns = tuple(LIDAR_BOX.columns)
        parts: dict[str, list[np.ndarray]] = {c: [] for c in columns}
        try:
            for group in sorted({loc.group for loc in locations}):
                rows = [loc.row for loc in locations if loc.group == group]
                table = file.table(group, columns, self.where(index))
                for c in columns:
                    parts[c].append(scalar_values(table.column(c), rows, c, null=0 if c in UNSET_AS_ZERO else None))
        except FrameDecodeError as exc:
            raise InputError(str(exc), file.path, self.where(index)) from None
        column = {c: np.concatenate(v) if v else np.zeros(0) for c, v in parts.items()}
        ids = column["key.laser_object_id"]
        labels = {
            "box": np.stack([column[f"{BOX}.box.{p}"].astype(np.float64) for p in (
                "center.x", "center.y", "center.z", "size.x", "size.y", "size.z", "heading")], axis=1),
            "type": column[f"{BOX}.type"].astype(np.int64),
            "id": np.array(ids.tolist(), dtype=str) if len(ids) else np.zeros(0, dtype=str),
            "num_lidar_points_in_box": column[f"{BOX}.num_lidar_points_in_box"].astype(np.int64),
            "num_top_lidar_points_in_box": column[f"{BOX}.num_top_lidar_points_in_box"].astype(np.int64),
            "detection_difficulty_level": column[f"{BOX}.difficulty_level.detection"].astype(np.int64),
            "tracking_difficulty_level": column[f"{BOX}.difficulty_level.tracking"].astype(np.int64),
            "speed": np.stack([column[f"{BOX}.speed.x"], column[f"{BOX}.speed.y"]], axis=1).astype(np.float64),
        }
        problem = limits.labels_problem(labels)
        if problem:
            raise InputError(problem, file.path, self.where(index))
        return labels

    def read(self, index: int) -> V2FrameRecord:
        """Frame ``index``'s arrays from the component files (shapes checked, values not yet)."""
        timestamp = self.timestamps[index]
        pose = self._pose(index)
        calibrations = self.calibrations()
        lidar = self.files[LIDAR.name]
        columns = tuple(f"{RETURN_COLUMNS[ret]}.{part}" for ret in self.returns for part in ("values", "shape"))
        locations = {}
        for name in self.lasers:
            if (timestamp, LASER_IDS[name]) not in lidar.rows:
                has = [LASER_NAMES.get(laser, str(laser)) for ts, laser in lidar.rows if ts == timestamp]
                if has:
                    raise InputError(f"frame has no {name} laser (has: {', '.join(has)})", lidar.path, self.where(index))
            locations[name] = self._single_row(lidar, (timestamp, LASER_IDS[name]), index, f"{name} laser")
            if name not in calibrations:
                raise InputError(f"context has no calibration for the {name} laser",
                                 self.files[LIDAR_CALIBRATION.name].path)
        read = {}
        for name in sorted(self.lasers, key=lambda laser: locations[laser].group):  # each row group decoded once
            for ret in self.returns:
                read[(name, ret)] = self._matrix(lidar, locations[name], RETURN_COLUMNS[ret], columns, 4,
                                                 f"{name} return {ret} range image", index)
        images = {(name, ret): read[(name, ret)] for name in self.lasers for ret in self.returns}
        pixel_pose = None
        if "TOP" in self.lasers:
            poses = self.files[LIDAR_POSE.name]
            location = self._single_row(poses, (timestamp, LASER_IDS["TOP"]), index, "TOP range image pose")
            pixel_pose = self._matrix(poses, location, POSE_COLUMN, tuple(LIDAR_POSE.columns), 6,
                                      "TOP range image pose", index)
        return V2FrameRecord(index, timestamp, pose, calibrations, images, pixel_pose, self._labels(index))

    def frame_spans(self, index: int) -> list[InputSpan]:
        """The bytes frame ``index`` is read from: every row group holding its rows in each component file it
        reads, and the calibration file whole (a few kB)."""
        spans = []
        for file in self.files.values():
            if file.component is LIDAR_CALIBRATION:
                spans.append(InputSpan(str(file.path)))
            else:
                spans += [file.group_span(group) for group in file.groups_of(self.timestamps[index])]
        return spans

    # -- decoding ---------------------------------------------------------------------
    def _pixel_poses(self, parsed: V2FrameRecord) -> PixelPoses | None:
        if parsed.pixel_pose is None:
            return None
        try:
            return checked_pixel_poses(parsed.pixel_pose, parsed.pose)
        except FrameDecodeError as exc:
            raise InputError(str(exc), self.files[LIDAR_POSE.name].path, self.where(parsed.index)) from None

    def _boxes(self, parsed: V2FrameRecord) -> Boxes:
        return frame_boxes(parsed.labels)

    def _checked(self, parsed: V2FrameRecord, name: str, ret: int, pixel_pose) -> np.ndarray:
        """The frame's image (laser ``name``, return ``ret``) with ``checked_return``'s and the pose shape's checks."""
        image = parsed.images[(name, ret)]
        try:
            checked_return(image, parsed.calibrations[name], name, ret)
        except FrameDecodeError as exc:
            raise InputError(str(exc), self.files[LIDAR.name].path, self.where(parsed.index)) from None
        try:
            check_pose_shape(name, image, pixel_pose)
        except FrameDecodeError as exc:
            raise InputError(str(exc), self.files[LIDAR_POSE.name].path, self.where(parsed.index)) from None
        return image

    def _decoded(self, parsed: V2FrameRecord, job) -> tuple[dict, Boxes]:
        try:
            return self._images(parsed, job)
        except FrameDecodeError as exc:  # a laser's returns of different shapes
            raise InputError(str(exc), self.files[LIDAR.name].path, self.where(parsed.index)) from None

    def decode(self, index: int) -> WaymoFrame:
        """Read and decode frame ``index`` (in timestamp order) into a ``WaymoFrame``."""
        parsed = self.read(index)
        try:
            world_to_vehicle = f32math.inverse(parsed.pose) if "TOP" in self.lasers else None
        except np.linalg.LinAlgError:
            raise InputError("frame pose is singular", self.files[VEHICLE_POSE.name].path, self.where(index)) from None

        def build(record, name, ret, poses):
            image = self._checked(record, name, ret, poses)
            return laser_range_image(image, name, record.calibrations[name], world_to_vehicle, poses, self._slabs)

        images, boxes = self._decoded(parsed, build)
        return WaymoFrame(
            frame_id=f"{self.context_name}_{parsed.timestamp_micros}",
            range_images=images,
            boxes=boxes,
            pose=parsed.pose,
            calibrations=parsed.calibrations,
            timestamp_micros=parsed.timestamp_micros,
            context_name=self.context_name,
            source=str(self.path),
            record=index,
        )

    def check(self, index: int) -> None:
        """Raise ``InputError`` if frame ``index`` would not decode: everything ``decode`` checks, no geometry."""
        self._decoded(self.read(index), self._checked)

    # -- sequence protocol ------------------------------------------------------------
    def _good_frames(self) -> list[int]:
        if self._good is None:
            if not self.skip_bad:
                self._good = list(range(len(self.timestamps)))
            else:
                self.skipped = []
                good = []
                for index in range(len(self.timestamps)):
                    try:
                        self.check(index)
                    except InputError as exc:
                        self.skipped.append((index, str(exc)))
                        continue
                    good.append(index)
                self._good = good
        return self._good

    def __len__(self) -> int:
        return len(self._good_frames())

    def __getitem__(self, index: int) -> WaymoFrame:
        good = self._good_frames()
        if not -len(good) <= index < len(good):
            raise IndexError(f"frame {index} out of range ({len(good)} frames in {self.path})")
        return self.decode(good[index])

    def __iter__(self) -> Iterator[WaymoFrame]:
        """Decode every frame in timestamp order (skipping bad frames when ``skip_bad``)."""
        if self._good is not None:
            for index in self._good:
                yield self.decode(index)
            return
        self.skipped = []
        for index in range(len(self.timestamps)):
            try:
                frame = self.decode(index)
            except InputError as exc:
                if not self.skip_bad:
                    raise
                self.skipped.append((index, str(exc)))
                continue
            yield frame

    def __repr__(self) -> str:
        return f"WaymoV2Segment({str(self.folder)!r}, {self.context_name!r}, frames={len(self.timestamps)})"

