"""The blueprint: a 3D view beside tabs of range-image panels, labels, layers, targets and the estimator."""
from __future__ import annotations

import rerun.blueprint as rrb

from .content import ViewContent

PAINTED_CHANNELS = ("intensity", "elongation")
"""Channels shown as plain images beside the colour-mapped range."""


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
    lidar_views = [rrb.Spatial2DView(origin=f"lidars/{tag}/{what}", contents=[f"+ $origin/{part}"], name=f"{tag} {part}")
                   for tag in content.lidars for what, part in (("range", "range"), ("labels", "class"))]
    if lidar_views:
        panels.append(rrb.Tabs(*lidar_views, name="other lidars"))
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
