"""Waymo AP / APH on hand-computed cases (rules of the official detection metrics; docs/metrics.md)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rangekit.errors import InputError
from rangekit.metrics import waymo_detection
from rangekit.metrics.matching import max_weight_matching
from rangekit.metrics.waymo_ap import average_precision

VEHICLE, PEDESTRIAN, SIGN, CYCLIST = 1, 2, 3, 4
CAR = (4.0, 2.0, 1.5)
VEH_L1 = "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1"
VEH_L2 = "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2"


def car(x: float, y: float = 0.0, heading: float = 0.0, size=CAR) -> list[float]:
    return [x, y, 0.0, *size, heading]


def evaluate(pred_boxes, pred_scores, gt_boxes, *, pred_types=None, gt_types=None, difficulty=None,
             pred_frames=None, gt_frames=None):
    n, m = len(pred_boxes), len(gt_boxes)
    return waymo_detection(
        np.array(pred_boxes, dtype=np.float64).reshape(-1, 7),
        np.full(n, VEHICLE) if pred_types is None else np.array(pred_types),
        np.array(pred_scores, dtype=np.float32),
        np.zeros(n, np.int64) if pred_frames is None else np.array(pred_frames),
        np.array(gt_boxes, dtype=np.float64).reshape(-1, 7),
        np.full(m, VEHICLE) if gt_types is None else np.array(gt_types),
        np.zeros(m, np.int64) if gt_frames is None else np.array(gt_frames),
        np.ones(m, np.int64) if difficulty is None else np.array(difficulty),
    )


def test_keys_are_the_official_breakdown_names():
    result = evaluate([], [], [car(10)])
    types = ("VEHICLE", "PEDESTRIAN", "SIGN", "CYCLIST")
    expected = [f"OBJECT_TYPE_TYPE_{t}_LEVEL_{lv}" for t in types for lv in (1, 2)]
    expected += [f"RANGE_TYPE_{t}_{r}_LEVEL_{lv}" for t in types for r in ("[0, 30)", "[30, 50)", "[50, +inf)") for lv in (1, 2)]
    assert list(result) == expected
    assert set(result[VEH_L1]) == {"AP", "APH"}


def test_perfect_predictions_give_one():
    gts = [car(10), car(20, 5, 0.4), car(-15, -3, 2.0)]
    result = evaluate(gts, [0.9, 0.6, 0.3], gts)
    assert result[VEH_L1]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert result[VEH_L1]["APH"] == pytest.approx(1.0, abs=1e-6)


def test_empty_predictions_give_zero():
    result = evaluate([], [], [car(10), car(20)])
    assert all(v == {"AP": 0.0, "APH": 0.0} for v in result.values())


def test_one_false_positive_above_the_only_true_positive_halves_ap():
    # Cut-offs <= 0.5: TP 1, FP 1 -> (P 0.5, R 1); above: recall 0 -> P 1, lowered to 0.5 at r = 0.
    result = evaluate([car(10), car(40)], [0.5, 0.9], [car(10)])
    assert result[VEH_L1]["AP"] == pytest.approx(0.5, abs=1e-6)


def test_false_positive_between_two_true_positives():
    # Two boxes; TP 0.9, FP 0.8, TP 0.7. Curve: (R 1, P 2/3), (R 0.5, P 1).
    # Envelope sampled every 0.05: 2/3 from R 1 down to 0.55, trapezoid to (0.5, 1), then 1 to R 0.
    expected = (2 / 3) * 0.45 + 0.05 * (2 / 3 + 1) / 2 + 0.5
    result = evaluate([car(10), car(40), car(20)], [0.9, 0.8, 0.7], [car(10), car(20)])
    assert result[VEH_L1]["AP"] == pytest.approx(expected, abs=1e-5)


def test_heading_off_by_pi_keeps_ap_and_zeroes_aph():
    result = evaluate([car(10, heading=np.pi)], [0.8], [car(10)])
    assert result[VEH_L1]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert result[VEH_L1]["APH"] == pytest.approx(0.0, abs=1e-6)


def test_heading_off_by_half_pi_halves_aph():
    square = (3.0, 3.0, 1.5)  # a square footprint turned by 90 degrees is the same box
    result = evaluate([car(10, heading=np.pi / 2, size=square)], [0.8], [car(10, size=square)])
    assert result[VEH_L1]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert result[VEH_L1]["APH"] == pytest.approx(0.5, abs=1e-6)


def test_level_2_contains_level_1():
    gts, difficulty = [car(10), car(20)], [1, 2]
    only_level_1 = evaluate([car(10)], [0.8], gts, difficulty=difficulty)
    assert only_level_1[VEH_L1]["AP"] == pytest.approx(1.0, abs=1e-6)  # the LEVEL_2 box is no FN at LEVEL_1
    assert only_level_1[VEH_L2]["AP"] == pytest.approx(0.5, abs=1e-6)  # ... but is one at LEVEL_2
    # A match to a LEVEL_2 box is a TP at LEVEL_1 too (the official op does not drop it): recall 1/2 at both levels.
    only_level_2 = evaluate([car(20)], [0.8], gts, difficulty=difficulty)
    assert only_level_2[VEH_L1]["AP"] == pytest.approx(0.5, abs=1e-6)
    assert only_level_2[VEH_L2]["AP"] == pytest.approx(0.5, abs=1e-6)


def test_unset_difficulty_counts_as_level_1():
    result = evaluate([], [], [car(10)], difficulty=[0])
    also = evaluate([car(10)], [0.5], [car(10), car(20)], difficulty=[1, 0])
    assert result[VEH_L1]["AP"] == 0.0
    assert also[VEH_L1]["AP"] == pytest.approx(0.5, abs=1e-6)


def test_range_buckets_use_each_box_own_distance():
    # Box centre at 29.9 m, prediction at 30.1 m: IoU 3.8 / 4.2 matches them overall, but they sit
    # in different range shards, so [0, 30) has an unmatched box and [30, 50) an unmatched prediction.
    result = evaluate([car(30.1)], [0.8], [car(29.9)])
    assert result[VEH_L1]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert result["RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_1"]["AP"] == 0.0
    assert result["RANGE_TYPE_VEHICLE_[30, 50)_LEVEL_1"]["AP"] == 0.0
    far = evaluate([car(0, 60)], [0.8], [car(0, 60)])
    assert far["RANGE_TYPE_VEHICLE_[50, +inf)_LEVEL_2"]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert far["RANGE_TYPE_VEHICLE_[30, 50)_LEVEL_2"]["AP"] == 0.0


def test_range_counts_the_height_of_the_centre():
    # sqrt(29.9^2 + 2.5^2) = 30.004 m: the [30, 50) bucket, though the ground distance is 29.9 m.
    box = [29.9, 0.0, 2.5, *CAR, 0.0]
    result = evaluate([box], [0.8], [box])
    assert result["RANGE_TYPE_VEHICLE_[30, 50)_LEVEL_1"]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert result["RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_1"]["AP"] == 0.0


@pytest.mark.parametrize(
    "kind, size, shift, matched",
    [
        # IoU of two equal boxes shifted by d along their length l: (l - d) / (l + d).
        (VEHICLE, CAR, 0.69, True),  # 3.31 / 4.69 = 0.7058 >= 0.7
        (VEHICLE, CAR, 0.72, False),  # 3.28 / 4.72 = 0.6949
        (PEDESTRIAN, (1.0, 0.8, 1.8), 0.32, True),  # 0.68 / 1.32 = 0.515 >= 0.5
        (PEDESTRIAN, (1.0, 0.8, 1.8), 0.35, False),  # 0.65 / 1.35 = 0.481
        (CYCLIST, (2.0, 0.8, 1.7), 0.65, True),  # 1.35 / 2.65 = 0.509
        (CYCLIST, (2.0, 0.8, 1.7), 0.70, False),  # 1.30 / 2.70 = 0.481
        (SIGN, (0.6, 0.1, 0.6), 0.19, True),  # 0.41 / 0.79 = 0.519
        (SIGN, (0.6, 0.1, 0.6), 0.21, False),  # 0.39 / 0.81 = 0.481
    ],
)
def test_iou_thresholds_per_class(kind, size, shift, matched):
    name = {VEHICLE: "VEHICLE", PEDESTRIAN: "PEDESTRIAN", CYCLIST: "CYCLIST", SIGN: "SIGN"}[kind]
    result = evaluate([car(10 + shift, size=size)], [0.8], [car(10, size=size)], pred_types=[kind], gt_types=[kind])
    assert result[f"OBJECT_TYPE_TYPE_{name}_LEVEL_1"]["AP"] == pytest.approx(1.0 if matched else 0.0, abs=1e-6)


def test_classes_never_match_each_other():
    result = evaluate([car(10)], [0.8], [car(10)], pred_types=[CYCLIST], gt_types=[VEHICLE])
    assert result[VEH_L1]["AP"] == 0.0
    assert result["OBJECT_TYPE_TYPE_CYCLIST_LEVEL_1"]["AP"] == 0.0


def test_breakdown_without_ground_truth_is_zero():
    result = evaluate([car(10)], [0.8], [], )
    assert result[VEH_L1] == {"AP": 0.0, "APH": 0.0}


def test_frames_are_matched_separately():
    result = evaluate([car(10)], [0.8], [car(10)], pred_frames=[1], gt_frames=[2])
    assert result[VEH_L1]["AP"] == 0.0
    result = evaluate([car(10), car(10)], [0.8, 0.7], [car(10), car(10)], pred_frames=[5, 9], gt_frames=[9, 5])
    assert result[VEH_L1]["AP"] == pytest.approx(1.0, abs=1e-6)


def test_matching_maximises_total_iou_not_score_order():
    # Boxes A (x=0) and B (x=0.5) overlap. p1 (0.9) has IoU 0.839 with A and 0.928 with B; p2 (0.8) only
    # reaches B (0.818). The assignment p1-A + p2-B (1.657) beats p1-B alone: both boxes found, AP 1.
    # A score-first greedy matcher would give p1 to B and leave p2 a false positive.
    result = evaluate([car(0.35), car(0.9)], [0.9, 0.8], [car(0.0), car(0.5)])
    assert result[VEH_L1]["AP"] == pytest.approx(1.0, abs=1e-6)


def test_max_weight_matching_against_brute_force():
    import itertools

    rng = np.random.default_rng(3)
    for _ in range(200):
        rows, cols = (int(v) for v in rng.integers(1, 6, 2))
        weights = rng.integers(0, 6, (rows, cols)) * rng.integers(0, 2, (rows, cols))
        match = max_weight_matching(weights)
        total = sum(weights[i, j] for i, j in enumerate(match) if j >= 0)
        if rows <= cols:
            best = max(sum(weights[i, perm[i]] for i in range(rows)) for perm in itertools.permutations(range(cols), rows))
        else:
            best = max(sum(weights[perm[j], j] for j in range(cols)) for perm in itertools.permutations(range(rows), cols))
        assert total == best
        used = [j for j in match if j >= 0]
        assert len(used) == len(set(used)) and all(weights[i, j] > 0 for i, j in enumerate(match) if j >= 0)


@pytest.mark.parametrize(
    "precision, recall, delta, expected",
    [  # the official metrics_utils_test.cc cases
        ([], [], 0.05, 0.0),
        ([0.1], [0.2], 0.05, 0.2 * 0.1),
        ([0.1, 0.05], [0.2, 1.0], 0.05, 0.05 * 0.8 + 0.1 * 0.2 + (0.1 - 0.05) * 0.5 * 0.05),
        ([0.1, 0.05], [0.2, 1.0], 1.0, 0.2 * 0.1 + 0.5 * (0.1 + 0.05) * 0.8),
        ([0.1, 0.0, 0.05], [0.2, 0.4, 1.0], 0.05, 0.05 * 0.8 + 0.1 * 0.2 + (0.1 - 0.05) * 0.5 * 0.05),
    ],
)
def test_average_precision_matches_the_official_unit_cases(precision, recall, delta, expected):
    assert average_precision(np.array(precision), np.array(recall), np.float32(delta)) == pytest.approx(expected, abs=1e-6)


def _random_scene(seed: int):
    rng = np.random.default_rng(seed)
    gt = np.column_stack([rng.uniform(-60, 60, (12, 2)), rng.uniform(-1, 1, 12), np.tile(CAR, (12, 1)), rng.uniform(-3, 3, 12)])
    near = gt[rng.integers(0, 12, 16)] + rng.normal(0, [0.4, 0.4, 0.1, 0.1, 0.1, 0.1, 0.3], (16, 7))
    far = np.column_stack([rng.uniform(-60, 60, (4, 2)), np.zeros(4), np.tile(CAR, (4, 1)), np.zeros(4)])
    pred = np.concatenate([near, far])
    kinds = rng.choice([VEHICLE, PEDESTRIAN], 20, p=[0.8, 0.2])
    return pred, kinds, rng.uniform(0, 1, 20).astype(np.float32), rng.integers(0, 3, 20), gt, rng.integers(0, 3, 12), rng.integers(1, 3, 12)


@settings(derandomize=True, max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_prediction_order_does_not_change_results(seed):
    pred, kinds, scores, frames, gt, gt_frames, difficulty = _random_scene(seed)
    gt_types = np.full(len(gt), VEHICLE)
    base = waymo_detection(pred, kinds, scores, frames, gt, gt_types, gt_frames, difficulty)
    order = np.random.default_rng(seed + 1).permutation(len(pred))
    again = waymo_detection(pred[order], kinds[order], scores[order], frames[order], gt, gt_types, gt_frames, difficulty)
    for key, value in base.items():
        assert again[key]["AP"] == pytest.approx(value["AP"], abs=1e-6), key
        assert again[key]["APH"] == pytest.approx(value["APH"], abs=1e-6), key


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(pred_box=np.zeros((1, 6))), "pred_box must be (K, 7)"),
        (dict(pred_box=np.array([[0, 0, 0, 4, 2, np.nan, 0]])), "non-finite value or non-positive size"),
        (dict(pred_box=np.array([[0, 0, 0, 4, 0, 1.5, 0]])), "non-positive size"),
        (dict(pred_type=np.array([7])), "type outside 0..4"),
        (dict(pred_score=np.array([np.inf])), "non-finite score"),
        (dict(pred_frame=np.array([0.5])), "integer frame ids"),
        (dict(gt_difficulty=np.array([3])), "difficulty outside"),
        (dict(gt_type=np.array([1, 1])), "gt_type has 2 entries, gt_box has 1 rows"),
    ],
)
def test_bad_arrays_raise_input_errors(change, message):
    args = dict(pred_box=np.array([car(10)]), pred_type=np.array([1]), pred_score=np.array([0.5]), pred_frame=np.array([0]),
                gt_box=np.array([car(10)]), gt_type=np.array([1]), gt_frame=np.array([0]), gt_difficulty=np.array([1]))
    args.update(change)
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        waymo_detection(**args)


def _reference(pred, kinds, scores, frames, gt, gt_types, gt_frames, difficulty) -> dict[str, float]:
    """The official loop written plainly: every frame, shard and cut-off matched on its own (vehicle shards only)."""
    from rangekit.box_iou import iou_3d
    from rangekit.metrics.matching import quantised_weight
    from rangekit.metrics.waymo import heading_accuracy
    from rangekit.metrics.waymo_config import SCORE_CUTOFFS
    from rangekit.metrics.waymo_ap import precision_recall

    def bucket(boxes):
        return np.digitize(np.linalg.norm(boxes[:, :3].astype(np.float32).astype(np.float64), axis=1), [30.0, 50.0])

    shards = {"OBJECT_TYPE_TYPE_VEHICLE": (lambda b: np.ones(len(b), bool))}
    for k, name in enumerate(("[0, 30)", "[30, 50)", "[50, +inf)")):
        shards[f"RANGE_TYPE_VEHICLE_{name}"] = (lambda b, k=k: bucket(b) == k)
    out = {}
    for shard, member in shards.items():
        tp = np.zeros((2, len(SCORE_CUTOFFS)))
        fp, fn, ha = np.zeros_like(tp), np.zeros_like(tp), np.zeros_like(tp)
        for frame in np.union1d(frames, gt_frames):
            pi = np.flatnonzero((frames == frame) & (kinds == VEHICLE))
            pi = pi[member(pred[pi])]
            gi = np.flatnonzero((gt_frames == frame) & (gt_types == VEHICLE))
            gi = gi[member(gt[gi])]
            iou = iou_3d(pred[pi].astype(np.float32).astype(np.float64), gt[gi].astype(np.float32).astype(np.float64)).astype(np.float32)
            weight = np.where(iou >= np.float32(0.7), quantised_weight(iou), 0)
            for c, cutoff in enumerate(SCORE_CUTOFFS):
                alive = np.flatnonzero(scores[pi] >= cutoff)
                match = max_weight_matching(weight[alive]) if len(gi) else np.full(len(alive), -1)
                hit = match >= 0
                matched_gt = gi[match[hit]]
                for lv in (1, 2):
                    tp[lv - 1, c] += hit.sum()
                    fp[lv - 1, c] += (~hit).sum()
                    ha[lv - 1, c] += heading_accuracy(pred[pi[alive[hit]], 6], gt[matched_gt, 6]).sum()
                    level = np.maximum(difficulty[gi], 1)
                    fn[lv - 1, c] += (level <= lv).sum() - (np.maximum(difficulty[matched_gt], 1) <= lv).sum()
        for lv in (1, 2):
            p, r = precision_recall(tp[lv - 1], fp[lv - 1], fn[lv - 1])
            ph, rh = precision_recall(tp[lv - 1], fp[lv - 1], fn[lv - 1], weighted_tp=ha[lv - 1])
            out[f"{shard}_LEVEL_{lv}"] = (average_precision(p, r), average_precision(ph, rh))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_banded_matching_equals_matching_every_cut_off(seed):
    # Crowded scenes: overlapping boxes, several predictions per box, so groups of every shape compete.
    rng = np.random.default_rng(seed)
    n_gt = 24
    gt = np.column_stack([np.r_[rng.uniform(28, 32, 12), rng.uniform(48, 52, 12)], rng.uniform(-0.3, 0.3, n_gt), np.zeros(n_gt),
                          np.tile(CAR, (n_gt, 1)), rng.uniform(-0.3, 0.3, n_gt)])
    pred = gt[rng.integers(0, n_gt, 60)] + rng.normal(0, [0.3, 0.1, 0.05, 0.1, 0.05, 0.05, 0.3], (60, 7))
    scores = np.round(rng.uniform(0, 1, 60), 2).astype(np.float32)  # repeated scores: bands with several predictions
    frames, gt_frames = rng.integers(0, 2, 60), rng.integers(0, 2, n_gt)
    kinds, gt_types, difficulty = np.full(60, VEHICLE), np.full(n_gt, VEHICLE), rng.integers(1, 3, n_gt)
    result = waymo_detection(pred, kinds, scores, frames, gt, gt_types, gt_frames, difficulty)
    for key, (ap, aph) in _reference(pred, kinds, scores, frames, gt, gt_types, gt_frames, difficulty).items():
        assert result[key]["AP"] == pytest.approx(ap, abs=1e-6), key
        assert result[key]["APH"] == pytest.approx(aph, abs=1e-6), key
