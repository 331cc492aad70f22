"""Mutation survivors of the Waymo modules (bench/mutation.py), killed by behaviour tests."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rangekit.conventions import CHANNEL_INDEX, CHANNELS
from rangekit.datasets.waymo_width import beam_intrinsics
from rangekit.multi_image import join_images, split_images
from rangekit.range_image import RangeImage
from rangekit.sample import Sample

ROWS = np.array([0.05, -0.02, -0.3])  # beam inclinations (rad), highest first


def _native_image(width: int) -> RangeImage:
    tensor = np.zeros((len(CHANNELS), len(ROWS), width), dtype=np.float32)
    tensor[CHANNEL_INDEX["inclination"]] = ROWS[:, None].astype(np.float32)
    shape = (len(ROWS), width)
    return RangeImage(tensor, np.zeros(shape, bool), np.full(shape, -1, np.int32))


@pytest.mark.parametrize("width, offset", [(600, math.pi / 600), (2650, math.pi / 2650), (601, 0.0)])
def test_native_beams_shoot_at_the_native_column_centres(width, offset):
    # WOD's column c is centred at azimuth pi - (c + 0.5) * 2 pi / W: modulo one shot (2 pi / W) that is
    # pi / W for an even W and 0 for an odd W; the shots need no shift onto the native grid.
    intrinsics = beam_intrinsics(_native_image(width))
    assert intrinsics.azimuth_steps == width
    step = 2 * math.pi / width
    wrapped = np.mod(intrinsics.azimuth_offset - offset + step / 2, step) - step / 2
    assert np.abs(wrapped).max() < 1e-9
    assert np.abs(intrinsics.column_shift()).max() < 1e-9
    # a point on each native column centre, on each beam at 20 m, lands in that column and row
    cols = np.arange(width)
    azimuth = math.pi - (cols + 0.5) * step
    for row, inclination in enumerate(ROWS):
        d = 20.0 * math.cos(inclination)
        points = np.column_stack([d * np.cos(azimuth), d * np.sin(azimuth), np.full(width, 20.0 * math.sin(inclination))])
        got_row, got_col = intrinsics.assign(points, width)
        assert got_row.tolist() == [row] * width
        assert got_col.tolist() == cols.tolist()


def test_joining_the_one_image_of_a_single_lidar_sample_gives_the_sample_back():
    # join_images is split_images' inverse: a sample of one lidar splits into {None: sample} and joins back
    # into it unchanged (no "lidars" meta is added to it).
    mask = np.array([[True, False, True]])
    sample = Sample({"range_image": np.arange(24, dtype=np.float32).reshape(8, 1, 3), "mask": mask,
                     "boxes": np.zeros((0, 7), np.float32)}, {"width": 3, "height": 1, "dataset": "waymo"})
    parts = split_images(sample)
    assert list(parts) == [None]
    joined = join_images(parts)
    assert joined.meta == {"width": 3, "height": 1, "dataset": "waymo"}
    assert sorted(joined.tensors) == ["boxes", "mask", "range_image"]
    assert joined.tensors["mask"].tolist() == [[True, False, True]]
