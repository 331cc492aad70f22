"""Samples with several images (one per lidar): split into one-image Samples and joined back.

A sample's main image has the plain names of ``docs/targets.md``
(``range_image``, ``mask``, ``target/class``, ...); each further image, tagged
with its lidar's name, has the same tensors named by
:func:`rangekit.tensors.tagged` (``range_image/FRONT``, ``target/FRONT/class``)
and its geometry (``width``, ``height``, ``full_width``, ``column_offset``,
``fov``, ``stats``) in ``meta["lidars"][tag]``. The box list (``boxes``,
``box_class``, ``box_difficulty``) is the frame's, shared by every image.
"""
from __future__ import annotations

from typing import Any

from .sample import Sample
from .tensors import SHARED_NAMES, image_tags, tagged, untagged

LIDARS_META = "lidars"
GEOMETRY_KEYS: tuple[str, ...] = ("width", "height", "full_width", "column_offset", "fov", "stats")
"""The meta keys that describe one image: top level for the main image, ``meta["lidars"][tag]`` for the others."""


def split_images(sample: Sample) -> dict[str | None, Sample]:
    """Each image of ``sample`` as a one-image Sample with the plain names, the box list in each (None: the main one)."""
    tags = image_tags(sample.tensors)
    if tags == [None]:
        return {None: sample}
    parts: dict[str | None, dict[str, Any]] = {tag: {} for tag in tags}
    for name, value in sample.tensors.items():
        if name in SHARED_NAMES:
            for tensors in parts.values():
                tensors[name] = value
            continue
        plain, tag = untagged(name, tags)
        parts[tag][plain] = value
    shared = {k: v for k, v in sample.meta.items() if k != LIDARS_META}
    geometry = sample.meta.get(LIDARS_META, {})
    out = {}
    for tag, tensors in parts.items():
        meta = dict(shared) if tag is None else {**shared, **geometry.get(tag, {})}
        out[tag] = Sample(tensors, meta)
    return out


def join_images(parts: dict[str | None, Sample]) -> Sample:
    """The inverse of :func:`split_images`: one Sample; the box list and the shared meta come from the main part."""
    if list(parts) == [None]:
        return parts[None]
    main = parts.get(None, next(iter(parts.values())))
    tensors = {name: value for name, value in main.tensors.items() if name in SHARED_NAMES}
    meta = dict(main.meta)
    lidars = {}
    for tag, part in parts.items():
        tensors.update({tagged(name, tag): value for name, value in part.tensors.items() if name not in SHARED_NAMES})
        if tag is not None:
            lidars[tag] = {key: part.meta[key] for key in GEOMETRY_KEYS if key in part.meta}
    meta[LIDARS_META] = lidars
    return Sample(tensors, meta)
