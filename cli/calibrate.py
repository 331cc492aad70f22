"""``rangekit calibrate``: estimate laser intrinsics from a dataset's point clouds."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import typer
from rich import box
from rich.progress import track
from rich.table import Table

from rangekit.errors import ConfigError
from rangekit.calibration.hough import HoughConfig, hough_estimate
from rangekit.calibration.plot import write_accumulator_png
from rangekit.io.kitti import KittiDataset, read_velodyne

from .common import console, err_console, plain, reports_errors

app = typer.Typer(help="Estimate per-laser inclination, height and shot grid (Hough voting).", no_args_is_help=True)


@app.command("kitti")
@reports_errors
def calibrate_kitti(
    root: Path = typer.Argument(..., help="KITTI object root (holding training/velodyne) or a split folder."),
    out: Path = typer.Option(..., "--out", "-o", help="Where to write the intrinsics JSON."),
    frames: int = typer.Option(3, help="Frames that vote together (the first N of the split)."),
    split: str = typer.Option("training", help="Split folder under ROOT."),
    num_lasers: int = typer.Option(0, help="Lasers to find (0: detect the count)."),
    png: Path = typer.Option(None, help="Accumulator picture (default: next to --out, .hough.png)."),
) -> None:
    """Estimate a KITTI scanner's intrinsics; print a per-laser table, write JSON and the accumulator PNG."""
    if frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {frames}")
    ds = KittiDataset(root, split=split)
    n = min(frames, len(ds))
    clouds = [read_velodyne(ds.velodyne_path(i)) for i in track(range(n), description="reading", console=err_console)]
    started = time.perf_counter()
    result = hough_estimate(clouds, num_lasers or None, HoughConfig())
    elapsed = time.perf_counter() - started
    intr = result.intrinsics
    intr.to_json(out)
    png = png or out.with_suffix(".hough.png")
    title = f"{ds.root.name}: {n} frame(s), {intr.num_lasers} lasers, {intr.diagnostics['num_points']} points"
    write_accumulator_png(png, result.accumulator, intr, title)
    console.print(_table(intr, title))
    low = intr.low_confidence_rows()
    console.print(
        f"{intr.num_lasers} lasers, {intr.azimuth_steps} shots per revolution, estimated in {elapsed:.2f} s; "
        f"wrote [bold]{plain(out)}[/] and [bold]{plain(png)}[/]"
    )
    if low:
        err_console.print(f"[yellow]low confidence[/] for rows {', '.join(map(str, low))} (see flags)")
    for note in intr.diagnostics.get("warnings", []):
        err_console.print(f"[yellow]warning[/]: {plain(note)}")


_COLUMNS = ("row", "incl\n[deg]", "height\n[m]", "az off\n[mdeg]", "h. off\n[m]", "points", "rms\n[mm]", "peak",
            "grid", "flags")
"""Headers, two lines where a unit follows, so that the table (one space between columns) fits 80 columns."""


def _table(intr, title: str) -> Table:
    """The per-laser table; its headers keep their units (escaped: rich reads ``[deg]`` as markup)."""
    per = intr.diagnostics["per_laser"]
    table = Table(title=plain(title), box=box.SIMPLE_HEAD, padding=0, show_edge=False)
    for col in _COLUMNS:
        if col == "flags":
            table.add_column(col, justify="left", min_width=len("height-prior"))  # the longest flag, unbroken
        else:
            table.add_column(plain(col), justify="right", no_wrap=True)
    grid = per.get("grid_score", [math.nan] * intr.num_lasers)
    for i in range(intr.num_lasers):
        table.add_row(
            str(i),
            f"{np.degrees(intr.inclination[i]):+.4f}",
            f"{intr.height[i]:.4f}",
            f"{np.degrees(intr.azimuth_offset[i]) * 1000:+.1f}",
            f"{intr.horizontal_offset[i]:+.4f}",
            str(per["points"][i]),
            f"{per['residual_rms_mm'][i]:.2f}",
            f"{per['peak_strength'][i]:.0f}",
            f"{grid[i]:.3f}",
            ", ".join(per["flags"][i]) or "ok",
        )
    return table
