"""Rotated BEV and 3D IoU against overlaps computed by hand, analytic ones and a seeded Monte Carlo estimate."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rangekit import box_iou
from rangekit.box_iou import bev_intersection, bev_iou, iou_3d
from rangekit.errors import InputError


def box(x=0.0, y=0.0, z=0.0, length=1.0, width=1.0, height=1.0, heading=0.0) -> np.ndarray:
    return np.array([x, y, z, length, width, height, heading], dtype=np.float64)


def random_boxes(rng: np.random.Generator, count: int) -> np.ndarray:
    boxes = np.empty((count, 7))
    boxes[:, 0:3] = rng.uniform(-2.0, 2.0, (count, 3))
    boxes[:, 3:6] = rng.uniform(0.3, 5.0, (count, 3))
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, count)
    return boxes


def test_axis_aligned_overlap_by_hand():
    # [0, 4] x [0, 2] against [3, 5] x [1, 4]: 1 x 1 overlap; areas 8 and 6.
    a = box(2.0, 1.0, 0.0, 4.0, 2.0, 1.0)
    b = box(4.0, 2.5, 0.0, 2.0, 3.0, 1.0)
    assert bev_intersection(a, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert bev_iou(a, b)[0, 0] == pytest.approx(1.0 / 13.0, abs=1e-12)


def test_length_along_heading_and_heading_counter_clockwise():
    # A 4 x 1 box turned by +90 degrees covers the same ground as a 1 x 4 box at heading 0.
    assert bev_iou(box(length=4.0, width=1.0, heading=math.pi / 2), box(length=1.0, width=4.0))[0, 0] == pytest.approx(1.0, abs=1e-12)
    # Turned by +30 degrees, its far end lies up and to the left of +x; a small box there is inside it.
    heading = math.radians(30)
    probe = box(1.5 * math.cos(heading), 1.5 * math.sin(heading), length=0.2, width=0.2)
    long_box = box(length=4.0, width=1.0, heading=heading)
    assert bev_intersection(long_box, probe)[0, 0] == pytest.approx(0.04, abs=1e-12)
    assert bev_intersection(box(length=4.0, width=1.0, heading=-heading), probe)[0, 0] == 0.0


def test_unit_square_against_itself_turned_45_degrees_is_a_regular_octagon():
    # The turned square cuts a right isosceles triangle of height (sqrt 2 - 1) / 2 off each corner:
    # 1 - 4 ((sqrt 2 - 1) / 2)^2 = 2 (sqrt 2 - 1), and IoU 2 (sqrt 2 - 1) / (2 - 2 (sqrt 2 - 1)) = 1 / sqrt 2.
    square, turned = box(), box(heading=math.pi / 4)
    assert bev_intersection(square, turned)[0, 0] == pytest.approx(2 * (math.sqrt(2) - 1), abs=1e-12)
    assert bev_iou(square, turned)[0, 0] == pytest.approx(1 / math.sqrt(2), abs=1e-12)


def test_rectangle_against_itself_turned_90_degrees():
    # 4 x 2 against 2 x 4 about the same centre: a 2 x 2 overlap, IoU 4 / (8 + 8 - 4).
    assert bev_iou(box(length=4.0, width=2.0), box(length=4.0, width=2.0, heading=math.pi / 2))[0, 0] == pytest.approx(1 / 3, abs=1e-12)


def test_identical_boxes_give_one_and_disjoint_boxes_zero():
    rng = np.random.default_rng(3)
    boxes = random_boxes(rng, 50)
    boxes[:, 0:2] += rng.uniform(-500.0, 500.0, (50, 2))
    assert np.allclose(np.diag(bev_iou(boxes, boxes)), 1.0, atol=1e-9)
    assert np.allclose(np.diag(iou_3d(boxes, boxes)), 1.0, atol=1e-9)
    apart = boxes.copy()
    apart[:, 0] += 20.0  # no box here is wider than 2 * hypot(5, 5) / 2 ~ 7.1 m
    assert not bev_iou(boxes, apart).diagonal().any()
    stacked = boxes.copy()
    stacked[:, 2] += boxes[:, 5]  # directly on top: touching faces, no volume in common
    assert np.allclose(np.diag(bev_iou(boxes, stacked)), 1.0, atol=1e-9)
    assert np.allclose(np.diag(iou_3d(boxes, stacked)), 0.0, atol=1e-9)


def test_3d_iou_takes_z_as_the_box_centre():
    # Same footprint; z spans [-1, 1] and [0.5, 1.5]: 0.5 of 2 + 1 - 0.5 in common.
    a = box(z=0.0, height=2.0)
    b = box(z=1.0, height=1.0)
    assert iou_3d(a, b)[0, 0] == pytest.approx(0.2, abs=1e-12)
    assert bev_iou(a, b)[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_random_pairs_match_a_monte_carlo_estimate():
    rng = np.random.default_rng(20261217)
    a, b = random_boxes(rng, 60), random_boxes(rng, 60)
    samples = 100_000
    expected = np.empty(len(a))
    for k, (p, q) in enumerate(zip(a, b)):
        local = rng.uniform(-0.5, 0.5, (samples, 2)) * p[3:5]
        c, s = math.cos(p[6]), math.sin(p[6])
        dx = p[0] + c * local[:, 0] - s * local[:, 1] - q[0]
        dy = p[1] + s * local[:, 0] + c * local[:, 1] - q[1]
        c, s = math.cos(q[6]), math.sin(q[6])
        inside = (np.abs(c * dx + s * dy) <= q[3] / 2) & (np.abs(-s * dx + c * dy) <= q[4] / 2)
        overlap = inside.mean() * p[3] * p[4]
        expected[k] = overlap / (p[3] * p[4] + q[3] * q[4] - overlap)
    measured = np.diag(bev_iou(a, b))
    assert np.count_nonzero(expected > 0.05) > 20  # the pairs really overlap
    np.testing.assert_allclose(measured, expected, atol=1e-2)


def test_matrix_is_symmetric_and_independent_of_chunking(monkeypatch):
    rng = np.random.default_rng(5)
    a, b = random_boxes(rng, 30), random_boxes(rng, 20)
    whole = bev_iou(a, b)
    np.testing.assert_allclose(whole, bev_iou(b, a).T, atol=1e-12)
    monkeypatch.setattr(box_iou, "_CHUNK_PAIRS", 7)
    np.testing.assert_array_equal(bev_iou(a, b), whole)
    assert whole.shape == (30, 20) and (whole > 0).sum() > 50


def test_empty_inputs_bad_shapes_and_non_finite_boxes():
    assert bev_iou(np.zeros((0, 7)), np.zeros((3, 7))).shape == (0, 3)
    assert iou_3d(np.zeros((2, 7)), np.zeros((0, 7))).shape == (2, 0)
    with pytest.raises(InputError, match=r"\(K, 7\)"):
        bev_iou(np.zeros((2, 5)), np.zeros((2, 7)))
    broken = np.ones((3, 7))
    broken[1, 6] = np.nan
    with pytest.raises(InputError, match=r"b: 1 boxes have a non-finite value \(first: box 1"):
        iou_3d(np.ones((2, 7)), broken)
