"""WaymoV2Split: every context of a WOD v2 split folder as one sequence of frames."""
from __future__ import annotations

import bisect
from collections.abc import Iterator
from pathlib import Path

from ..waymo.segment import WaymoFrame
from .layout import split_contexts
from .segment import WaymoV2Segment


class WaymoV2Split:
    """Every context of a v2 split folder as one sequence of ``WaymoFrame``: contexts sorted by name, frames in
    timestamp order. ``options`` as in ``WaymoV2Segment``; each context is opened on first use."""

    def __init__(self, folder: str | Path, **options):
        self.root = Path(folder)
        self.contexts = split_contexts(self.root)
        self.options = options
        self._segments: dict[int, WaymoV2Segment] = {}
        self._starts: list[int] | None = None

    def segment(self, c: int) -> WaymoV2Segment:
        """The segment of context ``c`` (index into ``contexts``)."""
        if c not in self._segments:
            self._segments[c] = WaymoV2Segment(self.root, self.contexts[c], **self.options)
        return self._segments[c]

    def _offsets(self) -> list[int]:
        """Index of each context's first frame, plus the total (opens every context once)."""
        if self._starts is None:
            starts = [0]
            for c in range(len(self.contexts)):
                starts.append(starts[-1] + len(self.segment(c)))
            self._starts = starts
        return self._starts

    def locate(self, index: int) -> tuple[WaymoV2Segment, int]:
        """(segment, frame index within it) of split frame ``index``."""
        starts = self._offsets()
        if not -starts[-1] <= index < starts[-1]:
            raise IndexError(f"frame {index} out of range ({starts[-1]} frames in {len(self.contexts)} contexts)")
        index %= starts[-1]
        c = bisect.bisect_right(starts, index) - 1
        return self.segment(c), index - starts[c]

    def __len__(self) -> int:
        return self._offsets()[-1]

    def __getitem__(self, index: int) -> WaymoFrame:
        segment, local = self.locate(index)
        return segment[local]

    def __iter__(self) -> Iterator[WaymoFrame]:
        for c in range(len(self.contexts)):
            yield from self.segment(c)
