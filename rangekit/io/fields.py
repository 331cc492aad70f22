"""The point fields rangekit reads from generic point clouds, and how files and messages spell them."""
from __future__ import annotations

FIELDS: tuple[str, ...] = ("x", "y", "z", "intensity", "ring")
"""The columns rangekit uses: coordinates (m, sensor frame), intensity, and the point's laser ring."""

FIELD_ALIASES: dict[str, str] = {
    "x": "x", "y": "y", "z": "z",
    "intensity": "intensity", "intensities": "intensity", "reflectance": "intensity", "i": "intensity",
    "ring": "ring", "laser": "ring", "laser_id": "ring", "channel": "ring", "beam": "ring",
}
"""Field names as inputs spell them (lower case) -> rangekit's column names (:data:`FIELDS`)."""
