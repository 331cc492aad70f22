"""Mutation survivors of rangekit/metrics/*.py (bench/mutation.py), killed by behaviour tests.

Expected values follow the devkit's rules by hand (evaluate_object.cpp; docs/metrics.md).
"""
from __future__ import annotations

import numpy as np
import pytest

from rangekit.box_iou import bev_iou
from rangekit.errors import InputError
from rangekit.metrics import kitti_detection, waymo_detection
from rangekit.metrics.matching import max_weight_matching
from rangekit.metrics.pairs import same_group_overlaps
from rangekit.metrics.predictions import read_predictions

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


def _vehicle_ap(pred_boxes, pred_scores, gt_boxes) -> dict[str, float]:
    pred_boxes, gt_boxes = np.array(pred_boxes, dtype=np.float64), np.array(gt_boxes, dtype=np.float64)
    n, m = len(pred_boxes), len(gt_boxes)
    result = waymo_detection(pred_boxes, np.ones(n, np.int64), np.array(pred_scores, dtype=np.float32),
                             np.zeros(n, np.int64), gt_boxes, np.ones(m, np.int64), np.zeros(m, np.int64),
                             np.ones(m, np.int64))
    return result["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1"]


def test_waymo_predictions_scored_below_the_first_nonzero_cutoff_count_at_cutoff_zero():
    # Scores in [0, 0.01) pass only the 0.0 cut-off, and there they are detections like any other.
    # A perfect prediction scored 0.005: at cut-off 0.0 tp 1, fp 0 (precision 1, recall 1); above it recall 0
    # (precision 1 by definition): AP = APH = 1 (to the float32 sum over 0.05 recall steps).
    box = [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    result = _vehicle_ap([box], [0.005], [box])
    assert result["AP"] == pytest.approx(1.0, abs=1e-6)
    assert result["APH"] == pytest.approx(1.0, abs=1e-6)
    # A second, false prediction far away, also scored 0.005: at cut-off 0.0 precision 1/2 at recall 1, above it
    # recall 0: the envelope is 1/2 over recalls (0, 1], AP = APH = 0.5.
    far = [60.0, 30.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    result = _vehicle_ap([box, far], [0.005, 0.005], [box])
    assert result["AP"] == pytest.approx(0.5, abs=1e-6)
    assert result["APH"] == pytest.approx(0.5, abs=1e-6)


def test_max_weight_matching_is_exact_for_weights_beyond_float64_integers():
    # float64 holds every integer only up to 2^53; these weights differ by units above 2^60. The six
    # assignments' totals (rows 0, 1, 2 to columns): (2, 0, 1) 2^60 + 8, (2, 1, 0) 2^60 + 7, (0, 2, 1) 2^60 + 6,
    # (1, 2, 0) 2^60 + 5, (0, 1, 2) 6, (1, 0, 2) 6: the first is the one maximum.
    big = 2**60
    weights = np.array([[2, 1, big + 3], [3, 2, big + 2], [2, 2, 2]], dtype=np.int64)
    assert max_weight_matching(weights).tolist() == [2, 0, 1]


def test_same_group_overlaps_over_many_groups_split_into_chunks_finds_every_pair():
    # 200 frames of 20 boxes 10 m apart, the same boxes on both sides: (20 * g)^2 entries pass 2^16 past
    # g = 12 frames, so the frames are overlapped in several chunks. Each box overlaps only its twin (IoU 1).
    frames, per_frame = 200, 20
    k = np.arange(per_frame)
    one_frame = np.column_stack([10.0 * k, np.zeros(per_frame), np.zeros(per_frame),
                                 np.full(per_frame, 4.0), np.full(per_frame, 2.0), np.full(per_frame, 1.5),
                                 np.zeros(per_frame)])
    boxes = np.tile(one_frame, (frames, 1))
    group = np.repeat(np.arange(frames), per_frame)
    i, j, value = same_group_overlaps(boxes, boxes, group, group, bev_iou)
    assert i.tolist() == list(range(frames * per_frame))
    assert j.tolist() == list(range(frames * per_frame))
    assert np.allclose(value, 1.0, atol=1e-12)


def test_predictions_with_negative_headings_are_read_and_a_negative_size_is_refused(tmp_path):
    # Headings are angles (any sign); only the length, width and height must not be negative.
    boxes = np.array([[10.0, 2.0, -1.0, 4.0, 1.8, 1.5, -2.5], [20.0, -3.0, -1.0, 0.8, 0.6, 1.7, -0.1]])
    np.savez(tmp_path / "000000.npz", boxes=boxes, scores=np.array([0.9, 0.4]), classes=np.array([1, 2]))
    (frame,) = read_predictions(tmp_path, ["000000"])
    assert frame.boxes.tolist() == boxes.tolist()
    assert frame.scores.tolist() == [0.9, 0.4] and frame.classes.tolist() == [1, 2]
    boxes[1, 4] = -0.6
    np.savez(tmp_path / "000000.npz", boxes=boxes, scores=np.array([0.9, 0.4]), classes=np.array([1, 2]))
    with pytest.raises(InputError, match=r"1 detections with a non-finite value or negative size \(first: row 1\)"):
        read_predictions(tmp_path, ["000000"])


def test_waymo_a_prediction_scored_1_is_alone_at_the_1_0_cutoff():
    # The cut-offs end 0.99, 1.0: a true positive scored 1.0 passes the 1.0 cut-off, a false one scored 0.995
    # does not. At 1.0: precision 1, recall 1 (at 0.99 and below: 1/2, recall 1): the envelope is 1, AP = 1.
    box = [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    far = [60.0, 30.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    result = _vehicle_ap([box, far], [1.0, 0.995], [box])
    assert result["AP"] == pytest.approx(1.0, abs=1e-6)
