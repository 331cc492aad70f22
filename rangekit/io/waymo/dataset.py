"""WaymoDataset: the frames of one or more WOD segments as one indexable sequence."""
from __future__ import annotations

import bisect
from collections.abc import Iterator, Sequence
from pathlib import Path

from ...errors import ConfigError, InputError
from .frame import LASER_NAMES
from .segment import RETURNS, WaymoFrame, WaymoSegment


def segment_paths(source: str | Path | Sequence[str | Path]) -> list[Path]:
    """The segment files of a folder (every ``*.tfrecord*`` in it, sorted by name) or of a list of paths."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        if path.is_dir():
            paths = sorted(p for p in path.iterdir() if p.is_file() and ".tfrecord" in p.name)
            if not paths:
                raise InputError("folder holds no .tfrecord segments", path)
            return paths
        if not path.exists():
            raise InputError("no such file or folder; pass a WOD .tfrecord segment, a folder of them, or a list", path)
        return [path]
    paths = [Path(p) for p in source]
    if not paths:
        raise InputError("no segments given (empty list)")
    return paths


class WaymoDataset:
    """Frames of WOD perception segments: ``len(ds)``, ``ds[i]`` -> ``WaymoFrame``, ``ds.sample(i)``.

    ``source`` is a segment, a folder of segments or a list of them; frames
    are numbered through the segments in order, records in file order.
    ``ds[i]`` has every laser's range images (``range_images[(laser, r)]``),
    ``points`` (all lasers and returns, vehicle frame) and ``boxes``.
    ``ds.sample(i)`` packs one laser's return-1 image (return 2 as the extra
    layer) with its box targets through ``rangekit.targets.build_sample``,
    the same target code as KITTI: Waymo classes Vehicle, Pedestrian,
    Cyclist, Sign, difficulty LEVEL_1 / LEVEL_2. ``skip_bad`` as in
    ``WaymoSegment``; ``skipped()`` lists what was skipped, per segment.
    """

    def __init__(
        self,
        source: str | Path | Sequence[str | Path],
        skip_bad: bool = False,
        lasers: Sequence[str] = tuple(LASER_NAMES.values()),
        returns: Sequence[int] = RETURNS,
        workers: int | None = None,
        target_laser: str = "TOP",
        class_map=None,
    ):
        self.paths = segment_paths(source)
        self.segments = [WaymoSegment(p, skip_bad=skip_bad, lasers=lasers, returns=returns, workers=workers) for p in self.paths]
        if target_laser not in self.segments[0].lasers or 1 not in self.segments[0].returns:
            raise ConfigError(f"target_laser {target_laser!r} must be among the decoded lasers with return 1")
        self.target_laser = target_laser
        self.class_map = class_map
        self._starts: list[int] | None = None

    def _offsets(self) -> list[int]:
        """Index of each segment's first frame, plus the total (reads record headers once)."""
        if self._starts is None:
            starts = [0]
            for segment in self.segments:
                starts.append(starts[-1] + len(segment))
            self._starts = starts
        return self._starts

    def __len__(self) -> int:
        return self._offsets()[-1]

    def locate(self, index: int) -> tuple[WaymoSegment, int]:
        """(segment, frame index within it) of dataset frame ``index``."""
        starts = self._offsets()
        total = starts[-1]
        if not -total <= index < total:
            raise IndexError(f"frame {index} out of range ({total} frames in {len(self.segments)} segments)")
        index %= total
        s = bisect.bisect_right(starts, index) - 1
        return self.segments[s], index - starts[s]

    def __getitem__(self, index: int) -> WaymoFrame:
        segment, local = self.locate(index)
        return segment[local]

    def __iter__(self) -> Iterator[WaymoFrame]:
        for segment in self.segments:
            yield from segment

    def sample(self, index: int):
        """Frame ``index`` as a ``rangekit.Sample`` with box targets (see ``WaymoFrame.sample``)."""
        return self[index].sample(self.target_laser, self.class_map)

    def skipped(self) -> list[tuple[str, int, str]]:
        """(segment path, record, reason) of every record skipped so far (``skip_bad``)."""
        return [(str(seg.path), record, reason) for seg in self.segments for record, reason in seg.skipped]

    def close(self) -> None:
        for segment in self.segments:
            segment.close()

    def __repr__(self) -> str:
        return f"WaymoDataset({len(self.segments)} segments)"
