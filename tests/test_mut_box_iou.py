"""Mutation survivors of rangekit/box_iou.py (bench/mutation.py), killed by behaviour tests."""
from __future__ import annotations

import numpy as np
import pytest

from rangekit.box_iou import bev_iou, iou_3d


def test_identical_boxes_of_zero_area_or_volume_overlap_nothing():
    # The documented rule: boxes of zero area overlap nothing (IoU 0), even a box with itself,
    # where the union is 0 too (0 / 0 must not read as a perfect match).
    flat = np.array([[1.0, 2.0, 0.5, 0.0, 2.0, 1.5, 0.3]])  # zero length: zero footprint
    assert bev_iou(flat, flat).tolist() == [[0.0]]
    assert iou_3d(flat, flat).tolist() == [[0.0]]
    thin = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 0.0, 0.3]])  # zero height: footprint 8 m^2, zero volume
    assert iou_3d(thin, thin).tolist() == [[0.0]]
    assert bev_iou(thin, thin)[0, 0] == pytest.approx(1.0, abs=1e-12)  # its footprint overlaps itself fully
