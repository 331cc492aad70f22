"""Box targets: per-pixel training targets of a range image, packed with it into a Sample.

The per-frame step of a conversion is ``build_sample(assemble(frame, intr),
frame.boxes, class_map, meta, difficulty)`` (a dataset adapter's
``frame_sample`` calls it). Pixels are the main image's valid pixels; a pixel
belongs to the box that contains its point (oriented box in the sensor /
vehicle frame, a point on a face counts as inside, overlaps go to the lower
box index, as :func:`rangekit.boxes.points_in_boxes`). Every name and value
is defined in ``docs/targets.md``; the names are :mod:`rangekit.tensors`'
(also importable from here), the class map is :mod:`rangekit.class_map`'s
and the box-in-pixel search :mod:`rangekit.box_search`'s.
:func:`compute_targets` recomputes the targets of any Sample (e.g. an
augmented one) from its image and box list.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np

from .box_search import pixel_owners, point_owners
from .boxes import Boxes
from .class_map import BACKGROUND, IGNORE, ClassMap
from .conventions import CHANNEL_INDEX, TWO_PI, wrap_angle
from .errors import InputError
from .range_image import RangeImage
from .sample import Sample
from .tensors import (
    BOX_CLASS,
    BOX_DIFFICULTY,
    BOX_PIXELS,
    BOX_POINTS,
    BOXES,
    FIELD_PREFIX,
    LAYER_NAMES,
    LAYERS_COL,
    LAYERS_LAYER,
    LAYERS_POINT_INDEX,
    LAYERS_POINTS,
    LAYERS_ROW,
    MASK,
    POINT_INDEX,
    RANGE_IMAGE,
    TARGET_BOX,
    TARGET_BOX_RELATIVE,
    TARGET_CLASS,
    TARGET_INSTANCE,
    TARGET_LEFT_SAME,
    TARGET_N_POINTS,
    TARGET_NAMES,
    TARGET_NUM_VALID,
    TARGET_TOP_SAME,
)

NEIGHBOUR_EMPTY = -1
"""``top_same`` / ``left_same`` value where this pixel or its neighbour is empty or off the image."""


DifficultyRule = Callable[[Boxes, np.ndarray], np.ndarray]
"""A dataset's difficulty rule: (boxes, box_points (M,) points inside each box) -> (M,) int8 levels."""


def keep_difficulty(boxes: Boxes, box_points: np.ndarray) -> np.ndarray:
    """The boxes' own difficulty levels (the reader's), as int8."""
    return boxes.difficulty.astype(np.int8)


def build_sample(
    range_image: RangeImage,
    boxes: Boxes,
    class_map: ClassMap,
    meta: Mapping[str, Any] | None = None,
    difficulty: DifficultyRule = keep_difficulty,
) -> Sample:
    """Pack a range image and its frame's boxes into a Sample with all training targets.

    ``boxes`` in the image's sensor / vehicle frame; ``class_map`` gives their
    training ids and ``difficulty(boxes, box_points)`` their difficulty
    levels (default: the boxes' own). A dataset's defaults for both are its
    adapter's (``rangekit.datasets.get(name).class_map`` / ``.difficulty``).
    ``meta`` is copied into the Sample's metadata, with the image's geometry,
    stats and the class map added. Boxes with non-finite parameters or a
    non-positive size raise an :class:`InputError` naming the frame and the box.
    """
    meta = dict(meta or {})
    frame_id = meta.get("frame_id")
    params = np.asarray(boxes.params, dtype=np.float64)
    bad = ~(np.isfinite(params).all(axis=1) & (params[:, 3:6] > 0).all(axis=1))
    if bad.any():
        first = int(np.argmax(bad))
        raise InputError(f"{int(bad.sum())} boxes have a non-finite or non-positive size (first: box {first}: {params[first].tolist()})", record=frame_id)
    box_params = params.astype(np.float32)
    box_params[:, 6] = wrap_angle(box_params[:, 6])
    tensors: dict[str, np.ndarray] = {
        RANGE_IMAGE: range_image.tensor,
        MASK: range_image.mask,
        POINT_INDEX: range_image.point_index,
        **dict(zip(LAYER_NAMES, range_image.layer_points())),
        BOXES: box_params,
        BOX_CLASS: class_map.lookup(boxes.class_names),
    }
    for name, value in range_image.fields.items():
        tensors[FIELD_PREFIX + name] = value
    geometry = {"full_width": int(range_image.full_width), "column_offset": int(range_image.column_offset)}
    tensors.update(compute_targets(tensors, geometry["full_width"]))
    tensors[BOX_DIFFICULTY] = np.asarray(difficulty(boxes, tensors[BOX_POINTS]), dtype=np.int8)
    meta.setdefault("frame_id", None)
    meta.update(
        fov=_fov_edges(range_image),
        width=int(range_image.width),
        height=int(range_image.height),
        stats=dict(range_image.stats),
        class_map=class_map.to_dict(),
        **geometry,
    )
    return Sample(tensors, meta)


def _fov_edges(range_image: RangeImage) -> list[float] | None:
    """The crop's (left, right) edge azimuths in radians, None for a full sweep (``assemble``'s ``fov``)."""
    if range_image.width == range_image.full_width:
        return None
    step = TWO_PI / range_image.full_width
    left = math.pi - range_image.column_offset * step
    return [float(wrap_angle(left)), float(wrap_angle(left - range_image.width * step))]


def compute_targets(tensors: Mapping[str, np.ndarray], full_width: int) -> dict[str, np.ndarray]:
    """All :data:`TARGET_NAMES` tensors from a Sample's image, mask, layers and box list.

    ``tensors`` needs ``range_image``, ``mask``, ``boxes`` and ``box_class``
    (``layers/points`` optional, counted in ``box_points``). ``full_width`` is the
    width of the full sweep: on a full 360 degree image (width ==
    full_width) column 0's left neighbour is the last column.
    """
    image = tensors[RANGE_IMAGE]
    mask = tensors[MASK]
    params = np.asarray(tensors[BOXES], dtype=np.float32).reshape(-1, 7)
    box_class = np.asarray(tensors[BOX_CLASS], dtype=np.int8)
    height, width = mask.shape
    owner = pixel_owners(image, mask, params)

    out: dict[str, np.ndarray] = {}
    flat = np.flatnonzero(owner >= 0)
    own = owner.reshape(-1)[flat]
    pixels = np.bincount(own, minlength=len(params)).astype(np.int32)
    out[TARGET_INSTANCE] = owner
    out[TARGET_CLASS] = _fill(flat, box_class[own], (height, width), np.int8)
    out[TARGET_TOP_SAME], out[TARGET_LEFT_SAME] = _same_object(owner, mask, wraps=width == full_width)
    out[TARGET_N_POINTS] = _fill(flat, pixels[own], (height, width), np.int32)
    out[TARGET_NUM_VALID] = np.array([np.count_nonzero(mask)], dtype=np.int32)
    box = np.zeros((7, height * width), dtype=np.float32)
    relative = np.zeros((7, height * width), dtype=np.float32)
    if flat.size:
        own_params = params[own].astype(np.float64)
        box[:, flat] = own_params.T
        relative[:, flat] = relative_boxes(own_params, image.reshape(len(image), -1)[:, flat]).T
    out[TARGET_BOX] = box.reshape(7, height, width)
    out[TARGET_BOX_RELATIVE] = relative.reshape(7, height, width)

    points = pixels.copy()
    if LAYERS_POINTS in tensors and len(params):
        layer_xyz = np.asarray(tensors[LAYERS_POINTS])[:, CHANNEL_INDEX["x"] : CHANNEL_INDEX["z"] + 1].T
        inside = point_owners(layer_xyz, params)
        points += np.bincount(inside[inside >= 0], minlength=len(params)).astype(np.int32)
    out[BOX_PIXELS] = pixels
    out[BOX_POINTS] = points
    return out


def relative_boxes(box: np.ndarray, channels: np.ndarray) -> np.ndarray:
    """(K, 7) boxes seen from their pixels: the range-view regression targets.

    ``box`` (K, 7) x, y, z, l, w, h, heading; ``channels`` (8, K) the pixels'
    ``CHANNELS``. Returns (dx, dy, dz, l, w, h, dheading): the offset from the
    pixel's point to the box centre, dx / dy rotated into the frame of the
    pixel's azimuth channel a (an assembled image: the point's measured
    azimuth; dx along the horizontal ray, dy to its left), and heading - a
    wrapped to [-pi, pi).
    """
    azimuth = channels[CHANNEL_INDEX["azimuth"]].astype(np.float64)
    c, s = np.cos(azimuth), np.sin(azimuth)
    dx = box[:, 0] - channels[CHANNEL_INDEX["x"]]
    dy = box[:, 1] - channels[CHANNEL_INDEX["y"]]
    out = np.empty((len(box), 7), dtype=np.float64)
    out[:, 0] = c * dx + s * dy
    out[:, 1] = c * dy - s * dx
    out[:, 2] = box[:, 2] - channels[CHANNEL_INDEX["z"]]
    out[:, 3:6] = box[:, 3:6]
    out[:, 6] = wrap_angle(box[:, 6] - azimuth)
    return out


def _fill(flat: np.ndarray, values: np.ndarray, shape: tuple[int, int], dtype) -> np.ndarray:
    out = np.zeros(shape[0] * shape[1], dtype=dtype)
    out[flat] = values
    return out.reshape(shape)


def _same_object(owner: np.ndarray, mask: np.ndarray, wraps: bool) -> tuple[np.ndarray, np.ndarray]:
    """(top_same, left_same) int8: 1 same box, 0 not, NEIGHBOUR_EMPTY where either pixel is empty."""

    def compare(here, there, here_valid, there_valid, out):
        np.copyto(out, ((here == there) & (here >= 0)).view(np.int8))
        np.copyto(out, np.int8(NEIGHBOUR_EMPTY), where=~(here_valid & there_valid))

    top = np.full(owner.shape, NEIGHBOUR_EMPTY, dtype=np.int8)
    compare(owner[1:], owner[:-1], mask[1:], mask[:-1], top[1:])
    left = np.full(owner.shape, NEIGHBOUR_EMPTY, dtype=np.int8)
    compare(owner[:, 1:], owner[:, :-1], mask[:, 1:], mask[:, :-1], left[:, 1:])
    if wraps:
        compare(owner[:, :1], owner[:, -1:], mask[:, :1], mask[:, -1:], left[:, :1])
    return top, left


__all__ = [
    "BACKGROUND",
    "BOXES",
    "BOX_CLASS",
    "BOX_DIFFICULTY",
    "BOX_PIXELS",
    "BOX_POINTS",
    "ClassMap",
    "DifficultyRule",
    "FIELD_PREFIX",
    "IGNORE",
    "LAYERS_COL",
    "LAYERS_LAYER",
    "LAYERS_POINTS",
    "LAYERS_POINT_INDEX",
    "LAYERS_ROW",
    "LAYER_NAMES",
    "MASK",
    "NEIGHBOUR_EMPTY",
    "POINT_INDEX",
    "RANGE_IMAGE",
    "TARGET_BOX",
    "TARGET_BOX_RELATIVE",
    "TARGET_CLASS",
    "TARGET_INSTANCE",
    "TARGET_LEFT_SAME",
    "TARGET_NAMES",
    "TARGET_NUM_VALID",
    "TARGET_N_POINTS",
    "TARGET_TOP_SAME",
    "build_sample",
    "compute_targets",
    "keep_difficulty",
    "relative_boxes",
    "wrap_angle",
]
