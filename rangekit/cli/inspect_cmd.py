"""``rangekit inspect``: read a dataset and print what is in it."""
from __future__ import annotations

import numpy as np
import typer
from rich.table import Table

from rangekit.datasets.rosbag import bag_files
from rangekit.io.rosbag import POINTCLOUD2, RosBag

from .common import console, dataset_inputs, plain, reports_errors
from .convert import COLUMNS, POINT_DTYPE, input_options


def bag_topics_table(bag) -> Table:
    """A ROS 2 bag's topics: name, message type, message count; PointCloud2 topics (what rangekit reads) marked."""
    with RosBag(bag) as opened:
        topics = opened.topics()
    table = Table(title=f"{plain(bag)} ({len(topics)} topic{'' if len(topics) == 1 else 's'})")
    for col in ("topic", "type", "messages", "frames"):
        table.add_column(plain(col))
    for t in topics:
        table.add_row(plain(t.topic), plain(t.schema_name), str(t.message_count),
                      "yes (--topic)" if t.schema_name == POINTCLOUD2 else "")
    return table


@reports_errors
def inspect_command(
    inputs: list[str] = typer.Argument(..., metavar="PATH", help="A KITTI object root (holding training/velodyne) "
                                       "or split folder, a Waymo .tfrecord segment or v2 split folder, point-cloud files or "
                                       "folders, or a ROS 2 bag (.mcap). Detected, or named first: kitti, waymo, points, rosbag."),
    split: str = typer.Option("training", help="KITTI: the split folder under PATH."),
    limit: int = typer.Option(0, help="Read at most this many frames (0: all)."),
    columns: str = COLUMNS,
    point_dtype: str = POINT_DTYPE,
    topic: str = typer.Option("", help="ROS 2 bags: a PointCloud2 topic to read frame by frame (without it, the "
                              "bag's topics are listed)."),
) -> None:
    """Summarise a dataset: points, range, boxes per class and difficulty, frame by frame; a ROS 2 bag's topics."""
    adapter, paths = dataset_inputs(inputs, "inspect")
    options = adapter.input_options(input_options(columns, point_dtype, topic=topic))
    for path in paths:
        if adapter.name == "rosbag":
            for bag in bag_files(path):
                console.print(bag_topics_table(bag))
            if not topic:
                continue
        ds = adapter.reader(path, split, False) if adapter.open_scans is None else adapter.open_scans([path], options, False)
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
