"""Augmentation of Samples: horizontal flip and horizontal shift, exact on the pixel grid.

Both move whole pixels, so image, mask, point_index, extra layers, targets
and boxes stay consistent with each other (docs/augment.md):

- :func:`flip` mirrors the scene about the sensor's x-z plane (y -> -y):
  column c of the full sweep becomes W - 1 - c; a crop's window is mirrored.
- :func:`shift` rotates the scene about +z by ``k`` columns (angle
  -k * 2 pi / W, so column c becomes c + k): a 360 degree image rolls with
  wrap-around; a crop keeps its pixels and its window moves by k columns
  within the full sweep.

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
from .conventions import CHANNEL_INDEX, TWO_PI
from .errors import ConfigError
from .sample import Sample

_X, _Y, _AZ = CHANNEL_INDEX["x"], CHANNEL_INDEX["y"], CHANNEL_INDEX["azimuth"]
_CHANNEL_IMAGES = (T.RANGE_IMAGE, T.LAYERS_RANGE_IMAGE)
_BOX_PARAMS = (T.BOXES, T.TARGET_BOX)
_PIXEL_IMAGES = (
    T.MASK,
    T.POINT_INDEX,
    T.LAYERS_MASK,
    T.LAYERS_POINT_INDEX,
    T.TARGET_CLASS,
    T.TARGET_INSTANCE,
    T.TARGET_TOP_SAME,
    T.TARGET_N_POINTS,
)
_UNCHANGED = (T.BOX_CLASS, T.BOX_DIFFICULTY, T.BOX_POINTS, T.BOX_PIXELS, T.TARGET_NUM_VALID)


def rotate_xy(x: np.ndarray, y: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) rotated by ``angle`` (radians, counter-clockwise about +z), float64 maths, input dtype out."""
    c, s = math.cos(angle), math.sin(angle)
    x64, y64 = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    dtype = np.result_type(x, y)
    return (c * x64 - s * y64).astype(dtype), (s * x64 + c * y64).astype(dtype)


def rotate_points(points: np.ndarray, angle: float) -> np.ndarray:
    """A copy of (N, >=3) ``points`` rotated about +z by ``angle`` radians (x, y columns 0 and 1)."""
    out = np.array(points, copy=True)
    out[:, 0], out[:, 1] = rotate_xy(points[:, 0], points[:, 1], angle)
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
    width = sample[T.MASK].shape[-1]
    return full_width, offset, width


def _check_names(sample: Sample) -> None:
    known = (*_CHANNEL_IMAGES, *_BOX_PARAMS, *_PIXEL_IMAGES, *_UNCHANGED, T.TARGET_LEFT_SAME, T.TARGET_BOX_RELATIVE)
    unknown = [k for k in sample.tensors if k not in known and not k.startswith(T.FIELD_PREFIX)]
    if unknown:
        raise ConfigError(f"augment: no rule to transform tensor(s) {', '.join(sorted(unknown))}")


def _new_meta(sample: Sample, offset: int, width: int, full_width: int, step: dict[str, Any]) -> dict[str, Any]:
    meta = dict(sample.meta)
    meta["column_offset"] = offset
    if width < full_width:
        left = math.pi - offset * TWO_PI / full_width
        meta["fov"] = [float(T.wrap_angle(left)), float(T.wrap_angle(left - width * TWO_PI / full_width))]
    meta["augment"] = [*sample.meta.get("augment", []), step]
    return meta


def _negate(values: np.ndarray) -> np.ndarray:
    """-values, with 0 staying +0 (empty pixels keep the bytes of an assembled image)."""
    return np.subtract(values.dtype.type(0), values)


def flip(sample: Sample) -> Sample:
    """The sample mirrored about the sensor's x-z plane (y -> -y, azimuth and heading negated)."""
    _check_names(sample)
    full_width, offset, width = _geometry(sample)
    out: dict[str, np.ndarray] = {}
    for name, value in sample.tensors.items():
        if name in _CHANNEL_IMAGES:
            value = value[..., ::-1].copy()
            value[..., _Y, :, :] = _negate(value[..., _Y, :, :])
            value[..., _AZ, :, :] = _negate(value[..., _AZ, :, :])
        elif name == T.BOXES:
            value = value.copy()
            value[:, 1] = _negate(value[:, 1])
            value[:, 6] = T.wrap_angle(_negate(value[:, 6]))
        elif name == T.TARGET_BOX:
            value = value[..., ::-1].copy()
            value[1] = _negate(value[1])
            value[6] = T.wrap_angle(_negate(value[6]))
        elif name == T.TARGET_BOX_RELATIVE:
            value = value[..., ::-1].copy()
            value[1] = _negate(value[1])
            value[6] = T.wrap_angle(_negate(value[6]))
        elif name == T.TARGET_LEFT_SAME:
            value = _flip_left_same(value, wraps=width == full_width)
        elif name in _PIXEL_IMAGES or name.startswith(T.FIELD_PREFIX):
            value = value[..., ::-1].copy()
        out[name] = value
    new_offset = 0 if width == full_width else (full_width - offset - width) % full_width
    return Sample(out, _new_meta(sample, new_offset, width, full_width, {"flip": True}))


def _flip_left_same(left: np.ndarray, wraps: bool) -> np.ndarray:
    """left_same after a flip: the old right neighbour becomes the left one."""
    out = np.empty_like(left)
    out[:, 1:] = left[:, :0:-1]
    out[:, 0] = left[:, 0] if wraps else T.NEIGHBOUR_EMPTY
    return out


def _roll(value: np.ndarray, k: int) -> np.ndarray:
    """``np.roll(value, k, axis=-1)`` for 0 < k < W, as two block copies."""
    out = np.empty_like(value)
    out[..., k:] = value[..., :-k]
    out[..., :k] = value[..., -k:]
    return out


def shift(sample: Sample, columns: int) -> Sample:
    """The sample with the scene rotated about +z by ``columns`` columns (column c -> c + columns).

    A full 360 degree image rolls (wrap-around); a crop keeps its pixels and
    its window moves to ``column_offset + columns`` in the full sweep. x, y,
    azimuth, box centres and headings rotate; range, inclination and the
    box-relative targets are rotation invariant and stay as they are.
    """
    _check_names(sample)
    full_width, offset, width = _geometry(sample)
    k = int(columns) % full_width
    if k == 0:
        return Sample(dict(sample.tensors), _new_meta(sample, offset, width, full_width, {"shift": 0}))
    angle = shift_angle(k, full_width)
    roll = width == full_width
    mask = sample[T.MASK]
    out: dict[str, np.ndarray] = {}
    for name, value in sample.tensors.items():
        if name in _CHANNEL_IMAGES:
            value = _rotate_channels(value, angle, mask if name == T.RANGE_IMAGE else sample[T.LAYERS_MASK])
            value = _roll(value, k) if roll else value
        elif name == T.BOXES:
            value = _rotate_boxes(value.T, angle, None).T.copy()
        elif name == T.TARGET_BOX:
            value = _rotate_boxes(value, angle, sample[T.TARGET_INSTANCE] >= 0)
            value = _roll(value, k) if roll else value
        elif roll and (name in _PIXEL_IMAGES or name in (T.TARGET_LEFT_SAME, T.TARGET_BOX_RELATIVE) or name.startswith(T.FIELD_PREFIX)):
            value = _roll(value, k)
        out[name] = value
    new_offset = 0 if roll else (offset + k) % full_width
    return Sample(out, _new_meta(sample, new_offset, width, full_width, {"shift": k}))


def _rotate_channels(image: np.ndarray, angle: float, mask: np.ndarray) -> np.ndarray:
    """A copy of a (..., 8, H, W) channel image with x, y and azimuth rotated; empty pixels stay 0."""
    out = image.copy()
    x, y = image[..., _X, :, :], image[..., _Y, :, :]
    out[..., _X, :, :], out[..., _Y, :, :] = rotate_xy(x, y, angle)
    azimuth = T.wrap_angle(image[..., _AZ, :, :].astype(np.float64) + angle).astype(np.float32)
    out[..., _AZ, :, :] = np.where(mask, azimuth, np.float32(0))
    return out


def _rotate_boxes(params: np.ndarray, angle: float, owned: np.ndarray | None) -> np.ndarray:
    """A copy of (7, ...) box parameters rotated about +z; where ``owned`` is False they stay 0."""
    out = params.copy()
    out[0], out[1] = rotate_xy(params[0], params[1], angle)
    heading = T.wrap_angle(params[6].astype(np.float64) + angle).astype(params.dtype)
    out[6] = heading if owned is None else np.where(owned, heading, params.dtype.type(0))
    return out


@dataclass
class AugmentPolicy:
    """Random flips and shifts for a data loader, reproducible from ``seed``.

    Each call flips with probability ``flip_probability`` and shifts by a
    whole number of columns drawn uniformly from [-max_shift, max_shift]
    (``max_shift=None``: any column of the full sweep; 0: no shift).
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

    def draw(self, full_width: int, index: int | None = None) -> tuple[bool, int]:
        """(flip?, shift in columns) for one sample of a ``full_width`` sweep."""
        rng = self._rng if index is None else np.random.default_rng([self.seed, int(index)])
        flipped = bool(rng.random() < self.flip_probability)
        if self.max_shift is None:
            columns = int(rng.integers(0, full_width))
        else:
            columns = int(rng.integers(-self.max_shift, self.max_shift + 1))
        return flipped, columns

    def __call__(self, sample: Sample, index: int | None = None) -> Sample:
        flipped, columns = self.draw(int(sample.meta["full_width"]), index)
        if flipped:
            sample = flip(sample)
        return shift(sample, columns) if columns % int(sample.meta["full_width"]) else sample
