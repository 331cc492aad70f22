"""``rangekit inspect``: read a dataset and print what is in it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from rangekit.io.kitti import DIFFICULTY_NAMES, KittiDataset

from .common import console, plain, reports_errors

app = typer.Typer(help="Read a dataset and print a per-frame summary.", no_args_is_help=True)


@app.command("kitti")
@reports_errors
def inspect_kitti(
    root: Path = typer.Argument(..., help="KITTI object root (holding training/velodyne) or a split folder."),
    split: str = typer.Option("training", help="Split folder under ROOT."),
    limit: int = typer.Option(0, help="Read at most this many frames (0: all)."),
) -> None:
    """Summarise a KITTI object split: points, range, boxes per class and difficulty."""
    ds = KittiDataset(root, split=split)
    table = Table(title=f"{plain(ds.root)} ({len(ds)} frames)")
    for col in ("frame", "points", "max range [m]", "boxes", "classes", "difficulty"):
        table.add_column(plain(col))
    n = len(ds) if limit <= 0 else min(limit, len(ds))
    for i in range(n):
        frame = ds[i]
        rng = np.linalg.norm(frame.points[:, :3], axis=1)
        names, counts = np.unique(frame.boxes.class_names, return_counts=True)
        levels, lcounts = np.unique(frame.boxes.difficulty, return_counts=True)
        table.add_row(
            plain(frame.frame_id),
            str(len(frame.points)),
            f"{rng.max():.1f}" if len(rng) else "-",
            str(len(frame.boxes)),
            ", ".join(f"{a} {b}" for a, b in zip(names, counts)),
            ", ".join(f"{DIFFICULTY_NAMES[int(a)]} {b}" for a, b in zip(levels, lcounts)),
        )
    console.print(table)
