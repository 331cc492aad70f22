"""Waymo at any width: the points of both returns re-assembled (the KITTI path), none lost, bit for bit.

The expected values are the segment's own native range images, decoded by the
reader that tests/test_waymo_conformance.py holds to the official utilities.
"""
from __future__ import annotations

import numpy as np
import pytest

from rangekit import CHANNELS
from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.datasets.waymo import ADAPTER, frame_sample
from rangekit.datasets.waymo_width import parse_widths, width_of
from rangekit.errors import ConfigError
from rangekit.io.waymo import LASER_NAMES, WaymoSegment
from rangekit.shards import ShardDataset

XYZ = [CHANNELS.index(c) for c in "xyz"]
MEASURED = [CHANNELS.index(c) for c in ("range", "intensity", "elongation", "x", "y", "z")]


@pytest.fixture(scope="module")
def segment(waymo_dir):
    return waymo_dir / "segment.tfrecord"


@pytest.fixture(scope="module")
def frames(segment):
    decoded = WaymoSegment(segment)
    return [decoded[i] for i in range(len(decoded))]


def as_multiset(rows: np.ndarray) -> np.ndarray:
    """Rows of float32 values as their sorted bit patterns: equal multisets compare equal, bit for bit."""
    bits = np.ascontiguousarray(rows, dtype=np.float32).view(np.uint32)
    return bits[np.lexsort(bits.T[::-1])]


def native_rows(frame, laser: str, columns: list[int]) -> np.ndarray:
    """``columns`` of every point of both returns of ``laser``, plus the point's beam row (as float32 bits)."""
    parts = []
    for ret in (1, 2):
        image = frame.range_images[(laser, ret)]
        row, _ = np.nonzero(image.mask)
        parts.append(np.column_stack([image.tensor[columns][:, image.mask].T, row.astype(np.int32).view(np.float32)]))
    return np.concatenate(parts)


def sample_rows(sample, columns: list[int]) -> np.ndarray:
    """The same rows from a Sample: its image's valid pixels, then its layer points, with their rows."""
    image, mask = sample["range_image"], sample["mask"]
    row, _ = np.nonzero(mask)
    main = np.column_stack([image[columns][:, mask].T, row.astype(np.int32).view(np.float32)])
    layers = np.column_stack([sample["layers/points"][:, columns], sample["layers/row"].view(np.float32)])
    return np.concatenate([main, layers])


def test_top_at_2048_gives_back_every_native_point_bit_exact(tmp_path, segment, frames):
    """Converted at 2048 columns (TOP has 2650) and read back: every point of both returns, on its own beam."""
    convert(ConvertConfig("waymo", [str(segment)], width=2048), tmp_path, RunOptions(workers=1))
    shards = ShardDataset(tmp_path)
    assert len(shards) == len(frames) == 2
    counted = 0
    for index, frame in enumerate(frames):
        sample = shards.sample(index)
        assert sample["mask"].shape == (64, 2048) and sample.meta["full_width"] == 2048
        expected = native_rows(frame, "TOP", MEASURED)
        got = sample_rows(sample, MEASURED)
        assert len(got) == len(expected) > 160_000
        assert np.array_equal(as_multiset(got), as_multiset(expected))  # x, y, z, range, ... and the beam row
        assert len(np.unique(sample["layers/layer"])) >= 2  # 2650 shots in 2048 columns collide: layers by range
        stats = sample.meta["stats"]
        assert stats["input"] == stats["layer0"] + stats["extra_layers"] == len(expected)
        counted += len(got)
    assert counted == sum(len(native_rows(f, "TOP", XYZ)) for f in frames)


def test_unproject_of_the_image_at_2048_is_every_native_point(frames):
    """``RangeImage.unproject`` of the re-assembled TOP image (all layers): the native returns' x, y, z, bit for bit."""
    from rangekit.datasets.waymo_width import reassemble

    for frame in frames:
        returns = [frame.range_images[("TOP", 1)], frame.range_images[("TOP", 2)]]
        image = reassemble(returns, frame.calibrations["TOP"], 2048)
        native = np.concatenate([ret.unproject()[:, XYZ] for ret in returns])
        got = image.unproject()[:, XYZ]
        assert len(got) == len(native) == int(sum(ret.mask.sum() for ret in returns))
        assert np.array_equal(as_multiset(got), as_multiset(native))
        index = image.unproject_index()  # each point once: return 1's numbered first, then return 2's
        assert np.array_equal(np.sort(index), np.arange(len(native)))
        assert np.array_equal(got, native[index])


@pytest.mark.parametrize("laser", [name for name in LASER_NAMES.values() if name != "TOP"])
def test_other_lidars_at_their_own_width_give_back_every_point(frames, laser):
    """FRONT, SIDE_LEFT, SIDE_RIGHT, REAR (600 columns) at 512 and 1024: x, y, z bit for bit, every point."""
    for columns in (512, 1024):
        options = ADAPTER.sample_options(split="training", width=parse_widths(f"{laser}={columns}"))
        for frame in frames:
            sample, stats = frame_sample(frame, options, laser)
            assert sample["mask"].shape == (200, columns)
            expected = native_rows(frame, laser, XYZ)
            assert np.array_equal(as_multiset(sample_rows(sample, XYZ)), as_multiset(expected))
            assert stats["input"] == stats["layer0"] + stats["extra_layers"] == len(expected) > 90_000


def test_a_crop_at_2048_counts_the_points_outside_it(frames):
    options = ADAPTER.sample_options(split="training", width=2048, fov="front90")
    sample, stats = frame_sample(frames[0], options)
    assert sample["mask"].shape == (64, 512)
    inside = len(sample_rows(sample, XYZ))
    assert 0 < inside < stats["input"] and stats["outside_crop"] == stats["input"] - inside
    assert stats["input"] == len(native_rows(frames[0], "TOP", XYZ))


def test_empty_pixels_hold_their_row_and_column_angles(frames):
    """As in a native WOD image, inclination and azimuth are set at every pixel (laser frame)."""
    frame = frames[0]
    sample, _ = frame_sample(frame, ADAPTER.sample_options(split="training", width=2048))
    image, mask = sample["range_image"], sample["mask"]
    calibration = frame.calibrations["TOP"]
    rows = calibration.row_inclinations(64)
    empty_rows, empty_cols = np.nonzero(~mask)
    assert empty_rows.size > 0
    assert np.array_equal(image[CHANNELS.index("inclination"), empty_rows, empty_cols], rows[empty_rows])
    azimuths = calibration.column_azimuths(2048)
    assert np.array_equal(image[CHANNELS.index("azimuth"), empty_rows, empty_cols], azimuths[empty_cols])
    assert not image[CHANNELS.index("range"), empty_rows, empty_cols].any()


def test_width_spellings_are_one_config(segment):
    assert parse_widths("TOP=2048") == 2048 and parse_widths("2048") == 2048
    assert parse_widths("front=512, TOP=2048") == "TOP=2048,FRONT=512"
    assert parse_widths("TOP=native,REAR=native") == "native"
    same = [ConvertConfig("waymo", [str(segment)], width=w, lidars="TOP,FRONT").to_dict()
            for w in ("FRONT=512,TOP=2048", "TOP=2048,FRONT=512")]
    assert same[0] == same[1] and same[0]["width"] == "TOP=2048,FRONT=512"
    assert width_of("TOP=2048,FRONT=512", "FRONT") == 512 and width_of("TOP=2048,FRONT=512", "REAR") == "native"
    assert width_of(2048, "TOP") == 2048 and width_of(2048, "SIDE_LEFT") == "native"


@pytest.mark.parametrize("width, words", [("TOP=2048,LEFT=512", "unknown lidar 'LEFT'"),
                                          ("TOP=2048,top=1024", "names the TOP lidar twice"),
                                          ("FRONT=wide", "positive number of columns"),
                                          ("TOP=0", "from 1 to")])
def test_bad_waymo_widths_are_refused_when_the_config_is_built(segment, width, words):
    with pytest.raises(ConfigError, match=words):
        ConvertConfig("waymo", [str(segment)], width=width)


def test_rows_of_beams_reaching_straight_down_are_the_nearest_beam():
    """The short-range lidars' 200 uniform beams span +30 to -90 degrees: points beyond the row table's 63 degrees,
    and points nearer than its 0.5 m, still get their beam (within 0.4 beam spacings of it)."""
    from rangekit.sensor import LaserIntrinsics

    inclination = np.linspace(np.radians(29.7), np.radians(-89.7), 200)
    intrinsics = LaserIntrinsics(inclination, np.zeros(200), azimuth_steps=600)
    rng = np.random.default_rng(5)
    beam = rng.integers(0, 200, 20_000)
    spacing = inclination[0] - inclination[1]
    seen = inclination[beam] + rng.uniform(-0.4, 0.4, beam.size) * spacing
    distance = rng.uniform(0.2, 30.0, seen.size)
    azimuth = rng.uniform(-np.pi, np.pi, seen.size)
    points = np.stack([distance * np.cos(seen) * np.cos(azimuth), distance * np.cos(seen) * np.sin(azimuth),
                       distance * np.sin(seen)], axis=1).astype(np.float32)
    p = points.astype(np.float64)
    assert np.array_equal(intrinsics.rows(points), beam)
    assert (np.abs(np.tan(seen)) > 2).sum() > 3000 and (np.hypot(p[:, 0], p[:, 1]) < 0.5).sum() > 100
