"""ClassMap: a dataset's class names -> training class ids (the datasets' defaults are their adapters')."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .errors import ConfigError

BACKGROUND = 0
IGNORE = -1
"""Class id of boxes a trainer should neither learn nor penalise (e.g. KITTI Van for a Car detector)."""


@dataclass(frozen=True)
class ClassMap:
    """Dataset class names -> training class ids.

    Ids 1, 2, ... are training classes, 0 is background (never a box's id),
    :data:`IGNORE` (-1) marks boxes whose pixels a trainer should mask out.
    A name missing from ``ids`` gets ``unknown``; ``unknown=None`` makes it
    a :class:`ConfigError`.
    """

    ids: Mapping[str, int]
    unknown: int | None = None

    def __post_init__(self) -> None:
        for name, value in self.ids.items():
            if not isinstance(value, (int, np.integer)) or value == BACKGROUND or value < IGNORE or value > 127:
                raise ConfigError(f"class map: {name!r} -> {value!r}; ids are 1..127 or {IGNORE} (ignore)")
        if self.unknown is not None and self.unknown not in (IGNORE, *self.ids.values()):
            raise ConfigError(f"class map: unknown={self.unknown!r} must be {IGNORE} or one of the mapped ids")

    def lookup(self, names) -> np.ndarray:
        """(M,) int8 training ids of dataset class ``names``."""
        out = np.empty(len(names), dtype=np.int8)
        for i, name in enumerate(names):
            value = self.ids.get(str(name), self.unknown)
            if value is None:
                raise ConfigError(f"class {str(name)!r} is not in the class map ({', '.join(self.ids)}); add it or set unknown=")
            out[i] = value
        return out

    @property
    def names(self) -> dict[int, str]:
        """Training id -> the first dataset name mapped to it (ids >= 1)."""
        out: dict[int, str] = {}
        for name, value in self.ids.items():
            if value > 0:
                out.setdefault(int(value), name)
        return dict(sorted(out.items()))

    def to_dict(self) -> dict[str, Any]:
        return {"ids": {k: int(v) for k, v in self.ids.items()}, "unknown": self.unknown}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ClassMap":
        try:
            return cls(dict(data["ids"]), data.get("unknown"))
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"not a class map: {exc}") from None
