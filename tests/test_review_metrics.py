"""Review of rangekit.metrics against the official rules (waymo-open-dataset metrics/, KITTI evaluate_object.cpp).

Each expected value is worked out by hand from the official rule named in the test.
"""
from __future__ import annotations

import numpy as np
import pytest

from rangekit.metrics import kitti_detection, waymo_detection

VEH_L1 = "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1"
GT_CAR = [12.0, 3.0, 0.0, 4.5, 1.9, 1.6, 0.0]


def test_frames_far_apart_in_id_never_match():
    # The official op groups objects by their int64 frame id: a prediction in frame 2**61 is never
    # matched to a box in frame 0, so the only box is a FN and the prediction a FP: AP = APH = 0.
    gt = np.array([GT_CAR])
    result = waymo_detection(gt, [1], [0.9], np.array([2**61], np.int64), gt, [1], np.array([0], np.int64), [1])
    assert result[VEH_L1] == {"AP": 0.0, "APH": 0.0}
