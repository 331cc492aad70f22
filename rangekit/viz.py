"""Rerun logging of frames, range images, samples, the estimator's fit and RCD receptive fields.

Everything is logged static (one frame per recording) under fixed entity
paths, so a recording can be checked by path:

``world/points``            Points3D, coloured by laser row (or by range)
``world/boxes``             Boxes3D with class labels; ``world/boxes/heading`` arrows
``range/range``             DepthImage of the range channel (metres, colour-mapped)
``range/<channel>``         Image of intensity, elongation (and ``residual`` for KITTI)
``range/mask``              SegmentationImage: 1 where a pixel holds a return
``range/rcd/taps``          Points2D: the RCD sampling grid of each chosen pixel
``range/rcd/centres``       Points2D: the chosen pixels, labelled with range and dilation
``world/rcd``               Points3D: the same taps in 3D, on the sphere of the centre's range
``layers/<k>/range``        DepthImage of extra collision layer k (and ``layers/<k>/mask``)
``labels/class``            SegmentationImage of the per-pixel class target
``labels/instance``         SegmentationImage of the per-pixel instance target
``targets/<name>[/<part>]`` Image of every further ``target/*`` tensor (on demand)
``estimator/points``        Points3D coloured by |inclination residual|
``estimator/inclination``   BarChart, degrees per laser row (highest beam first)
``estimator/residual_rms``  BarChart, mrad per laser row
``estimator/accumulator``   Image of the Hough votes, log(1 + votes), rows = heights, columns = slopes;
                            ``estimator/accumulator/lasers`` Points2D at each laser's (slope, height)
``summary``                 TextDocument (markdown): source, counts, sensor

Image coordinates are pixel (u, v) = (column, row); 3D coordinates are the
source's sensor (KITTI) or vehicle (Waymo) frame in metres.
"""
from __future__ import annotations

import os
import sys
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from . import rcd
from .boxes import BOX_FIELDS
from .conventions import CHANNEL_INDEX
from .errors import ConfigError, InputError
from .range_image import RangeImage
from .sample import Sample
from .sensor import LaserIntrinsics

APPLICATION_ID = "rangekit"
PAINTED_CHANNELS = ("intensity", "elongation")


@dataclass
class RcdOverlay:
    """Which RCD receptive fields to draw: ``pixels`` (P, 2) (row, column), or None for ``count``
    pixels spread across the image (:func:`rangekit.rcd.default_pixels`).

    ``nominal_width`` is lambda in metres; ``kernel_size`` the grid's taps per side.
    """

    pixels: np.ndarray | None = None
    nominal_width: float = 1.0
    kernel_size: int = 8
    count: int = 5


@dataclass
class ViewContent:
    """What one view shows; built by the caller from whatever the source provides.

    ``points`` (N, >=3) metres; ``rows`` (N,) laser row per point (colours), or
    None to colour by range; ``boxes`` (M, 7) x, y, z, l, w, h, heading with
    ``box_names`` (M,) class names and ``box_class_ids`` (M,) training ids
    (-1 ignore) or None; ``tensor``/``mask`` the (8, H, W) channels
    and (H, W) validity; ``layers`` a list of (tensor, mask) collision layers;
    ``class_image``/``instance_image`` per-pixel targets; ``targets`` further
    per-pixel target arrays by name; ``class_names`` training id -> name;
    ``intrinsics`` the estimator's result (KITTI raw data only) and
    ``accumulator`` its ``rangekit.hough.HoughAccumulator`` when it was estimated here;
    ``full_width`` columns of the full sweep (for the horizontal resolution);
    ``title`` names the source and ``notes`` further lines of the summary.
    """

    points: np.ndarray
    rows: np.ndarray | None = None
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    box_names: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=str))
    box_class_ids: np.ndarray | None = None
    tensor: np.ndarray | None = None
    mask: np.ndarray | None = None
    point_index: np.ndarray | None = None
    layers: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    class_image: np.ndarray | None = None
    instance_image: np.ndarray | None = None
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    class_names: dict[int, str] = field(default_factory=dict)
    intrinsics: LaserIntrinsics | None = None
    accumulator: object | None = None
    full_width: int | None = None
    title: str = ""
    notes: dict[str, str] = field(default_factory=dict)


# ----------------------------------------------------------------------------- recordings


def new_recording(name: str) -> rr.RecordingStream:
    """A recording whose id is derived from ``name`` (same source and frame, same id)."""
    rid = uuid.uuid5(uuid.NAMESPACE_URL, f"rangekit:{name}")
    return rr.RecordingStream(APPLICATION_ID, recording_id=rid)


def connect_url(address: str) -> str:
    """A Rerun gRPC URL from ``HOST:PORT`` or a full ``rerun+http://.../proxy`` URL."""
    if "://" in address:
        return address
    if ":" not in address:
        raise ConfigError(f"--connect expects HOST:PORT (e.g. 127.0.0.1:9876) or a rerun+http:// URL, got {address!r}")
    return f"rerun+http://{address}/proxy"


def save_recording(content: ViewContent, path: str | Path, overlay: RcdOverlay | None = None) -> Path:
    """Log ``content`` into an .rrd file at ``path``, atomically (written beside, then renamed)."""
    path = Path(path)
    if path.suffix != ".rrd":
        raise ConfigError(f"a Rerun recording file must end in .rrd, got {path.name!r}")
    if not path.parent.is_dir():
        raise InputError("the folder for the recording does not exist", path.parent)
    if path.is_dir():
        raise ConfigError(f"{path} is a folder; pass a file name ending in .rrd")
    overlay = resolve_overlay(content, overlay)
    partial = path.with_name(path.name + ".partial")
    rec = new_recording(content.title or str(path))
    try:
        rec.save(partial)
        log_content(rec, content, overlay)
        rec.flush()
        rec.disconnect()
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return path


def require_display() -> None:
    """Raise a ``ConfigError`` saying what to do when a local viewer cannot open a window (Linux without X / Wayland)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError(
            "no display to open the Rerun viewer on (DISPLAY and WAYLAND_DISPLAY are unset); pass --save FILE.rrd "
            "to write a recording and open it where there is a display with `rerun FILE.rrd`, or --connect HOST:PORT"
        )


def show_recording(
    content: ViewContent, overlay: RcdOverlay | None = None, connect: str | None = None, timeout_s: float = 20.0
) -> None:
    """Send ``content`` to a running viewer at ``connect`` (HOST:PORT or URL), or spawn a local Rerun viewer."""
    if not connect:
        require_display()
    overlay = resolve_overlay(content, overlay)
    rec = new_recording(content.title or "view")
    where = f"the Rerun viewer at {connect_url(connect)}" if connect else "a local Rerun viewer"
    try:
        if connect:
            rec.connect_grpc(connect_url(connect))
        else:
            rec.spawn()
        log_content(rec, content, overlay)
        rec.flush(timeout_sec=timeout_s)
    except RuntimeError as exc:  # rerun's errors for a missing viewer binary, display or server
        raise ConfigError(
            f"could not send to {where} ({str(exc).splitlines()[0]}); start one with `rerun`, or pass "
            "--save FILE.rrd to write a recording and open it later with `rerun FILE.rrd`"
        ) from None


# ----------------------------------------------------------------------------- colours


def turbo(values: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """(N, 3) uint8 RGB turbo colours of ``values`` scaled from ``low`` to ``high``."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(values) == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    low = float(np.min(values)) if low is None else low
    high = float(np.max(values)) if high is None else high
    scaled = np.clip((values - low) / max(high - low, 1e-12), 0.0, 1.0)
    bgr = cv2.applyColorMap(np.round(scaled * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)
    return bgr.reshape(-1, 3)[:, ::-1].copy()


def heading_quaternions(headings: np.ndarray) -> np.ndarray:
    """(M, 4) quaternions (x, y, z, w) of yaw ``headings`` (radians) about +z."""
    half = np.asarray(headings, dtype=np.float64) / 2.0
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=1)


# ----------------------------------------------------------------------------- loggers


def log_points(rec: rr.RecordingStream, points: np.ndarray, rows: np.ndarray | None = None, path: str = "world/points") -> None:
    """Log (N, >=3) points, coloured by laser row when ``rows`` is given, else by range."""
    xyz = np.asarray(points)[:, :3].astype(np.float32)
    if rows is not None:
        colours = turbo(rows, 0, max(int(np.max(rows)) if len(rows) else 1, 1))
    else:
        colours = turbo(np.linalg.norm(xyz, axis=1), 0.0, 80.0)
    rec.log(path, rr.Points3D(xyz, colors=colours, radii=0.03), static=True)


def log_boxes(
    rec: rr.RecordingStream,
    params: np.ndarray,
    names: np.ndarray,
    class_ids: np.ndarray | None = None,
    path: str = "world/boxes",
) -> None:
    """Log (M, 7) boxes with class labels, and an arrow along each box's heading."""
    params = np.asarray(params, dtype=np.float64).reshape(-1, 7)
    labels = [str(n) for n in names]
    extra = {} if class_ids is None else {"class_ids": np.asarray(class_ids, dtype=np.uint16)}
    rec.log(
        path,
        rr.Boxes3D(
            centers=params[:, 0:3],
            half_sizes=params[:, 3:6] / 2.0,
            quaternions=heading_quaternions(params[:, 6]),
            labels=labels,
            **extra,
        ),
        static=True,
    )
    direction = np.stack([np.cos(params[:, 6]), np.sin(params[:, 6]), np.zeros(len(params))], axis=1)
    rec.log(
        f"{path}/heading",
        rr.Arrows3D(origins=params[:, 0:3], vectors=direction * params[:, 3:4] / 2.0, **extra),
        static=True,
    )


def log_channels(rec: rr.RecordingStream, tensor: np.ndarray, mask: np.ndarray, path: str = "range") -> None:
    """Log a (8, H, W) channel tensor: range as a colour-mapped depth image, intensity, elongation, mask."""
    rng = np.where(mask, tensor[CHANNEL_INDEX["range"]], 0.0).astype(np.float32)
    rec.log(f"{path}/range", rr.DepthImage(rng, meter=1.0, colormap="turbo"), static=True)
    for name in PAINTED_CHANNELS:
        rec.log(f"{path}/{name}", rr.Image(tensor[CHANNEL_INDEX[name]].astype(np.float32)), static=True)
    rec.log(f"{path}/mask", rr.SegmentationImage(mask.astype(np.uint8)), static=True)


def log_layers(rec: rr.RecordingStream, layers: list[tuple[np.ndarray, np.ndarray]], path: str = "layers") -> None:
    """Log each extra collision layer's range and mask under ``layers/<k>/``."""
    for k, (tensor, mask) in enumerate(layers):
        rng = np.where(mask, tensor[CHANNEL_INDEX["range"]], 0.0).astype(np.float32)
        rec.log(f"{path}/{k}/range", rr.DepthImage(rng, meter=1.0, colormap="turbo"), static=True)
        rec.log(f"{path}/{k}/mask", rr.SegmentationImage(mask.astype(np.uint8)), static=True)


IGNORE_DISPLAY_ID = 255
"""Display id of the ignore class (-1 in the targets): segmentation images need ids >= 0."""


def class_display(class_ids: np.ndarray) -> np.ndarray:
    """Training class ids as a uint16 image / array for Rerun: -1 (ignore) becomes 255."""
    ids = np.asarray(class_ids).astype(np.int64)
    return np.where(ids < 0, IGNORE_DISPLAY_ID, ids).astype(np.uint16)


def display_names(id_to_name: dict[int, str]) -> dict[int, str]:
    """Annotation names by display id: background 0, the training classes, ignore 255."""
    return {0: "background", **{int(i): n for i, n in id_to_name.items() if i > 0}, IGNORE_DISPLAY_ID: "ignore"}


def instance_display(instance: np.ndarray) -> np.ndarray:
    """Instance ids as a non-negative uint16 image: id + 1, 0 where a pixel has no instance (< 0)."""
    inst = np.asarray(instance).astype(np.int64)
    return np.where(inst < 0, 0, inst + 1).astype(np.uint16)


def log_labels(rec: rr.RecordingStream, class_image: np.ndarray | None, instance_image: np.ndarray | None) -> None:
    """Log the per-pixel class and instance targets as segmentation images."""
    if class_image is not None:
        rec.log("labels/class", rr.SegmentationImage(class_display(class_image)), static=True)
    if instance_image is not None:
        rec.log("labels/instance", rr.SegmentationImage(instance_display(instance_image)), static=True)


def log_targets(rec: rr.RecordingStream, targets: dict[str, np.ndarray], shape: tuple[int, int]) -> list[str]:
    """Log every per-pixel target (H, W) or (K, H, W) as images; returns the entity paths.

    A 7-plane target (a box per pixel) gets one image per box field
    (``targets/box/x`` ... ``targets/box/heading``), others ``targets/<name>/<k>``.
    """
    paths = []
    for name, array in sorted(targets.items()):
        array = np.asarray(array)
        if array.shape[-2:] != tuple(shape):
            continue
        planes = [array] if array.ndim == 2 else list(array.reshape(-1, *shape))
        parts = BOX_FIELDS if len(planes) == len(BOX_FIELDS) and array.ndim == 3 else range(len(planes))
        for part, plane in zip(parts, planes):
            entity = f"targets/{name}" if array.ndim == 2 else f"targets/{name}/{part}"
            rec.log(entity, rr.Image(plane.astype(np.float32)), static=True)
            paths.append(entity)
    return paths


def inclination_residuals(points: np.ndarray, intrinsics: LaserIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Laser row of each point and its residual (radians): elevation from that laser minus its inclination."""
    xyz = np.asarray(points)[:, :3].astype(np.float64)
    rows, _ = intrinsics.assign(xyz)
    d = np.hypot(xyz[:, 0], xyz[:, 1])
    residual = np.arctan2(xyz[:, 2] - intrinsics.height[rows], d) - intrinsics.inclination[rows]
    return rows, residual


def log_estimate(
    rec: rr.RecordingStream,
    points: np.ndarray,
    intrinsics: LaserIntrinsics,
    point_index: np.ndarray | None = None,
) -> None:
    """Log the estimator's fit: per-laser inclination and RMS residual, points by residual, residual image."""
    rows, residual = inclination_residuals(points, intrinsics)
    mrad = np.abs(residual) * 1e3
    rec.log(
        "estimator/points",
        rr.Points3D(np.asarray(points)[:, :3].astype(np.float32), colors=turbo(mrad, 0.0, 5.0), radii=0.03),
        static=True,
    )
    rec.log("estimator/inclination", rr.BarChart(np.degrees(intrinsics.inclination)), static=True)
    counts = np.bincount(rows, minlength=intrinsics.num_lasers)
    sq = np.bincount(rows, weights=residual**2, minlength=intrinsics.num_lasers)
    rms = np.sqrt(sq / np.maximum(counts, 1)) * 1e3
    rec.log("estimator/residual_rms", rr.BarChart(rms), static=True)
    if point_index is not None:
        image = np.zeros(point_index.shape, dtype=np.float32)
        filled = point_index >= 0
        image[filled] = mrad[point_index[filled]]
        rec.log("range/residual", rr.Image(image), static=True)


def choose_rcd_pixels(tensor: np.ndarray, mask: np.ndarray, overlay: RcdOverlay) -> np.ndarray:
    """(P, 2) (row, column) of the overlay's pixels (or the default spread), checked to hold returns."""
    height, width = mask.shape
    if overlay.pixels is None:
        return rcd.default_pixels(tensor[CHANNEL_INDEX["range"]], mask, overlay.count)
    pixels = np.asarray(overlay.pixels, dtype=np.int64).reshape(-1, 2)
    outside = (pixels[:, 0] < 0) | (pixels[:, 0] >= height) | (pixels[:, 1] < 0) | (pixels[:, 1] >= width)
    if outside.any():
        r, c = pixels[np.argmax(outside)]
        raise ConfigError(f"RCD pixel ({r},{c}) is outside the {height} x {width} range image")
    empty = ~mask[pixels[:, 0], pixels[:, 1]]
    if empty.any():
        r, c = pixels[np.argmax(empty)]
        raise ConfigError(f"RCD pixel ({r},{c}) holds no return; pick a pixel with a return (see range/mask)")
    return pixels


def resolve_overlay(content: ViewContent, overlay: RcdOverlay | None) -> RcdOverlay | None:
    """The overlay with its pixels chosen and checked (before any recording is opened)."""
    if overlay is None or content.tensor is None or content.mask is None:
        return overlay
    return replace(overlay, pixels=choose_rcd_pixels(content.tensor, content.mask, overlay))


def log_accumulator(rec: rr.RecordingStream, accumulator, intrinsics: LaserIntrinsics) -> None:
    """Log the Hough accumulator (votes over laser height x slope) and where each estimated laser sits in it."""
    rec.log("estimator/accumulator", rr.Image(np.log1p(accumulator.votes).astype(np.float32)), static=True)
    hi, ti = accumulator.cell(intrinsics.height, np.tan(intrinsics.inclination))
    labels = [f"row {l}: {np.degrees(a):+.2f} deg, {h:.3f} m" for l, (a, h) in enumerate(zip(intrinsics.inclination, intrinsics.height))]
    rec.log(
        "estimator/accumulator/lasers",
        rr.Points2D(np.stack([ti + 0.5, hi + 0.5], axis=1), labels=labels, show_labels=False, radii=1.0, colors=(255, 255, 255)),
        static=True,
    )


def log_rcd(
    rec: rr.RecordingStream,
    tensor: np.ndarray,
    mask: np.ndarray,
    overlay: RcdOverlay,
    full_width: int | None = None,
    intrinsics: LaserIntrinsics | None = None,
) -> np.ndarray:
    """Draw the RCD sampling grid of each chosen pixel over the range image and in 3D; returns the taps (P, k*k, 2).

    In 3D (``world/rcd``) each grid is drawn where its rays meet the sphere of
    the centre pixel's range: a patch of about (k - 1) lambda metres at any range.
    """
    width = mask.shape[1]
    pixels = choose_rcd_pixels(tensor, mask, overlay)
    if len(pixels) == 0:
        return np.zeros((0, overlay.kernel_size**2, 2))
    if intrinsics is not None:
        vertical = rcd.vertical_resolution(intrinsics.inclination)
    else:
        vertical = rcd.vertical_resolution_from_image(tensor[CHANNEL_INDEX["inclination"]], mask)
    resolution = rcd.AngularResolution(rcd.horizontal_resolution(full_width or width), vertical)
    ranges = tensor[CHANNEL_INDEX["range"]][pixels[:, 0], pixels[:, 1]].astype(np.float64)
    taps = rcd.receptive_field(pixels, ranges, resolution, overlay.nominal_width, overlay.kernel_size)
    du, dv = rcd.dilation_pixels(ranges, resolution, overlay.nominal_width)
    ids = np.repeat(np.arange(len(pixels), dtype=np.uint16), taps.shape[1])
    rec.log("range/rcd/taps", rr.Points2D(taps.reshape(-1, 2), class_ids=ids, radii=0.6), static=True)
    labels = [
        f"r={r:.1f} m, sigma={np.degrees(s):.2f} deg, dilation {a:.1f} x {b:.1f} px"
        for r, s, a, b in zip(ranges, rcd.dilation_angle(ranges, overlay.nominal_width), du, dv)
    ]
    centres = pixels[:, ::-1] + 0.5
    rec.log(
        "range/rcd/centres",
        rr.Points2D(centres, class_ids=np.arange(len(pixels), dtype=np.uint16), labels=labels, radii=1.5),
        static=True,
    )
    at = (slice(None), pixels[:, 0], pixels[:, 1])
    xyz = np.moveaxis(tensor[CHANNEL_INDEX["x"] : CHANNEL_INDEX["z"] + 1][at], 0, -1).astype(np.float64)
    azimuth = tensor[CHANNEL_INDEX["azimuth"]][pixels[:, 0], pixels[:, 1]].astype(np.float64)
    inclination = tensor[CHANNEL_INDEX["inclination"]][pixels[:, 0], pixels[:, 1]].astype(np.float64)
    patch = rcd.footprint(xyz, centres, azimuth, inclination, ranges, taps, resolution)
    rec.log("world/rcd", rr.Points3D(patch.reshape(-1, 3), class_ids=ids, radii=0.05), static=True)
    return taps


def log_annotations(rec: rr.RecordingStream, class_names: dict[int, str]) -> None:
    """One annotation context at the root: class id -> name and colour, used by boxes and class images."""
    ids = sorted(class_names)
    colours = turbo(np.arange(len(ids)), 0, max(len(ids) - 1, 1))
    infos = [rr.AnnotationInfo(id=int(i), label=class_names[i], color=tuple(int(v) for v in c)) for i, c in zip(ids, colours)]
    rec.log("/", rr.AnnotationContext(infos), static=True)


# ----------------------------------------------------------------------------- layout


def blueprint(content: ViewContent, target_paths: list[str], rcd_drawn: bool) -> rrb.Blueprint:
    """A 3D view beside the range-image panels (tabs: channels, labels, layers, targets, estimator)."""
    overlay = ["+ $origin/rcd/**"] if rcd_drawn else []
    channels = []
    if content.tensor is not None:
        channels.append(rrb.Spatial2DView(origin="range", contents=["+ $origin/range", *overlay], name="range"))
        for name in (*PAINTED_CHANNELS, "mask"):
            channels.append(rrb.Spatial2DView(origin="range", contents=[f"+ $origin/{name}", *overlay], name=name))
        if content.intrinsics is not None and content.point_index is not None:
            channels.append(rrb.Spatial2DView(origin="range", contents=["+ $origin/residual", *overlay], name="residual"))
    labels = []
    if content.class_image is not None:
        labels.append(rrb.Spatial2DView(origin="labels/class", name="class"))
    if content.instance_image is not None:
        labels.append(rrb.Spatial2DView(origin="labels/instance", name="instance"))
    for k in range(len(content.layers)):
        labels.append(rrb.Spatial2DView(origin=f"layers/{k}", contents=["+ $origin/range"], name=f"layer {k}"))
    panels = [rrb.Tabs(*channels, name="channels")] if channels else []
    if labels:
        panels.append(rrb.Tabs(*labels, name="labels and layers"))
    if target_paths:
        panels.append(rrb.Tabs(*[rrb.Spatial2DView(origin=p, name=p.removeprefix("targets/")) for p in target_paths], name="targets"))
    views3d = [rrb.Spatial3DView(origin="world", name="3D points and boxes")]
    if content.intrinsics is not None:
        views3d.append(rrb.Spatial3DView(origin="estimator", contents=["+ $origin/points"], name="estimator residuals"))
        estimator = [
            rrb.BarChartView(origin="estimator/inclination", name="inclination per laser [deg]"),
            rrb.BarChartView(origin="estimator/residual_rms", name="RMS residual per laser [mrad]"),
        ]
        if content.accumulator is not None:
            estimator.append(rrb.Spatial2DView(origin="estimator/accumulator", name="Hough accumulator (height x slope)"))
        panels.append(rrb.Horizontal(*estimator))
    left = rrb.Tabs(*views3d, rrb.TextDocumentView(origin="summary", name="summary"))
    if not panels:
        return rrb.Blueprint(left, collapse_panels=True)
    return rrb.Blueprint(rrb.Horizontal(left, rrb.Vertical(*panels), column_shares=[2, 3]), collapse_panels=True)


def summary_markdown(content: ViewContent) -> str:
    """A short markdown description of what the recording shows."""
    lines = [f"# {content.title or 'frame'}", ""]
    lines.append(f"- points: {len(content.points)}")
    names, counts = np.unique(np.asarray(content.box_names, dtype=str), return_counts=True)
    lines.append(f"- boxes: {len(content.boxes)}" + (" (" + ", ".join(f"{n} {c}" for n, c in zip(names, counts)) + ")" if len(names) else ""))
    if content.mask is not None:
        h, w = content.mask.shape
        lines.append(f"- range image: {h} x {w}, {int(content.mask.sum())} pixels with a return, {len(content.layers)} extra layers")
    if content.intrinsics is not None:
        lines.append(f"- sensor: {content.intrinsics!r}")
    lines += [f"- {key}: {value}" for key, value in content.notes.items()]
    return "\n".join(lines) + "\n"


def log_content(rec: rr.RecordingStream, content: ViewContent, overlay: RcdOverlay | None = None) -> None:
    """Log everything ``content`` holds, then send the layout."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("summary", rr.TextDocument(summary_markdown(content), media_type="text/markdown"), static=True)
    if content.class_names:
        log_annotations(rec, display_names(content.class_names))
    log_points(rec, content.points, content.rows)
    ids = None if content.box_class_ids is None else class_display(content.box_class_ids)
    log_boxes(rec, content.boxes, content.box_names, ids)
    rcd_drawn = False
    target_paths: list[str] = []
    if content.tensor is not None and content.mask is not None:
        log_channels(rec, content.tensor, content.mask)
        log_layers(rec, content.layers)
        if overlay is not None:
            rcd_drawn = len(log_rcd(rec, content.tensor, content.mask, overlay, content.full_width, content.intrinsics)) > 0
        target_paths = log_targets(rec, content.targets, content.mask.shape)
    log_labels(rec, content.class_image, content.instance_image)
    if content.intrinsics is not None:
        log_estimate(rec, content.points, content.intrinsics, content.point_index)
        if content.accumulator is not None:
            log_accumulator(rec, content.accumulator, content.intrinsics)
    rec.send_blueprint(blueprint(content, target_paths, rcd_drawn))


# ----------------------------------------------------------------------------- sources


def _xyz(tensor: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(K, 3) x, y, z of the valid pixels of a (8, H, W) channel tensor, row-major."""
    return np.moveaxis(tensor[CHANNEL_INDEX["x"] : CHANNEL_INDEX["z"] + 1], 0, -1)[mask]


def content_from_range_image(ri: RangeImage, title: str = "") -> ViewContent:
    """Points (every stored point of every layer, coloured by row), channels, mask and layers of a RangeImage."""
    rows_grid = np.broadcast_to(np.arange(ri.height)[:, None], ri.shape)
    stored = [ri, *ri.layers]
    return ViewContent(
        points=np.concatenate([layer.xyz[layer.mask] for layer in stored], axis=0),
        rows=np.concatenate([rows_grid[layer.mask] for layer in stored]),
        tensor=ri.tensor,
        mask=ri.mask,
        point_index=ri.point_index,
        layers=[(layer.tensor, layer.mask) for layer in ri.layers],
        full_width=ri.full_width,
        title=title,
    )


def content_from_sample(
    sample: Sample,
    class_names: dict[int, str] | None = None,
    with_targets: bool = False,
    title: str = "",
) -> ViewContent:
    """Everything a Sample holds: channels, mask, layers, class / instance images, boxes, targets.

    The 3D points are every stored point: the main image's, then each extra layer's.

    Expects the names of ``docs/targets.md``: ``range_image`` (8, H, W),
    ``mask``, ``point_index``, ``layers/range_image`` (K, 8, H, W) with
    ``layers/mask`` (K, H, W), ``target/class``, ``target/instance``, further
    ``target/*``, ``boxes`` (M, 7) and ``box_class`` (M,) class ids.
    ``class_names`` (training id -> name) defaults to the sample's own
    ``meta["class_map"]``.
    """
    t = sample.tensors
    if "range_image" not in t or "mask" not in t:
        raise InputError(f"sample has no range_image / mask tensors (has: {', '.join(sorted(t))})", record=sample.meta.get("frame_id"))
    tensor = np.asarray(t["range_image"], dtype=np.float32)
    mask = np.asarray(t["mask"]).astype(bool)
    names = dict(class_names or {})
    if not names and isinstance(sample.meta.get("class_map"), dict):
        from .targets import ClassMap

        names = ClassMap.from_dict(sample.meta["class_map"]).names
    box_ids = np.asarray(t.get("box_class", np.zeros(0)), dtype=np.int64).reshape(-1)
    boxes = np.asarray(t.get("boxes", np.zeros((0, 7))), dtype=np.float64).reshape(-1, 7)
    if len(box_ids) != len(boxes):
        raise InputError(f"{len(boxes)} boxes but {len(box_ids)} box_class entries", record=sample.meta.get("frame_id"))
    layers = []
    if "layers/range_image" in t and "layers/mask" in t:
        layers = [(np.asarray(a, np.float32), np.asarray(m).astype(bool)) for a, m in zip(t["layers/range_image"], t["layers/mask"])]
    targets = {}
    if with_targets:
        targets = {
            k.removeprefix("target/"): np.asarray(v)
            for k, v in t.items()
            if k.startswith("target/") and k not in ("target/class", "target/instance")
        }
    rows_grid = np.broadcast_to(np.arange(mask.shape[0])[:, None], mask.shape)
    stored = [(tensor, mask), *layers]  # every stored point: the main image, then each extra layer
    return ViewContent(
        points=np.concatenate([_xyz(t_, m_) for t_, m_ in stored], axis=0),
        rows=np.concatenate([rows_grid[m_] for _, m_ in stored]),
        boxes=boxes,
        box_names=np.array([names.get(int(i), "ignore" if i < 0 else str(int(i))) for i in box_ids], dtype=str),
        box_class_ids=box_ids,
        tensor=tensor,
        mask=mask,
        point_index=np.asarray(t["point_index"]) if "point_index" in t else None,
        layers=layers,
        class_image=t.get("target/class"),
        instance_image=t.get("target/instance"),
        targets=targets,
        class_names=names,
        full_width=sample.meta.get("full_width"),
        title=title,
    )
