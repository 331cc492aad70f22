"""Range images of one laser: inflate the WOD payloads, then build ``RangeImage`` tensors.

``return_range_image`` is the unit of work of a frame (one per laser and
return, run in parallel by ``WaymoSegment``, beside a ``top_pixel_poses``
job for the TOP pixel pose): inflate one return, check its shape against
the calibration, and turn it into points with ``geometry``;
``check_same_shapes`` then compares a laser's returns.
"""
from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from ...conventions import CHANNEL_INDEX, CHANNELS
from ...range_image import RangeImage
from . import f32math, geometry, limits
from .frame import FrameDecodeError, FrameRecord, LaserCalibration, inflate_matrix
from .slabs import SlabPool


def inflate_return(record: FrameRecord, name: str, ret: int) -> np.ndarray:
    """Inflate one laser's return ``ret`` range image [H, W, 4], its rows checked against the calibration
    and its values against ``limits`` (finite, ranges within ``MAX_RANGE_M``)."""
    if name not in record.lasers:
        has = ", ".join(record.lasers) or "no lidar data at all: a camera-only frame"
        raise FrameDecodeError(f"frame has no {name} laser (has: {has})")
    if name not in record.calibrations:
        raise FrameDecodeError(f"context has no calibration for the {name} laser")
    laser = record.lasers[name]
    calibration = record.calibrations[name]
    if ret not in laser.range_images:
        raise FrameDecodeError(f"{name} laser has no return {ret} range image")
    return checked_return(inflate_matrix(laser.range_images[ret], 4, f"{name} return {ret} range image"),
                          calibration, name, ret)


def checked_return(image: np.ndarray, calibration: LaserCalibration, name: str, ret: int) -> np.ndarray:
    """``image`` (laser ``name``'s return ``ret``, [H, W, 4]), its rows checked against ``calibration`` and
    its values against ``limits``; a ``FrameDecodeError`` naming the problem."""
    if calibration.beam_inclinations is not None and len(calibration.beam_inclinations) != image.shape[0]:
        raise FrameDecodeError(
            f"{name} return {ret} range image has {image.shape[0]} rows but the {name} calibration has "
            f"{len(calibration.beam_inclinations)} beam inclinations"
        )
    problem = limits.range_image_problem(image)
    if problem:
        raise FrameDecodeError(f"{name} return {ret} range image {problem}")
    return image


def check_same_shapes(name: str, images: dict[int, np.ndarray | RangeImage]) -> None:
    """Raise ``FrameDecodeError`` unless all of a laser's returns (raw or built) have one (H, W)."""
    shapes = {ret: tuple(image.shape[:2]) for ret, image in images.items()}  # RangeImage.shape is (H, W)
    first_ret, first = next(iter(shapes.items()))
    for ret, shape in shapes.items():
        if shape != first:
            raise FrameDecodeError(f"{name} return {ret} range image is {shape}, return {first_ret} is {first}")


def top_pixel_poses(record: FrameRecord) -> "PixelPoses | None":
    """Inflate the TOP lidar's per-pixel poses, with their per-column rotations; None without a TOP laser."""
    laser = record.lasers.get("TOP")
    if laser is None:
        return None  # inflate_return says so
    if laser.pixel_pose is None:
        raise FrameDecodeError("TOP laser has no range_image_pose_compressed (per-pixel pose)")
    return checked_pixel_poses(inflate_matrix(laser.pixel_pose, 6, "TOP range image pose"), record.pose)


def checked_pixel_poses(image: np.ndarray, frame_pose: np.ndarray) -> "PixelPoses":
    """``PixelPoses`` of a TOP pose image [H, W, 6], checked against ``limits`` and the frame pose (4, 4)."""
    poses = PixelPoses(image)
    problem = limits.sweep_motion_problem(poses.image[:1] if poses.per_column else poses.image, frame_pose[:3, 3])
    if problem:
        raise FrameDecodeError(f"TOP range image pose {problem}")
    if poses.per_column:
        poses.grid()
    return poses


def inflate_checked(
    record: FrameRecord, name: str, ret: int, pixel_pose: "Callable[[], PixelPoses | None]"
) -> np.ndarray:
    """``inflate_return``, and for TOP the check that ``pixel_pose()`` has the image's (H, W)."""
    image = inflate_return(record, name, ret)
    check_pose_shape(name, image, pixel_pose)
    return image


def check_pose_shape(name: str, image: np.ndarray, pixel_pose: "Callable[[], PixelPoses | None]") -> None:
    """For TOP, a ``FrameDecodeError`` unless ``pixel_pose()`` has the range image's (H, W)."""
    if name == "TOP":
        poses = pixel_pose()
        if poses is not None and poses.image.shape[:2] != image.shape[:2]:
            raise FrameDecodeError(f"TOP pixel pose is {poses.image.shape[:2]}, its range image is {image.shape[:2]}")


def return_range_image(
    record: FrameRecord,
    name: str,
    ret: int,
    world_to_vehicle: np.ndarray | None,
    pixel_pose: "Callable[[], PixelPoses | None]",
    slabs: SlabPool | None = None,
) -> RangeImage:
    """Decode laser ``name``'s return ``ret`` of ``record`` into a ``RangeImage``.

    ``pixel_pose`` (used for TOP): a function giving ``top_pixel_poses(record)``,
    e.g. the ``result`` of a job inflating them alongside. The arrays are
    views of one allocation (``output_arrays``), from ``slabs`` when given.
    """
    image = inflate_checked(record, name, ret, pixel_pose)
    return laser_range_image(image, name, record.calibrations[name], world_to_vehicle, pixel_pose, slabs)


def laser_range_image(
    image: np.ndarray,
    name: str,
    calibration: LaserCalibration,
    world_to_vehicle: np.ndarray | None,
    pixel_pose: "Callable[[], PixelPoses | None]",
    slabs: SlabPool | None = None,
) -> RangeImage:
    """``build_range_image`` of laser ``name``'s checked [H, W, 4] ``image`` into ``output_arrays`` (from
    ``slabs`` when given), with ``pixel_pose()`` for TOP."""
    poses = pixel_pose() if name == "TOP" else None
    out = output_arrays(*image.shape[:2], slabs=slabs)
    return build_range_image(image, calibration, poses, world_to_vehicle, out=out)


def output_arrays(height: int, width: int, slabs: SlabPool | None = None) -> tuple[np.ndarray, ...]:
    """(tensor, mask, point_index, no_label_zone) arrays of one image, for ``build_range_image(out=)``.

    All are views of one allocation, uninitialised (``build_range_image``
    writes every element): a slab of ``slabs`` when given, else new memory.
    A large one gets huge pages, so some hundred page faults fewer than
    separate (H, W) arrays when it is fresh. (A view keeps the whole
    allocation alive.) The tensor comes first, then the point index, then
    the flags, so that every array is aligned for its type.
    """
    pixels = height * width
    channels = len(CHANNELS)
    nbytes = pixels * (4 * channels + 4 + 1 + 1)
    memory = np.empty(nbytes, dtype=np.uint8) if slabs is None else slabs.take(nbytes)
    tensor, rest = np.split(memory, [pixels * 4 * channels])
    index, flags = np.split(rest, [pixels * 4])
    flags = flags.view(bool).reshape(2, height, width)
    return (tensor.view(np.float32).reshape(channels, height, width), flags[0],
            index.view(np.int32).reshape(height, width), flags[1])


def angle_tables(calibration: LaserCalibration, height: int, width: int) -> tuple[np.ndarray, ...]:
    """(inclinations, azimuths, sin_inc, cos_inc, sin_az, cos_az) float32 of a laser's rows and columns.

    Cached: a segment's calibrations are the same in every frame.
    """
    beams = calibration.beam_inclinations
    return _angle_tables(
        calibration.name,
        calibration.extrinsic.tobytes(),
        None if beams is None else beams.tobytes(),
        calibration.beam_inclination_min,
        calibration.beam_inclination_max,
        height,
        width,
    )


@functools.lru_cache(maxsize=64)
def _angle_tables(name, extrinsic, beams, lo, hi, height, width) -> tuple[np.ndarray, ...]:
    calibration = LaserCalibration(
        name, np.frombuffer(extrinsic).reshape(4, 4), None if beams is None else np.frombuffer(beams), lo, hi
    )
    inclinations = calibration.row_inclinations(height)
    azimuths = calibration.column_azimuths(width)
    tables = (inclinations, azimuths, *f32math.sincos(inclinations), *f32math.sincos(azimuths))
    for table in tables:
        table.flags.writeable = False
    return tables


def build_range_image(
    image: np.ndarray,
    calibration: LaserCalibration,
    pixel_pose: "PixelPoses | None" = None,
    world_to_vehicle: np.ndarray | None = None,
    dense: bool | None = None,
    out: tuple[np.ndarray, ...] | None = None,
) -> RangeImage:
    """``RangeImage`` from an inflated [H, W, 4] WOD range image.

    Pixels with range > 0 are valid (``mask``); their range, intensity,
    elongation and x, y, z (vehicle frame, metres) fill the tensor, zeros
    elsewhere. The inclination and azimuth channels hold every row's and
    column's angle (laser frame, radians) at all pixels. ``pixel_pose`` with
    ``world_to_vehicle`` (TOP only) applies the rolling-shutter correction.
    Images with mostly valid pixels are computed on the whole grid, a block
    of rows at a time so that the many passes stay in cache; sparse ones
    (second returns) on their valid pixels only. ``dense`` forces one way;
    both give the same result. ``out``: the arrays to fill, as
    ``output_arrays`` gives them (default: new ones); every element is
    written, whatever they held.
    """
    height, width = image.shape[:2]
    tables = angle_tables(calibration, height, width)
    inclinations, azimuths = tables[:2]
    tensor, valid, point_index, no_label_zone = output_arrays(height, width) if out is None else out
    tensor[CHANNEL_INDEX["inclination"]] = inclinations[:, None]
    tensor[CHANNEL_INDEX["azimuth"]] = azimuths[None, :]
    if dense is None:  # judged on every 8th row; either way the output is the same
        sample = image[::8, :, 0]
        dense = 2 * int(np.count_nonzero(sample > 0)) > sample.size
    if dense:
        block = max(1, _BLOCK_PIXELS // width)
        count = 0
        for r0 in range(0, height, block):
            rows = slice(r0, min(height, r0 + block))
            count = _dense_rows(image, valid, tensor, point_index, no_label_zone, rows, count, tables, calibration, pixel_pose, world_to_vehicle)
    else:
        np.greater(image[..., 0], 0.0, out=valid)
        count = int(np.count_nonzero(valid))
        _sparse(image, valid, count, tensor, point_index, tables, calibration, pixel_pose, world_to_vehicle)
        np.equal(image[..., 3], NO_LABEL_ZONE, out=no_label_zone)
    return RangeImage(tensor, valid, point_index, fields={"no_label_zone": no_label_zone}, stats={"valid": count})


NO_LABEL_ZONE = 1.0
"""Value of WOD's range-image channel 3 at pixels in a no label zone (elsewhere -1)."""

_BLOCK_PIXELS = 32768  # a block's work arrays (~60 bytes a pixel) fit in a 2 MB L2 cache; measured best of 4K..1M


def _dense_rows(image, valid, tensor, point_index, no_label_zone, rows, first, tables, calibration, pixel_pose, world_to_vehicle) -> int:
    """Fill ``rows`` of the outputs (``valid`` included), computing every pixel; returns the next point index.

    Empty pixels are cleared with a bitwise AND against an all-ones / all-zeros
    word per pixel, fused with the copy out of the interleaved WOD image: one
    pass per channel, and exact (+0.0 at empty pixels, whatever they held).
    """
    _, _, sin_inc, cos_inc, sin_az, cos_az = tables
    pixels = image[rows]
    shape = pixels.shape[:2]
    ok = np.greater(pixels[..., 0], 0.0, out=valid[rows])
    keep = np.negative(ok, dtype=np.int32, out=geometry.scratch("keep", shape, np.int32))  # -1 valid, 0 empty
    source = pixels.view(np.int32)
    target = tensor.view(np.int32)
    for c in range(3):  # range, intensity, elongation
        np.bitwise_and(source[..., c], keep, out=target[c, rows])
    xyz = geometry.laser_frame_points(tensor[0, rows], sin_inc[rows, None], cos_inc[rows, None], sin_az[None, :], cos_az[None, :])
    out = tensor[5:8, rows]
    if pixel_pose is None:
        geometry.transform(xyz, calibration.extrinsic, out, exact=False)
    else:
        rotation, translation = pixel_pose.grid()
        vehicle = geometry.transform(xyz, calibration.extrinsic, geometry.scratch("vehicle", xyz.shape, np.float32), exact=True)
        geometry.motion_compensate(vehicle, _rows(rotation, rows), _rows(translation, rows), world_to_vehicle, out)
    np.bitwise_and(target[5:8, rows], keep, out=target[5:8, rows])
    np.equal(pixels[..., 3], NO_LABEL_ZONE, out=no_label_zone[rows])
    # point index: running count of valid pixels, -1 (0 - 1) at empty ones
    index = point_index[rows].reshape(-1)
    np.cumsum(ok.reshape(-1), dtype=np.int32, out=index)
    count = int(index[-1])
    index += first
    index &= keep.reshape(-1)
    index -= 1
    return first + count


def _sparse(image, valid, count, tensor, point_index, tables, calibration, pixel_pose, world_to_vehicle) -> None:
    """Fill the measured and x, y, z channels (zeros at empty pixels) and the point index at the valid pixels."""
    _, _, sin_inc, cos_inc, sin_az, cos_az = tables
    tensor[:3] = 0.0
    tensor[5:] = 0.0
    width = image.shape[1]
    index = np.flatnonzero(valid)
    rows, cols = np.divmod(index, width)
    pixels = image.reshape(-1, 4)[index]
    xyz = geometry.laser_frame_points(pixels[:, 0], sin_inc[rows], cos_inc[rows], sin_az[cols], cos_az[cols])
    points = np.empty_like(xyz)
    if pixel_pose is None:
        geometry.transform(xyz, calibration.extrinsic, points, exact=False)
    else:
        vehicle = geometry.transform(xyz, calibration.extrinsic, np.empty_like(xyz), exact=True)
        rotation, translation = pixel_pose.at(index, cols)
        geometry.motion_compensate(vehicle, rotation, translation, world_to_vehicle, points)
    flat = tensor.reshape(len(CHANNELS), -1)
    for c in range(3):
        flat[c, index] = pixels[:, c]
        flat[5 + c, index] = points[c]
    point_index.fill(-1)
    point_index.reshape(-1)[index] = np.arange(count, dtype=np.int32)


def _rows(entries, rows: slice):
    """Rows ``rows`` of per-pixel (H, W) pose entries; per-column (W,) entries as they are."""
    if isinstance(entries, (list, tuple)):
        return type(entries)(_rows(entry, rows) for entry in entries)
    return entries[rows] if entries.ndim == 2 else entries


def _rows_identical(image: np.ndarray) -> bool:
    """Whether every row of an (H, W, C) array equals row 0, bit for bit."""
    bits = image.view(np.uint32)
    return bool((bits == bits[:1]).all())


class PixelPoses:
    """The TOP lidar's per-pixel vehicle poses [H, W, 6] (roll, pitch, yaw, x, y, z).

    A lidar fires all rows of a column at once, so WOD's pose images are
    constant down each column; then rotations are computed once per column
    and broadcast (the same numbers as per pixel, at 1/H of the cost).
    Otherwise they are computed per pixel.
    """

    def __init__(self, image: np.ndarray):
        self.image = image
        self.per_column = _rows_identical(image)
        problem = limits.pixel_pose_problem(image[:1] if self.per_column else image)
        if problem:
            raise FrameDecodeError(f"TOP range image pose {problem}")
        self._grid = None

    def _rotations(self, table: np.ndarray) -> tuple[list[list[np.ndarray]], tuple]:
        rotation = geometry.pose_rotations(table[..., 0], table[..., 1], table[..., 2])
        return geometry.widen_rotation(rotation), (table[..., 3], table[..., 4], table[..., 5])

    def grid(self):
        """Rotation entries (``widen_rotation``) and translations broadcasting over the (H, W) grid (computed once)."""
        if self._grid is None:
            table = np.ascontiguousarray(self.image[0]) if self.per_column else self.image
            self._grid = self._rotations(table)
        return self._grid

    def at(self, index: np.ndarray, cols: np.ndarray):
        """Rotation entries and translations of the pixels with flat ``index`` (columns ``cols``)."""
        if self.per_column:
            rotation, translation = self.grid()
            return [[entry[cols] for entry in row] for row in rotation], tuple(t[cols] for t in translation)
        return self._rotations(self.image.reshape(-1, 6)[index])
