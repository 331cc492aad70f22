"""Compare waymo_detection with the official tool's published figures on its own test files.

``compute_detection_metrics_main.cc`` of waymo-open-dataset lists the AP / APH it
prints for ``metrics/tools/fake_predictions.bin`` and ``fake_ground_truths.bin``
(serialised ``Objects`` protos). This reads both files with rangekit's protobuf
wire reader, sets the ground truth's difficulty as that tool does (boxes with no
lidar point dropped; an unset level is LEVEL_2 at <= 5 points, else LEVEL_1),
groups objects by (context_camera, timestamp) frame, runs ``waymo_detection`` and
prints every breakdown with the official value and the difference.

    python bench/check_waymo_official.py PATH/TO/waymo-open-dataset/src/waymo_open_dataset/metrics/tools
"""
from __future__ import annotations

import argparse
import struct
import sys
from pathlib import Path

import numpy as np

from rangekit.io.waymo.wire import as_bytes, as_double, as_int, as_str, group_fields
from rangekit.metrics import waymo_detection

OFFICIAL = {  # (AP, APH) as listed in compute_detection_metrics_main.cc
    "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1": (0.208277, 0.162823), "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2": (0.20542, 0.160523),
    "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_1": (0.129258, 0.0984962), "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_2": (0.125136, 0.0953438),
    "OBJECT_TYPE_TYPE_SIGN_LEVEL_1": (0.0926278, 0.0635938), "OBJECT_TYPE_TYPE_SIGN_LEVEL_2": (0.067927, 0.0466355),
    "OBJECT_TYPE_TYPE_CYCLIST_LEVEL_1": (0.0, 0.0), "OBJECT_TYPE_TYPE_CYCLIST_LEVEL_2": (0.0, 0.0),
    "RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_1": (0.154727, 0.129927), "RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_2": (0.154727, 0.129927),
    "RANGE_TYPE_VEHICLE_[30, 50)_LEVEL_1": (0.27302, 0.230956), "RANGE_TYPE_VEHICLE_[30, 50)_LEVEL_2": (0.270492, 0.228818),
    "RANGE_TYPE_VEHICLE_[50, +inf)_LEVEL_1": (0.218596, 0.155501), "RANGE_TYPE_VEHICLE_[50, +inf)_LEVEL_2": (0.212188, 0.150963),
    "RANGE_TYPE_PEDESTRIAN_[0, 30)_LEVEL_1": (0.19352, 0.155428), "RANGE_TYPE_PEDESTRIAN_[0, 30)_LEVEL_2": (0.19352, 0.155428),
    "RANGE_TYPE_PEDESTRIAN_[30, 50)_LEVEL_1": (0.144201, 0.103131), "RANGE_TYPE_PEDESTRIAN_[30, 50)_LEVEL_2": (0.134931, 0.0966024),
    "RANGE_TYPE_PEDESTRIAN_[50, +inf)_LEVEL_1": (0.0985548, 0.0779858), "RANGE_TYPE_PEDESTRIAN_[50, +inf)_LEVEL_2": (0.0960544, 0.075891),
    "RANGE_TYPE_SIGN_[0, 30)_LEVEL_1": (0.106175, 0.0716929), "RANGE_TYPE_SIGN_[0, 30)_LEVEL_2": (0.0651952, 0.0439717),
    "RANGE_TYPE_SIGN_[30, 50)_LEVEL_1": (0.15528, 0.117763), "RANGE_TYPE_SIGN_[30, 50)_LEVEL_2": (0.13587, 0.103042),
    "RANGE_TYPE_SIGN_[50, +inf)_LEVEL_1": (0.075276, 0.0507518), "RANGE_TYPE_SIGN_[50, +inf)_LEVEL_2": (0.0596342, 0.040206),
    **{f"RANGE_TYPE_CYCLIST_{r}_LEVEL_{lv}": (0.0, 0.0) for r in ("[0, 30)", "[30, 50)", "[50, +inf)") for lv in (1, 2)},
}

_BOX_FIELDS = {1: 0, 2: 1, 3: 2, 5: 3, 4: 4, 6: 5, 7: 6}  # proto field -> x, y, z, length, width, height, heading


def read_objects(path: Path) -> dict[str, np.ndarray]:
    """An ``Objects`` file as arrays: box (N, 7), type, score, difficulty, points, frame key."""
    boxes, kinds, scores, levels, points, keys = [], [], [], [], [], []
    for wire, value in group_fields(memoryview(path.read_bytes())).get(1, []):
        obj = group_fields(as_bytes(wire, value, 1))
        label = group_fields(as_bytes(*obj[1][0], 1)) if 1 in obj else {}
        box = np.zeros(7)
        if 1 in label:
            for field, entries in group_fields(as_bytes(*label[1][0], 1)).items():
                if field in _BOX_FIELDS:
                    box[_BOX_FIELDS[field]] = as_double(*entries[-1], field)
        boxes.append(box)
        kinds.append(as_int(*label[3][-1], 3) if 3 in label else 0)
        levels.append(as_int(*label[5][-1], 5) if 5 in label else 0)
        points.append(as_int(*label[7][-1], 7) if 7 in label else 0)
        scores.append(struct.unpack("<f", obj[2][-1][1])[0] if 2 in obj else 1.0)
        context = as_str(*obj[4][-1], 4) if 4 in obj else ""
        camera = as_int(*obj[6][-1], 6) if 6 in obj else 0
        keys.append(f"{context}_{camera}/{as_int(*obj[5][-1], 5) if 5 in obj else 0}")
    return {"box": np.array(boxes).reshape(-1, 7), "type": np.array(kinds), "score": np.array(scores, np.float32),
            "level": np.array(levels), "points": np.array(points), "key": np.array(keys)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tools", type=Path, help="waymo-open-dataset's src/waymo_open_dataset/metrics/tools folder")
    args = parser.parse_args()
    pred = read_objects(args.tools / "fake_predictions.bin")
    gt = read_objects(args.tools / "fake_ground_truths.bin")
    keep = gt["points"] > 0
    gt = {k: v[keep] for k, v in gt.items()}
    level = np.where(gt["level"] == 0, np.where(gt["points"] <= 5, 2, 1), gt["level"])
    frames = {key: i for i, key in enumerate(sorted(set(pred["key"]) | set(gt["key"])))}
    result = waymo_detection(pred["box"], pred["type"], pred["score"], np.array([frames[k] for k in pred["key"]], np.int64),
                             gt["box"], gt["type"], np.array([frames[k] for k in gt["key"]], np.int64), level)
    print(f"{len(pred['box'])} predictions, {len(gt['box'])} boxes, {len(frames)} frames")
    worst = 0.0
    for name, (ap, aph) in OFFICIAL.items():
        ours = result[name]
        diff = max(abs(ours["AP"] - ap), abs(ours["APH"] - aph))
        worst = max(worst, diff)
        print(f"{name:42s} AP {ours['AP']:.6f} (official {ap:.6f})  APH {ours['APH']:.6f} (official {aph:.6f})  diff {diff:.2e}")
    print(f"largest difference: {worst:.2e}")
    return 0 if worst <= 1e-3 else 1


if __name__ == "__main__":
    sys.exit(main())
