"""All five Waymo lidars in one conversion: each its own image and targets, checked against the official points.

``reference_points.npz`` holds, per frame, laser and return, the official
utilities' (range, intensity, elongation, x, y, z) rows of every pixel with
range > 0, row-major (see tests/test_waymo_conformance.py).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rangekit import CHANNELS
from rangekit.augment import AugmentPolicy, flip, shift, shift_step
from rangekit.cli.main import app
from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.errors import ConfigError
from rangekit.io.waymo import LASER_IDS
from rangekit.shards import ShardDataset
from rangekit.tensors import tagged
from rangekit.viz import open_view

from test_viz import image_of, read_rrd

ALL = ("TOP", "FRONT", "SIDE_LEFT", "SIDE_RIGHT", "REAR")
MEASURED = [CHANNELS.index(c) for c in ("range", "intensity", "elongation")]
XYZ = [CHANNELS.index(c) for c in "xyz"]
XYZ_TOLERANCE = 1e-4  # metres, as the conformance test


def tag_of(lidar: str) -> str | None:
    return None if lidar == "TOP" else lidar


@pytest.fixture(scope="module")
def segment(waymo_dir):
    return waymo_dir / "segment.tfrecord"


@pytest.fixture(scope="module")
def reference(waymo_dir):
    with np.load(waymo_dir / "reference_points.npz") as data:
        return {key: data[key] for key in data.files}


@pytest.fixture(scope="module")
def five(tmp_path_factory, segment):
    """The shared segment converted by the CLI with all five lidars."""
    out = tmp_path_factory.mktemp("five")
    result = CliRunner().invoke(app, ["convert", "waymo", str(segment), "--out", str(out), "--workers", "1",
                                      "--lidars", ",".join(ALL)])
    assert result.exit_code == 0, result.output
    return out


def assert_matches_reference(points: np.ndarray, expected: np.ndarray, what: str) -> None:
    """(K, 8) channel rows against the official (K, 6) rows: same count, order and measured values; x, y, z to 1e-4 m."""
    assert points.shape[0] == expected.shape[0] > 0, what
    assert np.array_equal(points[:, MEASURED], expected[:, :3]), what
    assert float(np.abs(points[:, XYZ] - expected[:, 3:]).max()) <= XYZ_TOLERANCE, what


def test_every_lidar_gives_its_own_image_equal_to_the_official_points(five, reference):
    shards = ShardDataset(five)
    assert len(shards) == 2
    for index in range(2):
        sample = shards.sample(index)
        for lidar in ALL:
            tag = tag_of(lidar)
            image, mask = sample[tagged("range_image", tag)], sample[tagged("mask", tag)]
            key = f"frame{index}_laser{LASER_IDS[lidar]}_return"
            assert_matches_reference(image[:, mask].T, reference[key + "1"], f"{lidar} return 1")
            # return 2 is the extra layer, its points in row-major order
            assert np.all(sample[tagged("layers/layer", tag)] == 1)
            assert_matches_reference(sample[tagged("layers/points", tag)], reference[key + "2"], f"{lidar} return 2")
            assert sample[tagged("target/class", tag)].shape == mask.shape
            assert sample[tagged("target/box", tag)].shape == (7, *mask.shape)
            assert len(sample[tagged("box_points", tag)]) == len(sample["boxes"])
        assert sample["mask"].shape == (64, 2650)
        assert sorted(sample.meta["lidars"]) == sorted(ALL[1:])
        assert all(sample.meta["lidars"][lidar]["width"] == 600 for lidar in ALL[1:])
        # every lidar sees boxes: each has pixels with a class
        assert all((sample[tagged("target/instance", tag_of(lidar))] >= 0).sum() > 100 for lidar in ALL)


def test_items_of_the_dataset_hold_every_lidar(five):
    item = ShardDataset(five)[1]
    assert {f"mask/{lidar}" for lidar in ALL[1:]} <= set(item) and item["range_image/REAR"].shape == (8, 200, 600)


def test_top_alone_keeps_todays_names_and_config(segment, tmp_path):
    """--lidars TOP is the default config, and its samples have no tagged tensors (shard bytes: test_adapters)."""
    default = ConvertConfig("waymo", [str(segment)], limit=1)
    assert ConvertConfig("waymo", [str(segment)], limit=1, lidars="top").to_dict() == default.to_dict()
    convert(default, tmp_path, RunOptions(workers=1))
    sample = ShardDataset(tmp_path).sample(0)
    assert "lidars" not in sample.meta and not any(name.count("/") and "FRONT" in name for name in sample.tensors)


def test_resume_refuses_another_choice_of_lidars(segment, tmp_path):
    convert(ConvertConfig("waymo", [str(segment)], limit=1), tmp_path, RunOptions(workers=1))
    with pytest.raises(ConfigError, match="lidars"):
        convert(ConvertConfig("waymo", [str(segment)], limit=1, lidars=["TOP", "FRONT"]), tmp_path, RunOptions(workers=1))


def test_lidars_with_their_own_widths_give_back_every_point(segment, tmp_path, reference):
    """--lidars TOP,FRONT --width TOP=2048,FRONT=512: both re-assembled, every point of both returns back."""
    config = ConvertConfig("waymo", [str(segment)], lidars="TOP,FRONT", width="TOP=2048,FRONT=512")
    convert(config, tmp_path, RunOptions(workers=1))
    for index in range(2):
        sample = ShardDataset(tmp_path).sample(index)
        assert sample["mask"].shape == (64, 2048) and sample["mask/FRONT"].shape == (200, 512)
        for lidar in ("TOP", "FRONT"):
            tag = tag_of(lidar)
            image, mask = sample[tagged("range_image", tag)], sample[tagged("mask", tag)]
            got = np.concatenate([image[:, mask].T, sample[tagged("layers/points", tag)]])
            key = f"frame{index}_laser{LASER_IDS[lidar]}_return"
            expected = np.concatenate([reference[key + "1"], reference[key + "2"]])
            assert len(got) == len(expected)
            # measured values exactly, as a multiset (the layers now hold collisions by range)
            order = np.lexsort(got[:, MEASURED].T[::-1])
            expected_order = np.lexsort(expected[:, :3].T[::-1])
            assert np.array_equal(got[order][:, MEASURED], expected[expected_order][:, :3])


def test_flip_and_shift_move_every_lidar_by_one_rotation(five):
    sample = ShardDataset(five).sample(0)
    assert shift_step(sample) == 53  # 2650 / gcd(2650, 600): 12 columns of the 600-column lidars, 7.2 degrees
    flipped = flip(sample)
    shifted = shift(sample, 53)
    y = CHANNELS.index("y")
    for lidar in ALL:
        tag = tag_of(lidar)
        mask, image = sample[tagged("mask", tag)], sample[tagged("range_image", tag)]
        columns = 53 if tag is None else 12
        assert np.array_equal(flipped[tagged("mask", tag)], mask[:, ::-1])
        assert np.array_equal(flipped[tagged("range_image", tag)][y][:, ::-1][mask], -image[y][mask])
        assert np.array_equal(shifted[tagged("mask", tag)], np.roll(mask, columns, axis=1))
        angle = -53 * 2 * np.pi / 2650  # the same rotation for every lidar
        rotated_x = image[CHANNELS.index("x")] * np.cos(angle) - image[y] * np.sin(angle)
        moved = np.roll(mask, columns, axis=1)
        x_new = shifted[tagged("range_image", tag)][CHANNELS.index("x")][moved]
        assert np.abs(x_new - np.roll(rotated_x, columns, axis=1)[moved]).max() < 1e-4
    assert np.array_equal(flipped["boxes"][:, 1], -sample["boxes"][:, 1])
    with pytest.raises(ConfigError, match="multiples of 53"):
        shift(sample, 1)
    policy = AugmentPolicy(flip_probability=0.0, seed=3)
    assert all(policy.draw(2650, index=i, step=shift_step(sample))[1] % 53 == 0 for i in range(20))
    assert ShardDataset(five, augment=policy)[0]["meta"]["augment"][0]["shift"] % 53 == 0


def test_viewer_shows_every_lidar(five, tmp_path, reference):
    content = open_view(five, 1)
    assert sorted(content.lidars) == sorted(ALL[1:])
    every = sum(len(v) for k, v in reference.items() if k.startswith("frame1_"))
    assert len(content.points) == every
    from rangekit.viz import save_recording

    rrd = tmp_path / "five.rrd"
    save_recording(content, rrd)
    data = read_rrd(rrd)
    for lidar in ALL[1:]:
        shown = image_of(data[f"/lidars/{lidar}/range/mask"], "SegmentationImage")
        assert int(shown.sum()) == len(reference[f"frame1_laser{LASER_IDS[lidar]}_return1"])


@pytest.mark.parametrize("options, words", [({"lidars": "TOP,LEFT"}, "unknown lidar"),
                                            ({"lidars": "FRONT,REAR"}, "lack TOP"),
                                            ({"lidars": "TOP,FRONT,front"}, "names a lidar twice"),
                                            ({"width": "FRONT=512"}, "converts TOP")])
def test_bad_lidar_choices_are_refused_when_the_config_is_built(segment, options, words):
    with pytest.raises(ConfigError, match=words):
        ConvertConfig("waymo", [str(segment)], **options)


def test_kitti_has_no_lidars_to_pick(kitti_root):
    with pytest.raises(ConfigError, match="one sensor"):
        ConvertConfig("kitti", [str(kitti_root)], lidars=["TOP"])


def test_viewer_of_the_raw_segment_shows_the_shards_sample(five, segment):
    """`rangekit view frame SEGMENT --lidars ...` makes exactly the sample the conversion stored."""
    from rangekit.viz import ViewOptions

    viewed = open_view(segment, 0, ViewOptions(lidars=",".join(ALL))).sample
    stored = ShardDataset(five).sample(0)
    assert sorted(viewed.tensors) == sorted(stored.tensors)
    for name, value in stored.tensors.items():
        assert viewed.tensors[name].dtype == value.dtype, name
        np.testing.assert_array_equal(viewed.tensors[name], value, err_msg=name)
    assert viewed.meta == stored.meta
    with pytest.raises(ConfigError, match="one sensor"):
        open_view(Path(__file__).resolve().parents[1] / "fixtures" / "kitti", 0, ViewOptions(lidars="TOP,FRONT"))


def test_float16_shards_cast_and_expand_every_lidars_tensors(five, segment, tmp_path):
    """--dtype float16 casts each lidar's per-pixel floats and point lists; its box targets expand through its own
    instance image, equal to the float32 shards' values cast."""
    convert(ConvertConfig("waymo", [str(segment)], lidars="TOP,FRONT", dtype="float16", limit=1), tmp_path,
            RunOptions(workers=1))
    half, full = ShardDataset(tmp_path).sample(0), ShardDataset(five).sample(0)
    for tag in (None, "FRONT"):
        for name in ("range_image", "layers/points", "target/box", "target/box_relative"):
            stored = half[tagged(name, tag)]
            assert stored.dtype == np.float16, tagged(name, tag)
            assert np.array_equal(stored, full[tagged(name, tag)].astype(np.float16)), tagged(name, tag)
        assert np.array_equal(half[tagged("target/instance", tag)], full[tagged("target/instance", tag)])
    assert half["boxes"].dtype == np.float32
