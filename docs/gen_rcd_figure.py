"""Draw docs/img/rcd_fields.png: RCD receptive fields on a range image (the seed paper's Figure 1).

A real KITTI scan (``../shared/data/kitti``, frame 1) when present, else the shipped
fixture; intrinsics estimated from the scan (or the fixture's true ones); the
front 180 degrees of a 2048-column image, rows stretched 4x so the 64 lasers are
visible. Five pixels from near to far (``rangekit.rcd.default_pixels``) show their
8 x 8 grids (lambda = 0.5 m) shrinking with range.

    python docs/gen_rcd_figure.py [OUT.png]
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import cv2
import numpy as np

from rangekit import rcd
from rangekit.assembly import assemble
from rangekit.conventions import CHANNEL_INDEX
from rangekit.io.kitti import KittiDataset
from rangekit.sensor import LaserIntrinsics
from rangekit.viz import turbo

REPO = Path(__file__).resolve().parents[1]
SHARED_KITTI = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data")) / "kitti"
ROW_SCALE = 4
NOMINAL_WIDTH = 0.5  # lambda, metres: small enough that the near grids stay mostly on the image
COLOURS = ((255, 255, 255), (255, 64, 255), (64, 255, 255), (255, 255, 64), (255, 128, 0))


def load() -> tuple[np.ndarray, np.ndarray, LaserIntrinsics, str]:
    if (SHARED_KITTI / "training" / "velodyne" / "000001.bin").exists():
        from rangekit.calibration.hough import estimate_intrinsics

        frame = KittiDataset(SHARED_KITTI)[1]
        intrinsics, name = estimate_intrinsics([frame.points]), "KITTI training 000001"
    else:
        frame = KittiDataset(REPO / "fixtures" / "kitti")[1]
        intrinsics, name = LaserIntrinsics.from_json(REPO / "fixtures" / "kitti" / "intrinsics_true.json"), "fixture 000001"
    image = assemble(frame, intrinsics, width=2048, fov="front180")
    return image.tensor, image.mask, intrinsics, name


def draw(tensor: np.ndarray, mask: np.ndarray, intrinsics: LaserIntrinsics) -> np.ndarray:
    """RGB picture: range in turbo (black where empty), each field's taps and centre."""
    height, width = mask.shape
    rng = tensor[CHANNEL_INDEX["range"]]
    rgb = np.zeros((height, width, 3), dtype=np.uint8)
    rgb[mask] = turbo(np.log(rng[mask]), np.log(2.0), np.log(80.0))
    big = cv2.resize(rgb, (width, height * ROW_SCALE), interpolation=cv2.INTER_NEAREST)
    resolution = rcd.AngularResolution(rcd.horizontal_resolution(2048), rcd.vertical_resolution(intrinsics.inclination))
    pixels = rcd.default_pixels(rng, mask, 5)
    ranges = rng[pixels[:, 0], pixels[:, 1]].astype(np.float64)
    taps = rcd.receptive_field(pixels, ranges, resolution, nominal_width=NOMINAL_WIDTH)
    for k, (grid, (row, col), r) in enumerate(zip(taps, pixels, ranges)):
        colour = COLOURS[k % len(COLOURS)]
        at = np.round(grid * [1, ROW_SCALE]).astype(np.int32).reshape(8, 8, 2)
        for line in (*at, *at.transpose(1, 0, 2)):  # the grid's rows and columns
            cv2.polylines(big, [np.ascontiguousarray(line)], False, colour, 1, cv2.LINE_AA)
        for u, v in at.reshape(-1, 2):
            cv2.circle(big, (int(u), int(v)), 3, colour, -1, cv2.LINE_AA)
        centre = (int(col + 0.5), int((row + 0.5) * ROW_SCALE))
        cv2.drawMarker(big, centre, (255, 255, 0), cv2.MARKER_CROSS, 14, 2)
        for thickness, ink in ((4, (0, 0, 0)), (1, colour)):  # outlined, legible on any colour
            cv2.putText(big, f"{r:.0f} m", (centre[0] + 8, centre[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.6, ink, thickness, cv2.LINE_AA)
    return big


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / "docs" / "img" / "rcd_fields.png"
    tensor, mask, intrinsics, name = load()
    picture = draw(tensor, mask, intrinsics)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), picture[:, :, ::-1])
    print(f"wrote {out} from {name}: {picture.shape[1]} x {picture.shape[0]} px")


if __name__ == "__main__":
    main()
