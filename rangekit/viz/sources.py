"""Open any source the viewer takes as a :class:`~rangekit.viz.ViewContent`.

A SOURCE is a shards folder (``manifest.json`` from ``rangekit convert``), a
KITTI object root or split folder (``training/velodyne/*.bin``), one KITTI
``.bin`` scan, or a Waymo ``.tfrecord`` segment. Raw KITTI data goes through
the whole pipeline: laser intrinsics (estimated from the frame, or loaded),
assembly and per-pixel targets.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError, InputError
from ..frame import Frame
from ..io.kitti import KittiDataset, read_velodyne
from ..sensor import LaserIntrinsics
from .content import ViewContent, content_from_sample

SOURCE_HELP = (
    "pass a shards folder (holding manifest.json, made by `rangekit convert`), a KITTI object root "
    "(holding training/velodyne/NNNNNN.bin), a KITTI .bin scan, or a Waymo .tfrecord segment"
)


@dataclass
class ViewOptions:
    """How raw data becomes an image: ``width`` columns of the full sweep, ``fov`` crop
    (None, ``"front90"``, ...), ``intrinsics`` a JSON file from ``rangekit calibrate``
    (None: estimate from the frame), ``with_targets`` log every ``target/*`` tensor,
    ``color_by`` ``"row"`` (laser row) or ``"range"`` for the 3D points."""

    width: int = 2048
    fov: str | None = None
    intrinsics: Path | None = None
    with_targets: bool = False
    color_by: str = "row"

    def __post_init__(self) -> None:
        if self.color_by not in ("row", "range"):
            raise ConfigError(f"points are coloured by 'row' or 'range', not {self.color_by!r}")


def source_kind(source: str | Path) -> str:
    """``"shards"``, ``"kitti"``, ``"kitti-bin"`` or ``"waymo"``; an ``InputError`` saying what to pass otherwise."""
    path = Path(source)
    if not path.exists():
        raise InputError(f"no such file or folder; {SOURCE_HELP}", path)
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".bin":
            return "kitti-bin"
        if suffix == ".tfrecord" or path.name.endswith(".tfrecord.gz"):
            return "waymo"
        raise InputError(f"unsupported file type {suffix or '(no extension)'!r}; {SOURCE_HELP}", path)
    if (path / "manifest.json").is_file():
        return "shards"
    if (path / "velodyne").is_dir() or (path / "training" / "velodyne").is_dir() or (path / "testing" / "velodyne").is_dir():
        return "kitti"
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
        content = _kitti_view(_kitti_frame(Path(source), index, kind), options)
    if options.color_by == "range":
        content.rows = None
    content.notes = {"source": f"{source} ({kind}), frame {index}", **content.notes}
    return content


def _check_index(index: int, count: int, what: str, path: Path) -> None:
    if not 0 <= index < count:
        raise ConfigError(f"--index {index} is out of range: {path} holds {count} {what} (0..{count - 1})")


def _kitti_frame(path: Path, index: int, kind: str) -> Frame:
    if kind == "kitti":
        ds = KittiDataset(path)
        _check_index(index, len(ds), "frames", path)
        return ds[index]
    # A .bin inside a KITTI layout (.../velodyne/NNNNNN.bin) gets its labels and calibration.
    split = path.parent.parent
    if path.parent.name == "velodyne" and (split / "calib" / f"{path.stem}.txt").is_file():
        ds = KittiDataset(split)
        if path.stem in ds.frame_ids:
            return ds[ds.frame_ids.index(path.stem)]
    from ..boxes import Boxes

    return Frame(frame_id=path.stem, points=read_velodyne(path), boxes=Boxes.empty(), source=str(path))


def _intrinsics(frame: Frame, options: ViewOptions):
    """(intrinsics, Hough accumulator or None): loaded from ``options.intrinsics`` or estimated from the frame."""
    if options.intrinsics is not None:
        return LaserIntrinsics.from_json(options.intrinsics), None
    from ..calibration.hough import hough_estimate

    result = hough_estimate([frame.points])
    return result.intrinsics, result.accumulator


def _kitti_view(frame: Frame, options: ViewOptions) -> ViewContent:
    from ..assembly import assemble
    from ..targets import build_sample

    intrinsics, accumulator = _intrinsics(frame, options)
    image = assemble(frame, intrinsics, width=options.width, fov=options.fov)
    sample = build_sample(image, frame.boxes, meta={"frame_id": frame.frame_id, "dataset": "kitti"})
    content = content_from_sample(sample, with_targets=options.with_targets, title=frame.source)
    content.full_width = image.full_width
    content.points = frame.points
    content.rows = intrinsics.assign(frame.points, image.full_width)[0]
    content.boxes = frame.boxes.params
    content.box_names = frame.boxes.class_names  # the dataset's own names; box_class_ids keep the training ids
    content.intrinsics = intrinsics
    content.accumulator = accumulator
    content.point_index = image.point_index
    where = f"loaded from {options.intrinsics}" if options.intrinsics is not None else "estimated from this frame alone"
    content.notes = {"frame id": frame.frame_id, "intrinsics": where, "assembly": _stats(image.stats)}
    return content


def _stats(stats: dict) -> str:
    return ", ".join(f"{key} {value}" for key, value in sorted(stats.items()))


def _shards_view(path: Path, index: int, options: ViewOptions) -> ViewContent:
    from ..shards import ShardDataset

    ds = ShardDataset(path)
    _check_index(index, len(ds), "frames", path)
    sample = ds.sample(index)
    content = content_from_sample(sample, with_targets=options.with_targets, title=f"{path}[{index}]")
    content.notes = {"frame id": str(sample.meta.get("frame_id")), "assembly": _stats(sample.meta.get("stats", {}))}
    return content


def _waymo_view(path: Path, index: int, options: ViewOptions) -> ViewContent:
    """The TOP lidar's first return as the range image (second return as its layer), every laser in 3D."""
    from ..io.waymo import WaymoSegment

    segment = WaymoSegment(path)
    _check_index(index, len(segment), "frames", path)
    frame = segment[index]
    if ("TOP", 1) not in frame.range_images:
        raise InputError("frame has no TOP lidar range image", path, f"frame {index}")
    content = content_from_sample(frame.sample("TOP"), with_targets=options.with_targets, title=f"{path}[{index}]")
    content.points = frame.points[:, :3]
    content.rows = None  # five lasers: colour by range
    content.box_names = frame.boxes.class_names
    content.notes = {"frame id": frame.frame_id, "lasers": ", ".join(f"{n}/{r}" for n, r in sorted(frame.range_images))}
    return content
