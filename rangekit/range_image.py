"""RangeImage: the one range-image container every reader and the assembly return."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .conventions import CHANNEL_INDEX, CHANNELS


@dataclass
class RangeImage:
    """An L x A range image as named 2D fields.

    ``tensor`` (C, H, W) float32 with channels ``CHANNELS`` (range,
    intensity, elongation, inclination, azimuth, x, y, z; metres / radians,
    x, y, z in the sensor or vehicle frame); ``mask`` (H, W) bool, True where
    a pixel holds a return; ``point_index`` (H, W) int32, the index of the
    source point of each pixel in the input cloud (-1 when empty or when the
    image did not come from a point cloud).

    ``column_offset`` is the column of the full sweep at which this image's
    column 0 sits (non-zero for field-of-view crops) and ``full_width`` the
    width of the full 360 degree sweep. ``fields`` holds further named (H, W)
    layers (e.g. Waymo's ``no_label_zone``), ``layers`` the extra collision
    layers of an assembly (see ``rangekit.assembly``) and ``stats`` counts.
    """

    tensor: np.ndarray
    mask: np.ndarray
    point_index: np.ndarray
    column_offset: int = 0
    full_width: int | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    layers: list["RangeImage"] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.tensor.ndim != 3 or self.tensor.shape[0] != len(CHANNELS):
            raise ValueError(f"RangeImage.tensor must be ({len(CHANNELS)}, H, W), got {self.tensor.shape}")
        if self.mask.shape != self.tensor.shape[1:] or self.point_index.shape != self.tensor.shape[1:]:
            raise ValueError("RangeImage: mask and point_index must be (H, W) like the tensor")
        if self.full_width is None:
            self.full_width = self.width

    @property
    def height(self) -> int:
        return self.tensor.shape[1]

    @property
    def width(self) -> int:
        return self.tensor.shape[2]

    @property
    def shape(self) -> tuple[int, int]:
        return self.tensor.shape[1], self.tensor.shape[2]

    def channel(self, name: str) -> np.ndarray:
        """The (H, W) view of one channel by name, e.g. ``ri.channel("range")``."""
        return self.tensor[CHANNEL_INDEX[name]]

    @property
    def range(self) -> np.ndarray:
        return self.channel("range")

    @property
    def xyz(self) -> np.ndarray:
        """(H, W, 3) view-free copy of the x, y, z channels."""
        i = CHANNEL_INDEX["x"]
        return np.moveaxis(self.tensor[i : i + 3], 0, -1)

    def unproject(self) -> np.ndarray:
        """(K, C) float32 rows of the valid pixels, row-major pixel order, channels ``CHANNELS``."""
        return self.tensor[:, self.mask].T.copy()

    def __repr__(self) -> str:
        return (
            f"RangeImage({self.height}x{self.width}, valid={int(self.mask.sum())}, "
            f"column_offset={self.column_offset}, full_width={self.full_width}, layers={len(self.layers)})"
        )
