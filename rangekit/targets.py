"""Box targets: per-pixel training targets of a range image, packed with it into a Sample.

The per-frame step of a conversion is ``build_sample(assemble(frame, intr),
frame.boxes, meta=...)``. Pixels are the main image's valid pixels; a pixel
belongs to the box that contains its point (oriented box in the sensor /
vehicle frame, a point on a face counts as inside, overlaps go to the lower
box index, as :func:`rangekit.boxes.points_in_boxes`). Every name and value
is defined in ``docs/targets.md``; the names are the constants below.
:func:`compute_targets` recomputes the targets of any Sample (e.g. an
augmented one) from its image and box list.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from .boxes import Boxes
from .conventions import CHANNEL_INDEX, TWO_PI
from .errors import ConfigError, InputError
from .range_image import RangeImage
from .sample import Sample

RANGE_IMAGE = "range_image"
MASK = "mask"
POINT_INDEX = "point_index"
LAYERS_POINTS = "layers/points"
LAYERS_ROW = "layers/row"
LAYERS_COL = "layers/col"
LAYERS_LAYER = "layers/layer"
LAYERS_POINT_INDEX = "layers/point_index"
LAYER_NAMES: tuple[str, ...] = (LAYERS_POINTS, LAYERS_ROW, LAYERS_COL, LAYERS_LAYER, LAYERS_POINT_INDEX)
"""The extra layers as a point list: the fields of :class:`rangekit.range_image.LayerPoints`, in order."""
FIELD_PREFIX = "field/"
TARGET_CLASS = "target/class"
TARGET_INSTANCE = "target/instance"
TARGET_TOP_SAME = "target/top_same"
TARGET_LEFT_SAME = "target/left_same"
TARGET_N_POINTS = "target/n_points"
TARGET_NUM_VALID = "target/num_valid"
TARGET_BOX = "target/box"
TARGET_BOX_RELATIVE = "target/box_relative"
BOXES = "boxes"
BOX_CLASS = "box_class"
BOX_DIFFICULTY = "box_difficulty"
BOX_POINTS = "box_points"
BOX_PIXELS = "box_pixels"

TARGET_NAMES: tuple[str, ...] = (
    TARGET_CLASS,
    TARGET_INSTANCE,
    TARGET_TOP_SAME,
    TARGET_LEFT_SAME,
    TARGET_N_POINTS,
    TARGET_NUM_VALID,
    TARGET_BOX,
    TARGET_BOX_RELATIVE,
    BOX_POINTS,
    BOX_PIXELS,
)
"""The tensors :func:`compute_targets` derives from a Sample's image and box list."""

BACKGROUND = 0
IGNORE = -1
"""Class id of boxes a trainer should neither learn nor penalise (e.g. KITTI Van for a Car detector)."""
NEIGHBOUR_EMPTY = -1
"""``top_same`` / ``left_same`` value where this pixel or its neighbour is empty or off the image."""


@dataclass(frozen=True)
class ClassMap:
    """Dataset class names -> training class ids.

    Ids 1, 2, ... are training classes, 0 is background (never a box's id),
    :data:`IGNORE` (-1) marks boxes whose pixels a trainer should mask out.
    A name missing from ``ids`` gets ``unknown``; ``unknown=None`` makes it
    a :class:`ConfigError`.
    """

    ids: Mapping[str, int]
    unknown: int | None = None

    def __post_init__(self) -> None:
        for name, value in self.ids.items():
            if not isinstance(value, (int, np.integer)) or value == BACKGROUND or value < IGNORE or value > 127:
                raise ConfigError(f"class map: {name!r} -> {value!r}; ids are 1..127 or {IGNORE} (ignore)")
        if self.unknown is not None and self.unknown not in (IGNORE, *self.ids.values()):
            raise ConfigError(f"class map: unknown={self.unknown!r} must be {IGNORE} or one of the mapped ids")

    def lookup(self, names) -> np.ndarray:
        """(M,) int8 training ids of dataset class ``names``."""
        out = np.empty(len(names), dtype=np.int8)
        for i, name in enumerate(names):
            value = self.ids.get(str(name), self.unknown)
            if value is None:
                raise ConfigError(f"class {str(name)!r} is not in the class map ({', '.join(self.ids)}); add it or set unknown=")
            out[i] = value
        return out

    @property
    def names(self) -> dict[int, str]:
        """Training id -> the first dataset name mapped to it (ids >= 1)."""
        out: dict[int, str] = {}
        for name, value in self.ids.items():
            if value > 0:
                out.setdefault(int(value), name)
        return dict(sorted(out.items()))

    def to_dict(self) -> dict[str, Any]:
        return {"ids": {k: int(v) for k, v in self.ids.items()}, "unknown": self.unknown}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ClassMap":
        try:
            return cls(dict(data["ids"]), data.get("unknown"))
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"not a class map: {exc}") from None


def wrap_angle(angle):
    """Angle(s) wrapped into [-pi, pi), radians, computed in float64."""
    return np.mod(np.asarray(angle, dtype=np.float64) + math.pi, TWO_PI) - math.pi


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


def pixel_owners(image: np.ndarray, mask: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(H, W) int32 index of the box containing each valid pixel's point, -1 for none.

    ``image`` (8, H, W) channels, ``mask`` (H, W), ``params`` (M, 7). Same
    test as :func:`rangekit.boxes.points_in_boxes` on the pixels' x, y, z,
    but each box only visits the columns whose points' azimuths (atan2(y, x)
    of the x, y channels, whatever frame they are in) can fall in the box's
    azimuth span: O(pixels in those columns), not O(pixels x boxes).
    """
    height, width = mask.shape
    owner = np.full((height, width), -1, dtype=np.int32)
    if len(params) == 0 or not mask.any():
        return owner
    xyz = image[CHANNEL_INDEX["x"] : CHANNEL_INDEX["z"] + 1]
    visits = _box_columns(*_column_arcs(xyz, mask), *_box_spans(params))
    for m in range(len(params) - 1, -1, -1):  # reverse so the lowest index wins
        cols = _as_columns(visits[m])
        if cols is None:
            continue
        sub = xyz[:, :, cols]
        rows, at = np.nonzero(mask[:, cols] & _near(sub, params[m]))
        if rows.size == 0:
            continue
        inside = _inside(sub[:, rows, at], params[m])
        columns = np.arange(width)[cols][at[inside]]
        owner[rows[inside], columns] = m
    return owner


def _box_columns(middle: np.ndarray, half: np.ndarray, span_middle: np.ndarray, span_half: np.ndarray) -> list[np.ndarray]:
    """Per box, the ascending columns whose arc of point azimuths meets the box's azimuth span.

    The test is |wrap(middle - span_middle)| <= half + span_half (radians, as
    ``_column_arcs`` and ``_box_spans`` give them), evaluated only on the
    columns a binary search over the sorted arc middles finds within reach:
    O(boxes x log columns + candidates), not O(boxes x columns).
    """
    valid = np.flatnonzero(half > -np.inf)
    if valid.size == 0:
        return [valid] * len(span_middle)
    wrapped = wrap_angle(middle[valid])  # in [-pi, pi): a span's window wraps at most once each way
    order = np.argsort(wrapped, kind="stable")
    ordered, columns = wrapped[order], valid[order]
    reach = float(half[valid].max())
    visits = []
    for m, (centre, width) in enumerate(zip(wrap_angle(span_middle), span_half)):
        if width + reach + _SEARCH_SLACK >= math.pi:  # the window would meet itself across the wrap
            candidates = valid
        else:
            margin = width + reach + _SEARCH_SLACK
            candidates = np.sort(_in_window(columns, ordered, centre - margin, centre + margin))
        hit = np.abs(wrap_angle(middle[candidates] - span_middle[m])) <= half[candidates] + span_half[m]
        visits.append(candidates[hit])
    return visits


def _in_window(items: np.ndarray, ordered: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The ``items`` whose angle in ``ordered`` (ascending, radians, aligned with ``items``) lies in [lo, hi]
    or in that window shifted a full turn either way (a window that crosses +-pi)."""
    return np.concatenate([
        items[np.searchsorted(ordered, lo + shift) : np.searchsorted(ordered, hi + shift, side="right")]
        for shift in (-TWO_PI, 0.0, TWO_PI)
    ])


_SEARCH_SLACK = 1e-9
"""Radians added to a box's search window: wrapping the middles first may round them by ~1e-16."""


def _near(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """A cheap float32 superset of ``_inside``: within the box's height band and bounding square (+1 mm)."""
    cx, cy, cz, length, width, height, _ = (float(v) for v in box)
    reach = np.float32(math.hypot(length, width) / 2 + 1e-3)
    return (
        (np.abs(xyz[2] - np.float32(cz)) <= np.float32(height / 2 + 1e-3))
        & (np.abs(xyz[0] - np.float32(cx)) <= reach)
        & (np.abs(xyz[1] - np.float32(cy)) <= reach)
    )


def _inside(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Whether points (3, ...) lie in one box, faces included: ``points_in_boxes``'s test, float64."""
    cx, cy, cz, length, width, height, heading = (float(v) for v in box)
    dx = xyz[0].astype(np.float64) - cx
    dy = xyz[1].astype(np.float64) - cy
    c, s = math.cos(heading), math.sin(heading)
    return (
        (np.abs(xyz[2].astype(np.float64) - cz) <= height / 2.0)
        & (np.abs(c * dx + s * dy) <= length / 2.0)
        & (np.abs(-s * dx + c * dy) <= width / 2.0)
    )


_ARC_MARGIN = 1e-5
"""Radians added to every azimuth arc: covers float32 atan2 rounding."""


def _column_arcs(xyz: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(middle, half-width) of the arc of azimuths the valid points of each column cover (radians).

    Empty columns get half-width -inf, so no box ever visits them.
    """
    azimuth = np.arctan2(xyz[1], xyz[0])
    valid = mask.any(axis=0)
    # Reference: the column's first valid point; offsets from it wrap into [-pi, pi].
    ref = azimuth[np.argmax(mask, axis=0), np.arange(mask.shape[1])]
    offset = azimuth - ref[None, :]
    np.subtract(offset, np.float32(TWO_PI), out=offset, where=offset > np.float32(math.pi))
    np.add(offset, np.float32(TWO_PI), out=offset, where=offset < np.float32(-math.pi))
    offset[~mask] = 0.0  # the reference's own offset is 0, so a zero never widens an arc
    low = offset.min(axis=0).astype(np.float64)
    high = offset.max(axis=0).astype(np.float64)
    middle = ref.astype(np.float64) + (low + high) / 2
    half = np.where(valid, (high - low) / 2, -np.inf)
    return middle, half


_FEW_BOXES = 8
"""Up to this many boxes, point_owners scans all points per box instead of sorting them by azimuth."""


def point_owners(xyz: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(K,) int32 box index of each of the points ``xyz`` (3, K), -1 for none; ``points_in_boxes``'s result.

    For sparse sets (extra layers). With many boxes the points are sorted by
    azimuth once and each box tests only those within its azimuth span; with
    a few, each box prefilters all points by its bounding square.
    """
    owner = np.full(xyz.shape[1], -1, dtype=np.int32)
    if len(params) == 0 or xyz.shape[1] == 0:
        return owner
    if len(params) <= _FEW_BOXES:
        for m in range(len(params) - 1, -1, -1):
            near = np.flatnonzero(_near(xyz, params[m]))
            owner[near[_inside(xyz[:, near], params[m])]] = m
        return owner
    azimuth = np.arctan2(xyz[1], xyz[0]).astype(np.float64)
    order = np.argsort(azimuth, kind="stable")
    ordered = azimuth[order]
    span_middle, span_half = _box_spans(params)
    for m in range(len(params) - 1, -1, -1):  # reverse so the lowest index wins
        if span_half[m] >= math.pi:
            candidates = order
        else:
            candidates = _in_window(order, ordered, span_middle[m] - span_half[m], span_middle[m] + span_half[m])
        inside = _inside(xyz[:, candidates], params[m])
        owner[candidates[inside]] = m
    return owner


def _box_spans(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(middle, half-width) of the azimuths (radians) each box covers, plus ``_ARC_MARGIN``.

    A box whose footprint holds the z axis covers every azimuth: half-width 4 (> pi).
    """
    params = np.asarray(params, dtype=np.float64)
    cx, cy, length, width, heading = params[:, 0], params[:, 1], params[:, 3], params[:, 4], params[:, 6]
    c, s = np.cos(heading), np.sin(heading)
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
    along, across = signs[None, :, 0] * (length / 2)[:, None], signs[None, :, 1] * (width / 2)[:, None]
    x = cx[:, None] + c[:, None] * along - s[:, None] * across
    y = cy[:, None] + s[:, None] * along + c[:, None] * across
    centre = np.arctan2(cy, cx)
    delta = wrap_angle(np.arctan2(y, x) - centre[:, None])
    middle = centre + (delta.max(axis=1) + delta.min(axis=1)) / 2
    half = (delta.max(axis=1) - delta.min(axis=1)) / 2 + _ARC_MARGIN
    holds_axis = (np.abs(-c * cx - s * cy) <= length / 2) & (np.abs(s * cx - c * cy) <= width / 2)
    return middle, np.where(holds_axis, 4.0, half)


def _as_columns(cols: np.ndarray) -> slice | np.ndarray | None:
    """A slice for a contiguous run of column indices, the indices otherwise, None for none."""
    if cols.size == 0:
        return None
    if cols[-1] - cols[0] + 1 == cols.size:
        return slice(int(cols[0]), int(cols[-1]) + 1)
    return cols
