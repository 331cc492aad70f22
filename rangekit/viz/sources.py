"""Open any source the viewer takes as a :class:`~rangekit.viz.ViewContent`.

A SOURCE is a shards folder (``manifest.json`` from ``rangekit convert``),
or anything a dataset adapter detects (``rangekit.datasets``): a KITTI
object root or split folder (``training/velodyne/*.bin``), one KITTI
``.bin`` scan, or a Waymo ``.tfrecord`` segment. Raw data goes through the
adapter's ``view``, which makes the sample with the adapter's own
frame -> Sample step, the one conversion uses: the viewer shows exactly
what a shard of the same frame and options holds.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .. import datasets
from ..datasets import kitti
from ..datasets.base import DatasetAdapter, ViewRequest, check_index, parse_width, stats_text
from ..errors import ConfigError, InputError
from ..shards import ShardDataset
from .content import ViewContent, content_from_sample

SOURCE_HELP = (
    "pass a shards folder (holding manifest.json, made by `rangekit convert`), a KITTI object root "
    "(holding training/velodyne/NNNNNN.bin), a KITTI .bin scan, a Waymo .tfrecord segment, or a point-cloud "
    "file (.npy, .pcd, .ply) or folder of them"
)


@dataclass
class ViewOptions:
    """How raw data becomes an image, as ``rangekit convert`` makes it: ``width`` columns of the full
    sweep or ``"native"`` (None: the dataset's default, KITTI 2048, Waymo native), ``fov`` crop (None,
    ``"front90"``, ...), ``layers`` cap on collision layers (None: all), ``split`` named in the metadata
    (None: the KITTI split, or a Waymo segment's folder name), ``intrinsics`` a JSON file from
    ``rangekit calibrate`` (None: estimate from the frame), ``with_targets`` log every ``target/*`` tensor,
    ``color_by`` ``"row"`` (laser row) or ``"range"`` for the 3D points; ``lidars`` the lidars of a
    Waymo segment to make images of (None: TOP), as ``rangekit convert --lidars``; ``input_options`` a
    point-cloud input's layout (``columns``, ``point_dtype``, ``labels``, ``calib``: a lone ``.bin`` given
    them is read as a generic point cloud, not as a KITTI scan)."""

    width: int | str | None = None
    fov: str | None = None
    intrinsics: Path | None = None
    with_targets: bool = False
    color_by: str = "row"
    layers: int | None = None
    split: str | None = None
    lidars: str | list[str] | None = None
    input_options: dict | None = None

    def __post_init__(self) -> None:
        if self.color_by not in ("row", "range"):
            raise ConfigError(f"points are coloured by 'row' or 'range', not {self.color_by!r}")
        if self.width is not None and not (isinstance(self.width, str) and "=" in self.width):
            self.width = parse_width(self.width)  # LIDAR=N pairs: the dataset's adapter reads them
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
    else:
        adapter = datasets.get(kind.removesuffix("-bin"))
        if kind == "kitti-bin" and options.input_options:  # a layout named: a generic .bin, not KITTI's
            adapter = datasets.get("points")
        content = _raw_view(adapter, Path(source), index, options)
    if options.color_by == "range":
        content.rows = None
    content.notes = {"source": f"{source} ({kind}), frame {index}", **content.notes}
    return content


def _raw_view(adapter: DatasetAdapter, path: Path, index: int, options: ViewOptions) -> ViewContent:
    """A raw frame through its dataset adapter: the sample conversion would store, beside the frame itself."""
    if options.lidars is not None and not adapter.lidars:
        raise ConfigError(f"--lidars picks among a dataset's several lidars; {adapter.name} has one sensor")
    width = options.width if adapter.width_parser is None or options.width is None else adapter.width_parser(options.width)
    if isinstance(width, str) and width != "native" and adapter.width_parser is None:
        raise ConfigError(f"width must be a positive number of columns or 'native', got {width!r}")
    request = ViewRequest(width, options.fov, options.layers, options.split, options.intrinsics, options.lidars,
                          adapter.input_options(options.input_options))
    frame = adapter.view(path, index, request)
    content = content_from_sample(frame.sample, with_targets=options.with_targets, title=frame.title)
    content.points = frame.points
    content.rows = frame.rows
    if frame.boxes is not None:
        content.boxes = frame.boxes
    content.box_names = frame.box_names  # the dataset's own names; box_class_ids keep the training ids
    content.intrinsics = frame.intrinsics
    content.accumulator = frame.accumulator
    content.notes = dict(frame.notes)
    return content


def _shards_view(path: Path, index: int, options: ViewOptions) -> ViewContent:
    ds = ShardDataset(path)
    check_index(index, len(ds), path)
    sample = ds.sample(index)
    content = content_from_sample(sample, with_targets=options.with_targets, title=f"{path}[{index}]")
    content.notes = {"frame id": str(sample.meta.get("frame_id")), "assembly": stats_text(sample.meta.get("stats", {}))}
    return content
