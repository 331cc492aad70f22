"""LaserIntrinsics: the sensor model of a spinning multi-laser LiDAR.

Laser l sits at height ``height[l]`` (metres, on the spin axis, sensor frame)
and fires at inclination ``inclination[l]`` (radians above the horizontal), so
a return at horizontal distance d = hypot(x, y) satisfies
z = height[l] + d * tan(inclination[l]). Rows are ordered so row 0 is the
highest beam. Each laser fires ``azimuth_steps`` shots per revolution, the
first at ``azimuth_offset[l]`` (radians).

Estimate once (``rangekit.estimate_intrinsics``), then ``assign`` points to
(row, column), and ``unproject`` pixels back to points.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .conventions import azimuth_to_column
from .errors import InputError


@dataclass
class LaserIntrinsics:
    """Per-laser inclination (rad), height (m), azimuth offset (rad); shots per revolution."""

    inclination: np.ndarray
    height: np.ndarray
    azimuth_offset: np.ndarray | None = None
    azimuth_steps: int = 2048
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.inclination = np.asarray(self.inclination, dtype=np.float64).reshape(-1)
        self.height = np.asarray(self.height, dtype=np.float64).reshape(-1)
        if self.azimuth_offset is None:
            self.azimuth_offset = np.zeros_like(self.inclination)
        self.azimuth_offset = np.asarray(self.azimuth_offset, dtype=np.float64).reshape(-1)
        if not (len(self.inclination) == len(self.height) == len(self.azimuth_offset)):
            raise ValueError("LaserIntrinsics: inclination, height and azimuth_offset need one entry per laser")
        if len(self.inclination) > 1 and np.any(np.diff(self.inclination) > 0):
            raise ValueError("LaserIntrinsics: rows must be ordered highest beam first (inclination decreasing)")

    @property
    def num_lasers(self) -> int:
        return len(self.inclination)

    def assign(self, points: np.ndarray, width: int = 2048) -> tuple[np.ndarray, np.ndarray]:
        """Laser row and azimuth column of each point of (N, >=3) ``points`` (sensor frame).

        The row is the laser whose beam passes closest in inclination to the
        point, seen from that laser's own height; the column is the point's
        azimuth binned into ``width`` columns (``rangekit.conventions``).
        """
        xyz = np.asarray(points)[:, :3].astype(np.float64, copy=False)
        d = np.hypot(xyz[:, 0], xyz[:, 1])
        z = xyz[:, 2]
        # Candidate rows from the angle seen at the mean height, then exact check of neighbours.
        phi = np.arctan2(z - self.height.mean(), d)
        order = -self.inclination  # increasing
        guess = np.searchsorted(order, -phi)
        best_row = np.zeros(len(xyz), dtype=np.int64)
        best_err = np.full(len(xyz), np.inf)
        for k in range(-2, 3):
            cand = np.clip(guess + k, 0, self.num_lasers - 1)
            err = np.abs(np.arctan2(z - self.height[cand], d) - self.inclination[cand])
            better = err < best_err
            best_err[better] = err[better]
            best_row[better] = cand[better]
        col = np.floor(azimuth_to_column(np.arctan2(xyz[:, 1], xyz[:, 0]), width)).astype(np.int64)
        col = np.minimum(col, width - 1)
        return best_row.astype(np.int32), col.astype(np.int32)

    def to_dict(self) -> dict:
        return {
            "num_lasers": self.num_lasers,
            "azimuth_steps": int(self.azimuth_steps),
            "inclination": [float(v) for v in self.inclination],
            "height": [float(v) for v in self.height],
            "azimuth_offset": [float(v) for v in self.azimuth_offset],
            "diagnostics": self.diagnostics,
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "LaserIntrinsics":
        try:
            return cls(
                inclination=data["inclination"],
                height=data["height"],
                azimuth_offset=data.get("azimuth_offset"),
                azimuth_steps=int(data.get("azimuth_steps", 2048)),
                diagnostics=data.get("diagnostics", {}),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a LaserIntrinsics description: {exc}", source) from None

    def to_json(self, path: str | Path | None = None) -> str:
        """Serialise to a JSON string; also write it to ``path`` when given."""
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_json(cls, source: str | Path) -> "LaserIntrinsics":
        """Load from a JSON file path or a JSON string."""
        text = str(source)
        where = "<string>"
        if not text.lstrip().startswith("{"):
            path = Path(source)
            if not path.is_file():
                raise InputError("intrinsics file not found", path)
            text, where = path.read_text(), str(path)
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"invalid JSON: {exc}", where) from None
        return cls.from_dict(data, where)

    def __repr__(self) -> str:
        deg = np.degrees(self.inclination)
        return (
            f"LaserIntrinsics({self.num_lasers} lasers, inclination {deg.min():+.2f}..{deg.max():+.2f} deg, "
            f"height {self.height.min():.3f}..{self.height.max():.3f} m, azimuth_steps={self.azimuth_steps})"
        )
