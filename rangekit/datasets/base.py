"""What every dataset adapter provides (:class:`DatasetAdapter`), and the pieces adapters share.

An adapter is the one place a dataset's knowledge lives: how to recognise
its files (``detect``), its default :class:`~rangekit.targets.ClassMap` and
difficulty rule, the option checks a conversion config gets when it is
built (``check_options``), its conversion frame source (``source``, a class
built from the config in every worker) and, in its module, the one
frame -> Sample function that conversion, the viewer and the library all use.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np

from ..calibration.hough import HoughConfig, HoughResult, hough_estimate
from ..class_map import ClassMap
from ..errors import ConfigError, InputError
from ..frame import Frame
from ..quality import measured_shot_grid
from ..sample import Sample
from ..sensor import LaserIntrinsics
from ..targets import DifficultyRule

if TYPE_CHECKING:
    from ..convert.config import ConvertConfig


@dataclass(frozen=True)
class SampleOptions:
    """How a frame becomes a Sample: the class map, the split named in the metadata, and the image geometry.

    ``width``: columns of the full sweep or ``"native"``; ``fov``: the
    horizontal crop (``"full"``, ``"front90"``, ...); ``layers``: the cap on
    collision layers per pixel (None: all).
    """

    class_map: ClassMap
    split: str
    width: int | str = 2048
    fov: str = "full"
    layers: int | None = None


def no_input_options(given: Mapping[str, Any] | None) -> None:
    """The input options of a dataset that takes none: a ``ConfigError`` naming any given."""
    if given:
        raise ConfigError(f"this dataset takes no input options, got {', '.join(sorted(given))}")
    return None


@dataclass(frozen=True)
class DatasetAdapter:
    """One dataset's plug into rangekit (see the module docstring).

    ``detect(path)`` is True when ``path`` (a file or folder) holds this
    dataset; ``reader(path, split, drop_nonfinite)`` opens one input as a
    sequence of :class:`~rangekit.frame.Frame` (what ``inspect`` reads);
    ``has_scans`` whether its frames are raw sensor-frame scans the laser
    intrinsics are estimated from (the reader's ``scan(i)``: what
    ``calibrate`` reads); ``source`` the conversion frame source class,
    called as ``source(config, sensor, threads)``; ``default_split(inputs)``
    the split a conversion names when none is given; ``difficulty_names``
    the words for its difficulty levels; ``view(path, index, request)`` one
    frame of an input as the viewer shows it (:class:`ViewFrame`);
    ``width_parser`` reads its width option where it takes more than
    :func:`parse_width` does (None: ``parse_width``); ``lidars`` the
    sensors a conversion may pick (``ConvertConfig.lidars``; empty: one sensor).
    ``input_options(given)`` checks and completes the dataset's own input
    options (a point-cloud layout, a bag topic: the conversion config's
    ``input_options``; the default takes none); ``open_scans(inputs,
    options, drop_nonfinite)``, for point-cloud datasets, opens the inputs
    as :class:`~rangekit.datasets.point_frames.PointFrames` with those options.
    """

    name: str
    description: str
    class_map: ClassMap
    difficulty: DifficultyRule
    detect: Callable[[Path], bool]
    check_options: Callable[["ConvertConfig"], None]
    source: type
    reader: Callable[[Path, str, bool], Sequence[Frame]]
    default_split: Callable[[Sequence[Path]], str]
    difficulty_names: Mapping[int, str]
    view: Callable[[Path, int, "ViewRequest"], "ViewFrame"]
    has_scans: bool = True
    default_width: int | str = 2048
    width_parser: Callable[[int | str], int | str] | None = None
    lidars: tuple[str, ...] = ()
    open_scans: Callable[[Sequence[Path], Mapping[str, Any] | None, bool], Any] | None = None
    input_options: Callable[[Mapping[str, Any] | None], dict[str, Any] | None] = no_input_options

    def sample_options(self, class_map: ClassMap | None = None, split: str = "", width: int | str | None = None,
                       fov: str | None = None, layers: int | None = None) -> SampleOptions:
        """:class:`SampleOptions` with this dataset's defaults where an argument is None."""
        return SampleOptions(class_map or self.class_map, split, self.default_width if width is None else width,
                             fov or "full", layers)


@dataclass(frozen=True)
class ViewRequest:
    """How the viewer wants a raw frame: as ``rangekit convert`` would make it (see :class:`SampleOptions`).

    None: the dataset's default. ``intrinsics``: a LaserIntrinsics JSON file
    for raw scans (None: estimate from the frame itself); ``lidars``: the
    lidars to make images of, as ``ConvertConfig.lidars`` (None: the default);
    ``input_options``: the dataset's input options (see ``DatasetAdapter.input_options``).
    """

    width: int | str | None = None
    fov: str | None = None
    layers: int | None = None
    split: str | None = None
    intrinsics: Path | None = None
    lidars: str | Sequence[str] | None = None
    input_options: Mapping[str, Any] | None = None


@dataclass
class ViewFrame:
    """One raw frame as the viewer shows it: its ``sample`` (the shard's, for the same options) and the frame.

    ``points`` (N, >=3) metres, the frame's own cloud; ``rows`` (N,) laser
    row per point or None (colour by range); ``boxes`` (M, 7) (None: the
    sample's box list) and ``box_names`` the dataset's boxes and class names; ``intrinsics`` and
    ``accumulator`` where raw scans were calibrated; ``notes`` lines of the summary.
    """

    sample: Sample
    points: np.ndarray
    rows: np.ndarray | None
    boxes: np.ndarray | None
    box_names: np.ndarray
    title: str
    notes: dict[str, str] = field(default_factory=dict)
    intrinsics: LaserIntrinsics | None = None
    accumulator: object | None = None


class EstimatedSensorSource:
    """What a conversion source whose sensor is a laser-model estimate (``sensor["intrinsics"]``) shares.

    Its :class:`~rangekit.sensor.LaserIntrinsics` are built once and kept
    between frames (their row lookup table costs more than a frame).
    """

    _intrinsics: tuple[dict[str, Any], LaserIntrinsics] | None = None

    def intrinsics(self, sensor: dict[str, Any]) -> LaserIntrinsics:
        """``sensor``'s LaserIntrinsics, kept while the sensor stays the same."""
        if self._intrinsics is None or self._intrinsics[0] != sensor["intrinsics"]:
            self._intrinsics = (sensor["intrinsics"], LaserIntrinsics.from_dict(sensor["intrinsics"]))
        return self._intrinsics[1]

    def shots_per_revolution(self, sensor: dict[str, Any]) -> int | None:
        """The intrinsics' measured shots per revolution (None where the estimate found no shot grid)."""
        return measured_shot_grid(self.intrinsics(sensor))


def check_index(index: int, count: int, path: Path) -> None:
    """A ``ConfigError`` when frame ``index`` is not one of the ``count`` frames of ``path``."""
    if not 0 <= index < count:
        raise ConfigError(f"--index {index} is out of range: {path} holds {count} frames (0..{count - 1})")


def stats_text(stats: Mapping[str, int]) -> str:
    """A frame's stats as one line of the viewer's summary."""
    return ", ".join(f"{key} {value}" for key, value in sorted(stats.items()))


def parse_width(width: int | str) -> int | str:
    """A width option as given on a command line or in a config: a positive column count, or ``"native"``."""
    if isinstance(width, str) and width != "native":
        if not width.isdigit():
            raise ConfigError(f"width must be a positive number of columns or 'native', got {width!r}")
        width = int(width)
    if isinstance(width, int) and not 0 < width <= MAX_WIDTH:
        raise ConfigError(f"width must be a number of columns from 1 to {MAX_WIDTH}, got {width}")
    return width


MAX_WIDTH = 1 << 16
"""Most columns a full sweep may have (the densest spinning lidars fire a few thousand shots a turn)."""


def frame_stats(range_image, class_names) -> dict[str, int]:
    """The image's point counts plus ``boxes/<class>`` label counts of one frame."""
    stats = {str(k): int(v) for k, v in range_image.stats.items()}
    names, counts = np.unique(np.asarray(class_names, dtype=str), return_counts=True)
    stats.update({f"boxes/{name}": int(c) for name, c in zip(names, counts)})
    return dict(sorted(stats.items()))


def estimate_from_scans(read: Callable[[int], np.ndarray], count: int, frames: int, num_lasers: int | None = None,
                        skip_bad: bool = False, where: str | Path = "",
                        config: HoughConfig | None = None) -> tuple[HoughResult, list[int], int]:
    """Estimate laser intrinsics from the first ``frames`` readable scans of ``count``.

    ``read(i)`` returns scan ``i`` (N, >=3) in the sensor frame, metres.
    A scan that raises ``InputError`` fails the estimate, or with
    ``skip_bad`` is passed over (the next one is read instead). Returns the
    Hough result, the indices of every scan tried (read or not), in order,
    and how many scans the estimate used.
    An ``InputError`` naming ``where`` when no scan could be read.
    """
    clouds, tried = read_first_scans(read, count, frames, skip_bad, where)
    return hough_estimate(clouds, num_lasers, config), tried, len(clouds)


def read_first_scans(read: Callable[[int], Any], count: int, frames: int, skip_bad: bool = False,
                     where: str | Path = "") -> tuple[list[Any], list[int]]:
    """``read(i)`` of the first ``frames`` readable of ``count`` scans, and the indices of every scan tried.

    A scan that raises ``InputError`` fails, or with ``skip_bad`` is passed
    over; an ``InputError`` naming ``where`` when none could be read.
    """
    clouds, tried = [], []
    for index in range(count):
        if len(clouds) == frames:
            break
        tried.append(index)
        try:
            clouds.append(read(index))
        except InputError:
            if not skip_bad:
                raise
    if not clouds:
        raise InputError("no readable frame to estimate the laser intrinsics from", where or None)
    return clouds, tried
