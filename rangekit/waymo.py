"""The Waymo reader under its short name: ``from rangekit.waymo import WaymoSegment``.

The same objects (and the same ``__all__``) as :mod:`rangekit.io.waymo`, where they are defined.
"""
from __future__ import annotations

from .io.waymo import *  # noqa: F403 - this module is that package's public names, under a short name
from .io.waymo import __all__  # noqa: F401
