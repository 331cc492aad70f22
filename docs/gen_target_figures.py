"""Draw docs/img/targets_kitti.png: every per-pixel target of a real KITTI frame.

KITTI training frame 000002 from ``../shared/data/kitti`` (a car at 9 m and one at
35 m; the fixture when the real data is missing), intrinsics estimated from the
scan, the 90 degrees in front (where KITTI has labels) of a 2048-column image. One
labelled panel per target, rows stretched 4x so the 64 lasers are visible.

    python docs/gen_target_figures.py [OUT.png]
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import cv2
import numpy as np

from rangekit.assembly import assemble
from rangekit.datasets.kitti import CLASS_MAP as KITTI_CLASSES
from rangekit.calibration.hough import estimate_intrinsics
from rangekit.io.kitti import KittiDataset
from rangekit.targets import build_sample
from rangekit.viz import turbo

REPO = Path(__file__).resolve().parents[1]
SHARED_KITTI = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data")) / "kitti"
ROW_SCALE = 4
EMPTY = (40, 40, 40)
PALETTE = np.array([(0, 0, 0), (255, 80, 80), (80, 200, 255), (255, 220, 60), (160, 255, 120), (230, 120, 255)], np.uint8)
TRI_STATE = {1: (90, 220, 90), 0: (230, 70, 70), -1: EMPTY}


def load():
    root = SHARED_KITTI if (SHARED_KITTI / "training" / "velodyne" / "000002.bin").exists() else REPO / "fixtures" / "kitti"
    dataset = KittiDataset(root)
    frame = dataset[min(2, len(dataset) - 1)]
    intrinsics = estimate_intrinsics(frame.points)
    image = assemble(frame.points, intrinsics, width=2048, fov="front90")
    return build_sample(image, frame.boxes, KITTI_CLASSES, meta={"frame_id": frame.frame_id}), f"{root.name} {frame.frame_id}"


def colour_scalar(values: np.ndarray, valid: np.ndarray, low: float, high: float) -> np.ndarray:
    rgb = np.full(values.shape + (3,), EMPTY, dtype=np.uint8)
    rgb[valid] = turbo(values[valid], low, high)
    return rgb


def colour_labels(labels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    rgb = np.full(labels.shape + (3,), EMPTY, dtype=np.uint8)
    rgb[mask] = PALETTE[np.mod(labels[mask], len(PALETTE))]
    rgb[mask & (labels < 0)] = (120, 120, 120)  # ignore (-1) / no box
    return rgb


def colour_tri_state(values: np.ndarray, foreground: np.ndarray) -> np.ndarray:
    """Same / different / no neighbour on box pixels; background pixels black."""
    rgb = np.zeros(values.shape + (3,), dtype=np.uint8)
    for value, colour in TRI_STATE.items():
        rgb[(values == value) & (foreground | (value == -1))] = colour
    return rgb


def panels(sample) -> list[tuple[str, np.ndarray]]:
    mask = sample["mask"]
    rng = sample["range_image"][0]
    instance = sample["target/instance"]
    fg = instance >= 0
    box = sample["target/box"]
    rel = sample["target/box_relative"]
    offset = np.hypot(rel[0], rel[1])
    n_points = sample["target/n_points"].astype(np.float64)
    return [
        ("range_image[range] (log, 2-80 m)", colour_scalar(np.log(np.maximum(rng, 1e-3)), mask, np.log(2), np.log(80))),
        ("target/class (0 background, 1 Car, 2 Pedestrian, 3 Cyclist; grey: ignore)", colour_labels(sample["target/class"].astype(np.int64), mask)),
        ("target/instance (one colour per box; black: none)", colour_labels(np.where(fg, instance % 5 + 1, 0), mask)),
        ("target/top_same (box pixels: green same, red different; grey: no neighbour)", colour_tri_state(sample["target/top_same"], fg)),
        ("target/left_same (box pixels: green same, red different; grey: no neighbour)", colour_tri_state(sample["target/left_same"], fg)),
        ("target/n_points (log, 1 - max)", colour_scalar(np.log(np.maximum(n_points, 1)), fg, 0.0, np.log(max(n_points.max(), 2)))),
        ("target/box[heading] (-pi..pi)", colour_scalar(box[6], fg, -np.pi, np.pi)),
        ("target/box_relative |dx, dy| (0-3 m)", colour_scalar(offset, fg, 0.0, 3.0)),
    ]


def labelled(title: str, rgb: np.ndarray) -> np.ndarray:
    big = cv2.resize(rgb, (rgb.shape[1] * 2, rgb.shape[0] * ROW_SCALE), interpolation=cv2.INTER_NEAREST)
    bar = np.full((26, big.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(bar, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, big])


def draw(sample) -> np.ndarray:
    return np.vstack([labelled(title, rgb) for title, rgb in panels(sample)])


def main(out: str = str(REPO / "docs" / "img" / "targets_kitti.png")) -> None:
    sample, name = load()
    picture = draw(sample)
    cv2.imwrite(out, picture[..., ::-1])
    print(f"wrote {out}: {picture.shape[1]}x{picture.shape[0]} px, {name}")


if __name__ == "__main__":
    main(*sys.argv[1:2])
