"""Open any source the viewer takes as a :class:`~rangekit.viz.ViewContent`.

A SOURCE is a shards folder (``manifest.json`` from ``rangekit convert``),
or anything a dataset adapter detects (``rangekit.datasets``): a KITTI
object root or split folder (``training/velodyne/*.bin``), one KITTI
``.bin`` scan, or a Waymo ``.tfrecord`` segment. Raw data goes through the
adapter's own frame -> Sample step, the one conversion uses, so the viewer
shows exactly what a shard of the same frame and options holds.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .. import datasets
from ..boxes import Boxes
from ..datasets import kitti, waymo
from ..datasets.base import estimate_from_scans, parse_width
from ..errors import ConfigError, InputError
from ..frame import Frame
from ..io.kitti import KittiDataset, read_velodyne
from ..io.waymo import WaymoSegment
from ..sensor import LaserIntrinsics
from ..shards import ShardDataset
from .content import ViewContent, content_from_sample

SOURCE_HELP = (
    "pass a shards folder (holding manifest.json, made by `rangekit convert`), a KITTI object root "
    "(holding training/velodyne/NNNNNN.bin), a KITTI .bin scan, or a Waymo .tfrecord segment"
)


@dataclass
class ViewOptions:
    """How raw data becomes an image, as ``rangekit convert`` makes it: ``width`` columns of the full
    sweep or ``"native"`` (None: the dataset's default, KITTI 2048, Waymo native), ``fov`` crop (None,
    ``"front90"``, ...), ``layers`` cap on collision layers (None: all), ``split`` named in the metadata
    (None: the KITTI split, or a Waymo segment's folder name), ``intrinsics`` a JSON file from
    ``rangekit calibrate`` (None: estimate from the frame), ``with_targets`` log every ``target/*`` tensor,
    ``color_by`` ``"row"`` (laser row) or ``"range"`` for the 3D points."""

    width: int | str | None = None
    fov: str | None = None
    intrinsics: Path | None = None
    with_targets: bool = False
    color_by: str = "row"
    layers: int | None = None
    split: str | None = None

    def __post_init__(self) -> None:
        if self.color_by not in ("row", "range"):
            raise ConfigError(f"points are coloured by 'row' or 'range', not {self.color_by!r}")
        if self.width is not None:
            self.width = parse_width(self.width)
        if self.layers is not None and self.layers <= 0:
            raise ConfigError(f"layers must be positive or None, got {self.layers}")


def source_kind(source: str | Path) -> str:
    """``"shards"``, ``"kitti"``, ``"kitti-bin"`` or ``"waymo"``; an ``InputError`` saying what to pass otherwise."""
    path = Path(source)
    if not path.exists():
        raise InputError(f"no such file or folder; {SOURCE_HELP}", path)
    if path.is_dir() and (path / "manifest.json").is_file():
        return "shards"
    for adapter in datasets.ADAPTERS.values():
        if adapter.detect(path):
            return f"{adapter.name}-bin" if adapter is kitti.ADAPTER and path.is_file() else adapter.name
    if path.is_file():
        suffix = path.suffix.lower()
        raise InputError(f"unsupported file type {suffix or '(no extension)'!r}; {SOURCE_HELP}", path)
    entries = sorted(p.name for p in path.iterdir())
    if not entries:
        raise InputError(f"the folder is empty; {SOURCE_HELP}", path)
    if any(name.endswith(".mcap") for name in entries):
        raise InputError(
            "holds .mcap shards but no manifest.json: the conversion did not finish; rerun `rangekit convert` "
            "(it resumes) or point at a finished shards folder",
            path,
        )
    shown = ", ".join(entries[:8]) + (", ..." if len(entries) > 8 else "")
    raise InputError(f"neither a shards folder nor a KITTI object root (it holds: {shown}); {SOURCE_HELP}", path)


def open_view(source: str | Path, index: int = 0, options: ViewOptions | None = None) -> ViewContent:
    """The content to view for frame ``index`` of ``source`` (see the module docstring)."""
    options = options or ViewOptions()
    kind = source_kind(source)
    if kind == "shards":
        content = _shards_view(Path(source), index, options)
    elif kind == "waymo":
        content = _waymo_view(Path(source), index, options)
    else:
        content = _kitti_view(Path(source), index, kind, options)
    if options.color_by == "range":
        content.rows = None
    content.notes = {"source": f"{source} ({kind}), frame {index}", **content.notes}
    return content


def _check_index(index: int, count: int, what: str, path: Path) -> None:
    if not 0 <= index < count:
        raise ConfigError(f"--index {index} is out of range: {path} holds {count} {what} (0..{count - 1})")


def _kitti_frame(path: Path, index: int, kind: str) -> tuple[Frame, KittiDataset | None]:
    """The frame, and the dataset it belongs to (None for a lone scan outside a KITTI layout)."""
    if kind == "kitti":
        ds = KittiDataset(path)
        _check_index(index, len(ds), "frames", path)
        return ds[index], ds
    # A .bin inside a KITTI layout (.../velodyne/NNNNNN.bin) gets its labels and calibration.
    split = path.parent.parent
    if path.parent.name == "velodyne" and (split / "calib" / f"{path.stem}.txt").is_file():
        ds = KittiDataset(split)
        if path.stem in ds.frame_ids:
            return ds[ds.frame_ids.index(path.stem)], ds
    return Frame(frame_id=path.stem, points=read_velodyne(path), boxes=Boxes.empty(), source=str(path)), None


def _intrinsics(frame: Frame, options: ViewOptions):
    """(intrinsics, Hough accumulator or None): loaded from ``options.intrinsics`` or estimated from the frame."""
    if options.intrinsics is not None:
        return LaserIntrinsics.from_json(options.intrinsics), None
    result = estimate_from_scans(lambda _: frame.points, 1, 1, where=frame.source)[0]
    return result.intrinsics, result.accumulator


def _kitti_view(path: Path, index: int, kind: str, options: ViewOptions) -> ViewContent:
    frame, ds = _kitti_frame(path, index, kind)
    intrinsics, accumulator = _intrinsics(frame, options)
    split = options.split if options.split is not None else (ds.split if ds else "")
    sample_options = kitti.ADAPTER.sample_options(split=split, width=options.width, fov=options.fov,
                                                  layers=options.layers)
    name = kitti.source_name(frame, ds.root) if ds else Path(frame.source).name
    sample, _ = kitti.frame_sample(frame, intrinsics, sample_options, name)
    content = content_from_sample(sample, with_targets=options.with_targets, title=frame.source)
    content.points = frame.points
    content.rows = intrinsics.assign(frame.points, content.full_width)[0]
    content.boxes = frame.boxes.params
    content.box_names = frame.boxes.class_names  # the dataset's own names; box_class_ids keep the training ids
    content.intrinsics = intrinsics
    content.accumulator = accumulator
    where = f"loaded from {options.intrinsics}" if options.intrinsics is not None else "estimated from this frame alone"
    content.notes = {"frame id": frame.frame_id, "intrinsics": where, "assembly": _stats(sample.meta["stats"])}
    return content


def _stats(stats: dict) -> str:
    return ", ".join(f"{key} {value}" for key, value in sorted(stats.items()))


def _shards_view(path: Path, index: int, options: ViewOptions) -> ViewContent:
    ds = ShardDataset(path)
    _check_index(index, len(ds), "frames", path)
    sample = ds.sample(index)
    content = content_from_sample(sample, with_targets=options.with_targets, title=f"{path}[{index}]")
    content.notes = {"frame id": str(sample.meta.get("frame_id")), "assembly": _stats(sample.meta.get("stats", {}))}
    return content


def _waymo_view(path: Path, index: int, options: ViewOptions) -> ViewContent:
    """The TOP lidar's first return as the range image (second return as its layer), every laser in 3D."""
    segment = WaymoSegment(path)
    _check_index(index, len(segment), "frames", path)
    frame = segment[index]
    if (waymo.LASER, 1) not in frame.range_images:
        raise InputError(f"frame has no {waymo.LASER} lidar range image", path, f"frame {index}")
    split = options.split if options.split is not None else waymo.ADAPTER.default_split([path])
    sample_options = waymo.ADAPTER.sample_options(split=split, width=options.width, fov=options.fov,
                                                  layers=options.layers)
    sample, _ = waymo.frame_sample(frame, sample_options)
    content = content_from_sample(sample, with_targets=options.with_targets, title=f"{path}[{index}]")
    content.points = frame.points[:, :3]
    content.rows = None  # five lasers: colour by range
    content.box_names = frame.boxes.class_names
    content.notes = {"frame id": frame.frame_id, "lasers": ", ".join(f"{n}/{r}" for n, r in sorted(frame.range_images))}
    return content
