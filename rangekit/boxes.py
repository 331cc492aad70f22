"""3D boxes in the sensor / vehicle frame and points-in-box tests.

A box is (x, y, z, length, width, height, heading): centre, extents along the
box's own x / y / z axes, and yaw of its length axis about +z (radians).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError

BOX_FIELDS: tuple[str, ...] = ("x", "y", "z", "length", "width", "height", "heading")


@dataclass
class Boxes:
    """A frame's labelled 3D boxes.

    ``params`` (M, 7) float64 in the frame's sensor / vehicle frame (metres,
    radians); ``class_names`` (M,) the dataset's own class names;
    ``difficulty`` (M,) int8 in the dataset's own scale (KITTI: 0 easy,
    1 moderate, 2 hard, -1 unknown; Waymo: 1 LEVEL_1, 2 LEVEL_2, 0 unset);
    ``attrs`` dataset-specific per-box arrays (KITTI truncation, occlusion,
    alpha, bbox2d; Waymo track id, num_lidar_points_in_box, ...).
    """

    params: np.ndarray
    class_names: np.ndarray
    difficulty: np.ndarray
    attrs: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.params = np.asarray(self.params, dtype=np.float64).reshape(-1, 7)
        self.class_names = np.asarray(self.class_names, dtype=str).reshape(-1)
        self.difficulty = np.asarray(self.difficulty, dtype=np.int8).reshape(-1)
        m = len(self.params)
        if len(self.class_names) != m or len(self.difficulty) != m:
            raise ConfigError("Boxes: params, class_names and difficulty must have the same length")
        for key, value in self.attrs.items():
            if len(value) != m:
                raise ConfigError(f"Boxes: attribute {key!r} has {len(value)} rows, expected {m}")

    @classmethod
    def empty(cls) -> "Boxes":
        return cls(np.zeros((0, 7)), np.zeros(0, dtype=str), np.zeros(0, dtype=np.int8))

    def __len__(self) -> int:
        return len(self.params)

    def __getitem__(self, index) -> "Boxes":
        """Select boxes by index array, slice or boolean mask."""
        if isinstance(index, (int, np.integer)):
            index = [index]
        return Boxes(
            self.params[index],
            self.class_names[index],
            self.difficulty[index],
            {k: v[index] for k, v in self.attrs.items()},
        )

    @property
    def centers(self) -> np.ndarray:
        return self.params[:, 0:3]

    @property
    def sizes(self) -> np.ndarray:
        return self.params[:, 3:6]

    @property
    def headings(self) -> np.ndarray:
        return self.params[:, 6]

    def corners(self) -> np.ndarray:
        """(M, 8, 3) corners; the first four are the bottom face, counter-clockwise."""
        return box_corners(self.params)

    def __repr__(self) -> str:
        names, counts = np.unique(self.class_names, return_counts=True)
        inner = ", ".join(f"{n}: {c}" for n, c in zip(names, counts))
        return f"Boxes({len(self)}: {inner})"


def box_corners(params: np.ndarray) -> np.ndarray:
    """(M, 8, 3) corners of (M, 7) boxes; bottom face first, counter-clockwise."""
    params = np.asarray(params, dtype=np.float64).reshape(-1, 7)
    signs = np.array(
        [[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]],
        dtype=np.float64,
    )
    local = signs[None] * (params[:, None, 3:6] / 2.0)
    c, s = np.cos(params[:, 6]), np.sin(params[:, 6])
    x = c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
    y = s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
    return np.stack([x, y, local[..., 2]], axis=-1) + params[:, None, 0:3]


def points_in_boxes(points: np.ndarray, params: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Index of the box containing each point, -1 for none.

    ``points`` (N, >=3) and ``params`` (M, 7) in the same frame. A point on a
    face counts as inside; ``margin`` (metres) grows every box on all sides.
    Where boxes overlap, the box with the lowest index wins. Memory is O(N),
    never O(N x M): each box first keeps only the points inside its
    axis-aligned bounding square.
    """
    xyz = np.asarray(points)[:, :3]
    params = np.asarray(params, dtype=np.float64).reshape(-1, 7)
    owner = np.full(len(xyz), -1, dtype=np.int32)
    for m in range(len(params) - 1, -1, -1):  # reverse so the lowest index wins
        cx, cy, cz, length, width, height, heading = params[m]
        half = np.array([length, width, height]) / 2.0 + margin
        reach = float(np.hypot(half[0], half[1]))
        near = np.flatnonzero(
            (np.abs(xyz[:, 0] - cx) <= reach) & (np.abs(xyz[:, 1] - cy) <= reach) & (np.abs(xyz[:, 2] - cz) <= half[2])
        )
        if near.size == 0:
            continue
        dx = xyz[near, 0] - cx
        dy = xyz[near, 1] - cy
        c, s = np.cos(heading), np.sin(heading)
        inside = (np.abs(c * dx + s * dy) <= half[0]) & (np.abs(-s * dx + c * dy) <= half[1])
        owner[near[inside]] = m
    return owner
