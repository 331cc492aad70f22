"""The ``points`` dataset: point-cloud files (``rangekit convert points DIR|FILES --columns ...``).

Folders or lists of raw ``.bin`` (any ``--columns`` layout, float32 or
float64), ``.npy``, ``.pcd`` and ``.ply`` files, one frame each
(:class:`~rangekit.datasets.point_frames.FileFrames`), with optional labels;
everything else is the shared point-cloud machinery of
:mod:`rangekit.datasets.point_source`. Its input options (``columns``,
``point_dtype``, ``labels``, ``calib``) live in the conversion config's
``input_options`` (``docs/points.md``).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from ..class_map import IGNORE, ClassMap
from ..errors import ConfigError
from ..io.points import SUFFIXES, PointLayout
from ..targets import keep_difficulty
from .base import DatasetAdapter, ViewFrame, ViewRequest
from .point_frames import FileFrames
from .point_source import PointCloudSource, view_point_frame

if TYPE_CHECKING:
    from ..convert.config import ConvertConfig

NAME = "points"
CLASS_MAP = ClassMap({"Car": 1, "Pedestrian": 2, "Cyclist": 3}, unknown=IGNORE)
"""Default: Car 1, Pedestrian 2, Cyclist 3 (KITTI's names); every other class ignored (-1)."""


POINTS_OPTIONS: dict[str, Any] = {"columns": ["x", "y", "z", "intensity"], "point_dtype": "float32", "labels": None,
                                  "calib": None}
"""The ``points`` dataset's input options and their defaults (KITTI's 4 float32 columns, no labels)."""


def points_options(given: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``points`` input options, complete and normalised (columns a list, paths absolute); a
    ``ConfigError`` for an unknown option or a bad layout."""
    given = dict(given or {})
    unknown = sorted(set(given) - set(POINTS_OPTIONS))
    if unknown:
        raise ConfigError(f"the points dataset takes no option {', '.join(unknown)} (it takes: "
                          f"{', '.join(POINTS_OPTIONS)})")
    options = {**POINTS_OPTIONS, **{k: v for k, v in given.items() if v is not None}}
    layout = PointLayout.parse(options["columns"], options["point_dtype"])
    options["columns"], options["point_dtype"] = list(layout.columns), layout.dtype
    for key in ("labels", "calib"):
        if options[key] is not None:
            options[key] = str(Path(options[key]).expanduser().resolve())
    return options


def open_scans(inputs: list[Path], options: Mapping[str, Any] | None, drop_nonfinite: bool) -> FileFrames:
    """The inputs as frames with these input options (``rangekit calibrate``, ``inspect``, the library)."""
    options = points_options(options)
    return FileFrames(list(inputs), PointLayout.parse(options["columns"], options["point_dtype"]), options["labels"],
                      options["calib"], drop_nonfinite)


class PointsSource(PointCloudSource):
    """The ``points`` conversion source: the config's inputs as :class:`FileFrames`."""

    @classmethod
    def open_frames(cls, config: "ConvertConfig") -> FileFrames:
        return open_scans([Path(p) for p in config.inputs], config.input_options, config.drop_nonfinite)


def detect(path: Path) -> bool:
    """A ``.npy``, ``.pcd`` or ``.ply`` file, or a folder of point-cloud files (a KITTI ``.bin`` is KITTI's)."""
    if path.is_file():
        return path.suffix.lower() in (".npy", ".pcd", ".ply")
    return path.is_dir() and any(p.suffix.lower() in SUFFIXES for p in path.iterdir())


def check_options(config: "ConvertConfig") -> None:
    """Nothing beyond the input options (``points_options``, run by the config): any number of inputs."""


def view(path: Path, index: int, request: ViewRequest) -> ViewFrame:
    """Frame ``index`` of a point-cloud file or folder, as conversion makes it (:func:`view_point_frame`)."""
    return view_point_frame(open_scans([path], request.input_options, False), index, request, ADAPTER)


ADAPTER = DatasetAdapter(
    name=NAME,
    description="point-cloud files (.bin with --columns, .npy, .pcd, .ply) or folders of them",
    class_map=CLASS_MAP,
    difficulty=keep_difficulty,
    detect=detect,
    check_options=check_options,
    source=PointsSource,
    reader=lambda path, split, drop_nonfinite: open_scans([path], None, drop_nonfinite),
    default_split=lambda inputs: (inputs[0] if Path(inputs[0]).is_dir() else Path(inputs[0]).parent).name,
    difficulty_names={-1: "unknown"},
    view=view,
    open_scans=open_scans,
    input_options=points_options,
)
