"""What a view shows (:class:`ViewContent`), and how a RangeImage or a Sample becomes one."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..conventions import CHANNEL_INDEX
from ..errors import InputError
from ..range_image import LayerPoints, RangeImage
from ..sample import Sample
from ..sensor import LaserIntrinsics
from ..class_map import ClassMap
from ..multi_image import split_images
from ..tensors import BOX_CLASS, BOXES, LAYER_NAMES, MASK, POINT_INDEX, RANGE_IMAGE, TARGET_CLASS, TARGET_INSTANCE


@dataclass
class RcdOverlay:
    """Which RCD receptive fields to draw: ``pixels`` (P, 2) (row, column), or None for ``count``
    pixels spread across the image (:func:`rangekit.rcd.default_pixels`).

    ``nominal_width`` is lambda in metres; ``kernel_size`` the grid's taps per side.
    """

    pixels: np.ndarray | None = None
    nominal_width: float = 1.0
    kernel_size: int = 8
    count: int = 5


@dataclass
class ViewContent:
    """What one view shows; built by the caller from whatever the source provides.

    ``points`` (N, >=3) metres; ``rows`` (N,) laser row per point (colours), or
    None to colour by range; ``boxes`` (M, 7) x, y, z, l, w, h, heading with
    ``box_names`` (M,) class names and ``box_class_ids`` (M,) training ids
    (-1 ignore) or None; ``tensor``/``mask`` the (8, H, W) channels
    and (H, W) validity; ``layers`` a list of (tensor, mask) collision layers;
    ``class_image``/``instance_image`` per-pixel targets; ``targets`` further
    per-pixel target arrays by name; ``class_names`` training id -> name;
    ``intrinsics`` the estimator's result (KITTI raw data only) and
    ``accumulator`` its ``rangekit.calibration.hough.HoughAccumulator`` when it was estimated here;
    ``full_width`` columns of the full sweep (for the horizontal resolution);
    ``title`` names the source and ``notes`` further lines of the summary;
    ``sample`` the Sample shown, when it came from one (exactly what a
    shard of the same frame and options holds); ``lidars`` the further
    images of a sample with one per lidar, by lidar name (their points are
    in ``points`` too).
    """

    points: np.ndarray
    rows: np.ndarray | None = None
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    box_names: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=str))
    box_class_ids: np.ndarray | None = None
    tensor: np.ndarray | None = None
    mask: np.ndarray | None = None
    point_index: np.ndarray | None = None
    layers: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    class_image: np.ndarray | None = None
    instance_image: np.ndarray | None = None
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    class_names: dict[int, str] = field(default_factory=dict)
    intrinsics: LaserIntrinsics | None = None
    accumulator: object | None = None
    full_width: int | None = None
    title: str = ""
    notes: dict[str, str] = field(default_factory=dict)
    sample: Sample | None = None
    lidars: dict[str, "ViewContent"] = field(default_factory=dict)


def _xyz(tensor: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(K, 3) x, y, z of the valid pixels of a (8, H, W) channel tensor, row-major."""
    return np.moveaxis(tensor[CHANNEL_INDEX["x"] : CHANNEL_INDEX["z"] + 1], 0, -1)[mask]


def content_from_range_image(ri: RangeImage, title: str = "") -> ViewContent:
    """Points (every stored point of every layer, coloured by row), channels, mask and layers of a RangeImage."""
    rows_grid = np.broadcast_to(np.arange(ri.height)[:, None], ri.shape)
    stored = [ri, *ri.layers]
    return ViewContent(
        points=np.concatenate([layer.xyz[layer.mask] for layer in stored], axis=0),
        rows=np.concatenate([rows_grid[layer.mask] for layer in stored]),
        tensor=ri.tensor,
        mask=ri.mask,
        point_index=ri.point_index,
        layers=[(layer.tensor, layer.mask) for layer in ri.layers],
        full_width=ri.full_width,
        title=title,
    )


def content_from_sample(
    sample: Sample,
    class_names: dict[int, str] | None = None,
    with_targets: bool = False,
    title: str = "",
) -> ViewContent:
    """Everything a Sample holds: channels, mask, layers, class / instance images, boxes, targets.

    The 3D points are every stored point: the main image's, then each extra layer's.

    Expects the names of ``docs/targets.md``: ``range_image`` (8, H, W),
    ``mask``, ``point_index``, the extra layers' point list ``layers/*``
    (shown as dense per-layer images), ``target/class``, ``target/instance``, further
    ``target/*``, ``boxes`` (M, 7) and ``box_class`` (M,) class ids.
    ``class_names`` (training id -> name) defaults to the sample's own
    ``meta["class_map"]``.
    """
    parts = split_images(sample)
    if len(parts) > 1:
        return _multi_image_content(parts, sample, class_names, with_targets, title)
    t = sample.tensors
    if RANGE_IMAGE not in t or MASK not in t:
        raise InputError(f"sample has no range_image / mask tensors (has: {', '.join(sorted(t))})", record=sample.meta.get("frame_id"))
    tensor = np.asarray(t[RANGE_IMAGE], dtype=np.float32)
    mask = np.asarray(t[MASK]).astype(bool)
    names = dict(class_names or {})
    if not names and isinstance(sample.meta.get("class_map"), dict):
        names = ClassMap.from_dict(sample.meta["class_map"]).names
    box_ids = np.asarray(t.get(BOX_CLASS, np.zeros(0)), dtype=np.int64).reshape(-1)
    boxes = np.asarray(t.get(BOXES, np.zeros((0, 7))), dtype=np.float64).reshape(-1, 7)
    if len(box_ids) != len(boxes):
        raise InputError(f"{len(boxes)} boxes but {len(box_ids)} box_class entries", record=sample.meta.get("frame_id"))
    layers = []
    if all(name in t for name in LAYER_NAMES):
        listed = LayerPoints(*(np.asarray(t[name]) for name in LAYER_NAMES))
        listed = listed._replace(points=listed.points.astype(np.float32))
        layers = [(layer.tensor, layer.mask) for layer in listed.images(mask.shape)]
    targets = {}
    if with_targets:
        targets = {
            k.removeprefix("target/"): np.asarray(v)
            for k, v in t.items()
            if k.startswith("target/") and k not in (TARGET_CLASS, TARGET_INSTANCE)
        }
    rows_grid = np.broadcast_to(np.arange(mask.shape[0])[:, None], mask.shape)
    stored = [(tensor, mask), *layers]  # every stored point: the main image, then each extra layer
    return ViewContent(
        points=np.concatenate([_xyz(t_, m_) for t_, m_ in stored], axis=0),
        rows=np.concatenate([rows_grid[m_] for _, m_ in stored]),
        boxes=boxes,
        box_names=np.array([names.get(int(i), "ignore" if i < 0 else str(int(i))) for i in box_ids], dtype=str),
        box_class_ids=box_ids,
        tensor=tensor,
        mask=mask,
        point_index=np.asarray(t[POINT_INDEX]) if POINT_INDEX in t else None,
        layers=layers,
        class_image=t.get(TARGET_CLASS),
        instance_image=t.get(TARGET_INSTANCE),
        targets=targets,
        class_names=names,
        full_width=sample.meta.get("full_width"),
        title=title,
        sample=sample,
    )


def _multi_image_content(parts: dict, sample: Sample, class_names, with_targets: bool, title: str) -> ViewContent:
    """The main image's content, each further lidar's in ``lidars``, and every lidar's points in 3D."""
    main = content_from_sample(parts[None], class_names, with_targets, title)
    main.lidars = {tag: content_from_sample(part, class_names, with_targets, f"{title} {tag}")
                   for tag, part in parts.items() if tag is not None}
    main.points = np.concatenate([main.points, *(c.points for c in main.lidars.values())], axis=0)
    main.rows = np.concatenate([main.rows, *(c.rows for c in main.lidars.values())])
    main.sample = sample
    return main
