"""Loggers: each puts one piece of a view (points, boxes, images, RCD fields, the estimator's fit) into a recording."""
from __future__ import annotations

import cv2
import numpy as np
import rerun as rr

from .. import rcd
from ..boxes import BOX_FIELDS
from ..conventions import CHANNEL_INDEX
from ..errors import ConfigError
from ..sensor import LaserIntrinsics
from .content import RcdOverlay, ViewContent
from .layout import PAINTED_CHANNELS, blueprint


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
    log_mask(rec, f"{path}/mask", mask)


def log_layers(rec: rr.RecordingStream, layers: list[tuple[np.ndarray, np.ndarray]], path: str = "layers") -> None:
    """Log each extra collision layer's range and mask under ``layers/<k>/``."""
    for k, (tensor, mask) in enumerate(layers):
        rng = np.where(mask, tensor[CHANNEL_INDEX["range"]], 0.0).astype(np.float32)
        rec.log(f"{path}/{k}/range", rr.DepthImage(rng, meter=1.0, colormap="turbo"), static=True)
        log_mask(rec, f"{path}/{k}/mask", mask)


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


def log_labels(rec: rr.RecordingStream, class_image: np.ndarray | None, instance_image: np.ndarray | None,
               path: str = "labels") -> None:
    """Log the per-pixel class and instance targets as segmentation images."""
    if class_image is not None:
        rec.log(f"{path}/class", rr.SegmentationImage(class_display(class_image)), static=True)
    if instance_image is not None:
        rec.log(f"{path}/instance", rr.SegmentationImage(instance_display(instance_image)), static=True)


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
    colours = turbo(np.arange(len(pixels)), 0, max(len(pixels) - 1, 1))  # one colour per field, in 2D and 3D
    tap_colours = np.repeat(colours, taps.shape[1], axis=0)
    rec.log("range/rcd/taps", rr.Points2D(taps.reshape(-1, 2), colors=tap_colours, radii=0.6), static=True)
    labels = [
        f"r={r:.1f} m, sigma={np.degrees(s):.2f} deg, dilation {a:.1f} x {b:.1f} px"
        for r, s, a, b in zip(ranges, rcd.dilation_angle(ranges, overlay.nominal_width), du, dv)
    ]
    centres = pixels[:, ::-1] + 0.5
    rec.log(
        "range/rcd/centres",
        rr.Points2D(centres, colors=colours, labels=labels, radii=1.5),
        static=True,
    )
    at = (slice(None), pixels[:, 0], pixels[:, 1])
    xyz = np.moveaxis(tensor[CHANNEL_INDEX["x"] : CHANNEL_INDEX["z"] + 1][at], 0, -1).astype(np.float64)
    azimuth = tensor[CHANNEL_INDEX["azimuth"]][pixels[:, 0], pixels[:, 1]].astype(np.float64)
    inclination = tensor[CHANNEL_INDEX["inclination"]][pixels[:, 0], pixels[:, 1]].astype(np.float64)
    patch = rcd.footprint(xyz, centres, azimuth, inclination, ranges, taps, resolution)
    rec.log("world/rcd", rr.Points3D(patch.reshape(-1, 3), colors=tap_colours, radii=0.05), static=True)
    return taps


CLASS_ENTITIES = ("labels/class", "world/boxes")
"""Where the class annotation context applies (and below): the class image and the boxes."""
MASK_CLASSES = {0: "empty", 1: "return"}


def log_annotations(rec: rr.RecordingStream, class_names: dict[int, str], paths: tuple[str, ...] = CLASS_ENTITIES) -> None:
    """Class id -> name and colour for the entities ``paths`` (and their children), so a box and its pixels match."""
    ids = sorted(class_names)
    colours = turbo(np.arange(len(ids)), 0, max(len(ids) - 1, 1))
    infos = [rr.AnnotationInfo(id=int(i), label=class_names[i], color=tuple(int(v) for v in c)) for i, c in zip(ids, colours)]
    for path in paths:
        rec.log(path, rr.AnnotationContext(infos), static=True)


def log_mask(rec: rr.RecordingStream, path: str, mask: np.ndarray) -> None:
    """A validity mask as a segmentation image labelled empty (0, black) / return (1, white)."""
    infos = [rr.AnnotationInfo(id=0, label=MASK_CLASSES[0], color=(0, 0, 0)), rr.AnnotationInfo(id=1, label=MASK_CLASSES[1], color=(255, 255, 255))]
    rec.log(path, rr.AnnotationContext(infos), static=True)
    rec.log(path, rr.SegmentationImage(mask.astype(np.uint8)), static=True)


def summary_markdown(content: ViewContent) -> str:
    """A short markdown description of what the recording shows."""
    lines = [f"# {content.title or 'frame'}", ""]
    lines.append(f"- points: {len(content.points)}")
    names, counts = np.unique(np.asarray(content.box_names, dtype=str), return_counts=True)
    lines.append(f"- boxes: {len(content.boxes)}" + (" (" + ", ".join(f"{n} {c}" for n, c in zip(names, counts)) + ")" if len(names) else ""))
    for name, shown in (("range image", content), *((f"{tag} range image", c) for tag, c in content.lidars.items())):
        if shown.mask is not None:
            h, w = shown.mask.shape
            lines.append(f"- {name}: {h} x {w}, {int(shown.mask.sum())} pixels with a return, {len(shown.layers)} extra layers")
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
    for tag, lidar in content.lidars.items():
        log_channels(rec, lidar.tensor, lidar.mask, path=f"lidars/{tag}/range")
        log_layers(rec, lidar.layers, path=f"lidars/{tag}/layers")
        log_labels(rec, lidar.class_image, lidar.instance_image, path=f"lidars/{tag}/labels")
    if content.intrinsics is not None:
        log_estimate(rec, content.points, content.intrinsics, content.point_index)
        if content.accumulator is not None:
            log_accumulator(rec, content.accumulator, content.intrinsics)
    rec.send_blueprint(blueprint(content, target_paths, rcd_drawn))
