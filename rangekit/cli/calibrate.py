"""``rangekit calibrate``: estimate laser intrinsics from a dataset's point clouds."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import typer
from rich import box
from rich.table import Table

from rangekit import datasets
from rangekit.calibration.plot import write_accumulator_png
from rangekit.errors import ConfigError
from rangekit.quality import QualityError, QualityGates, check_estimate

from .common import console, dataset_inputs, plain, reports_errors
from .convert import (COLUMNS, DROP_NONFINITE, GATE, POINT_DTYPE, SENSOR, TOPIC, expected_lasers, input_options,
                      report_sensor)



@reports_errors
def calibrate_command(
    inputs: list[str] = typer.Argument(..., metavar="PATH", help="A dataset of raw scans: a KITTI object root "
                                       "(holding training/velodyne) or split folder, point-cloud files or folders, or "
                                       "a ROS 2 bag. Detected, or named first (kitti, points, rosbag)."),
    out: Path = typer.Option(..., "--out", "-o", help="Where to write the intrinsics JSON."),
    frames: int = typer.Option(3, help="Frames that vote together (the first N of the split)."),
    split: str = typer.Option("training", help="Split folder under PATH."),
    num_lasers: int = typer.Option(0, help="Lasers to find (0: detect the count)."),
    sensor: str = SENSOR,
    gate: list[str] = GATE,
    accept_low_quality: bool = typer.Option(False, "--accept-low-quality",
                                            help="Write the JSON even when the estimate fails a quality gate."),
    png: Path = typer.Option(None, help="Accumulator picture (default: next to --out, .hough.png)."),
    drop_nonfinite: bool = DROP_NONFINITE,
    columns: str = COLUMNS,
    point_dtype: str = POINT_DTYPE,
    topic: str = TOPIC,
) -> None:
    """Estimate a scanner's laser intrinsics; print a per-laser table, write JSON and the accumulator PNG.

    Scans with a ring column (points --columns ...,ring, or a ring field) take
    their rows from it and fit only the lines and shot grid (no accumulator
    picture). The estimate must pass the quality gates (docs/quality.md);
    otherwise the table and picture are still shown and written, the JSON
    only with --accept-low-quality.
    """
    if frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {frames}")
    adapter, paths = dataset_inputs(inputs, "calibrate")
    if not adapter.has_scans:
        raise ConfigError(f"{adapter.name} frames are not raw scans (they come with their own lidar calibration); "
                          "calibrate takes: " + ", ".join(a.description for a in datasets.ADAPTERS.values() if a.has_scans))
    expected = expected_lasers(num_lasers, sensor)
    gates = QualityGates(num_lasers=expected).with_overrides(gate or [])
    started = time.perf_counter()
    intr, accumulator, root, n = datasets.estimate_laser_model(
        adapter, paths, split, frames, expected, drop_nonfinite, input_options(columns, point_dtype, topic=topic))
    elapsed = time.perf_counter() - started
    failures = check_estimate(intr, gates)
    png = png or out.with_suffix(".hough.png")
    title = f"{root.name}: {n} frame(s), {intr.num_lasers} lasers, {intr.diagnostics['num_points']} points"
    if accumulator is not None:
        png.parent.mkdir(parents=True, exist_ok=True)
        write_accumulator_png(png, accumulator, intr, title)
    else:
        title += ", rows from the ring column"
    console.print(_table(intr, title))
    report_sensor({"intrinsics": intr.to_dict(), "origin": f"estimated from {n} frame(s)"},
                  [f.to_dict() for f in failures] if accept_low_quality else [])
    if failures and not accept_low_quality:
        picture = f" (accumulator picture: {png})" if accumulator is not None else ""
        raise QualityError(f"the laser intrinsics estimated from {n} frame(s){picture}", failures, root)
    out.parent.mkdir(parents=True, exist_ok=True)
    intr.to_json(out)
    wrote = f"[bold]{plain(out)}[/]" + (f" and [bold]{plain(png)}[/]" if accumulator is not None else "")
    console.print(
        f"{intr.num_lasers} lasers, {intr.azimuth_steps} shots per revolution, read and estimated in {elapsed:.2f} s; "
        f"wrote {wrote}"
    )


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
            f"{per['peak_strength'][i]:.0f}" if "peak_strength" in per else "-",
            f"{grid[i]:.3f}",
            ", ".join(per["flags"][i]) or "ok",
        )
    return table
