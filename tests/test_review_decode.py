"""Review of rangekit.decode: expected values worked out by hand from the documented rules (docs/decode.md)."""
from __future__ import annotations

import numpy as np

from rangekit.decode import detect


def _two_pixel_object(second_sizes) -> dict[str, np.ndarray]:
    """One row of two joined foreground pixels at x = 12 m, both regressing the centre (12, 3, 0), heading 0.3."""
    range_image = np.zeros((8, 1, 2), np.float32)
    range_image[[0, 5], 0, :] = 12.0  # range and x; y, z, azimuth 0
    regression = np.zeros((7, 1, 2), np.float32)
    regression[:, 0, 0] = [0.0, 3.0, 0.0, 4.5, 1.9, 1.6, 0.3]
    regression[:, 0, 1] = [0.0, 3.0, 0.0, *second_sizes, 0.3]
    outputs = {"class_scores": np.full((1, 1, 2), 0.9, np.float32), "top_same": np.zeros((1, 2), np.float32),
               "left_same": np.ones((1, 2), np.float32), "box_relative": regression}
    return detect(outputs, range_image, np.ones((1, 2), bool), full_sweep=False, merge_iou=None)


def test_a_pixel_regressing_size_zero_keeps_its_centre_and_heading():
    # Sizes clamp at 0 (a negative size counts as 0), but the pixel's regressed centre and heading still count:
    # the group's box is the mean of (12, 3, 0, 4.5, 1.9, 1.6, 0.3) and (12, 3, 0, 0, 0, 0, 0.3), whether the
    # second pixel's sizes are slightly negative or exactly 0 (before: exactly 0 put its centre at the sensor).
    expected = [12.0, 3.0, 0.0, 2.25, 0.95, 0.8, 0.3]
    for sizes in ([-1e-4, -1e-4, -1e-4], [0.0, 0.0, 0.0]):
        found = _two_pixel_object(sizes)
        np.testing.assert_allclose(found["boxes"], [expected], atol=1e-6)
