"""Waymo range images at any width: one lidar's points re-assembled into a W-column image.

WOD range images come at each lidar's own shots per revolution (TOP 2650
columns, the other four 600). For another width the points of both returns
go through :func:`rangekit.assembly.assemble`, the path KITTI scans take: the
calibrated beam inclinations are the rows, each point's column is its
azimuth binned into ``width`` columns, and points sharing a pixel go to extra
layers in order of range, so nothing is lost.

Each point is placed by its beam direction (its native row's inclination and
its native column's azimuth, in the laser frame turned by the extrinsic's yaw
so that columns follow ``rangekit.conventions`` as the native ones do) and
carries its native channel values unchanged: range, intensity, elongation,
inclination, azimuth and x, y, z (vehicle frame, rolling-shutter corrected)
are the native pixel's float32 values, bit for bit. Empty pixels hold 0 except
the inclination and azimuth channels, which hold their row's and column's
angles (laser frame, radians) as in a native image.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from ..assembly import assemble
from ..conventions import CHANNEL_INDEX, TWO_PI
from ..errors import ConfigError
from ..io.waymo.frame import LASER_IDS, LaserCalibration
from ..range_image import RangeImage
from ..sensor import LaserIntrinsics
from .base import parse_width

NO_LABEL_ZONE = "no_label_zone"


def beam_intrinsics(native: RangeImage) -> LaserIntrinsics:
    """The lidar as a :class:`LaserIntrinsics`: one laser per row at its calibrated inclination, at the origin.

    ``native`` is one of the lidar's WOD range images (its inclination channel
    holds each row's beam, row 0 the highest). Its shots sit on the native
    column centres ``pi - (c + 0.5) * 2 pi / W``, which ``azimuth_offset`` says.
    Cached (with its row lookup table): a segment's beams are the same in every frame.
    """
    inclination = np.ascontiguousarray(native.tensor[CHANNEL_INDEX["inclination"], :, 0], dtype=np.float64)
    return _beam_intrinsics(inclination.tobytes(), native.width)


@functools.lru_cache(maxsize=16)
def _beam_intrinsics(inclination: bytes, steps: int) -> LaserIntrinsics:
    rows = np.frombuffer(inclination)
    step = TWO_PI / steps
    offset = np.full(len(rows), (math.pi - 0.5 * step) % step)
    return LaserIntrinsics(rows, np.zeros(len(rows)), azimuth_offset=offset, azimuth_steps=steps)


def native_points(returns: list[RangeImage]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(channels (K, C) float32, rows, cols, no_label_zone (K,) bool) of every valid pixel of ``returns``.

    Return by return, row-major within one: the first return's points keep
    their ``point_index``, the second's follow.
    """
    parts = []
    for image in returns:
        row, col = np.nonzero(image.mask)
        zone = image.fields.get(NO_LABEL_ZONE)
        parts.append((image.tensor[:, row, col].T, row, col,
                      np.zeros(row.size, bool) if zone is None else zone[row, col]))
    channels, rows, cols, zones = (np.concatenate(column) for column in zip(*parts))
    return np.ascontiguousarray(channels), rows, cols, zones


def beam_directions(channels: np.ndarray, rows: np.ndarray, cols: np.ndarray, native: RangeImage) -> np.ndarray:
    """(K, 3) float32 points on each pixel's beam at its range: the assembly's input.

    Laser frame turned by the extrinsic's yaw (the frame the native columns are
    laid out in): x forward, z along the spin axis, metres.
    """
    inclination = native.tensor[CHANNEL_INDEX["inclination"], :, 0].astype(np.float64)[rows]
    azimuth = math.pi - (cols + 0.5) * (TWO_PI / native.width)
    distance = channels[:, CHANNEL_INDEX["range"]].astype(np.float64)
    horizontal = distance * np.cos(inclination)
    xyz = np.stack([horizontal * np.cos(azimuth), horizontal * np.sin(azimuth), distance * np.sin(inclination)], axis=1)
    return xyz.astype(np.float32)


def reassemble(returns: list[RangeImage], calibration: LaserCalibration, width: int, fov=None,
               layers: int | None = None) -> RangeImage:
    """One lidar's returns (1 first, then 2) as a ``width``-column image, its collisions in extra layers.

    ``fov`` and ``layers`` as :func:`rangekit.assembly.assemble` takes them
    (a crop, a cap on layers). ``point_index`` numbers the first return's
    points row-major, then the second's; ``stats`` are the assembly's
    (``input`` = ``layer0`` + ``extra_layers`` + ``outside_crop`` + ...).
    """
    native = returns[0]
    channels, rows, cols, zones = native_points(returns)
    image = assemble(beam_directions(channels, rows, cols, native), beam_intrinsics(native), width=width, fov=fov,
                     layers=layers, point_fields=("x", "y", "z"))
    columns = (image.column_offset + np.arange(image.width)) % image.full_width
    row_angles = native.tensor[CHANNEL_INDEX["inclination"], :, 0]
    column_angles = calibration.column_azimuths(image.full_width)[columns]
    zone_image = np.zeros(image.shape, dtype=bool)
    for layer in (image, *image.layers):
        ids = layer.point_index[layer.mask]
        layer.tensor[CHANNEL_INDEX["inclination"]] = row_angles[:, None]
        layer.tensor[CHANNEL_INDEX["azimuth"]] = column_angles[None, :]
        layer.tensor[:, layer.mask] = channels[ids].T
    zone_image[image.mask] = zones[image.point_index[image.mask]]
    image.fields = {NO_LABEL_ZONE: zone_image}
    return image


def parse_widths(width: int | str) -> int | str:
    """A Waymo ``--width``: ``"native"``, ``N`` (the TOP lidar's columns) or ``LIDAR=N,...`` pairs, canonical.

    Pairs set each named lidar's width (``N`` or ``native``); lidars not named
    stay native. The canonical form (what a config stores) lists the pairs in
    laser order (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR) without the native
    ones, and is a plain ``N`` when only TOP's is set, ``"native"`` when none
    is: two spellings of one choice are one config. A ``ConfigError`` for any
    other text, an unknown lidar or one named twice.
    """
    if not isinstance(width, str) or "=" not in width:
        return parse_width(width)
    chosen: dict[str, int | str] = {}
    for pair in width.split(","):
        name, _, value = pair.partition("=")
        name = name.strip().upper()
        if name not in LASER_IDS:
            raise ConfigError(f"width {width!r}: unknown lidar {name!r} (the lidars: {', '.join(LASER_IDS)})")
        if name in chosen:
            raise ConfigError(f"width {width!r} names the {name} lidar twice")
        chosen[name] = parse_width(value.strip())
    pairs = [(name, chosen[name]) for name in LASER_IDS if chosen.get(name, "native") != "native"]
    if not pairs:
        return "native"
    if [name for name, _ in pairs] == ["TOP"]:
        return pairs[0][1]
    return ",".join(f"{name}={value}" for name, value in pairs)


def width_of(width: int | str, laser: str) -> int | str:
    """The columns (or ``"native"``) of ``laser`` under a canonical Waymo width (see :func:`parse_widths`)."""
    if isinstance(width, str) and "=" in width:
        return dict(parse_pair(pair) for pair in width.split(",")).get(laser, "native")
    return width if laser == "TOP" else "native"


def parse_pair(pair: str) -> tuple[str, int | str]:
    """``"FRONT=512"`` -> ``("FRONT", 512)``."""
    name, _, value = pair.partition("=")
    return name, parse_width(value)
