"""Mutation survivors of rangekit/calibration/ring_fit.py (bench/mutation.py), killed by behaviour tests."""
from __future__ import annotations

import numpy as np

from rangekit.calibration.ring_fit import RingFitConfig, _group_median, fit_rings


def test_group_median_is_the_middle_value_or_the_mean_of_the_two_middle_ones():
    values = np.array([3.0, 1.0, 2.0, 10.0, 4.0, 8.0, 6.0, 99.0, 0.5])
    group = np.array([0, 0, 0, 1, 1, 1, 1, 1, 3])
    use = np.array([True] * 7 + [False, True])  # the 99 is left out
    # group 0: 1, 2, 3 -> 2; group 1: 4, 6, 8, 10 -> 7; group 2: none -> 0; group 3: 0.5 alone
    assert _group_median(values, group, 4, use).tolist() == [2.0, 7.0, 0.0, 0.5]


def _rings_on_exact_lines(points_per_ring: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Points exactly on lines z = tan(inclination) * d (height 0), ring r at inclination 2 - 2 r degrees,
    distances 5..25 m; ring r's points spread over the full turn."""
    xyz, ring = [], []
    for r, count in enumerate(points_per_ring):
        azimuth = np.linspace(-np.pi, np.pi, count, endpoint=False)
        d = 5.0 + 20.0 * (np.arange(count) % 97) / 96
        z = np.tan(np.radians(2.0 - 2.0 * r)) * d
        xyz.append(np.column_stack([d * np.cos(azimuth), d * np.sin(azimuth), z]))
        ring.append(np.full(count, r))
    return np.concatenate(xyz), np.concatenate(ring)


def test_few_points_flags_only_lasers_under_a_quarter_of_the_median_laser_s_points():
    # docs/sensor.md: few-points = "it explains under a quarter of the median laser's points". Median 400:
    # a ring of exactly 100 points is not under a quarter, one of 99 is.
    config = RingFitConfig(estimate_azimuth=False, height_prior=False)
    for last, flagged in ((100, False), (99, True)):
        fit = fit_rings([_rings_on_exact_lines([400, 400, 400, 400, last])], config=config)
        per_laser = fit.intrinsics.diagnostics["per_laser"]
        assert per_laser["points"] == [400, 400, 400, 400, last]
        assert [("few-points" in flags) for flags in per_laser["flags"]] == [False] * 4 + [flagged]
