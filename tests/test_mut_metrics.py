"""Mutation survivors of rangekit/metrics/*.py (bench/mutation.py), killed by behaviour tests.

Expected values follow the devkit's rules by hand (evaluate_object.cpp; docs/metrics.md).
"""
from __future__ import annotations

import numpy as np
import pytest

from rangekit.metrics import kitti_detection

CAR_BOX = [10.0, 0.0, 0.0, 4.0, 1.8, 1.5, 0.0]


def test_kitti_a_detection_of_another_class_never_takes_a_box_from_the_class():
    # One moderate Car (100 px high). Two detections on it: a Car scored 0.5 and a higher-scored Pedestrian
    # 30 px high. For the Car class the devkit gives that Pedestrian ignored_det = -1 at moderate (taller than
    # the 25 px minimum, another class) and skips it, so the Car detection is the one true positive:
    # precision [1, 0, ..., 0] at the 41 recall steps, R11 = 1/11 (R40 skips step 0: 0).
    boxes = np.array([CAR_BOX, CAR_BOX])
    result = kitti_detection(
        boxes, ["Car", "Pedestrian"], np.array([0.5, 0.9]), np.zeros(2, np.int64),
        boxes[:1], ["Car"], np.zeros(1, np.int64),
        pred_bbox=np.array([[0.0, 0.0, 50.0, 100.0], [0.0, 0.0, 20.0, 30.0]]),
        gt_bbox=np.array([[0.0, 0.0, 50.0, 100.0]]), gt_occlusion=np.zeros(1, np.int64), gt_truncation=np.zeros(1),
    )
    for metric in ("bev", "3d"):
        assert result[f"Car/{metric}/moderate/R11"] == pytest.approx(1 / 11)
        assert result[f"Car/{metric}/hard/R11"] == pytest.approx(1 / 11)
