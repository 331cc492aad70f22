"""Frame sources for ``rangekit convert``: a dataset split as numbered frames -> Samples.

A source is rebuilt from the (plain-data) conversion config in every worker,
so a task is a pure function of (config, sensor description, frame indices).
``sensor()`` runs once in the driver (KITTI: estimate or load the
``LaserIntrinsics``; Waymo: the segments' calibrations) and its result is
passed to every task and stored in the manifest, with the inputs it was
made from (``InputSpan``s, fingerprinted by the conversion).
``frame_inputs(index)`` names the bytes a frame is made from, so a resumed
conversion can tell which shards' inputs changed. ``threads`` is how many
threads one frame's decoding may use (0: as many as there are cores); it
never changes the output.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import ConfigError, EstimationError, InputError
from ..fingerprints import InputSpan
from ..quality import max_row_points, measured_shot_grid
from ..range_image import RangeImage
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

    def __init__(self, config: "ConvertConfig", sensor: dict[str, Any] | None = None, threads: int = 0):
        from ..io.kitti import KittiDataset

        if len(config.inputs) != 1:
            raise ConfigError(f"kitti conversion takes one dataset root, got {len(config.inputs)} inputs")
        self.config = config
        self.ds = KittiDataset(config.inputs[0], split=config.split, drop_nonfinite=config.drop_nonfinite)
        self.split = self.ds.split
        n = len(self.ds)
        self.count = n if config.limit <= 0 else min(config.limit, n)
        self._intrinsics: tuple[dict[str, Any], LaserIntrinsics] | None = None

    def __len__(self) -> int:
        return self.count

    def frame_id(self, index: int) -> str:
        return self.ds.frame_ids[index]

    def source_path(self, index: int) -> str:
        return str(self.ds.velodyne_path(index))

    def skipped(self) -> list[dict[str, str]]:
        return []

    def frame_inputs(self, index: int) -> list[InputSpan]:
        """The scan, and the calibration and label files (present or not) of frame ``index``."""
        frame_id = self.ds.frame_ids[index]
        spans = [InputSpan(str(self.ds.velodyne_path(index))), InputSpan(str(self.ds.root / "calib" / f"{frame_id}.txt"))]
        if self.ds.has_labels:
            spans.append(InputSpan(str(self.ds.root / "label_2" / f"{frame_id}.txt")))
        return spans

    def sensor(self) -> tuple[dict[str, Any], list[InputSpan]]:
        """``{"intrinsics": LaserIntrinsics dict}`` loaded from a file or estimated from the first frames,
        and the files it came from (the intrinsics file, or every scan tried for the estimate)."""
        choice = self.config.intrinsics
        if choice != "auto":
            return {"intrinsics": LaserIntrinsics.from_json(Path(choice)).to_dict(), "origin": str(choice)}, [InputSpan(choice)]
        from ..calibration.hough import estimate_intrinsics
        from ..io.kitti import read_velodyne

        clouds, tried = [], []
        for i in range(len(self)):
            if len(clouds) == self.config.intrinsics_frames:
                break
            tried.append(InputSpan(str(self.ds.velodyne_path(i))))
            try:
                clouds.append(read_velodyne(self.ds.velodyne_path(i), drop_nonfinite=self.config.drop_nonfinite))
            except InputError:
                if not self.config.skip_bad:
                    raise
        if not clouds:
            raise InputError("no readable frame to estimate the laser intrinsics from", self.ds.root)
        try:
            intrinsics = estimate_intrinsics(clouds, num_lasers=self.config.num_lasers)
        except EstimationError as exc:
            raise EstimationError(f"{self.ds.root}: the laser intrinsics cannot be estimated from the first "
                                  f"{len(clouds)} scans: {exc}; pass --intrinsics FILE with this sensor's "
                                  "calibration, or check that these are scans of a spinning lidar") from None
        return {"intrinsics": intrinsics.to_dict(), "origin": f"estimated from the first {len(clouds)} frames"}, tried

    def sensor_layout(self, tried: int) -> list[str]:
        """What decides which inputs ``sensor()`` reads: the intrinsics file, or the ids of the first ``tried``
        frames (a frame added among them changes the estimate)."""
        if self.config.intrinsics != "auto":
            return [self.config.intrinsics]
        return list(self.ds.frame_ids[:tried])

    def shots_per_revolution(self, sensor: dict[str, Any]) -> int | None:
        """The intrinsics' measured shots per revolution (None where the estimate found no shot grid)."""
        return measured_shot_grid(self.intrinsics(sensor))

    def intrinsics(self, sensor: dict[str, Any]) -> LaserIntrinsics:
        """``sensor``'s LaserIntrinsics, kept between frames (its row lookup table costs more than a frame)."""
        if self._intrinsics is None or self._intrinsics[0] != sensor["intrinsics"]:
            self._intrinsics = (sensor["intrinsics"], LaserIntrinsics.from_dict(sensor["intrinsics"]))
        return self._intrinsics[1]

    def sample(self, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
        """Frame ``index`` read, assembled into a range image and turned into a training sample."""
        from ..assembly import assemble
        from ..targets import build_sample

        frame = self.ds[index]
        intrinsics = self.intrinsics(sensor)
        image = assemble(frame.points, intrinsics, width=self.config.width, fov=self.config.fov, layers=self.config.layers)
        source = Path(frame.source).relative_to(self.ds.root.parent).as_posix()  # where the data sits never changes a shard
        meta = {"frame_id": frame.frame_id, "dataset": "kitti", "split": self.split, "source": source}
        sample = build_sample(image, frame.boxes, class_map(self.config), meta)
        return sample, {**frame_stats(image, frame.boxes.class_names), "max_row_points": max_row_points(image)}


def class_map(config: "ConvertConfig"):
    """The config's ``ClassMap`` (its ``{"ids", "unknown"}`` dict), else the dataset's default."""
    from ..targets import ClassMap, class_map_for

    return class_map_for(config.dataset) if config.class_map is None else ClassMap.from_dict(config.class_map)


def crop_columns(image: RangeImage, offset: int, width: int) -> RangeImage:
    """Columns ``offset .. offset + width - 1`` (wrapping) of a full-sweep image and its layers and fields."""
    cols = (offset + np.arange(width)) % image.width
    return RangeImage(
        tensor=np.ascontiguousarray(image.tensor[:, :, cols]),
        mask=np.ascontiguousarray(image.mask[:, cols]),
        point_index=np.ascontiguousarray(image.point_index[:, cols]),
        column_offset=offset,
        full_width=image.width,
        fields={k: np.ascontiguousarray(v[:, cols]) for k, v in image.fields.items()},
        layers=[crop_columns(layer, offset, width) for layer in image.layers],
    )


def _calibration_dict(calibration) -> dict[str, Any]:
    beams = calibration.beam_inclinations
    return {
        "extrinsic": np.asarray(calibration.extrinsic, dtype=float).tolist(),
        "beam_inclinations": None if beams is None else np.asarray(beams, dtype=float).tolist(),
        "beam_inclination_min": float(calibration.beam_inclination_min),
        "beam_inclination_max": float(calibration.beam_inclination_max),
    }


class WaymoSource:
    """Waymo segments (``config.inputs``, in the order given): the TOP lidar's range images.

    The main image is the TOP lidar's first return (vehicle frame, the
    sensor's native 2650 columns); the second return is the extra layer.
    Frames are numbered through the segments in order, records in file order.
    """

    dataset = "waymo"
    laser = "TOP"

    def __init__(self, config: "ConvertConfig", sensor: dict[str, Any] | None = None, threads: int = 0):
        self.config = config
        self.threads = threads
        self.split = config.split
        self._segments: dict[int, Any] = {}
        if sensor is None:  # the driver: scan every segment's record headers once
            counts = [len(self.segment(s).records) for s in range(len(config.inputs))]
        else:  # a task: the counts the driver stored, and only the segments it reads get opened
            counts = [entry["frames"] for entry in sensor["segments"]]
        self.frames = [(s, r) for s, n in enumerate(counts) for r in range(n)]
        if config.limit > 0:
            self.frames = self.frames[: config.limit]

    def segment(self, s: int):
        """The ``WaymoSegment`` of input ``s``, opened on first use."""
        if s not in self._segments:
            from ..io.waymo import WaymoSegment

            self._segments[s] = WaymoSegment(self.config.inputs[s], skip_bad=self.config.skip_bad, lasers=(self.laser,),
                                             workers=self.threads or None)
        return self._segments[s]

    def __len__(self) -> int:
        return len(self.frames)

    def frame_id(self, index: int) -> str:
        s, r = self.frames[index]
        return f"{Path(self.config.inputs[s]).name}:{r}"

    def source_path(self, index: int) -> str:
        return self.config.inputs[self.frames[index][0]]

    def skipped(self) -> list[dict[str, str]]:
        """Unreadable tails of segments whose record framing breaks (``skip_bad`` only)."""
        out = []
        for s, path in enumerate(self.config.inputs):
            error = self.segment(s).records.framing_error
            if error is not None:
                out.append({"frame_id": f"{Path(path).name}:{error.record}..", "source": path,
                            "reason": error.reason + " (the rest of the segment is unreadable)"})
        return out

    def record_span(self, s: int, r: int) -> InputSpan:
        """The bytes of record ``r`` of segment ``s`` (its payload, inside the TFRecord framing)."""
        offset, length = self.segment(s).records.offsets()[r]
        return InputSpan(self.config.inputs[s], offset, length)

    def frame_inputs(self, index: int) -> list[InputSpan]:
        """The frame's own record in its segment."""
        return [self.record_span(*self.frames[index])]

    def sensor_layout(self, tried: int) -> list[int]:
        """The record count of each segment (the sensor description lists them; a segment that grew changes it)."""
        return [len(self.segment(s).records) for s in range(len(self.config.inputs))]

    def shots_per_revolution(self, sensor: dict[str, Any]) -> int | None:
        """None: Waymo range images come as the lidar's own grid, one row per beam."""
        return None

    def sensor(self) -> tuple[dict[str, Any], list[InputSpan]]:
        """``{"segments": [{path, context_name, calibrations: {laser: ...}}]}`` from each segment's first record's
        context (checked: ``InputError`` fails the segment, see ``WaymoSegment.context``), and the records read
        for it."""
        out, spans = [], []
        for s, path in enumerate(self.config.inputs):
            seg = self.segment(s)
            entry: dict[str, Any] = {"path": path, "frames": len(seg.records)}
            if len(seg.records):
                used, context_name, calibrations = seg.context()
                entry["context_name"] = context_name
                entry["calibrations"] = {name: _calibration_dict(c) for name, c in sorted(calibrations.items())}
                spans += [self.record_span(s, r) for r in range(used + 1)]
            out.append(entry)
        return {"laser": self.laser, "segments": out}, spans

    def sample(self, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
        """Frame ``index``: TOP returns 1 (image) and 2 (layer), cropped to the fov, with targets."""
        from ..assembly import fov_columns
        from ..targets import build_sample

        s, r = self.frames[index]
        frame = self.segment(s).decode(r)
        first = frame.range_images[(self.laser, 1)]
        second = frame.range_images.get((self.laser, 2))
        if self.config.width not in ("native", first.width):
            raise ConfigError(f"Waymo range images come at the lidar's native {first.width} columns; "
                              f"use --width native (got {self.config.width})")
        image = RangeImage(first.tensor, first.mask, first.point_index, fields=dict(first.fields),
                           layers=[] if second is None or not second.mask.any() else [second])
        offset, width = fov_columns(self.config.fov, first.width)
        cropped = crop_columns(image, offset, width) if width < first.width else image
        layer0 = int(cropped.mask.sum())
        extra = int(sum(int(layer.mask.sum()) for layer in cropped.layers))
        total = int(first.mask.sum()) + (0 if second is None else int(second.mask.sum()))
        cropped.stats = {"input": total, "layer0": layer0, "extra_layers": extra, "outside_crop": total - layer0 - extra,
                         "layers": 1 + len(cropped.layers)}
        meta = {"frame_id": frame.frame_id, "dataset": "waymo", "split": self.split,
                "source": Path(self.source_path(index)).name,
                "record": r, "context_name": frame.context_name, "timestamp_micros": int(frame.timestamp_micros),
                "pose": np.asarray(frame.pose, dtype=float).tolist()}
        sample = build_sample(cropped, frame.boxes, class_map(self.config), meta)
        return sample, frame_stats(cropped, frame.boxes.class_names)


SOURCES = {"kitti": KittiSource, "waymo": WaymoSource}


def open_source(config: "ConvertConfig", sensor: dict[str, Any] | None = None, threads: int = 0):
    """The frame source the config names; in a task, ``sensor`` (from the driver) spares rescanning inputs."""
    try:
        kind = SOURCES[config.dataset]
    except KeyError:
        raise ConfigError(f"unknown dataset {config.dataset!r} (known: {', '.join(sorted(SOURCES))})") from None
    return kind(config, sensor, threads)


def read_sample(source, index: int, sensor: dict[str, Any]) -> tuple[Sample, dict[str, int]]:
    """``source.sample`` with any failure turned into an ``InputError`` naming the file and frame."""
    try:
        return source.sample(index, sensor)
    except InputError as exc:
        raise InputError(exc.reason, exc.path or source.source_path(index), exc.record or source.frame_id(index)) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", source.source_path(index), source.frame_id(index)) from None
