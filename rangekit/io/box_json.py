"""A simple JSON label file: one frame's 3D boxes in the sensor frame (schema in ``docs/points.md``).

```json
{"boxes": [{"class": "Car", "center": [x, y, z], "size": [length, width, height], "heading": yaw,
            "difficulty": 0}]}
```

``center`` is the box centre (m, sensor frame: x forward, y left, z up),
``size`` its extents along its own axes (m, positive), ``heading`` the yaw
of its length axis about +z (rad, counter-clockwise from +x); ``difficulty``
is optional (a whole number, -1 when absent). Keys other than these are
ignored. Every number lies within +-:data:`MAX_BOX_VALUE` (metres, or
radians for the heading). Anything else is an ``InputError`` naming the
file and the box.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..boxes import Boxes
from ..errors import InputError
from ..point_checks import MAX_RANGE_M

MAX_BOX_VALUE = MAX_RANGE_M
"""The largest magnitude of a box's centre, size (m) and heading (rad): farther than a LiDAR measures is no
label, and float32 (the shards' boxes) keeps a heading to 0.1 mrad up to it."""


def read_box_json(path: str | Path) -> Boxes:
    """The boxes of one JSON label file (see the module docstring)."""
    path = Path(path)
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise InputError(f"cannot read the label file: {exc.strerror}", path) from None
    except UnicodeDecodeError as exc:
        raise InputError(f"not UTF-8 text ({exc.reason} at byte {exc.start})", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"invalid JSON: {exc.msg}", path, f"line {exc.lineno}") from None
    except RecursionError:
        raise InputError("invalid JSON: nested too deeply to be a label file", path) from None
    if not isinstance(data, dict) or not isinstance(data.get("boxes"), list):
        raise InputError('expected an object {"boxes": [...]} (see docs/points.md)', path)
    names, params, difficulty = [], [], []
    for i, box in enumerate(data["boxes"]):
        where = f"box {i}"
        if not isinstance(box, dict):
            raise InputError("a box is an object with class, center, size and heading", path, where)
        name = box.get("class")
        if not isinstance(name, str) or not name:
            raise InputError("class must be a non-empty string", path, where)
        center = _numbers(box.get("center"), 3, "center", path, where)
        size = _numbers(box.get("size"), 3, "size", path, where)
        if min(size) <= 0:
            raise InputError(f"size must be positive, got {size}", path, where)
        heading = _numbers([box.get("heading")], 1, "heading", path, where)[0]
        level = box.get("difficulty", -1)
        if isinstance(level, bool) or not isinstance(level, int) or not -1 <= level <= 127:
            raise InputError(f"difficulty must be a whole number from -1 to 127, got {level!r}", path, where)
        names.append(name)
        params.append([*center, *size, heading])
        difficulty.append(level)
    if not params:
        return Boxes.empty()
    return Boxes(np.array(params, dtype=np.float64), np.array(names), np.array(difficulty, dtype=np.int8))


def _numbers(value, count: int, key: str, path: Path, where: str) -> list[float]:
    """``value`` as ``count`` finite numbers; an ``InputError`` naming the key otherwise."""
    ok = isinstance(value, list) and len(value) == count and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and _finite(v) for v in value)
    if not ok:
        shown = json.dumps(value) if value is not None else "missing"
        raise InputError(f"{key} must be {count} finite number{'s' if count > 1 else ''}, got {shown[:60]}", path, where)
    numbers = [float(v) for v in value]
    if max(abs(v) for v in numbers) > MAX_BOX_VALUE:
        raise InputError(f"{key} must lie within +-{MAX_BOX_VALUE:g}, got {json.dumps(numbers)[:60]}", path, where)
    return numbers


def _finite(number: int | float) -> bool:
    """Whether ``number`` is a finite float (an integer of hundreds of digits is not)."""
    try:
        return math.isfinite(float(number))
    except OverflowError:
        return False
