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


def test_equal_iou_goes_to_the_first_prediction_as_the_official_hungarian():
    # Two predictions of the same box, one turned by pi: the same 3D IoU (0.780902 quantised) with the label.
    # The official Hungarian (hungarian.cc) gives a tie to the first prediction of the frame, whatever the scores:
    # at cut-offs <= 0.45 both survive and the first (score 0.455, right heading) matches: TP 1 with heading
    # accuracy 1, FP 1; at 0.46 .. 0.90 only the turned one: TP 1, heading accuracy 0. Best precision at
    # recall 1: AP max(0.5, 1) = 1, APH max(0.5, 0) = 0.5.
    gt = np.array([GT_CAR])
    ahead = [12.2, 3.1, 0.05, 4.5, 1.9, 1.6, 0.0]
    turned = [12.2, 3.1, 0.05, 4.5, 1.9, 1.6, np.pi]
    result = waymo_detection(np.array([ahead, turned]), [1, 1], [0.455, 0.905], [0, 0], gt, [1], [0], [1])
    assert result[VEH_L1]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert result[VEH_L1]["APH"] == pytest.approx(0.5, abs=1e-6)
    # Listed the other way round, the turned one is first and takes the tie: APH 0 at every cut-off.
    result = waymo_detection(np.array([turned, ahead]), [1, 1], [0.905, 0.455], [0, 0], gt, [1], [0], [1])
    assert result[VEH_L1]["APH"] == pytest.approx(0.0, abs=1e-6)


def _decoded_with_a_flat_box() -> np.ndarray:
    """``detect`` on two foreground pixels: one regresses the label box, one a negative width (decoded as width 0)."""
    from rangekit.decode import detect

    range_image = np.zeros((8, 1, 2), np.float32)
    range_image[[0, 5], 0, 0], range_image[[0, 5], 0, 1] = 12.0, 30.0  # range and x; y, z, azimuth 0
    regression = np.zeros((7, 1, 2), np.float32)
    regression[:, 0, 0] = [0.0, 3.0, 0.0, 4.5, 1.9, 1.6, 0.0]
    regression[:, 0, 1] = [0.0, 0.0, 0.0, 4.5, -0.3, 1.6, 0.0]
    outputs = {"class_scores": np.array([[[0.9, 0.95]]], np.float32), "top_same": np.zeros((1, 2), np.float32),
               "left_same": np.zeros((1, 2), np.float32), "box_relative": regression}
    found = detect(outputs, range_image, np.ones((1, 2), bool), full_sweep=False)
    assert found["boxes"][0, 4] == 0.0  # the flat box scores 0.95, the good one 0.9
    return found["boxes"]


def test_flat_detections_are_false_positives_for_waymo():
    # The official op takes any box; a prediction with an extent <= 1 cm has IoU 0 (iou.cc), so it is a FP.
    # Cut-offs <= 0.90: TP 1, FP 1, precision 0.5 at recall 1; above: recall 0. AP = APH = 0.5.
    boxes = _decoded_with_a_flat_box()
    result = waymo_detection(boxes, [1, 1], [0.95, 0.9], [0, 0], np.array([GT_CAR]), [1], [0], [1])
    assert result[VEH_L1]["AP"] == pytest.approx(0.5, abs=1e-6)
    assert result[VEH_L1]["APH"] == pytest.approx(0.5, abs=1e-6)


def test_flat_detections_are_false_positives_for_kitti():
    # The devkit's overlap of a box of zero area is 0, so the flat detection is a FP: one threshold (0.9),
    # TP 1 and FP 1 there, precision 0.5; the curve reads 0.5 at every recall step.
    boxes = _decoded_with_a_flat_box()
    result = kitti_detection(boxes, ["Car", "Car"], [0.95, 0.9], [0, 0], np.array([GT_CAR]), ["Car"], [0],
                             gt_difficulty=[0], recall_sampling="curve")
    assert result["Car/bev/easy/R40"] == pytest.approx(0.5)
    assert result["Car/3d/easy/R11"] == pytest.approx(0.5)


def test_huge_boxes_overlap_nothing_as_in_the_official_iou():
    # iou.cc: ComputeIoU returns 0 when any extent of either box is >= 1e6 m, so even a prediction equal to
    # such a box is a FP and the box a FN: AP 0.
    huge = np.array([[12.0, 3.0, 0.0, 2.0e6, 1.9, 1.6, 0.0]])
    result = waymo_detection(huge, [1], [0.9], [0], huge, [1], [0], [1])
    assert result[VEH_L1] == {"AP": 0.0, "APH": 0.0}
