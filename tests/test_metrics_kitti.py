"""KITTI AP on hand-computed cases (rules of the devkit's evaluate_object.cpp; docs/metrics.md)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rangekit.errors import ConfigError, InputError
from rangekit.metrics import kitti_detection

CAR = (4.0, 1.8, 1.5)
TALL = (0.0, 0.0, 50.0, 100.0)  # a 100 px high image box: every difficulty's minimum height


def cars(n: int) -> np.ndarray:
    """n boxes 10 m apart on a grid (no two overlap)."""
    i = np.arange(n)
    return np.column_stack([5 + 10.0 * (i % 10), -40 + 10.0 * (i // 10), np.zeros(n), np.tile(CAR, (n, 1)), np.zeros(n)])


def run(pred, pred_names, scores, gt, gt_names, *, occlusion=None, pred_bbox=None, gt_bbox=None, **extra):
    n, m = len(pred), len(gt)
    return kitti_detection(
        pred, pred_names, np.asarray(scores, dtype=np.float64), np.zeros(n, np.int64), gt, gt_names, np.zeros(m, np.int64),
        pred_bbox=np.tile(TALL, (n, 1)) if pred_bbox is None else pred_bbox,
        gt_bbox=np.tile(TALL, (m, 1)) if gt_bbox is None else gt_bbox,
        gt_occlusion=np.zeros(m, np.int64) if occlusion is None else occlusion, gt_truncation=np.zeros(m), **extra,
    )


def perfect(n: int) -> dict[str, float]:
    gt = cars(n)
    return run(gt, ["Car"] * n, np.linspace(0.99, 0.5, n), gt, ["Car"] * n)


@pytest.mark.parametrize(
    "n, r40, r11",
    [
        # The devkit picks one threshold per recall step of 1/40 it reaches: with n < 40 boxes every TP
        # is one threshold and the curve has only n points (precision 0 beyond), so AP stays low.
        (1, 0.0, 1 / 11),  # precision [1, 0, ...]: R40 skips point 0, R11 takes points 0, 4, ..., 40
        (40, 39 / 40, 10 / 11),  # 40 points: 0..39 are 1, point 40 is 0
        (80, 1.0, 1.0),  # 80 boxes: every other TP is a threshold, 41 points
    ],
)
def test_r40_and_r11_of_perfect_detections(n, r40, r11):
    result = perfect(n)
    for metric in ("bev", "3d", "image"):
        assert result[f"Car/{metric}/moderate/R40"] == pytest.approx(r40)
        assert result[f"Car/{metric}/moderate/R11"] == pytest.approx(r11)


def test_one_false_positive_above_all_true_positives():
    # 80 TPs below one FP: at the k-th threshold precision is (k + 1) / (k + 2), rising, so the
    # monotone envelope is the last point's 80 / 81 everywhere.
    gt = cars(80)
    pred = np.concatenate([gt, [[200, 200, 0, *CAR, 0]]])
    result = run(pred, ["Car"] * 81, np.r_[np.linspace(0.9, 0.5, 80), 0.95], gt, ["Car"] * 80)
    assert result["Car/bev/moderate/R40"] == pytest.approx(80 / 81)
    assert result["Car/3d/hard/R11"] == pytest.approx(80 / 81)


def _with_extra_box(name: str, detected_as: str) -> dict[str, float]:
    """80 detected cars plus one box of class ``name``, detected (highest score) as ``detected_as``."""
    gt = np.concatenate([cars(80), [[200, 200, 0, *CAR, 0]]])
    scores = np.r_[np.linspace(0.9, 0.5, 80), 0.95]
    return run(gt, ["Car"] * 80 + [detected_as], scores, gt, ["Car"] * 80 + [name])


def test_van_is_ignored_for_car():
    assert _with_extra_box("Van", "Car")["Car/bev/moderate/R40"] == pytest.approx(1.0)  # neither TP nor FP
    assert _with_extra_box("Truck", "Car")["Car/bev/moderate/R40"] == pytest.approx(80 / 81)  # not a neighbour: FP
    # An undetected Van is no FN either: 40 cars found, 40 Vans missed still give the 40-box figure.
    gt = cars(80)
    result = run(gt[:40], ["Car"] * 40, np.linspace(0.9, 0.5, 40), gt, ["Car"] * 40 + ["Van"] * 40)
    assert result["Car/bev/moderate/R40"] == pytest.approx(39 / 40)


def test_person_sitting_is_ignored_for_pedestrian():
    gt = np.concatenate([cars(80), [[200, 200, 0, *CAR, 0]]])
    gt[:, 3:6] = (0.8, 0.8, 1.7)
    scores = np.r_[np.linspace(0.9, 0.5, 80), 0.95]
    sitting = run(gt, ["Pedestrian"] * 81, scores, gt, ["Pedestrian"] * 80 + ["Person_sitting"])
    cyclist = run(gt, ["Pedestrian"] * 81, scores, gt, ["Pedestrian"] * 80 + ["Cyclist"])
    assert sitting["Pedestrian/3d/moderate/R40"] == pytest.approx(1.0)
    assert cyclist["Pedestrian/3d/moderate/R40"] == pytest.approx(80 / 81)
    assert cyclist["Cyclist/3d/moderate/R40"] == 0.0  # its only box was detected as a pedestrian


def test_dontcare_swallows_image_false_positives_only():
    # A false positive (highest score) whose image box lies in a DontCare region: the devkit drops it
    # in the 2D image metric; BEV and 3D compare it with DontCare's 3D placeholder, which overlaps nothing.
    gt = cars(80)
    pred = np.concatenate([gt, [[200, 200, 0, *CAR, 0]]])
    pred_bbox = np.concatenate([np.tile(TALL, (80, 1)), [[1000, 0, 1050, 100]]])
    gt_bbox = np.tile(TALL, (80, 1))
    gt_bbox[:, 0] += 10 * np.arange(80)  # distinct image boxes: no two cars overlap in the image either
    gt_bbox[:, 2] += 10 * np.arange(80)
    pred_bbox[:80] = gt_bbox
    args = dict(pred_bbox=pred_bbox, gt_bbox=gt_bbox)
    scores = np.r_[np.linspace(0.9, 0.5, 80), 0.95]
    plain = run(pred, ["Car"] * 81, scores, gt, ["Car"] * 80, **args)
    region = run(pred, ["Car"] * 81, scores, gt, ["Car"] * 80, dontcare_bbox=[[990, -5, 1060, 110]], dontcare_frame=[0], **args)
    assert plain["Car/image/moderate/R40"] == pytest.approx(80 / 81)
    assert region["Car/image/moderate/R40"] == pytest.approx(1.0)
    assert region["Car/bev/moderate/R40"] == pytest.approx(80 / 81)
    elsewhere = run(pred, ["Car"] * 81, scores, gt, ["Car"] * 80, dontcare_bbox=[[990, -5, 1060, 110]], dontcare_frame=[1], **args)
    assert elsewhere["Car/image/moderate/R40"] == pytest.approx(80 / 81)  # a region of another frame


def test_occluded_boxes_count_only_at_hard():
    # 40 visible cars detected, 40 heavily occluded (level 2) missed.
    gt = cars(80)
    occlusion = np.r_[np.zeros(40), np.full(40, 2)].astype(int)
    result = run(gt[:40], ["Car"] * 40, np.linspace(0.9, 0.5, 40), gt, ["Car"] * 80, occlusion=occlusion)
    assert result["Car/bev/easy/R40"] == pytest.approx(39 / 40)  # the occluded ones are ignored
    assert result["Car/bev/moderate/R40"] == pytest.approx(39 / 40)
    # Hard: 80 valid, 40 found. Thresholds at TPs 1, 2, 4, ..., 40 (21 points) with precision 1.
    assert result["Car/bev/hard/R40"] == pytest.approx(20 / 40)
    assert result["Car/bev/hard/R11"] == pytest.approx(6 / 11)


def test_shard_difficulty_levels_give_the_same_figures():
    gt = cars(80)
    level = np.r_[np.zeros(40), np.full(40, 2)].astype(int)
    result = kitti_detection(gt[:40], ["Car"] * 40, np.linspace(0.9, 0.5, 40), np.zeros(40, int), gt, ["Car"] * 80,
                             np.zeros(80, int), gt_difficulty=level)
    assert result["Car/bev/easy/R40"] == pytest.approx(39 / 40)
    assert result["Car/bev/hard/R40"] == pytest.approx(20 / 40)
    assert "Car/image/easy/R40" not in result  # no image boxes, no image metric


def test_minimum_height_of_ground_truth_and_detections():
    gt = cars(80)
    gt_bbox = np.tile(TALL, (80, 1))
    gt_bbox[40:, 3] = 40.0  # 40 px high: ignored at easy (the devkit drops height <= 40), kept at moderate
    result = run(gt[:40], ["Car"] * 40, np.linspace(0.9, 0.5, 40), gt, ["Car"] * 80, gt_bbox=gt_bbox)
    assert result["Car/bev/easy/R40"] == pytest.approx(39 / 40)
    assert result["Car/bev/moderate/R40"] == pytest.approx(20 / 40)
    # A false positive only 30 px high is ignored at easy (< 40 px), counted at moderate (>= 25 px).
    pred = np.concatenate([gt, [[200, 200, 0, *CAR, 0]]])
    pred_bbox = np.concatenate([np.tile(TALL, (80, 1)), [[0, 0, 20, 30]]])
    small_fp = run(pred, ["Car"] * 81, np.r_[np.linspace(0.9, 0.5, 80), 0.95], gt, ["Car"] * 80, pred_bbox=pred_bbox)
    assert small_fp["Car/bev/easy/R40"] == pytest.approx(1.0)
    assert small_fp["Car/bev/moderate/R40"] == pytest.approx(80 / 81)


@pytest.mark.parametrize(
    "name, size, shift, matched",
    [
        ("Car", CAR, 0.69, True),  # BEV IoU (4 - d) / (4 + d) = 0.7058 > 0.7
        ("Car", CAR, 0.72, False),  # 0.6949
        ("Pedestrian", (1.0, 0.8, 1.7), 0.32, True),  # 0.515 > 0.5
        ("Pedestrian", (1.0, 0.8, 1.7), 0.35, False),  # 0.481
        ("Cyclist", (2.0, 0.8, 1.7), 0.65, True),  # 0.509
        ("Cyclist", (2.0, 0.8, 1.7), 0.70, False),  # 0.481
    ],
)
def test_overlap_thresholds_per_class(name, size, shift, matched):
    gt = cars(80)
    gt[:, 3:6] = size
    pred = gt.copy()
    pred[0, 0] += shift
    result = run(pred, [name] * 80, np.r_[0.99, np.linspace(0.9, 0.5, 79)], gt, [name] * 80)
    # Box 0's detection has the highest score: matched, all 80 found; missed, it is an FP above 79 TPs.
    expected = 1.0 if matched else 79 / 80
    assert result[f"{name}/bev/moderate/R40"] == pytest.approx(expected)
    assert result[f"{name}/3d/moderate/R40"] == pytest.approx(expected)


def test_no_predictions_and_no_ground_truth_give_zero():
    gt = cars(5)
    none = run(np.zeros((0, 7)), [], [], gt, ["Car"] * 5)
    assert all(value == 0.0 for value in none.values())
    no_truth = run(gt, ["Car"] * 5, np.full(5, 0.5), np.zeros((0, 7)), [])
    assert all(value == 0.0 for value in no_truth.values())


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    gt = cars(60)
    gt[:, :2] += rng.normal(0, 1.0, (60, 2))
    gt[:, 6] = rng.uniform(-np.pi, np.pi, 60)
    pred = np.concatenate([gt[rng.integers(0, 60, 70)], rng.uniform(-40, 100, (10, 7))])
    pred[:70, :2] += rng.normal(0, 0.3, (70, 2))
    pred[70:, 3:6] = CAR
    frames = rng.integers(0, 3, 80)
    bbox = np.column_stack([np.zeros(80), np.zeros(80), np.full(80, 30.0), rng.uniform(20, 120, 80)])
    return pred, rng.uniform(0, 1, 80), frames, bbox, gt, rng.integers(0, 3, 60)


@settings(derandomize=True, max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_prediction_order_does_not_change_results(seed):
    pred, scores, frames, bbox, gt, gt_frames = _scene(seed)
    names = np.array(["Car"] * 80)
    args = dict(gt_difficulty=np.zeros(60, int))
    base = kitti_detection(pred, names, scores, frames, gt, ["Car"] * 60, gt_frames, pred_bbox=bbox, **args)
    order = np.random.default_rng(seed + 7).permutation(80)
    again = kitti_detection(pred[order], names[order], scores[order], frames[order], gt, ["Car"] * 60, gt_frames,
                            pred_bbox=bbox[order], **args)
    assert again == pytest.approx(base)


@pytest.mark.parametrize(
    "change, error, message",
    [
        (dict(pred_box=np.zeros((1, 5))), InputError, "pred_box must be"),
        (dict(pred_score=np.array([np.nan])), InputError, "finite scores"),
        (dict(gt_box=np.array([[0, 0, 0, 4, -1, 1, 0]])), InputError, "non-positive size"),
        (dict(pred_bbox=np.array([[10, 0, 5, 50.0]])), InputError, "right <= left"),
        (dict(gt_bbox=None), ConfigError, "needs the ground truth's difficulty"),
        (dict(gt_frame=np.array([0.5])), InputError, "integer frame ids"),
    ],
)
def test_bad_arrays_raise_clear_errors(change, error, message):
    box = np.array([[10, 0, 0, *CAR, 0]])
    args = dict(pred_box=box, pred_class=["Car"], pred_score=np.array([0.5]), pred_frame=np.array([0]), gt_box=box,
                gt_class=["Car"], gt_frame=np.array([0]), pred_bbox=np.array([TALL]), gt_bbox=np.array([TALL]),
                gt_occlusion=[0], gt_truncation=[0.0])
    args.update(change)
    with pytest.raises(error, match=message):
        kitti_detection(**args)


def _devkit_reference(pred, names, scores, frames, bbox, gt, gt_names, gt_frames, gt_bbox, occlusion, truncation,
                      cls: str, metric: str, difficulty: int) -> tuple[float, float]:
    """evaluate_object.cpp's eval_class written plainly: frame by frame, box by box, threshold by threshold."""
    from rangekit.box_iou import bev_iou, iou_3d

    min_height, max_occ, max_trunc = (40, 25, 25)[difficulty], (0, 1, 2)[difficulty], (0.15, 0.3, 0.5)[difficulty]
    min_overlap = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}[cls]
    neighbour = {"Car": "Van", "Pedestrian": "Person_sitting"}.get(cls)
    overlap_of = bev_iou if metric == "bev" else iou_3d
    data = []
    n_gt = 0
    for f in np.union1d(frames, gt_frames):
        g = np.flatnonzero(gt_frames == f)
        d = np.flatnonzero(frames == f)
        ignored_gt = []
        for i in g:
            valid = 1 if gt_names[i] == cls else (0 if gt_names[i] == neighbour else -1)
            height = gt_bbox[i, 3] - gt_bbox[i, 1]
            ignore = occlusion[i] > max_occ or truncation[i] > max_trunc or height <= min_height
            code = 0 if (valid == 1 and not ignore) else (1 if (valid == 0 or (ignore and valid == 1)) else -1)
            n_gt += code == 0
            ignored_gt.append(code)
        ignored_det = []
        for j in d:
            height = int(abs(bbox[j, 1] - bbox[j, 3]))
            ignored_det.append(1 if height < min_height else (0 if names[j] == cls else -1))
        overlap = overlap_of(pred[d], gt[g]) if len(d) and len(g) else np.zeros((len(d), len(g)))
        data.append((g, d, ignored_gt, ignored_det, overlap))

    def statistics(g, d, ignored_gt, ignored_det, overlap, compute_fp, thresh):
        tp = fp = fn = 0
        v = []
        assigned = [False] * len(d)
        below = [compute_fp and scores[j] < thresh for j in d]
        for i in range(len(g)):
            if ignored_gt[i] == -1:
                continue
            det_idx, valid_detection, max_overlap, assigned_ignored = -1, -1e7, 0.0, False
            for j in range(len(d)):
                if ignored_det[j] == -1 or assigned[j] or below[j]:
                    continue
                o = overlap[j, i]
                if not compute_fp and o > min_overlap and scores[d[j]] > valid_detection:
                    det_idx, valid_detection = j, scores[d[j]]
                elif compute_fp and o > min_overlap and (o > max_overlap or assigned_ignored) and ignored_det[j] == 0:
                    max_overlap, det_idx, valid_detection, assigned_ignored = o, j, 1, False
                elif compute_fp and o > min_overlap and valid_detection == -1e7 and ignored_det[j] == 1:
                    det_idx, valid_detection, assigned_ignored = j, 1, True
            if valid_detection == -1e7 and ignored_gt[i] == 0:
                fn += 1
            elif valid_detection != -1e7 and (ignored_gt[i] == 1 or ignored_det[det_idx] == 1):
                assigned[det_idx] = True
            elif valid_detection != -1e7:
                tp += 1
                v.append(scores[d[det_idx]])
                assigned[det_idx] = True
        if compute_fp:
            fp = sum(1 for j in range(len(d)) if not (assigned[j] or ignored_det[j] in (-1, 1) or below[j]))
        return tp, fp, fn, v

    v = [s for frame in data for s in statistics(*frame, False, 0)[3]]
    v = sorted(v, reverse=True)
    thresholds, current = [], 0.0
    for i in range(len(v)):
        left = (i + 1) / n_gt
        right = (i + 2) / n_gt if i < len(v) - 1 else left
        if (right - current) < (current - left) and i < len(v) - 1:
            continue
        thresholds.append(v[i])
        current += 1 / 40
    precision = np.zeros(41)
    for t, thresh in enumerate(thresholds):
        tp = fp = 0
        for frame in data:
            a, b, _, _ = statistics(*frame, True, thresh)
            tp, fp = tp + a, fp + b
        precision[t] = tp / (tp + fp)
    precision = np.array([precision[i:].max() for i in range(41)])
    return precision[1:].sum() / 40, precision[::4].sum() / 11


@pytest.mark.parametrize("seed, cls, neighbour, other", [(0, "Car", "Van", "Truck"), (1, "Car", "Van", "Truck"),
                                                         (2, "Pedestrian", "Person_sitting", "Cyclist")])
def test_matches_a_plain_port_of_the_devkit_loop(seed, cls, neighbour, other):
    # Crowded frames: overlapping boxes, duplicate detections, neighbour classes, small image boxes, all difficulties.
    rng = np.random.default_rng(seed)
    n_gt, n_det = 160, 200
    gt = np.column_stack([rng.uniform(0, 60, n_gt), rng.uniform(-4, 4, n_gt), np.zeros(n_gt), np.tile(CAR, (n_gt, 1)),
                          rng.uniform(-0.2, 0.2, n_gt)])
    gt_names = rng.choice([cls, cls, cls, neighbour, other], n_gt)
    pred = gt[rng.integers(0, n_gt, n_det)] + rng.normal(0, [0.15, 0.1, 0.05, 0.05, 0.05, 0.05, 0.05], (n_det, 7))
    names = rng.choice([cls, cls, cls, other], n_det)
    scores = rng.uniform(0, 1, n_det)
    frames, gt_frames = rng.integers(0, 3, n_det), rng.integers(0, 3, n_gt)
    bbox = np.column_stack([np.zeros(n_det), np.zeros(n_det), np.full(n_det, 50.0), rng.uniform(20, 120, n_det)])
    gt_bbox = np.column_stack([np.zeros(n_gt), np.zeros(n_gt), np.full(n_gt, 50.0), rng.uniform(20, 120, n_gt)])
    occlusion, truncation = rng.integers(0, 3, n_gt), rng.uniform(0, 0.4, n_gt)
    result = kitti_detection(pred, names, scores, frames, gt, gt_names, gt_frames, pred_bbox=bbox, gt_bbox=gt_bbox,
                             gt_occlusion=occlusion, gt_truncation=truncation)
    for metric in ("bev", "3d"):
        for d, difficulty in enumerate(("easy", "moderate", "hard")):
            r40, r11 = _devkit_reference(pred, names, scores, frames, bbox, gt, gt_names, gt_frames, gt_bbox, occlusion,
                                         truncation, cls, metric, d)
            assert result[f"{cls}/{metric}/{difficulty}/R40"] == pytest.approx(r40), (metric, difficulty)
            assert result[f"{cls}/{metric}/{difficulty}/R11"] == pytest.approx(r11), (metric, difficulty)
