"""From collated shard items (``rangekit.shards.collate``) to the tensors the RCD-RPN reads and its losses need.

The network input is rotation invariant, so horizontal shifts and flips
(``rangekit.augment``) change only where things are: per pixel, the range
(m, / 30), intensity, elongation, z (m, / 2) and the return flag, all 0 on
empty pixels. The geometry the RCD blocks need, radians per column and per
row and whether columns wrap, comes from a sample (:func:`geometry`).
"""
from __future__ import annotations


from typing import Any, Mapping

import numpy as np
import torch

from ..conventions import CHANNEL_INDEX
from ..rcd import AngularResolution, horizontal_resolution, vertical_resolution_from_image
from ..targets import (MASK, RANGE_IMAGE, TARGET_BOX_RELATIVE, TARGET_CLASS, TARGET_INSTANCE, TARGET_LEFT_SAME,
                       TARGET_N_POINTS, TARGET_NUM_VALID, TARGET_TOP_SAME)

INPUT_FEATURES = ("range / 30 m", "intensity", "elongation", "z / 2 m", "return flag")
_SCALES = {"range": 1 / 30.0, "intensity": 1.0, "elongation": 1.0, "z": 0.5}
TARGET_TENSORS = (TARGET_CLASS, TARGET_TOP_SAME, TARGET_LEFT_SAME, TARGET_N_POINTS, TARGET_NUM_VALID,
                  TARGET_BOX_RELATIVE, TARGET_INSTANCE)


def geometry(item: Mapping[str, Any]) -> tuple[AngularResolution, bool]:
    """(angular resolution, columns wrap) of one shard item: 2 pi / full_width per column, measured rows."""
    meta = item["meta"]
    image, mask = np.asarray(item[RANGE_IMAGE]), np.asarray(item[MASK])
    vertical = vertical_resolution_from_image(image[CHANNEL_INDEX["inclination"]], mask)
    full_width = int(meta["full_width"])
    return AngularResolution(horizontal_resolution(full_width), vertical), int(meta["width"]) == full_width


def input_features(range_image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, 5, H, W) float32 network input from (B, 8, H, W) channels and (B, H, W) mask."""
    rows = [range_image[:, CHANNEL_INDEX[name]] * scale for name, scale in _SCALES.items()]
    rows.append(mask.to(range_image.dtype))
    return torch.stack(rows, dim=1) * mask.unsqueeze(1)


def to_device(batch: Mapping[str, Any], device: torch.device | str) -> dict[str, torch.Tensor]:
    """The image, mask, features and targets of a collated batch as tensors on ``device``."""
    image = torch.as_tensor(np.asarray(batch[RANGE_IMAGE]), dtype=torch.float32, device=device)
    mask = torch.as_tensor(np.asarray(batch[MASK]), device=device)
    out = {RANGE_IMAGE: image, MASK: mask, "features": input_features(image, mask),
           "range": image[:, CHANNEL_INDEX["range"]]}
    for name in TARGET_TENSORS:
        out[name] = torch.as_tensor(np.asarray(batch[name]), device=device)
    out[TARGET_BOX_RELATIVE] = out[TARGET_BOX_RELATIVE].float()
    return out


