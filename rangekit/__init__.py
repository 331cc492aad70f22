"""rangekit: range-image LiDAR datasets for range-view 3D detectors."""
from __future__ import annotations

__version__ = "0.1.0"

import sys

from . import conventions
from .boxes import Boxes, points_in_boxes
from .conventions import CHANNELS
from .errors import ConfigError, EstimationError, InputError, RangekitError
from .frame import Frame
from .io import kitti
from .io import waymo

# The readers under their short names as modules too: ``import rangekit.waymo``,
# ``from rangekit.kitti import KittiDataset`` (the same module objects as rangekit.io.*).
sys.modules[f"{__name__}.kitti"] = kitti
sys.modules[f"{__name__}.waymo"] = waymo
del sys  # used only here: not one of the package's names
from .range_image import RangeImage
from .sensor import LaserIntrinsics
from .calibration import HoughConfig, estimate_intrinsics
from .convert import ConvertConfig, convert
from .shards import ShardDataset
from . import synth
from . import augment, targets
from .assembly import assemble
from .targets import ClassMap, build_sample

__all__ = [
    "Boxes",
    "ClassMap",
    "CHANNELS",
    "ConfigError",
    "ConvertConfig",
    "EstimationError",
    "Frame",
    "HoughConfig",
    "InputError",
    "LaserIntrinsics",
    "RangeImage",
    "RangekitError",
    "assemble",
    "augment",
    "build_sample",
    "ShardDataset",
    "conventions",
    "convert",
    "estimate_intrinsics",
    "kitti",
    "points_in_boxes",
    "targets",
    "waymo",
]
