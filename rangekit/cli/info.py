"""``rangekit info``: summarise a shard folder from its manifest."""
from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from rangekit.errors import InputError
from rangekit.fingerprints import changed_inputs
from rangekit.shards import MANIFEST_NAME, Manifest, sha256_file

from .common import console, err_console, plain, reports_errors


@reports_errors
def info(
    shards: Path = typer.Argument(..., help="A shard folder written by rangekit convert."),
    verify: bool = typer.Option(False, "--verify", help="Also check every shard's sha256 against the manifest, and every "
                                "input's bytes against the fingerprints it was converted from (reads them all)."),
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

    if not verify:
        console.print("shard files and inputs not verified: pass --verify to check every shard's sha256 against the "
                      "manifest and every input against its fingerprint")
        return
    folder = shards.parent if shards.is_file() else shards
    problems = []
    for s, entry in enumerate(m.shards):
        try:
            path = m.shard_file(folder, s, folder / MANIFEST_NAME)
        except InputError as exc:
            problems.append(str(exc))
            continue
        if sha256_file(path) != entry.sha256:
            problems.append(f"{path}: checksum mismatch (sha256 differs from the manifest's)")
    for problem in problems:
        err_console.print(f"[bold red]bad shard[/]: {plain(problem)}", markup=True, highlight=False)
    changed = changed_inputs(m)
    for problem in changed:
        err_console.print(f"[bold red]changed input[/]: {plain(problem)}", markup=True, highlight=False)
    if problems or changed:
        raise typer.Exit(1)
    inputs = sum(len(f.inputs) for f in m.frames) + len(m.source.get("sensor_inputs", []))
    console.print(f"all {len(m.shards)} shard checksums match; all {inputs} inputs hold the bytes they were converted from")
