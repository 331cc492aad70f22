"""Store simulated scans in KITTI's object layout: velodyne scans, label_2 files, calib files.

``ROOT/training/velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance),
``label_2/NNNNNN.txt`` (KITTI's 15-field rows: camera-frame bottom-centre
location, dimensions h w l, rotation_y, alpha, the 2D box in image_2
projected with P2 and clipped to the 1242 x 375 image, truncation and
occlusion) and ``calib/NNNNNN.txt`` (P0..P3, R0_rect, Tr_velo_to_cam,
Tr_imu_to_velo). As in KITTI, only objects inside the camera's view get a
label. ``rangekit.io.kitti.read_labels`` of what is written gives back the
simulator's velodyne-frame boxes up to the 2-decimal rounding of the format.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable

import numpy as np

from ..atomic import write_atomic
from ..boxes import Boxes, box_corners
from ..io.kitti import KittiCalib
from .simulate import SimScan

IMAGE_SIZE = (1242, 375)
"""KITTI image_2 width and height, pixels."""

_MIN_DEPTH = 0.1  # m: every corner must be this far in front of the camera to be projected
# Occlusion levels from the share of an object's rays that reach it first (KITTI: 0 fully visible,
# 1 partly occluded, 2 largely occluded).
_OCCLUSION_VISIBLE = (0.8, 0.4)


def typical_calib() -> KittiCalib:
    """KITTI's published calibration of the 2011-09-26 recordings (cameras 0..3, velodyne, IMU)."""
    focal, cu, cv = 7.215377e02, 6.095593e02, 1.728540e02
    projections = {}
    for name, (tx, ty, tz) in {
        "P0": (0.0, 0.0, 0.0),
        "P1": (-3.875744e02, 0.0, 0.0),
        "P2": (4.485728e01, 2.163791e-01, 2.745884e-03),
        "P3": (-3.395242e02, 2.199936e00, 2.729905e-03),
    }.items():
        projections[name] = np.array([[focal, 0.0, cu, tx], [0.0, focal, cv, ty], [0.0, 0.0, 1.0, tz]])
    rect = np.eye(4)
    rect[:3, :3] = [
        [9.999239e-01, 9.837760e-03, -7.445048e-03],
        [-9.869795e-03, 9.999421e-01, -4.278459e-03],
        [7.402527e-03, 4.351614e-03, 9.999631e-01],
    ]
    velo_to_cam = np.eye(4)
    velo_to_cam[:3] = [
        [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
        [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
        [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
    ]
    imu_to_velo = np.eye(4)
    imu_to_velo[:3] = [
        [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01],
        [-7.854027e-04, 9.998898e-01, -1.482298e-02, 3.195559e-01],
        [2.024406e-03, 1.482454e-02, 9.998881e-01, -7.997231e-01],
    ]
    return KittiCalib(P=projections, R0_rect=rect, Tr_velo_to_cam=velo_to_cam, Tr_imu_to_velo=imu_to_velo)


def format_calib(calib: KittiCalib) -> str:
    """The text of a KITTI object ``calib/*.txt`` file."""
    rows = [(name, calib.P[name]) for name in ("P0", "P1", "P2", "P3") if name in calib.P]
    rows += [("R0_rect", calib.R0_rect[:3, :3]), ("Tr_velo_to_cam", calib.Tr_velo_to_cam[:3])]
    if calib.Tr_imu_to_velo is not None:
        rows.append(("Tr_imu_to_velo", calib.Tr_imu_to_velo[:3]))
    return "".join(f"{name}: " + " ".join(f"{v:.12e}" for v in np.ravel(m)) + "\n" for name, m in rows) + "\n"


def label_rows(boxes: Boxes, calib: KittiCalib, image_size: tuple[int, int] = IMAGE_SIZE) -> tuple[list[str], np.ndarray]:
    """KITTI ``label_2`` rows for the boxes the camera sees, and the box index of each row.

    ``boxes`` are velodyne-frame boxes from :func:`rangekit.synth.simulate`
    (attrs ``num_points`` and ``visible_fraction``). A box gets a row when
    all its corners lie in front of the camera, its projected 2D box
    overlaps the image and at least one of its returns survived.
    """
    if len(boxes) == 0:
        return [], np.zeros(0, dtype=np.int64)
    width, height = image_size
    to_rect = calib.velo_to_rect
    corners = box_corners(boxes.params) @ to_rect[:3, :3].T + to_rect[:3, 3]  # (M, 8, 3)
    centre = boxes.centers @ to_rect[:3, :3].T + to_rect[:3, 3]
    uvw = np.concatenate([corners, np.ones(corners.shape[:2] + (1,))], axis=2) @ calib.P2.T
    in_front = corners[..., 2].min(axis=1) >= _MIN_DEPTH
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:3]
    full = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    clipped = np.clip(full, 0.0, [width - 1, height - 1, width - 1, height - 1])
    clipped_area = np.clip(clipped[:, 2] - clipped[:, 0], 0, None) * np.clip(clipped[:, 3] - clipped[:, 1], 0, None)
    seen = boxes.attrs["num_points"] > 0
    labelled = np.flatnonzero(in_front & (clipped[:, 2] - clipped[:, 0] >= 1) & (clipped[:, 3] - clipped[:, 1] >= 1) & seen)

    rows = []
    for m in labelled:
        full_area = (full[m, 2] - full[m, 0]) * (full[m, 3] - full[m, 1])
        truncation = 1.0 - clipped_area[m] / full_area
        visible = boxes.attrs["visible_fraction"][m]
        occlusion = 0 if visible >= _OCCLUSION_VISIBLE[0] else (1 if visible >= _OCCLUSION_VISIBLE[1] else 2)
        length, box_width, box_height, heading = boxes.params[m, 3:7]
        axis = to_rect[:3, :3] @ [math.cos(heading), math.sin(heading), 0.0]
        rotation_y = _wrap(math.atan2(-axis[2], axis[0]))
        alpha = _wrap(rotation_y - math.atan2(centre[m, 0], centre[m, 2]))
        bottom = centre[m] + [0.0, box_height / 2.0, 0.0]  # the camera's y axis points down
        values = [truncation, alpha, *clipped[m], box_height, box_width, length, *bottom, rotation_y]
        text = [f"{_round2(v):.2f}" for v in values]
        rows.append(" ".join([str(boxes.class_names[m]), text[0], str(occlusion), *text[1:]]))
    return rows, labelled


def write_kitti(
    root: str | Path,
    scans: Iterable[SimScan],
    calib: KittiCalib | None = None,
    first_index: int = 0,
) -> list[str]:
    """Write ``scans`` as frames ``first_index``, ... of ``ROOT/training``; returns the frame ids.

    ``calib`` defaults to :func:`typical_calib`. Every file is written
    beside its target and renamed into place, so a crash leaves no partial file.
    """
    calib = typical_calib() if calib is None else calib
    split = Path(root) / "training"
    folders = {name: split / name for name in ("velodyne", "label_2", "calib")}
    for folder in folders.values():
        folder.mkdir(parents=True, exist_ok=True)
    calib_text = format_calib(calib).encode()
    frame_ids = []
    for offset, scan in enumerate(scans):
        frame_id = f"{first_index + offset:06d}"
        rows, _ = label_rows(scan.boxes, calib)
        write_atomic(folders["velodyne"] / f"{frame_id}.bin", scan.points.astype("<f4").tobytes())
        write_atomic(folders["label_2"] / f"{frame_id}.txt", "".join(row + "\n" for row in rows).encode())
        write_atomic(folders["calib"] / f"{frame_id}.txt", calib_text)
        frame_ids.append(frame_id)
    return frame_ids


def _round2(value: float) -> float:
    """Round to 2 decimals with no negative zero, as KITTI prints."""
    return round(float(value), 2) + 0.0


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
