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
``lidars/<lidar>/range/...`` a further lidar's channels and mask (a sample with one image per lidar), with
                            ``lidars/<lidar>/layers/<k>/...`` and ``lidars/<lidar>/labels/{class,instance}``
``summary``                 TextDocument (markdown): source, counts, sensor

Image coordinates are pixel (u, v) = (column, row); 3D coordinates are the
source's sensor (KITTI) or vehicle (Waymo) frame in metres.

Modules: ``sources`` opens a SOURCE path as a ``ViewContent`` (``content``),
``loggers`` put its pieces into a ``rerun.RecordingStream``, ``layout`` builds
the blueprint and ``recording`` writes an .rrd file or sends to a viewer.
"""
from __future__ import annotations

from .content import RcdOverlay, ViewContent, content_from_range_image, content_from_sample
from .layout import blueprint
from .loggers import (
    log_accumulator,
    log_annotations,
    log_boxes,
    log_channels,
    log_content,
    log_estimate,
    log_labels,
    log_layers,
    log_points,
    log_rcd,
    log_targets,
    turbo,
)
from .recording import connect_url, new_recording, require_display, save_recording, show_recording
from .sources import ViewOptions, open_view, source_kind

__all__ = [
    "RcdOverlay",
    "ViewContent",
    "ViewOptions",
    "blueprint",
    "connect_url",
    "content_from_range_image",
    "content_from_sample",
    "log_accumulator",
    "log_annotations",
    "log_boxes",
    "log_channels",
    "log_content",
    "log_estimate",
    "log_labels",
    "log_layers",
    "log_points",
    "log_rcd",
    "log_targets",
    "new_recording",
    "open_view",
    "require_display",
    "save_recording",
    "show_recording",
    "source_kind",
    "turbo",
]
