"""``rangekit convert``: a dataset split -> shards (MCAP + safetensors) with a manifest."""
from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from rangekit.convert import ConvertConfig, ConvertResult, RunOptions, convert
from rangekit.errors import ConfigError
from rangekit.quality import SENSOR_PRESETS, QualityGates
from rangekit.sensor import LaserIntrinsics

from .common import console, dataset_inputs, err_console, plain, reports_errors

OUT = typer.Option(..., "--out", "-o", help="Output folder for the shards and manifest.json.")
WIDTH = typer.Option("2048", help="Columns of the full 360 degree sweep, or 'native'.")
FOV = typer.Option("full", help="Horizontal field of view: full, front90, or frontNN (NN degrees straight ahead).")
FRAMES_PER_SHARD = typer.Option(64, help="Frames per shard file.")
DTYPE = typer.Option("float32", help="Storage dtype of per-pixel float tensors: float32 or float16.")
WORKERS = typer.Option(0, help="Worker processes (local) or CPUs (local Ray runtime); 0: all cores.")
ENGINE = typer.Option("local", help="local (process pool) or ray.")
ADDRESS = typer.Option(None, help="Ray cluster address (default: start a local Ray runtime). On a cluster, "
                       "the inputs and --out must be paths every node sees (shared storage), and rangekit installed there.")
SKIP_BAD = typer.Option(False, "--skip-bad", help="Skip unreadable frames (listed in the manifest) instead of failing.")
LIMIT = typer.Option(0, help="Convert at most this many frames (0: all).")
LAYERS = typer.Option(0, help="Keep at most this many collision layers per pixel (0: all).")
OVERWRITE = typer.Option(False, "--overwrite", help="Replace a conversion with a different config in --out.")
NUM_LASERS = typer.Option(0, help="Lasers the sensor has (0: the estimate finds the count); checked by the quality gates.")
SENSOR = typer.Option("", help=f"Sensor preset giving the laser count: {', '.join(SENSOR_PRESETS)}.")
GATE = typer.Option(None, "--gate", help="Change a quality gate's threshold, NAME=VALUE (repeatable; docs/quality.md).")
ACCEPT_LOW_QUALITY = typer.Option(False, "--accept-low-quality",
                                  help="Write frames and estimates below a quality gate (recorded in the manifest).")
DROP_NONFINITE = typer.Option(False, "--drop-nonfinite",
                              help="Drop a scan's non-finite points and points beyond 1000 m (counted) instead of "
                              "refusing the frame.")
COMPRESSION = typer.Option("zstd", help="Chunk compression of the shards: zstd, lz4 or none (faster, larger).")
COLUMNS = typer.Option("", help="points: the columns of raw .bin (and 2-D .npy) files, comma-separated: x, y, z, "
                       "intensity, ring (aliases such as reflectance, channel), _NAME to skip one (default: KITTI's "
                       "x,y,z,intensity). Named files (structured .npy, .pcd, .ply) use their own fields.")
POINT_DTYPE = typer.Option("", help="points: every column's type in raw .bin files, float32 (default) or float64.")
LABELS = typer.Option(None, help="points: a folder of per-frame labels, FRAME_ID.json (boxes in the sensor frame, "
                      "docs/points.md) or FRAME_ID.txt (KITTI label_2 rows, with --calib).")
CALIB = typer.Option(None, help="points: the KITTI calibration of .txt labels: one file for every frame, or a folder "
                     "of FRAME_ID.txt.")
TOPIC = typer.Option("", help="rosbag: the sensor_msgs/msg/PointCloud2 topic, one frame per message (default: the "
                     "bag's only PointCloud2 topic).")


def input_options(columns: str = "", point_dtype: str = "", labels: Path | None = None,
                  calib: Path | None = None, topic: str = "") -> dict | None:
    """The dataset input options given on the command line (None: none); the adapter checks them."""
    given = {"columns": columns or None, "point_dtype": point_dtype or None,
             "labels": str(labels) if labels else None, "calib": str(calib) if calib else None, "topic": topic or None}
    return {k: v for k, v in given.items() if v is not None} or None


def expected_lasers(num_lasers: int, sensor: str) -> int | None:
    """The laser count from ``--num-lasers`` or a ``--sensor`` preset (None: detect it); both must agree."""
    if num_lasers < 0:
        raise ConfigError(f"--num-lasers must be positive (or 0 to detect the count), got {num_lasers}")
    preset = None
    if sensor:
        if sensor.lower() not in SENSOR_PRESETS:
            raise ConfigError(f"unknown --sensor {sensor!r}; presets: {', '.join(SENSOR_PRESETS)}")
        preset = SENSOR_PRESETS[sensor.lower()]
    if preset and num_lasers and preset != num_lasers:
        raise ConfigError(f"--sensor {sensor} has {preset} lasers, but --num-lasers says {num_lasers}")
    return (num_lasers or preset) or None


def gate_overrides(assignments: list[str] | None) -> dict | None:
    """``--gate NAME=VALUE`` assignments as the config's ``gates`` (only the changed thresholds)."""
    if not assignments:
        return None
    changed = QualityGates().with_overrides(assignments).to_dict()
    defaults = QualityGates().to_dict()
    return {k: v for k, v in changed.items() if v != defaults[k]} or None


def report_sensor(sensor: dict, gate_failures: list[dict]) -> None:
    """Print the estimate's warnings, its flagged lasers and any gate it fails (accepted low quality); name the
    unlabelled contexts (a Waymo v2 split without lidar_box/)."""
    for segment in sensor.get("segments", []):
        if segment.get("labels") is False:
            err_console.print(f"[yellow]note[/]: {plain(str(Path(segment['path']).parent))} has no lidar_box/ folder: "
                              f"the frames of context {plain(segment['context_name'])} are unlabelled (no boxes, "
                              "background targets), as in WOD's testing split")
    if "intrinsics" not in sensor:
        return
    intrinsics = LaserIntrinsics.from_dict(sensor["intrinsics"])
    err_console.print(f"laser intrinsics: {intrinsics.num_lasers} lasers, {intrinsics.azimuth_steps} shots per "
                      f"revolution ({plain(str(sensor.get('origin', '')))})")
    low = intrinsics.low_confidence_rows()
    if low:
        flags = intrinsics.diagnostics["per_laser"]["flags"]
        listed = ", ".join(f"{row} ({'/'.join(flags[row])})" for row in low)
        err_console.print(f"[yellow]low confidence[/] rows: {plain(listed)}")
    by_prior: dict[str, list[int]] = {}
    for row, priors in intrinsics.prior_rows().items():
        for prior in priors:
            by_prior.setdefault(prior, []).append(row)
    if by_prior:
        listed = "; ".join(f"{prior} {', '.join(map(str, rows))}" for prior, rows in sorted(by_prior.items()))
        err_console.print(f"lasers partly from a prior: {plain(listed)}")
    for note in intrinsics.diagnostics.get("warnings", []):
        err_console.print(f"[yellow]warning[/]: {plain(note)}")
    for failure in gate_failures:
        err_console.print(f"[yellow]accepted below a quality gate[/]: {plain(failure['what'])}: measured "
                          f"{failure['measured']:.4g}, limit {failure['limit']:.4g} ({failure['gate']})")


def _run(config: ConvertConfig, out: Path, options: RunOptions) -> None:
    columns = (
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("frames"),
        TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
    )
    with Progress(*columns, console=err_console, transient=False) as progress:
        bar = progress.add_task("reading the inputs", total=None, rate="")
        state = {"converted": 0, "started": time.perf_counter()}

        def on_stage(text: str) -> None:
            progress.console.print(f"{plain(text)} ...")
            progress.update(bar, description=plain(text))

        def on_plan(frames: int) -> None:
            progress.update(bar, total=frames, description="converting")
            state["started"] = time.perf_counter()

        def on_progress(frames: int, converted: bool) -> None:
            if converted:
                state["converted"] += frames
                elapsed = time.perf_counter() - state["started"]
                progress.update(bar, rate=f"{state['converted'] / max(elapsed, 1e-9):.1f} frames/s")
            progress.advance(bar, frames)

        try:
            result = convert(config, out, options, on_plan=on_plan, on_progress=on_progress, on_stage=on_stage,
                             on_sensor=report_sensor)
        except KeyboardInterrupt:
            progress.stop()
            err_console.print("[yellow]interrupted[/]: finished shards are kept; run the same command again to resume.")
            raise typer.Exit(130) from None
    _summary(result)


def _summary(result: ConvertResult) -> None:
    m = result.manifest
    points = m.point_counts()
    table = Table(title=plain(f"{result.out} ({m.source['dataset']} {m.source['split']})"), show_header=False)
    table.add_column("what")
    table.add_column("value", justify="right")
    frames_seconds = result.seconds - result.sensor_seconds
    rate = result.frames_written / frames_seconds if frames_seconds > 0 else 0.0
    rows = [
        ("frames", f"{m.num_frames}"),
        ("skipped frames", f"{len(m.skipped)}"),
        ("shards (written / reused)", f"{len(m.shards)} ({result.written} / {result.reused})"),
        ("size", f"{sum(s.bytes for s in m.shards) / 2**20:.1f} MiB"),
        ("points in layer 0", f"{points['layer0']:,}"),
        ("points in extra layers", f"{points['extra_layers']:,}"),
        ("points dropped (over --layers)", f"{points['dropped']:,}"),
        ("points outside the --fov crop", f"{points['outside_crop']:,}"),
        ("invalid points (NaN, zero range, out of view)", f"{points['invalid']:,}"),
        ("time", f"{result.seconds:.1f} s: {result.sensor_seconds:.1f} s sensor (intrinsics), "
                 f"{frames_seconds:.1f} s frames ({rate:.1f} frames/s written)"),
    ]
    accepted = m.quality.get("frame_failures", {})
    if accepted:
        rows.append(("frames below a quality gate (accepted)", f"{len(accepted)}"))
    for row in rows:
        table.add_row(*row)
    console.print(table)
    for s in m.skipped:
        err_console.print(f"[yellow]skipped[/] {plain(f'{s.source} [{s.frame_id}]: {s.reason}')}")


INPUTS = typer.Argument(..., metavar="PATH",
                        help="The inputs: a KITTI object root (holding training/velodyne) or split folder, Waymo "
                        ".tfrecord segments or Waymo v2 split folders (training/ holding lidar/, lidar_box/, ...: every "
                        "context), point-cloud files or folders (points), or ROS 2 bags (.mcap files or rosbag2 "
                        "folders; rosbag). The dataset is detected from the first PATH, or named first: kitti, waymo, "
                        "points, rosbag.")


@reports_errors
def convert_command(
    inputs: list[str] = INPUTS,
    out: Path = OUT,
    split: str = typer.Option("", help="KITTI: the split folder under the root (default training); Waymo: the split "
                              "named in the manifest (default: the segments' folder name; a v2 split folder's own name)."),
    width: str = typer.Option("", help="Columns of the full 360 degree sweep, or 'native' (default: the dataset's: "
                              "KITTI 2048, Waymo native, the TOP lidar's own 2650). Waymo: N is the TOP lidar's "
                              "width, LIDAR=N,... (e.g. TOP=2048,FRONT=512) each lidar's; others stay native."),
    fov: str = FOV,
    lidars: str = typer.Option("", help="Waymo: the lidars to convert, comma-separated among TOP, FRONT, SIDE_LEFT, "
                               "SIDE_RIGHT, REAR, TOP among them (default TOP): each its own image and targets in "
                               "the sample (docs/format.md)."),
    intrinsics: str = typer.Option("auto", help="KITTI: LaserIntrinsics JSON file, or 'auto' to estimate from the "
                                   "first frames."),
    intrinsics_frames: int = typer.Option(10, help="KITTI: frames to estimate the intrinsics from (with --intrinsics auto)."),
    frames_per_shard: int = FRAMES_PER_SHARD,
    dtype: str = DTYPE,
    layers: int = LAYERS,
    workers: int = WORKERS,
    engine: str = ENGINE,
    address: str = ADDRESS,
    skip_bad: bool = SKIP_BAD,
    limit: int = LIMIT,
    overwrite: bool = OVERWRITE,
    num_lasers: int = NUM_LASERS,
    sensor: str = SENSOR,
    gate: list[str] = GATE,
    accept_low_quality: bool = ACCEPT_LOW_QUALITY,
    compression: str = COMPRESSION,
    drop_nonfinite: bool = DROP_NONFINITE,
    columns: str = COLUMNS,
    point_dtype: str = POINT_DTYPE,
    labels: Path = LABELS,
    calib: Path = CALIB,
    topic: str = TOPIC,
) -> None:
    """Convert a dataset into shards: read (raw scans: estimate or load the laser intrinsics), assemble, write shards.

    `rangekit convert PATH` detects the dataset; `rangekit convert kitti ROOT`,
    `rangekit convert waymo SEGMENT...`, `rangekit convert points DIR|FILE...`
    and `rangekit convert rosbag BAG.mcap --topic /points` name it.
    """
    adapter, paths = dataset_inputs(inputs)
    config = ConvertConfig(adapter.name, [str(p) for p in paths], split=split or adapter.default_split(paths),
                           width=width or None, fov=fov, intrinsics=intrinsics,
                           intrinsics_frames=intrinsics_frames, frames_per_shard=frames_per_shard, dtype=dtype,
                           layers=layers or None, skip_bad=skip_bad, limit=limit,
                           num_lasers=expected_lasers(num_lasers, sensor), gates=gate_overrides(gate),
                           accept_low_quality=accept_low_quality, compression=compression,
                           drop_nonfinite=drop_nonfinite, lidars=lidars or None,
                           input_options=input_options(columns, point_dtype, labels, calib, topic))
    _run(config, out, RunOptions(engine=engine, workers=workers, address=address, overwrite=overwrite))
