"""Frame sources for ``rangekit convert``: a dataset split as numbered frames -> Samples.

A source is rebuilt from the (plain-data) conversion config in every worker,
so a task is a pure function of (config, sensor description, frame indices).
``sensor()`` runs once in the driver (KITTI: estimate or load the
``LaserIntrinsics``; Waymo: the segments' calibrations) and its result is
passed to every task and stored in the manifest.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ConfigError, InputError
from ..sample import Sample
from ..sensor import LaserIntrinsics

if TYPE_CHECKING:
    from ..convert import ConvertConfig


def frame_stats(range_image, class_names) -> dict[str, int]:
    """The assembly's point counts plus ``boxes/<class>`` label counts of one frame."""
    stats = {str(k): int(v) for k, v in range_image.stats.items()}
    names, counts = np.unique(np.asarray(class_names, dtype=str), return_counts=True)
    stats.update({f"boxes/{name}": int(c) for name, c in zip(names, counts)})
    return dict(sorted(stats.items()))


class KittiSource:
    """A KITTI object split (``config.inputs[0]``); frames in sorted frame-id order."""

    dataset = "kitti"

    def __init__(self, config: "ConvertConfig"):
        from ..io.kitti import KittiDataset

        if len(config.inputs) != 1:
            raise ConfigError(f"kitti conversion takes one dataset root, got {len(config.inputs)} inputs")
        self.config = config
        self.ds = KittiDataset(config.inputs[0], split=config.split)
        self.split = self.ds.split
        n = len(self.ds)
        self.count = n if config.limit <= 0 else min(config.limit, n)

    def __len__(self) -> int:
        return self.count

    def frame_id(self, index: int) -> str:
        return self.ds.frame_ids[index]

    def source_path(self, index: int) -> str:
        return str(self.ds.velodyne_path(index))

    def sensor(self) -> dict[str, Any]:
        """``{"intrinsics": LaserIntrinsics dict}``: loaded from a file or estimated from the first frames."""
        choice = self.config.intrinsics
        if choice != "auto":
            return {"intrinsics": LaserIntrinsics.from_json(Path(choice)).to_dict(), "origin": str(choice)}
        from ..hough import estimate_intrinsics

        clouds = []
        for i in range(len(self)):
            if len(clouds) == self.config.intrinsics_frames:
                break
            try:
                clouds.append(self.ds[i].points)
            except InputError:
                if not self.config.skip_bad:
                    raise
        if not clouds:
            raise InputError("no readable frame to estimate the laser intrinsics from", self.ds.root)
        intrinsics = estimate_intrinsics(clouds)
        return {"intrinsics": intrinsics.to_dict(), "origin": f"estimated from the first {len(clouds)} frames"}

    def sample(self, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
        """Frame ``index`` read, assembled into a range image and turned into a training sample."""
        from ..assembly import assemble
        from ..targets import build_sample

        intrinsics = LaserIntrinsics.from_dict(sensor["intrinsics"])
        frame = self.ds[index]
        image = assemble(frame.points, intrinsics, width=self.config.width, fov=self.config.fov, layers=self.config.layers)
        meta = {"frame_id": frame.frame_id, "dataset": "kitti", "split": self.split, "source": frame.source}
        sample = build_sample(image, frame.boxes, class_map(self.config), meta)
        return sample, frame_stats(image, frame.boxes.class_names)


def class_map(config: "ConvertConfig"):
    """The config's ``ClassMap`` (its ``{"ids", "unknown"}`` dict), else the dataset's default."""
    from ..targets import ClassMap, class_map_for

    return class_map_for(config.dataset) if config.class_map is None else ClassMap.from_dict(config.class_map)


SOURCES = {"kitti": KittiSource}


def open_source(config: "ConvertConfig"):
    """The frame source the config names."""
    try:
        kind = SOURCES[config.dataset]
    except KeyError:
        raise ConfigError(f"unknown dataset {config.dataset!r} (known: {', '.join(sorted(SOURCES))})") from None
    return kind(config)


def read_sample(source, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
    """``source.sample`` with any failure turned into an ``InputError`` naming the file and frame."""
    try:
        return source.sample(index, sensor)
    except InputError as exc:
        raise InputError(exc.reason, exc.path or source.source_path(index), exc.record or source.frame_id(index)) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", source.source_path(index), source.frame_id(index)) from None
