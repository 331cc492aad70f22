"""Draw docs/img/hough_kitti_000000.png: the Hough accumulator of KITTI frame 000000 with its lasers marked.

Needs the real KITTI frame (``../shared/data/kitti`` beside the checkout, or
``RANGEKIT_SHARED_DATA``).

    python docs/gen_hough_figure.py [OUT.png]
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from rangekit.calibration.hough import hough_estimate
from rangekit.calibration.plot import write_accumulator_png
from rangekit.io.kitti import read_velodyne

REPO = Path(__file__).resolve().parents[1]
SCAN = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data")) / "kitti/training/velodyne/000000.bin"


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / "docs/img/hough_kitti_000000.png"
    points = read_velodyne(SCAN)
    result = hough_estimate(points)
    title = f"KITTI training/000000: {len(points)} points, {result.intrinsics.num_lasers} lasers"
    write_accumulator_png(out, result.accumulator, result.intrinsics, title)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
