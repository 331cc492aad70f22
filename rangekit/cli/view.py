"""``rangekit view``: show a frame in the Rerun viewer or save it as an .rrd recording."""
from __future__ import annotations

from pathlib import Path

import typer

from .common import console, err_console, plain, reports_errors
from .convert import CALIB, COLUMNS, LABELS, POINT_DTYPE, TOPIC, input_options

app = typer.Typer(help="Look at data in the Rerun viewer (or save a recording to open later).", no_args_is_help=True)


@app.command("frame")
@reports_errors
def view_frame(
    source: Path = typer.Argument(
        ...,
        help="A shards folder (manifest.json), a KITTI object root (training/velodyne/*.bin), "
        "a KITTI .bin scan, a Waymo .tfrecord segment or a Waymo v2 split folder (frames numbered through its contexts), "
        "a point-cloud file (.npy, .pcd, .ply; a .bin with --columns) or folder of them, or a ROS 2 bag (.mcap, with --topic).",
    ),
    index: int = typer.Option(0, "--index", "-i", help="Frame to show, 0-based, in the source's frame order."),
    save: Path | None = typer.Option(
        None, "--save", help="Write the recording to FILE.rrd instead of opening a viewer (no display needed)."
    ),
    connect: str | None = typer.Option(
        None, "--connect", help="Send to a running viewer at HOST:PORT (e.g. 127.0.0.1:9876) or a rerun+http:// URL."
    ),
    rcd_pixels: str | None = typer.Option(
        None,
        "--rcd-pixels",
        help="Pixels ROW,COL;ROW,COL whose RCD receptive field to draw (default: 5 spread across the image; "
        "'' for none).",
    ),
    rcd_lambda: float = typer.Option(1.0, "--rcd-lambda", help="RCD nominal width lambda in metres: dilation arctan(lambda / range)."),
    targets: bool = typer.Option(False, "--targets/--no-targets", help="Also log every per-pixel box target as an image."),
    color_by: str = typer.Option("row", "--color-by", help="Colour the 3D points by laser 'row' or by 'range'."),
    width: str = typer.Option("", help="Raw data: columns of the full 360 degree sweep, or 'native' (default: the "
                              "dataset's, as `rangekit convert`: KITTI 2048, Waymo native; Waymo also LIDAR=N,...)."),
    fov: str | None = typer.Option(None, help="Raw data: horizontal crop, e.g. front90 (default: full sweep)."),
    layers: int = typer.Option(0, help="Raw data: keep at most this many collision layers per pixel (0: all)."),
    intrinsics: Path | None = typer.Option(
        None, help="Raw scans only: laser intrinsics JSON from `rangekit calibrate` (default: estimate from the frame)."
    ),
    columns: str = COLUMNS,
    point_dtype: str = POINT_DTYPE,
    labels: Path = LABELS,
    calib: Path = CALIB,
    topic: str = TOPIC,
    lidars: str = typer.Option("", help="Raw Waymo only: the lidars to make images of, as `rangekit convert --lidars` "
                               "(default TOP); a shards folder shows the lidars it holds."),
) -> None:
    """Show one frame: 3D points and boxes beside the range image, masks, labels, layers and RCD fields."""
    from rangekit import datasets, rcd, viz  # the viewer (Rerun) loads only for this command
    from rangekit.errors import ConfigError
    from rangekit.viz import ViewOptions, open_view, source_kind

    if save is not None and connect is not None:
        raise ConfigError("pass either --save FILE.rrd or --connect HOST:PORT, not both")
    pixels = None if rcd_pixels is None else rcd.parse_pixels(rcd_pixels)
    overlay = viz.RcdOverlay(pixels=pixels, nominal_width=rcd_lambda)
    if rcd_pixels is not None and len(pixels) == 0:
        overlay = None
    options = ViewOptions(width=width or None, fov=fov, intrinsics=intrinsics, with_targets=targets, color_by=color_by,
                          layers=layers or None, lidars=lidars or None,
                          input_options=input_options(columns, point_dtype, labels, calib, topic))
    kind = source_kind(source)
    if save is None and connect is None:
        viz.require_display()
    raw_scans = kind != "shards" and datasets.get(kind.removesuffix("-bin")).has_scans
    if intrinsics is None and raw_scans:
        err_console.print("estimating the laser intrinsics from this frame (pass --intrinsics FILE.json to reuse an estimate)")
    content = open_view(source, index, options)
    if save is not None:
        written = viz.save_recording(content, save, overlay)
        console.print(
            f"wrote {plain(written)}: {len(content.points)} points, {len(content.boxes)} boxes; "
            f"open it with `rerun {plain(written)}`"
        )
    else:
        viz.show_recording(content, overlay, connect)
