"""The ROS 2 bag adapter: one frame per ``sensor_msgs/msg/PointCloud2`` message of one topic.

``rangekit convert rosbag BAG.mcap --topic /points --out shards/``: the
inputs are ``.mcap`` bags or rosbag2 folders (``metadata.yaml`` beside the
bag's ``.mcap`` files, taken in name order, ``NAME_2`` before ``NAME_10``); frames are the topic's
messages in log-time order, bag after bag. Each message is decoded by
:mod:`rangekit.io.pointcloud2` and checked as every point-cloud input is
(:func:`rangekit.io.points.cloud_from_columns`); from there the generic
point-cloud machinery of :mod:`rangekit.datasets.point_source` takes over: rows
from the ring field where the messages carry one (``ring``, Ouster's
``channel``), the laser model, assembly, the viewer. A frame's input span
is the chunk record of the bag its message lies in.

The input option is ``topic`` (``--topic``): when it is not given, the
bag's only PointCloud2 topic; with none or several, a ``ConfigError``
lists them.
"""
from __future__ import annotations

import re
from bisect import bisect_right
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from ..errors import ConfigError, InputError
from ..fingerprints import InputSpan
from ..io.points import cloud_from_columns
from ..io.rosbag import POINTCLOUD2, PointCloudTopic, RosBag
from ..targets import keep_difficulty
from .base import DatasetAdapter, ViewFrame, ViewRequest
from .point_frames import PointFrame, PointFrames
from .point_source import PointCloudSource, view_point_frame
from .points import CLASS_MAP

if TYPE_CHECKING:
    from ..convert.config import ConvertConfig

NAME = "rosbag"
BAG_SUFFIX = ".mcap"
ROSBAG2_METADATA = "metadata.yaml"
ROSBAG_OPTIONS: dict[str, Any] = {"topic": None}
"""The rosbag dataset's input options and their defaults (None: the bag's only PointCloud2 topic)."""


def _numbered_name(path: Path) -> tuple:
    """A sort key that orders names by their numbers as numbers: rosbag2 names a split recording's files
    ``NAME_0.mcap``, ``NAME_1.mcap``, ..., ``NAME_10.mcap``."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", path.name))


def bag_files(path: Path) -> list[Path]:
    """The bags of one input: an ``.mcap`` file, or a rosbag2 folder's ``.mcap`` files in name order (numbers
    within the names compared as numbers)."""
    if path.is_dir():
        found = sorted((p for p in path.iterdir() if p.suffix.lower() == BAG_SUFFIX and p.is_file()), key=_numbered_name)
        if not found:
            raise InputError(f"the folder holds no {BAG_SUFFIX} bag (rangekit reads ROS 2 bags stored with the mcap "
                             "storage plugin)", path)
        return found
    if not path.is_file():
        raise InputError("no such file or folder", path)
    if path.suffix.lower() != BAG_SUFFIX:
        raise InputError(f"not a ROS 2 bag: expected a {BAG_SUFFIX} file or a rosbag2 folder", path)
    return [path]


def resolve_topic(topic: str | None, bags: Sequence[Path]) -> str:
    """``topic``, or the first bag's only PointCloud2 topic; a ``ConfigError`` listing them when that is not one."""
    if topic:
        return topic
    with RosBag(bags[0]) as opened:
        found = [t.topic for t in opened.topics() if t.schema_name == POINTCLOUD2]
        if not found:
            raise ConfigError(f"{bags[0]}: the bag has no {POINTCLOUD2} topic (its topics: {opened.topics_text()})")
        if len(found) > 1:
            raise ConfigError(f"{bags[0]}: pass --topic: the bag's {POINTCLOUD2} topics are {', '.join(found)}")
    return found[0]


class BagFrames(PointFrames):
    """The PointCloud2 messages of ``topic`` in ``inputs`` (bags or rosbag2 folders) as point-cloud frames.

    Frame ids are ``BAGSTEM-NNNNNN`` (the message's index within its bag);
    bags are opened once and kept open (each worker builds its own).
    """

    def __init__(self, inputs: Sequence[str | Path], topic: str | None = None, drop_nonfinite: bool = False):
        if not inputs:
            raise ConfigError("no inputs given")
        self.bags = [bag for given in map(Path, inputs) for bag in bag_files(given)]
        stems: dict[str, Path] = {}
        for bag in self.bags:
            if bag.stem in stems:
                raise InputError(f"two bags are named {bag.stem!r} ({stems[bag.stem]} and {bag}); frame ids are "
                                 "BAGNAME-INDEX, so bag names must be unique", bag)
            stems[bag.stem] = bag
        self.topic = resolve_topic(topic, self.bags)
        self.root = Path(inputs[0])
        self.split = self.root.stem
        self.topics: list[PointCloudTopic] = []
        try:
            for bag in self.bags:
                self.topics.append(PointCloudTopic(bag, self.topic, drop_nonfinite))
        except BaseException:
            self.close()
            raise
        self._starts = [0]
        for opened in self.topics:
            self._starts.append(self._starts[-1] + len(opened))

    def close(self) -> None:
        for opened in self.topics:
            opened.close()

    def __len__(self) -> int:
        return self._starts[-1]

    def _locate(self, index: int) -> tuple[PointCloudTopic, int]:
        """The bag's topic frame ``index`` lies in, and the message's index within it."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        bag = bisect_right(self._starts, index) - 1
        return self.topics[bag], index - self._starts[bag]

    def frame_id(self, index: int) -> str:
        opened, message = self._locate(index)
        return f"{opened.path.stem}-{message:06d}"

    def source_path(self, index: int) -> str:
        return str(self._locate(index)[0].path)

    def source_name(self, index: int) -> str:
        """``BAG.mcap:/topic:N``: the bag's name, the topic and the message's index."""
        opened, message = self._locate(index)
        return f"{opened.path.name}:{self.topic}:{message}"

    def spans(self, index: int) -> list[InputSpan]:
        """The chunk record of the bag that holds the message."""
        opened, message = self._locate(index)
        return [opened.input_span(message)]

    def read(self, index: int) -> PointFrame:
        """The message decoded and checked as a point cloud; ``InputError`` naming the bag, topic and message."""
        opened, message = self._locate(index)
        decoded = opened[message]
        columns = {"x": decoded.xyz[:, 0], "y": decoded.xyz[:, 1], "z": decoded.xyz[:, 2]}
        if decoded.intensity is not None:
            columns["intensity"] = decoded.intensity
        if decoded.ring is not None:
            columns["ring"] = decoded.ring
        try:
            cloud = cloud_from_columns(columns, opened.path)
        except InputError as exc:
            raise InputError(exc.reason, opened.path, opened.record(message)) from None
        cloud.dropped += decoded.dropped
        return PointFrame(self.frame_id(index), cloud, None, f"{opened.path} [{opened.record(message)}]")

    def __repr__(self) -> str:
        return f"BagFrames({str(self.root)!r}, {self.topic}, {len(self)} frames)"


def rosbag_options(given: Mapping[str, Any] | None) -> dict[str, Any]:
    """The rosbag input options, complete; a ``ConfigError`` for an unknown option or a topic that is no name."""
    given = dict(given or {})
    unknown = sorted(set(given) - set(ROSBAG_OPTIONS))
    if unknown:
        raise ConfigError(f"the rosbag dataset takes no option {', '.join(unknown)} (it takes: "
                          f"{', '.join(ROSBAG_OPTIONS)})")
    options = {**ROSBAG_OPTIONS, **{k: v for k, v in given.items() if v is not None}}
    if options["topic"] is not None and not (isinstance(options["topic"], str) and options["topic"]):
        raise ConfigError(f"--topic must name a topic, got {options['topic']!r}")
    return options


def detect(path: Path) -> bool:
    """An ``.mcap`` file, or a rosbag2 folder (``metadata.yaml`` beside its ``.mcap`` files)."""
    if path.is_file():
        return path.suffix.lower() == BAG_SUFFIX
    return (path / ROSBAG2_METADATA).is_file() and any(p.suffix.lower() == BAG_SUFFIX for p in path.iterdir())


def check_options(config: "ConvertConfig") -> None:
    """Names the topic in the config (the bag's only PointCloud2 topic when none was given), so the stored
    config says which topic was converted."""
    config.input_options["topic"] = resolve_topic(config.input_options["topic"], bag_files(Path(config.inputs[0])))


class RosbagSource(PointCloudSource):
    """The conversion source of ROS 2 bags: :class:`BagFrames` under the point-cloud machinery."""

    @classmethod
    def open_frames(cls, config: "ConvertConfig") -> BagFrames:
        return BagFrames(config.inputs, rosbag_options(config.input_options)["topic"], config.drop_nonfinite)


def open_scans(inputs: Sequence[Path], options: Mapping[str, Any] | None, drop_nonfinite: bool) -> BagFrames:
    """The bags' messages as frames (``rangekit calibrate``, ``inspect --topic``, the library)."""
    return BagFrames(list(inputs), rosbag_options(options)["topic"], drop_nonfinite)


def view(path: Path, index: int, request: ViewRequest) -> ViewFrame:
    return view_point_frame(open_scans([path], request.input_options, False), index, request, ADAPTER)


ADAPTER = DatasetAdapter(
    name=NAME,
    description="a ROS 2 bag (.mcap, or a rosbag2 folder) with sensor_msgs/msg/PointCloud2 messages (--topic)",
    class_map=CLASS_MAP,
    difficulty=keep_difficulty,
    detect=detect,
    check_options=check_options,
    source=RosbagSource,
    reader=lambda path, split, drop_nonfinite: open_scans([path], None, drop_nonfinite),
    default_split=lambda inputs: Path(inputs[0]).stem,
    difficulty_names={-1: "unknown"},
    view=view,
    open_scans=open_scans,
    input_options=rosbag_options,
)
