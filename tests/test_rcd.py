"""RCD receptive-field geometry against hand-computed values and its geometric meaning."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rangekit.errors import ConfigError
from rangekit.rcd import (
    AngularResolution,
    default_pixels,
    dilation_angle,
    dilation_pixels,
    horizontal_resolution,
    kernel_offsets,
    parse_pixels,
    receptive_field,
    vertical_resolution,
    vertical_resolution_from_image,
)


def test_dilation_angle_hand_values():
    # arctan(1 / 10) and arctan(1 / 1) = pi / 4, worked out by hand.
    assert dilation_angle(10.0, 1.0) == pytest.approx(0.0996686525, rel=1e-9)
    assert dilation_angle(2.0, 2.0) == pytest.approx(math.pi / 4, rel=1e-12)
    # Shrinks with range.
    angles = dilation_angle(np.array([5.0, 10.0, 20.0, 40.0]), 1.0)
    assert np.all(np.diff(angles) < 0)


def test_resolutions_hand_values():
    assert horizontal_resolution(2048) == pytest.approx(0.0030679616, rel=1e-8)  # 2 pi / 2048
    # 64 rows from +2 to -24.8 degrees: 26.8 / 63 degrees per row.
    inc = np.radians(np.linspace(2.0, -24.8, 64))
    assert vertical_resolution(inc) == pytest.approx(math.radians(26.8 / 63), rel=1e-12)


def test_dilation_pixels_hand_values():
    res = AngularResolution(horizontal=2 * math.pi / 2048, vertical=math.radians(0.4))
    du, dv = dilation_pixels(10.0, res, 1.0)
    # 0.0996686525 rad / 0.0030679616 rad = 32.4869 px; / 0.0069813170 rad = 14.2765 px.
    assert du == pytest.approx(32.4869, abs=1e-3)
    assert dv == pytest.approx(14.2765, abs=1e-3)


def test_kernel_offsets_even_and_odd():
    np.testing.assert_allclose(kernel_offsets(8), [-3.5, -2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(kernel_offsets(3), [-1, 0, 1])


def test_receptive_field_positions():
    res = AngularResolution(horizontal=0.01, vertical=0.02)
    taps = receptive_field(np.array([[10, 100]]), np.array([20.0]), res, nominal_width=2.0, kernel_size=8)
    assert taps.shape == (1, 64, 2)
    sigma = math.atan(2.0 / 20.0)  # 0.0996686525 rad
    du, dv = sigma / 0.01, sigma / 0.02
    # First tap: top-left of the grid; last: bottom-right; centre of the pattern is the pixel centre.
    assert taps[0, 0] == pytest.approx([100.5 - 3.5 * du, 10.5 - 3.5 * dv])
    assert taps[0, -1] == pytest.approx([100.5 + 3.5 * du, 10.5 + 3.5 * dv])
    assert taps[0].mean(axis=0) == pytest.approx([100.5, 10.5])
    # Row-major: the second tap moves one dilation along u only.
    assert taps[0, 1] - taps[0, 0] == pytest.approx([du, 0.0])


def test_neighbouring_taps_span_the_nominal_width_at_the_range():
    """The geometric meaning: adjacent taps are lambda metres apart at range r (tangent plane)."""
    res = AngularResolution(horizontal=horizontal_resolution(2048), vertical=math.radians(0.42))
    for r in (3.0, 12.0, 60.0):
        taps = receptive_field(np.array([[32, 1024]]), np.array([r]), res, nominal_width=1.5)
        step_u = taps[0, 1, 0] - taps[0, 0, 0]
        step_v = taps[0, 8, 1] - taps[0, 0, 1]
        assert r * math.tan(step_u * res.horizontal) == pytest.approx(1.5, rel=1e-12)
        assert r * math.tan(step_v * res.vertical) == pytest.approx(1.5, rel=1e-12)


def test_receptive_field_shrinks_with_range():
    res = AngularResolution(horizontal=0.003, vertical=0.007)
    taps = receptive_field(np.array([[30, 500], [30, 900]]), np.array([5.0, 50.0]), res)
    width = taps[:, :, 0].max(axis=1) - taps[:, :, 0].min(axis=1)
    assert width[0] > 9 * width[1]  # arctan(0.2) / arctan(0.02) = 9.87


def test_vertical_resolution_from_image_skips_empty_rows():
    inc = np.radians(np.linspace(2.0, -24.8, 64))
    image = np.repeat(inc[:, None], 16, axis=1)
    mask = np.ones_like(image, dtype=bool)
    mask[:3] = False
    mask[-2:] = False
    image[~mask] = 0.0  # garbage where empty must be ignored
    assert vertical_resolution_from_image(image, mask) == pytest.approx(math.radians(26.8 / 63), rel=1e-9)


def test_default_pixels_are_valid_spread_and_near_to_far():
    mask = np.zeros((64, 1000), dtype=bool)
    mask[40:, :] = True
    mask[:, 300] = False  # strip centre 300 of count=5 has no return and is skipped
    # Range falls with the row: 24 valid rows 40..63 hold 63 - row + 1 metres (1..24 m).
    rng = np.repeat((64.0 - np.arange(64))[:, None], 1000, axis=1)
    px = default_pixels(rng, mask, count=5)
    np.testing.assert_array_equal(px[:, 1], [100, 500, 700, 900])
    assert mask[px[:, 0], px[:, 1]].all()
    # Quantiles 0.1, 0.5, 0.7, 0.9 of the ranges 1..24 m (equally many of each): 3, 12.5, 17, 22 m;
    # 12.5 ties between 12 and 13 m and the first row in scan order (row 51, 13 m) wins.
    picked = rng[px[:, 0], px[:, 1]]
    np.testing.assert_array_equal(picked, [3, 13, 17, 22])
    assert default_pixels(rng, np.zeros_like(mask), 5).shape == (0, 2)


def test_parse_pixels_and_errors():
    np.testing.assert_array_equal(parse_pixels("32,1024; 40,512"), [[32, 1024], [40, 512]])
    assert parse_pixels("").shape == (0, 2)
    with pytest.raises(ConfigError, match="ROW,COL"):
        parse_pixels("32:1024")
    with pytest.raises(ConfigError, match="positive"):
        dilation_angle(0.0, 1.0)
    with pytest.raises(ConfigError, match="lambda"):
        dilation_angle(10.0, -1.0)


def test_footprint_neighbours_are_a_chord_of_sigma_apart():
    from rangekit.rcd import footprint

    res = AngularResolution(horizontal=horizontal_resolution(2048), vertical=math.radians(0.42))
    r = 20.0
    centre = np.array([[32, 1024]])
    taps = receptive_field(centre, np.array([r]), res, nominal_width=1.0)
    # A point straight ahead at 20 m, 2 m above the sensor origin (e.g. Waymo's vehicle frame).
    xyz = np.array([[r, 0.0, 2.0]])
    points = footprint(xyz, centre[:, ::-1] + 0.5, np.array([0.0]), np.array([0.0]), np.array([r]), taps, res)
    assert points.shape == (1, 64, 3)
    sigma = math.atan(1.0 / r)
    # Taps (row 3, col 3) and (row 3, col 4) straddle the centre row-wise: 0.5 dilation below it.
    left, right = points[0, 3 * 8 + 3], points[0, 3 * 8 + 4]
    assert np.linalg.norm(right - left) == pytest.approx(2 * r * math.sin(sigma / 2) * math.cos(0.5 * sigma), rel=1e-9)
    assert right[1] < left[1]  # a column to the right looks clockwise: towards -y
    # Every tap lies on the sphere of radius r around the sensor origin shifted by the anchor offset.
    np.testing.assert_allclose(np.linalg.norm(points[0] - [0.0, 0.0, 2.0], axis=1), r, rtol=1e-12)
    top, bottom = points[0, 3], points[0, 7 * 8 + 3]
    assert top[2] > bottom[2]  # row 0 of the grid is above
