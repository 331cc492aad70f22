"""Decoding: a range-view detector's per-pixel outputs back into 3D boxes (numpy only).

:func:`pixel_boxes` inverts ``target/box_relative`` (``docs/targets.md``):
c_xy = p_xy + R(a) (dx, dy), c_z = p_z + dz, heading = dheading + a, with p
the pixel's point and a its azimuth channel. :func:`detect` turns a whole
image of outputs into a box list, either by grouping pixels into objects
along the top / left same-object scores (``method="group"``, one box per
object, score-weighted) or by rotated-BEV non-maximum suppression of the
per-pixel boxes (``method="nms"``). Boxes are rangekit's: (x, y, z, length,
width, height, heading) in the image's sensor / vehicle frame, metres and
radians, z the box centre, heading wrapped to [-pi, pi). The grouping rule
and the options are described in ``docs/decode.md``.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .box_iou import bev_iou
from .conventions import CHANNEL_INDEX, TWO_PI, wrap_angle
from .errors import ConfigError, InputError
from .tensors import MASK, TARGET_BOX_RELATIVE, TARGET_CLASS, TARGET_LEFT_SAME, TARGET_TOP_SAME

CLASS_SCORES = "class_scores"
TOP_SAME = "top_same"
LEFT_SAME = "left_same"
BOX_RELATIVE = "box_relative"
OUTPUT_NAMES: tuple[str, ...] = (CLASS_SCORES, TOP_SAME, LEFT_SAME, BOX_RELATIVE)
"""The keys of a detector's outputs: (C, H, W), (H, W), (H, W) probabilities and the (7, H, W) regression."""

METHODS: tuple[str, ...] = ("group", "nms")

def pixel_boxes(range_image: np.ndarray, box_relative: np.ndarray) -> np.ndarray:
    """(7, H, W) float32 boxes (x, y, z, l, w, h, heading) from per-pixel relative regressions.

    ``range_image`` (8, H, W) a sample's ``range_image`` (channels as
    ``rangekit.CHANNELS``); ``box_relative`` (7, H, W) dx, dy, dz, l, w, h,
    dheading as ``target/box_relative``. Computed in float64 and rounded once
    to float32, so on a sample's own ``target/box_relative`` it gives
    ``target/box`` to within one float32 rounding of the centre offset (the
    sizes bit for bit). A pixel whose regressed length, width and height are
    all 0 (the targets' background) gives the all-zero box, as ``target/box``.
    """
    range_image, box_relative = _image(range_image), _regression(box_relative, range_image.shape[1:])
    return _pixel_boxes(range_image, box_relative).astype(np.float32)


def _pixel_boxes(range_image: np.ndarray, box_relative: np.ndarray) -> np.ndarray:
    """(7, ...) float64 boxes of pixels given as (8, ...) channels and (7, ...) regressions."""
    azimuth = range_image[CHANNEL_INDEX["azimuth"]].astype(np.float64)
    c, s = np.cos(azimuth), np.sin(azimuth)
    dx, dy = box_relative[0].astype(np.float64), box_relative[1].astype(np.float64)
    boxes = np.empty(box_relative.shape, dtype=np.float64)
    boxes[0] = range_image[CHANNEL_INDEX["x"]] + (c * dx - s * dy)
    boxes[1] = range_image[CHANNEL_INDEX["y"]] + (s * dx + c * dy)
    boxes[2] = range_image[CHANNEL_INDEX["z"]] + box_relative[2].astype(np.float64)
    boxes[3:6] = box_relative[3:6]
    boxes[6] = wrap_angle(box_relative[6].astype(np.float64) + azimuth)
    boxes[:, ~(box_relative[3:6] != 0).any(axis=0)] = 0.0
    return boxes


def is_full_sweep(meta: Mapping[str, Any]) -> bool:
    """Whether a sample's image is the full 360 degree sweep (its ``meta``: ``width == full_width``).

    On a full sweep column 0's left neighbour is the last column; on a crop
    (``meta["fov"]`` not null) it has none.
    """
    return int(meta["width"]) == int(meta["full_width"])


def looks_like_full_sweep(range_image: np.ndarray, mask: np.ndarray) -> bool:
    """Whether the image's azimuth channel spans 360 degrees, to within half a column.

    The span is W times the mean column step, measured from the first to
    the last column holding returns (circular mean azimuth per column,
    unwrapped along the columns). An image with returns in fewer than half
    its columns cannot tell and is taken as a crop. On KITTI and Waymo the
    estimate is within 0.05 columns of the truth; a crop one degree short
    of a full turn is 5 columns short at 2048 columns.
    """
    range_image, mask = _image(range_image), _mask(mask, range_image.shape[1:])
    width = mask.shape[1]
    columns = np.flatnonzero(mask.any(axis=0))
    if len(columns) < max(2, width / 2):
        return False
    azimuth = range_image[CHANNEL_INDEX["azimuth"]].astype(np.float64)
    mean_azimuth = np.arctan2((np.sin(azimuth) * mask).sum(axis=0), (np.cos(azimuth) * mask).sum(axis=0))[columns]
    swept = wrap_angle(mean_azimuth[:-1] - mean_azimuth[1:]).sum()  # azimuth falls with the column index
    step = swept / (columns[-1] - columns[0])
    return abs(step * width - TWO_PI) <= step / 2


def target_outputs(tensors: Mapping[str, np.ndarray], num_classes: int) -> dict[str, np.ndarray]:
    """A sample's ground-truth targets as perfect detector outputs (float32), e.g. to check a decoder.

    ``class_scores`` (num_classes, H, W) one-hot of ``target/class`` for ids
    1..num_classes (background and ignored pixels: all 0); ``top_same`` /
    ``left_same`` 1 where the target is 1, else 0; ``box_relative`` the target.
    """
    classes = np.asarray(tensors[TARGET_CLASS])
    ids = np.arange(1, num_classes + 1, dtype=classes.dtype)[:, None, None]
    return {
        CLASS_SCORES: (classes[None] == ids).astype(np.float32),
        TOP_SAME: (np.asarray(tensors[TARGET_TOP_SAME]) == 1).astype(np.float32),
        LEFT_SAME: (np.asarray(tensors[TARGET_LEFT_SAME]) == 1).astype(np.float32),
        BOX_RELATIVE: np.asarray(tensors[TARGET_BOX_RELATIVE], dtype=np.float32),
    }


def detect(
    outputs: Mapping[str, np.ndarray],
    range_image: np.ndarray,
    mask: np.ndarray,
    *,
    method: str = "group",
    score_threshold: float = 0.5,
    same_threshold: float = 0.5,
    merge_iou: float | None = 0.5,
    min_pixels: int = 1,
    nms_iou: float = 0.5,
    full_sweep: bool | None = None,
) -> dict[str, np.ndarray]:
    """Boxes from a detector's per-pixel outputs: ``{"boxes": (K, 7) float32, "scores": (K,) float32, "classes": (K,) int8}``.

    ``outputs``: ``class_scores`` (C, H, W) probabilities of training ids
    1..C, ``top_same`` / ``left_same`` (H, W) probabilities that the pixel
    above / to the left is the same object, ``box_relative`` (7, H, W) as
    ``target/box_relative``; ``range_image`` (8, H, W) and ``mask`` (H, W)
    the sample's. A valid pixel is foreground when its best class
    probability is at least ``score_threshold`` (and above 0); its class is
    that class.

    ``method="group"``: foreground neighbours join when the same-object
    probability between them is at least ``same_threshold`` (across the 360
    degree seam too when ``full_sweep``; None: :func:`looks_like_full_sweep`,
    pass :func:`is_full_sweep` of the sample's meta to be exact); each group
    of at least ``min_pixels`` pixels gives one box, the mean of its pixels'
    boxes weighted by their probability of the group's class (the class with
    the largest summed probability; heading averaged on the circle), scored
    by that mean probability. Groups of one class whose boxes overlap by BEV
    IoU >= ``merge_iou`` are one object split by gaps in the image, and
    merge (the one with more weight absorbs the others; None: no merging).
    ``method="nms"``: every foreground pixel's box, scored by its class
    probability, then greedy rotated-BEV NMS per class dropping boxes of
    IoU > ``nms_iou`` with a better one.
    Boxes come sorted by score, best first (ties: in pixel order).
    """
    _check_options(method, score_threshold, same_threshold, merge_iou, min_pixels, nms_iou)
    range_image = _image(range_image)
    shape = range_image.shape[1:]
    mask = _mask(mask, shape)
    class_scores = _output(outputs, CLASS_SCORES, None, shape, mask)
    regression = _output(outputs, BOX_RELATIVE, 7, shape, mask)
    best = class_scores.argmax(axis=0)
    best_score = np.take_along_axis(class_scores, best[None], axis=0)[0]
    foreground = mask & (best_score >= score_threshold) & (best_score > 0)
    rows, cols = np.nonzero(foreground)
    probabilities = class_scores[:, rows, cols].astype(np.float64).T  # (n, C)
    boxes = _pixel_boxes(range_image[:, rows, cols], regression[:, rows, cols]).T  # (n, 7)
    if method == "nms":
        pixel_class = best[rows, cols]
        scores = probabilities[np.arange(len(rows)), pixel_class]
        keep = _nms(boxes, scores, pixel_class, nms_iou)
        return _result(boxes[keep], scores[keep], pixel_class[keep] + 1)
    top_same = _output(outputs, TOP_SAME, 0, shape, mask)
    left_same = _output(outputs, LEFT_SAME, 0, shape, mask)
    wraps = looks_like_full_sweep(range_image, mask) if full_sweep is None else bool(full_sweep)
    first, second = _neighbour_pairs(foreground, top_same >= same_threshold, left_same >= same_threshold, wraps)
    labels = _components(len(rows), first, second)
    sums = _GroupSums.of(labels, probabilities, boxes)
    if merge_iou is not None:
        sums = sums.merged(merge_iou)
    kept = sums.pixels >= min_pixels
    return _result(*sums.boxes_scores_classes(kept))


def _neighbour_pairs(foreground: np.ndarray, top_joins: np.ndarray, left_joins: np.ndarray,
                     wraps: bool) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (into the row-major foreground pixels) of the neighbours that join."""
    index = np.full(foreground.shape, -1, dtype=np.int64)
    index[foreground] = np.arange(np.count_nonzero(foreground))
    vertical = foreground[1:] & foreground[:-1] & top_joins[1:]
    horizontal = foreground[:, 1:] & foreground[:, :-1] & left_joins[:, 1:]
    first = [index[1:][vertical], index[:, 1:][horizontal]]
    second = [index[:-1][vertical], index[:, :-1][horizontal]]
    if wraps:
        seam = foreground[:, 0] & foreground[:, -1] & left_joins[:, 0]
        first.append(index[:, 0][seam])
        second.append(index[:, -1][seam])
    return np.concatenate(first), np.concatenate(second)


def _components(count: int, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """(count,) component label of each node of an undirected graph, 0.. in order of the smallest member.

    Vectorised union-find: every round hooks each root to the smallest root
    it shares an edge with, then compresses paths; the number of components
    still to merge at least halves per round.
    """
    parent = np.arange(count)
    while True:
        root_first, root_second = parent[first], parent[second]
        apart = root_first != root_second
        if not apart.any():
            break
        high = np.maximum(root_first[apart], root_second[apart])
        low = np.minimum(root_first[apart], root_second[apart])
        np.minimum.at(parent, high, low)
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    return np.unique(parent, return_inverse=True)[1].reshape(-1)


class _GroupSums:
    """Per-group sums that a weighted mean box needs, so that groups merge by adding them.

    ``class_weight`` (G, C) summed class probabilities; ``weighted`` (G, C, 8)
    per class c the sums of p_c * (x, y, z, l, w, h, cos heading, sin heading)
    and ``weight`` (G, C) of p_c; ``pixels`` (G,); ``first`` (G,) the group's
    first pixel (for a stable order).
    """

    def __init__(self, class_weight, weighted, pixels, first):
        self.class_weight, self.weighted, self.pixels, self.first = class_weight, weighted, pixels, first

    @classmethod
    def of(cls, labels: np.ndarray, probabilities: np.ndarray, boxes: np.ndarray) -> "_GroupSums":
        groups = int(labels.max()) + 1 if len(labels) else 0
        features = np.concatenate([boxes[:, :6], np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])], axis=1)
        per_pixel = probabilities[:, :, None] * features[:, None, :]  # (n, C, 8)
        weighted = np.zeros((groups, *per_pixel.shape[1:]))
        np.add.at(weighted, labels, per_pixel)
        class_weight = np.zeros((groups, probabilities.shape[1]))
        np.add.at(class_weight, labels, probabilities)
        pixels = np.bincount(labels, minlength=groups)
        first = np.full(groups, len(labels))
        np.minimum.at(first, labels, np.arange(len(labels)))
        return cls(class_weight, weighted, pixels, first)

    def classes(self) -> np.ndarray:
        return self.class_weight.argmax(axis=1)

    def mean_boxes(self) -> np.ndarray:
        """(G, 7) float64 weighted mean box of each group under its own class."""
        rows = np.arange(len(self.pixels))
        best = self.classes()
        sums = self.weighted[rows, best]
        weight = self.class_weight[rows, best]
        boxes = np.empty((len(rows), 7))
        with np.errstate(invalid="ignore", divide="ignore"):
            boxes[:, :6] = sums[:, :6] / weight[:, None]
        boxes[:, 6] = np.arctan2(sums[:, 7], sums[:, 6])
        return boxes

    def merged(self, merge_iou: float) -> "_GroupSums":
        """Groups of one class with BEV IoU >= ``merge_iou`` absorbed by the heavier one (greedy, heaviest first)."""
        if len(self.pixels) < 2:
            return self
        boxes = self.mean_boxes()
        classes = self.classes()
        heavy_first = np.lexsort((self.first, -self.class_weight[np.arange(len(classes)), classes]))
        owner = np.full(len(classes), -1)
        for leader in heavy_first:
            if owner[leader] >= 0:
                continue
            owner[leader] = leader
            candidates = np.flatnonzero((owner < 0) & (classes == classes[leader]))
            if candidates.size:
                joins = bev_iou(boxes[leader : leader + 1], boxes[candidates])[0] >= merge_iou
                owner[candidates[joins]] = leader
        labels = np.unique(owner, return_inverse=True)[1].reshape(-1)
        count = int(labels.max()) + 1
        class_weight = np.zeros((count, self.class_weight.shape[1]))
        np.add.at(class_weight, labels, self.class_weight)
        weighted = np.zeros((count, *self.weighted.shape[1:]))
        np.add.at(weighted, labels, self.weighted)
        first = np.full(count, np.iinfo(np.int64).max)
        np.minimum.at(first, labels, self.first)
        return _GroupSums(class_weight, weighted, np.bincount(labels, weights=self.pixels).astype(np.int64), first)

    def boxes_scores_classes(self, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept groups' mean boxes, mean class probabilities and class ids (1..C), in first-pixel order."""
        order = np.flatnonzero(kept)[np.argsort(self.first[kept], kind="stable")]
        classes = self.classes()[order]
        scores = self.class_weight[order, classes] / self.pixels[order]
        return self.mean_boxes()[order], scores, classes + 1


def _nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Indices of the boxes kept by greedy per-class rotated-BEV NMS, best score first (ties: lower index)."""
    remaining = np.argsort(-scores, kind="stable")
    keep = []
    while remaining.size:
        best, rest = remaining[0], remaining[1:]
        keep.append(best)
        overlap = bev_iou(boxes[best : best + 1], boxes[rest])[0]
        remaining = rest[~((overlap > iou_threshold) & (classes[rest] == classes[best]))]
    return np.asarray(keep, dtype=np.int64)


def _result(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray) -> dict[str, np.ndarray]:
    """Sorted by score, best first; ties keep the given order. Headings wrapped to [-pi, pi)."""
    order = np.argsort(-scores, kind="stable")
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)[order]
    boxes[:, 6] = wrap_angle(boxes[:, 6])
    return {
        "boxes": boxes.astype(np.float32),
        "scores": np.asarray(scores, dtype=np.float32)[order],
        "classes": np.asarray(classes, dtype=np.int8)[order],
    }


def _check_options(method, score_threshold, same_threshold, merge_iou, min_pixels, nms_iou) -> None:
    if method not in METHODS:
        raise ConfigError(f"detect: method must be one of {', '.join(METHODS)}; got {method!r}")
    for name, value in (("score_threshold", score_threshold), ("same_threshold", same_threshold),
                        ("nms_iou", nms_iou), ("merge_iou", 0.5 if merge_iou is None else merge_iou)):
        if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
            raise ConfigError(f"detect: {name} must be a number from 0 to 1; got {value!r}")
    if not (isinstance(min_pixels, (int, np.integer)) and min_pixels >= 1):
        raise ConfigError(f"detect: min_pixels must be a whole number >= 1; got {min_pixels!r}")


def _image(range_image: np.ndarray) -> np.ndarray:
    image = np.asarray(range_image)
    if image.ndim != 3 or image.shape[0] != len(CHANNEL_INDEX):
        raise InputError(f"range_image must be ({len(CHANNEL_INDEX)}, H, W); got shape {image.shape}")
    return image


def _mask(mask: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != shape or mask.dtype != bool:
        raise InputError(f"{MASK} must be a bool (H, W) = {shape} array; got {mask.dtype} {mask.shape}")
    return mask


def _regression(box_relative: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    regression = np.asarray(box_relative)
    if regression.shape != (7, *shape):
        raise InputError(f"{BOX_RELATIVE} must be (7, H, W) = {(7, *shape)}; got shape {regression.shape}")
    return regression


def _output(outputs: Mapping[str, np.ndarray], name: str, channels: int | None, shape: tuple[int, ...],
            mask: np.ndarray) -> np.ndarray:
    """``outputs[name]`` checked: (channels, H, W) (None: any >= 1; 0: (H, W)), finite on the valid pixels."""
    if name not in outputs:
        raise InputError(f"detector outputs have no {name!r} (they need {', '.join(OUTPUT_NAMES)})")
    value = np.asarray(outputs[name])
    if channels is None:
        expected = "(C, H, W) with C >= 1 and (H, W) = " + str(shape)
        fits = value.ndim == 3 and value.shape[0] >= 1 and value.shape[1:] == shape
    else:
        expected = str(shape if channels == 0 else (channels, *shape))
        fits = value.shape == (shape if channels == 0 else (channels, *shape))
    if not fits:
        raise InputError(f"detector output {name!r} must have shape {expected}; got {value.shape}")
    if np.isfinite(value).all():
        return value
    valid = value[mask] if channels == 0 else value[:, mask]
    bad = ~np.isfinite(valid)
    if bad.any():
        rows, cols = np.nonzero(mask)
        pixel = int(np.flatnonzero(bad.any(axis=0) if channels != 0 else bad)[0])
        raise InputError(f"detector output {name!r} has {int(bad.sum())} non-finite values on valid pixels "
                         f"(first at row {rows[pixel]}, column {cols[pixel]})")
    return value
