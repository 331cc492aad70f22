"""The tensors of a Sample: their names, and one table of what each is and how shards store it.

Every name is defined in ``docs/targets.md``. :data:`TENSORS` is read by the
shard codec (which tensors are stored foreground-only, which float lists
``dtype="float16"`` casts), by augmentation (which tensors a flip or shift
leaves alone) and by the viewer.
"""
from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class TensorInfo:
    """One tensor of a Sample.

    ``kind``: ``"image"`` (..., H, W) per pixel, ``"points"`` one row per
    extra-layer point, ``"boxes"`` the box list (M, 7), ``"per-box"`` one
    value per box, ``"count"`` a (1,) count. ``storage``: ``"dense"`` as it
    is, or ``"foreground"`` as its values on the box pixels only
    (``foreground/<name>``, expanded on reading). ``float16``: whether
    ``dtype="float16"`` storage casts it (float32 values only).
    """

    name: str
    kind: str
    storage: str = "dense"
    float16: bool = False


TENSORS: tuple[TensorInfo, ...] = (
    TensorInfo(RANGE_IMAGE, "image", float16=True),
    TensorInfo(MASK, "image"),
    TensorInfo(POINT_INDEX, "image"),
    TensorInfo(LAYERS_POINTS, "points", float16=True),
    TensorInfo(LAYERS_ROW, "points"),
    TensorInfo(LAYERS_COL, "points"),
    TensorInfo(LAYERS_LAYER, "points"),
    TensorInfo(LAYERS_POINT_INDEX, "points"),
    TensorInfo(TARGET_CLASS, "image"),
    TensorInfo(TARGET_INSTANCE, "image"),
    TensorInfo(TARGET_TOP_SAME, "image"),
    TensorInfo(TARGET_LEFT_SAME, "image"),
    TensorInfo(TARGET_N_POINTS, "image"),
    TensorInfo(TARGET_NUM_VALID, "count"),
    TensorInfo(TARGET_BOX, "image", storage="foreground", float16=True),
    TensorInfo(TARGET_BOX_RELATIVE, "image", storage="foreground", float16=True),
    TensorInfo(BOXES, "boxes"),
    TensorInfo(BOX_CLASS, "per-box"),
    TensorInfo(BOX_DIFFICULTY, "per-box"),
    TensorInfo(BOX_POINTS, "per-box"),
    TensorInfo(BOX_PIXELS, "per-box"),
)
"""Every tensor ``build_sample`` makes; ``field/<name>`` images (:data:`FIELD_PREFIX`) come on top."""
BY_NAME: dict[str, TensorInfo] = {info.name: info for info in TENSORS}


def names_where(kind: str | None = None, storage: str | None = None, float16: bool | None = None) -> tuple[str, ...]:
    """The names of :data:`TENSORS` of ``kind`` / ``storage`` / ``float16`` (None: any), in table order."""
    return tuple(info.name for info in TENSORS if (kind is None or info.kind == kind)
                 and (storage is None or info.storage == storage) and (float16 is None or info.float16 == float16))


SHARED_NAMES: tuple[str, ...] = (BOXES, BOX_CLASS, BOX_DIFFICULTY)
"""The frame's box list: one for all of a sample's images. Every other tensor belongs to one image."""


def tagged(name: str, tag: str | None) -> str:
    """The name of tensor ``name`` of the image tagged ``tag`` (a lidar's name; None: the main image's own name).

    The tag follows the first part of the name: ``range_image/FRONT``,
    ``target/FRONT/class``, ``layers/FRONT/points``, ``field/FRONT/no_label_zone``.
    """
    if tag is None or name in SHARED_NAMES:
        return name
    head, sep, rest = name.partition("/")
    return f"{head}/{tag}/{rest}" if sep else f"{head}/{tag}"


def image_tags(names) -> list[str | None]:
    """The images of a sample with tensors ``names``: None for the main one (``mask``), then each ``mask/<tag>``."""
    names = list(names)
    tags = sorted(name.split("/")[1] for name in names if name.startswith(MASK + "/") and name.count("/") == 1)
    return ([None] if MASK in names else []) + tags


def untagged(name: str, tags) -> tuple[str, str | None]:
    """(the main image's name of tensor ``name``, its tag), for a sample with images ``tags``; (name, None) if untagged."""
    head, sep, rest = name.partition("/")
    tag, _, tail = rest.partition("/")
    if sep and tag in tags and tag is not None:
        return (f"{head}/{tail}" if tail else head), tag
    return name, None
