"""Augmentation of Samples: horizontal flip and horizontal shift, exact on the pixel grid.

Both move whole pixels, so image, mask, point_index, extra layers, targets
and boxes stay consistent with each other (docs/augment.md):

- :func:`flip` mirrors the scene about the sensor's x-z plane (y -> -y):
  column c of the full sweep becomes W - 1 - c; a crop's window is mirrored.
- :func:`shift` rotates the scene about +z by ``k`` columns (angle
  -k * 2 pi / W, so column c becomes c + k): a 360 degree image rolls with
  wrap-around; a crop keeps its pixels and its window moves by k columns
  within the full sweep.

A sample with one image per lidar moves every image by the same rotation
(:func:`transform`, :func:`shift_step`).

Pure numpy; tensors a transform leaves unchanged are shared with the input
Sample, not copied. :class:`AugmentPolicy` draws flips and shifts from a
seedable generator for data loaders.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import targets as T
from . import tensors
from .conventions import CHANNEL_INDEX, TWO_PI
from .errors import ConfigError
from .multi_image import join_images, split_images
from .sample import Sample

_X, _Y, _AZ = CHANNEL_INDEX["x"], CHANNEL_INDEX["y"], CHANNEL_INDEX["azimuth"]
_PIXEL_IMAGES = (
    T.MASK,
    T.POINT_INDEX,
    T.TARGET_CLASS,
    T.TARGET_INSTANCE,
    T.TARGET_TOP_SAME,
    T.TARGET_N_POINTS,
)
_UNCHANGED = (*tensors.names_where(kind="per-box"), *tensors.names_where(kind="count"))
"""Per-box values and counts: a flip or shift leaves them as they are."""


def rotate_xy(x: np.ndarray, y: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) float32 rotated by ``angle`` (radians, counter-clockwise about +z).

    float32 maths in a fixed order (x c - y s, x s + y c), so rotating points
    and rotating an image's x, y channels give the same bits.
    """
    x, y = np.asarray(x, dtype=np.float32), np.asarray(y, dtype=np.float32)
    new_x, new_y = x.copy(), y.copy()
    _rotate_into(new_x, new_y, angle)
    return new_x, new_y


def _rotate_into(x: np.ndarray, y: np.ndarray, angle: float) -> None:
    """``rotate_xy`` in place on float32 arrays (the same operations, so the same bits)."""
    c, s = np.float32(math.cos(angle)), np.float32(math.sin(angle))
    new_x = x * c
    new_x -= y * s
    y *= c
    y += x * s
    x[...] = new_x


def rotate_points(points: np.ndarray, angle: float) -> np.ndarray:
    """A float32 copy of (N, >=3) ``points`` rotated about +z by ``angle`` radians (x, y = columns 0, 1)."""
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, 0], out[:, 1] = rotate_xy(out[:, 0], out[:, 1], angle)
    return out


def mirror_points(points: np.ndarray) -> np.ndarray:
    """A copy of (N, >=3) ``points`` mirrored about the x-z plane (y -> -y)."""
    out = np.array(points, copy=True)
    out[:, 1] = -out[:, 1]
    return out


def shift_angle(columns: int, full_width: int) -> float:
    """The rotation about +z (radians) that moves the scene by ``columns`` columns of a ``full_width`` sweep."""
    return -columns * TWO_PI / full_width


def _geometry(sample: Sample) -> tuple[int, int, int]:
    try:
        full_width = int(sample.meta["full_width"])
        offset = int(sample.meta.get("column_offset", 0))
    except (KeyError, TypeError, ValueError):
        raise ConfigError("augment: the sample's meta needs full_width (and column_offset); build it with targets.build_sample") from None
    return full_width, offset, sample[T.MASK].shape[-1]


def _check_names(sample: Sample) -> None:
    known = (T.RANGE_IMAGE, *_PIXEL_IMAGES, *_UNCHANGED, *T.LAYER_NAMES, T.BOXES, T.TARGET_BOX, T.TARGET_LEFT_SAME,
             T.TARGET_BOX_RELATIVE)
    unknown = [k for k in sample.tensors if k not in known and not k.startswith(T.FIELD_PREFIX)]
    if unknown:
        raise ConfigError(f"augment: no rule to transform tensor(s) {', '.join(sorted(unknown))}")
    if T.TARGET_INSTANCE not in sample.tensors and (T.TARGET_BOX in sample.tensors or T.TARGET_BOX_RELATIVE in sample.tensors):
        raise ConfigError(f"augment: box targets move with their pixels, found through {T.TARGET_INSTANCE}; the sample has none")
    partial = [name for name in T.LAYER_NAMES if name not in sample.tensors]
    if 0 < len(partial) < len(T.LAYER_NAMES):
        raise ConfigError(f"augment: the extra layers' point list lacks {', '.join(partial)}")


def _new_meta(sample: Sample, offset: int, width: int, full_width: int, step: dict[str, Any]) -> dict[str, Any]:
    meta = dict(sample.meta)
    meta["column_offset"] = offset
    if width < full_width:
        left = math.pi - offset * TWO_PI / full_width
        meta["fov"] = [float(T.wrap_angle(left)), float(T.wrap_angle(left - width * TWO_PI / full_width))]
    meta["augment"] = [*sample.meta.get("augment", []), step]
    return meta


def flip(sample: Sample) -> Sample:
    """The sample mirrored about the sensor's x-z plane (y -> -y; azimuths and headings negated)."""
    return transform(sample, flip=True, columns=0)


def shift(sample: Sample, columns: int) -> Sample:
    """The sample with the scene rotated about +z by ``columns`` columns (column c -> c + columns).

    A full 360 degree image rolls (wrap-around); a crop keeps its pixels and
    its window moves to ``column_offset + columns`` in the full sweep. x, y,
    azimuth, box centres and headings rotate; range, inclination and the
    box-relative targets are rotation invariant and stay as they are.
    """
    return transform(sample, flip=False, columns=columns)


def transform(sample: Sample, flip: bool, columns: int) -> Sample:
    """``shift(flip(sample), columns)`` (or just the shift) in one pass over the tensors.

    A sample with several images (one per lidar, ``rangekit.multi_image``)
    moves each by the same rotation: ``columns`` counts the main image's
    columns, and must be a whole number of every image's columns
    (:func:`shift_step`); a flip mirrors each image within its own sweep.
    The box list moves once.
    """
    parts = split_images(sample)
    if len(parts) == 1:
        return _transform_image(sample, flip, columns)
    full_width = _geometry(parts[None])[0]
    k = int(columns) % full_width
    step = shift_step(sample)
    if k % step:
        raise ConfigError(f"augment: a shift of {columns} columns of {full_width} is not a whole number of columns of "
                          f"every lidar's image (widths {_widths(parts)}); shift by multiples of {step}")
    angle = shift_angle(k, full_width)
    moved = {tag: _transform_image(part, flip, k * _geometry(part)[0] // full_width, angle)
             for tag, part in parts.items()}
    return join_images(moved)


def _widths(parts: dict[str | None, Sample]) -> list[int]:
    return [_geometry(part)[0] for part in parts.values()]


def shift_step(sample: Sample) -> int:
    """The smallest shift (columns of the main image) that moves every image of ``sample`` by whole columns.

    1 for a one-image sample; e.g. 53 for Waymo's TOP (2650 columns) with the
    600-column lidars (7.2 degrees, 12 of their columns).
    """
    parts = split_images(sample)
    widths = _widths(parts)
    full_width = _geometry(parts[None])[0] if None in parts else widths[0]
    return math.lcm(*(full_width // math.gcd(full_width, width) for width in widths))


def _transform_image(sample: Sample, flip: bool, columns: int, angle: float | None = None) -> Sample:
    """:func:`transform` of a one-image sample; ``angle`` (radians) the rotation when the caller fixes it."""
    _check_names(sample)
    full_width, offset, width = _geometry(sample)
    k = int(columns) % full_width
    full = width == full_width
    roll = k if full else 0
    step: dict[str, Any] = {"flip": True} if flip else {}
    if k or not flip:
        step["shift"] = k
    if flip:
        offset = 0 if full else (full_width - offset - width) % full_width
    if not full:
        offset = (offset + k) % full_width
    if not flip and k == 0:
        return Sample(dict(sample.tensors), _new_meta(sample, offset, width, full_width, step))
    angle = shift_angle(k, full_width) if angle is None else angle
    foreground = None
    out: dict[str, np.ndarray] = {}
    if T.LAYERS_POINTS in sample.tensors:
        out.update(_move_layer_points(sample, flip, roll, width, angle))
    for name, value in sample.tensors.items():
        if name in out:
            continue
        if name in _UNCHANGED:
            out[name] = value
        elif name == T.BOXES:
            out[name] = _move_boxes(value.T.copy(), flip, angle).T.copy()
        elif name == T.TARGET_LEFT_SAME:
            out[name] = _permute_left_same(value, flip, roll, full)
        elif not flip and roll == 0 and name not in (T.RANGE_IMAGE, T.TARGET_BOX):
            out[name] = value  # a crop's window moves: its pixels stay
        elif name in (T.TARGET_BOX, T.TARGET_BOX_RELATIVE):
            if foreground is None:
                foreground = _foreground_moves(sample[T.TARGET_INSTANCE], flip, roll)
            out[name] = _move_box_targets(name, value, *foreground, flip, angle)
        else:
            moved = _permute_columns(value, flip, roll)
            if name == T.RANGE_IMAGE:
                _move_channels(moved, flip, angle, _permute_columns(sample[T.MASK], flip, roll))
            out[name] = moved
    return Sample(out, _new_meta(sample, offset, width, full_width, step))


def _foreground_moves(instance: np.ndarray, flip: bool, roll: int) -> tuple[np.ndarray, np.ndarray]:
    """(before, after): flat indices of the pixels of a box, and where the columns' move takes each."""
    width = instance.shape[-1]
    before = np.flatnonzero(instance.reshape(-1) >= 0)
    row, col = np.divmod(before, width)
    if flip:
        col = width - 1 - col
    return before, row * width + (col + roll) % width


def _move_box_targets(name: str, value: np.ndarray, before: np.ndarray, after: np.ndarray, flip: bool,
                      angle: float) -> np.ndarray:
    """``target/box`` or ``target/box_relative`` moved: its foreground values carried over, 0 elsewhere.

    The targets are 0 off the boxes' pixels (docs/targets.md), so only the
    foreground is read and written; the rest is fresh zeroed memory.
    """
    channels = value.shape[0]
    values = value.reshape(channels, -1)[:, before]
    if name == T.TARGET_BOX:
        _move_boxes(values, flip, angle)
    elif flip:  # box_relative: rotation invariant, mirrored
        _negate_into(values[1])
        _negate_heading(values[6])
    moved = np.zeros(value.shape, dtype=value.dtype)
    moved.reshape(channels, -1)[:, after] = values
    return moved


def _permute_columns(value: np.ndarray, flip: bool, roll: int) -> np.ndarray:
    """A copy of ``value`` with its last axis reversed (``flip``) and then rolled by ``roll``, in block copies."""
    source = value
    if flip:
        if value.itemsize == 1 and value.shape[-1] % 8 == 0 and value.flags.c_contiguous and value.size:
            # 1-byte types: reverse 8-byte words, then the bytes within each word (3x faster than a strided copy).
            source = value.view(np.uint64)[..., ::-1].byteswap().view(value.dtype)
            if roll == 0:
                return source
        else:
            source = value[..., ::-1]
    out = np.empty_like(value)
    if roll == 0:
        np.copyto(out, source)
    else:
        out[..., roll:] = source[..., :-roll]
        out[..., :roll] = source[..., -roll:]
    return out


def _permute_left_same(left: np.ndarray, flip: bool, roll: int, full: bool) -> np.ndarray:
    """left_same moved with the pixels; after a flip the old right neighbour is the new left one."""
    if flip:
        mirrored = np.empty_like(left)
        mirrored[:, 1:] = left[:, :0:-1]
        mirrored[:, 0] = left[:, 0] if full else T.NEIGHBOUR_EMPTY
        left = mirrored
    return _permute_columns(left, False, roll) if roll else left


def _negate_into(values: np.ndarray) -> None:
    """values = -values in place, with 0 staying +0 (empty pixels keep the bytes of an assembled image)."""
    np.subtract(values.dtype.type(0), values, out=values)


def _negate_heading(heading: np.ndarray) -> None:
    """Negate float32 headings in [-pi, pi] in place, keeping them in [-pi, pi)."""
    _negate_into(heading)
    pi = np.float32(math.pi)
    np.subtract(heading, np.float32(TWO_PI), out=heading, where=heading >= pi)


def _wrap_into(angle: np.ndarray) -> None:
    """Wrap float32 angles within one turn of [-pi, pi) into it, in place."""
    pi = np.float32(math.pi)
    np.subtract(angle, np.float32(TWO_PI), out=angle, where=angle >= pi)
    np.add(angle, np.float32(TWO_PI), out=angle, where=angle < -pi)


def _move_channels(image: np.ndarray, flip: bool, angle: float, mask: np.ndarray) -> None:
    """Mirror and / or rotate the y, x and azimuth channels of an (8, H, W) image in place."""
    x, y, azimuth = image[_X], image[_Y], image[_AZ]
    if flip:
        _negate_into(y)
        _negate_into(azimuth)
    if angle:
        # Assembled images hold 0 at empty pixels, Waymo's the column's angle everywhere: keep either.
        held = mask | (azimuth != 0)
        _rotate_into(x, y, angle)
        azimuth += np.float32(angle)
        _wrap_into(azimuth)
        azimuth[~held] = 0.0


def _move_layer_points(sample: Sample, flip: bool, roll: int, width: int, angle: float) -> dict[str, np.ndarray]:
    """The extra-layer point list mirrored and / or rotated, moved to its new pixels and re-sorted.

    Columns move like the image's (reversed within the stored width, then
    rolled); the list is sorted again by (layer, row, col).
    """
    points = sample[T.LAYERS_POINTS].copy()
    if flip:
        _negate_into(points[:, _Y])
        _negate_into(points[:, _AZ])
    if angle:
        x, y = rotate_xy(points[:, _X], points[:, _Y], angle)
        points[:, _X], points[:, _Y] = x, y
        azimuth = points[:, _AZ] + np.float32(angle)
        _wrap_into(azimuth)
        points[:, _AZ] = azimuth
    out = {name: sample[name] for name in T.LAYER_NAMES}
    out[T.LAYERS_POINTS] = points
    if not flip and roll == 0:
        return out  # a crop's window moves: its pixels stay
    col = out[T.LAYERS_COL].astype(np.int64)
    if flip:
        col = width - 1 - col
    if roll:
        col = (col + roll) % width
    height = sample[T.MASK].shape[0]
    order = np.argsort((out[T.LAYERS_LAYER].astype(np.int64) * height + out[T.LAYERS_ROW]) * width + col, kind="stable")
    out[T.LAYERS_COL] = col.astype(np.int32)
    return {name: value[order] for name, value in out.items()}


def _move_boxes(params: np.ndarray, flip: bool, angle: float) -> np.ndarray:
    """(7, K) float32 box parameters mirrored and / or rotated about +z (in place; returned)."""
    if flip:
        _negate_into(params[1])
        _negate_heading(params[6])
    if angle:
        params[0], params[1] = rotate_xy(params[0], params[1], angle)
        params[6] += np.float32(angle)
        _wrap_into(params[6])
    return params


@dataclass
class AugmentPolicy:
    """Random flips and shifts for a data loader, reproducible from ``seed``.

    Each call flips with probability ``flip_probability`` and shifts by a
    whole number of columns drawn uniformly from [-max_shift, max_shift]
    (``max_shift=None``: any column of the full sweep; 0: no shift), in
    multiples of the sample's :func:`shift_step` (1 for one image).
    ``policy(sample)`` draws from the policy's own stream; ``policy(sample,
    index=i)`` draws from (seed, i) alone, so a sample gets the same
    augmentation whatever worker or order it is loaded in.
    """

    flip_probability: float = 0.5
    max_shift: int | None = None
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.flip_probability <= 1.0:
            raise ConfigError(f"flip_probability must be in [0, 1], got {self.flip_probability}")
        if self.max_shift is not None and (isinstance(self.max_shift, bool) or int(self.max_shift) != self.max_shift or self.max_shift < 0):
            raise ConfigError(f"max_shift must be a non-negative number of columns or None, got {self.max_shift!r}")
        self._rng = np.random.default_rng(self.seed)

    def reseed(self, seed: int) -> None:
        """Restart the policy's own stream from ``seed`` (e.g. per data-loader worker)."""
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def draw(self, full_width: int, index: int | None = None, step: int = 1) -> tuple[bool, int]:
        """(flip?, shift in columns) for one sample of a ``full_width`` sweep; shifts in multiples of ``step``."""
        rng = self._rng if index is None else np.random.default_rng([self.seed, int(index)])
        flipped = bool(rng.random() < self.flip_probability)
        if self.max_shift is None:
            columns = int(rng.integers(0, full_width // step)) * step
        else:
            columns = int(rng.integers(-(self.max_shift // step), self.max_shift // step + 1)) * step
        return flipped, columns

    def __call__(self, sample: Sample, index: int | None = None) -> Sample:
        flipped, columns = self.draw(int(sample.meta["full_width"]), index, shift_step(sample))
        if not flipped and columns % int(sample.meta["full_width"]) == 0:
            return sample
        return transform(sample, flip=flipped, columns=columns)
