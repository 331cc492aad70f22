"""RangeImage: the one range-image container every reader and the assembly return."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .conventions import CHANNEL_INDEX, CHANNELS
from .errors import ConfigError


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
    layers (e.g. Waymo's ``no_label_zone``), ``layers`` the extra layers, each
    a RangeImage of the same shape (an assembly's second-closest, third-closest
    ... point per pixel; Waymo's second return), and ``stats`` counts (see
    ``rangekit.assembly`` for an assembly's keys). :meth:`layer_points` gives
    the extra layers as a point list (the form Samples and shards store);
    :meth:`LayerPoints.images` turns such a list back into dense layers.

    Images assembled from a point cloud also carry one entry per input point:
    ``point_row`` / ``point_col`` (N,) int32, the pixel of the point in this
    image (-1 when it has none: invalid or outside the crop), ``point_layer``
    (N,) int32, the layer holding it (0 = this image, k = ``layers[k - 1]``,
    -1 when not stored, e.g. beyond a layer cap) and ``point_status`` (N,)
    int8, why (codes in ``rangekit.assembly.POINT_STATUS``).

    Channels ``inclination`` and ``azimuth`` of an assembled image are the
    point's measured angles seen from the sensor origin,
    atan2(z, hypot(x, y)) and atan2(y, x), not the pixel centre's; x, y, z
    are the input coordinates themselves, so they round-trip bit-exactly.
    (Waymo's stored range images carry each row's and column's angles in
    the laser frame instead; see ``rangekit.io.waymo``.)
    """

    tensor: np.ndarray
    mask: np.ndarray
    point_index: np.ndarray
    column_offset: int = 0
    full_width: int | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    layers: list["RangeImage"] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=dict)
    point_row: np.ndarray | None = None
    point_col: np.ndarray | None = None
    point_layer: np.ndarray | None = None
    point_status: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.tensor.ndim != 3 or self.tensor.shape[0] != len(CHANNELS):
            raise ConfigError(f"RangeImage.tensor must be ({len(CHANNELS)}, H, W), got {self.tensor.shape}")
        if self.mask.shape != self.tensor.shape[1:] or self.point_index.shape != self.tensor.shape[1:]:
            raise ConfigError("RangeImage: mask and point_index must be (H, W) like the tensor")
        if self.full_width is None:
            self.full_width = self.width
        for layer in self.layers:
            if layer.shape != self.shape:
                raise ConfigError(f"RangeImage: extra layer {layer.shape} differs from the image {self.shape}")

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

    @property
    def num_layers(self) -> int:
        """Layers in all: this image plus ``len(layers)`` extra ones."""
        return 1 + len(self.layers)

    def _all_layers(self, layers: bool) -> list["RangeImage"]:
        return [self, *self.layers] if layers else [self]

    def layer_points(self) -> "LayerPoints":
        """The extra layers' stored points as a list: layer by layer, row-major pixel order within a layer."""
        parts = []
        for k, layer in enumerate(self.layers, start=1):
            row, col = np.nonzero(layer.mask)
            parts.append((layer.tensor[:, row, col].T, row, col, np.full(row.size, k), layer.point_index[row, col]))
        if not parts:
            return LayerPoints.empty()
        points, row, col, number, index = (np.concatenate(column) for column in zip(*parts))
        return LayerPoints(
            np.ascontiguousarray(points, dtype=np.float32),
            row.astype(np.int32),
            col.astype(np.int32),
            number.astype(np.int32),
            index.astype(np.int32),
        )

    def unproject(self, layers: bool = True) -> np.ndarray:
        """(K, C) float32 channel rows of the stored points, channels ``CHANNELS``.

        Layer by layer (this image first, then ``layers`` in order), row-major
        pixel order within a layer; ``layers=False`` gives this image's pixels
        only. ``unproject_index`` gives the source point of each row. The x, y,
        z and intensity values are the input's own float32 values.
        """
        return np.concatenate([ri.tensor[:, ri.mask].T for ri in self._all_layers(layers)], axis=0)

    def unproject_index(self, layers: bool = True) -> np.ndarray:
        """(K,) int32 source point index of each row of ``unproject(layers)``."""
        return np.concatenate([ri.point_index[ri.mask] for ri in self._all_layers(layers)])

    def __repr__(self) -> str:
        return (
            f"RangeImage({self.height}x{self.width}, valid={int(self.mask.sum())}, "
            f"column_offset={self.column_offset}, full_width={self.full_width}, layers={len(self.layers)})"
        )


class LayerPoints(NamedTuple):
    """The points of a range image's extra layers as flat (K,) lists, one entry per stored point.

    ``points`` (K, 8) float32 channel values in ``CHANNELS`` order (the
    pixel's values in its layer); ``row``, ``col`` (K,) int32 its pixel;
    ``layer`` (K,) int32 its layer number (1 = ``RangeImage.layers[0]``, as
    ``RangeImage.point_layer`` counts); ``point_index`` (K,) int32 its source
    point (-1 when the image did not come from a point cloud). Sorted by
    (layer, row, col), at most one point per (layer, pixel).
    """

    points: np.ndarray
    row: np.ndarray
    col: np.ndarray
    layer: np.ndarray
    point_index: np.ndarray

    @classmethod
    def empty(cls) -> "LayerPoints":
        none = np.zeros(0, dtype=np.int32)
        return cls(np.zeros((0, len(CHANNELS)), dtype=np.float32), none, none.copy(), none.copy(), none.copy())

    @property
    def num_layers(self) -> int:
        """Extra layers holding a point (the highest layer number)."""
        return int(self.layer.max()) if self.layer.size else 0

    def images(self, shape: tuple[int, int], count: int | None = None, column_offset: int = 0,
               full_width: int | None = None) -> list[RangeImage]:
        """The dense extra layers: ``count`` (default :attr:`num_layers`) RangeImages of ``shape`` (H, W).

        Empty pixels hold 0 and point index -1, as in an assembled image.
        """
        count = self.num_layers if count is None else count
        height, width = shape
        tensor = np.zeros((count, len(CHANNELS), height, width), dtype=np.float32)
        mask = np.zeros((count, height, width), dtype=bool)
        point_index = np.full((count, height, width), -1, dtype=np.int32)
        k = self.layer.astype(np.int64) - 1
        tensor[k, :, self.row, self.col] = self.points
        mask[k, self.row, self.col] = True
        point_index[k, self.row, self.col] = self.point_index
        return [RangeImage(tensor[i], mask[i], point_index[i], column_offset=column_offset, full_width=full_width)
                for i in range(count)]
