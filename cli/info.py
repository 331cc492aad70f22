"""``rangekit info``: summarise a shard folder from its manifest."""
from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from rangekit.shards import Manifest, sha256_file

from .common import console, err_console, plain, reports_errors


@reports_errors
def info(
    shards: Path = typer.Argument(..., help="A shard folder written by rangekit convert."),
    verify: bool = typer.Option(False, "--verify", help="Also check every shard's sha256 against the manifest."),
) -> None:
    """Print frames, shards, channels, tensors, class counts and kept / extra / dropped points."""
    m = Manifest.load(shards)
    totals = m.totals()
    head = Table(title=f"{plain(shards)}: {m.source.get('dataset')} {m.source.get('split')}", show_header=False)
    head.add_column("what")
    head.add_column("value")
    points = m.point_counts()
    for row in (
        ("frames", f"{m.num_frames} ({len(m.skipped)} skipped)"),
        ("shards", f"{len(m.shards)}, {sum(s.bytes for s in m.shards) / 2**20:.1f} MiB"),
        ("channels", ", ".join(m.channels)),
        ("storage dtype", str(m.config.get("dtype"))),
        ("points in layer 0", f"{points['layer0']:,}"),
        ("points in extra layers", f"{points['extra_layers']:,}"),
        ("points dropped (over --layers)", f"{points['dropped']:,}"),
        ("points outside the --fov crop", f"{points['outside_crop']:,}"),
        ("invalid points (NaN, zero range, out of view)", f"{points['invalid']:,}"),
    ):
        head.add_row(*row)
    console.print(head)

    classes = Table(title="boxes per class")
    classes.add_column("class")
    classes.add_column("id", justify="right")
    classes.add_column("boxes", justify="right")
    for name, class_id in sorted(m.class_map.get("ids", {}).items(), key=lambda kv: (kv[1] < 0, kv[1], kv[0])):
        classes.add_row(name, str(class_id), f"{totals.get(f'boxes/{name}', 0):,}")
    console.print(classes)

    tensors = Table(title="tensors per frame")
    for col in ("name", "dtype", "shape"):
        tensors.add_column(col)
    for name, spec in m.tensors.items():
        tensors.add_row(name, spec["dtype"], "(" + ", ".join("N" if d is None else str(d) for d in spec["shape"]) + ")")
    console.print(tensors)

    if verify:
        bad = [s.file for s in m.shards if sha256_file(Path(shards) / s.file) != s.sha256]
        for name in bad:
            err_console.print(f"[bold red]checksum mismatch[/]: {name}")
        if bad:
            raise typer.Exit(1)
        console.print(f"all {len(m.shards)} shard checksums match")
