"""``rangekit inspect``: read a dataset and print what is in it."""
from __future__ import annotations

import numpy as np
import typer
from rich.table import Table

from .common import console, dataset_inputs, plain, reports_errors


@reports_errors
def inspect_command(
    inputs: list[str] = typer.Argument(..., metavar="PATH", help="A KITTI object root (holding training/velodyne) "
                                       "or split folder, a Waymo .tfrecord segment or v2 split folder. Detected, or named first: "
                                       "kitti, waymo."),
    split: str = typer.Option("training", help="KITTI: the split folder under PATH."),
    limit: int = typer.Option(0, help="Read at most this many frames (0: all)."),
) -> None:
    """Summarise a dataset: points, range, boxes per class and difficulty, frame by frame."""
    adapter, paths = dataset_inputs(inputs, "inspect")
    for path in paths:
        ds = adapter.reader(path, split, False)
        table = Table(title=f"{plain(getattr(ds, 'root', path))} ({len(ds)} frames)")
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
                ", ".join(f"{adapter.difficulty_names.get(int(a), int(a))} {b}" for a, b in zip(levels, lcounts)),
            )
        console.print(table)
