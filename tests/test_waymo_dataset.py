"""WaymoDataset over folders and lists of segments, and its box-target samples."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import rangekit
from rangekit import CHANNELS, InputError
from rangekit.boxes import points_in_boxes
from rangekit.io.waymo import LASER_IDS, WaymoDataset, WaymoSegment
from rangekit.datasets.waymo import CLASS_MAP as WAYMO_CLASS_MAP


@pytest.fixture(scope="module")
def segment_path(waymo_dir):
    return waymo_dir / "segment.tfrecord"


def test_public_names():
    assert rangekit.waymo.WaymoSegment is WaymoSegment
    assert rangekit.waymo.WaymoDataset is WaymoDataset


def test_short_module_names_import():
    """``rangekit.waymo`` / ``rangekit.kitti`` import as modules, as the docs write them (a fresh interpreter)."""
    code = ("import rangekit.waymo, rangekit.kitti, rangekit.io.waymo, rangekit.io.kitti\n"
            "from rangekit.waymo import WaymoDataset, WaymoSegment\n"
            "from rangekit.kitti import KittiDataset\n"
            "assert rangekit.waymo.WaymoSegment is rangekit.io.waymo.WaymoSegment\n"
            "assert rangekit.kitti.KittiDataset is rangekit.io.kitti.KittiDataset\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_folder_and_list_sources(waymo_dir, segment_path):
    folder = WaymoDataset(waymo_dir)  # the folder also holds reference_points.npz, which is not a segment
    assert len(folder) == 2 and folder.paths == [segment_path]
    twice = WaymoDataset([segment_path, segment_path], lasers=("TOP",))
    assert len(twice) == 4
    first, third, last = twice[0], twice[2], twice[-1]
    assert first.frame_id == third.frame_id
    assert last.frame_id == twice[1].frame_id != first.frame_id
    assert set(first.range_images) == {("TOP", 1), ("TOP", 2)}
    assert np.array_equal(first.range_images[("TOP", 1)].tensor, third.range_images[("TOP", 1)].tensor)
    with pytest.raises(IndexError):
        twice[4]
    assert [f.record for f in twice] == [0, 1, 0, 1]


def test_bad_sources(tmp_path):
    with pytest.raises(InputError, match="no .tfrecord segments"):
        WaymoDataset(tmp_path)
    with pytest.raises(InputError, match="no such file"):
        WaymoDataset(tmp_path / "missing")


def test_frames_have_images_points_and_boxes(segment_path):
    frame = WaymoDataset([segment_path])[0]
    assert len(frame.range_images) == 10
    assert frame.points.shape[1] == len(frame.point_fields) and len(frame.points) > 500_000
    assert len(frame.boxes) == 75
    assert frame.boxes.params.shape == (75, 7)
    column = {name: frame.points[:, frame.point_fields.index(name)] for name in ("laser", "return", "no_label_zone", "range")}
    for (laser, ret), image in frame.range_images.items():  # each image's points, flagged as its pixels are
        rows = (column["laser"] == LASER_IDS[laser]) & (column["return"] == ret)
        assert np.array_equal(column["range"][rows], image.range[image.mask])
        assert np.array_equal(column["no_label_zone"][rows], image.fields["no_label_zone"][image.mask])
    assert 0 < column["no_label_zone"].sum() < len(frame.points) / 2


def test_sample_targets_come_from_the_labels(segment_path):
    dataset = WaymoDataset([segment_path])
    frame = dataset[0]
    sample = dataset.sample(0)
    image = frame.range_images[("TOP", 1)]
    assert np.array_equal(sample["range_image"], image.tensor)
    second = frame.range_images[("TOP", 2)]  # return 2 as the layer, listed point by point
    assert np.all(sample["layers/layer"] == 1) and len(sample["layers/points"]) == second.mask.sum() > 0
    assert np.array_equal(sample["layers/points"], second.tensor[:, second.mask].T)
    assert sample.meta["dataset"] == "waymo" and sample.meta["frame_id"] == frame.frame_id
    # classes: Vehicle 1, Pedestrian 2, Cyclist 3, Sign 4
    assert np.array_equal(sample["box_class"], WAYMO_CLASS_MAP.lookup(frame.boxes.class_names))
    assert np.array_equal(sample["box_difficulty"], frame.boxes.difficulty)
    # each valid pixel's instance is the box holding its point
    xyz = image.unproject()[:, [CHANNELS.index(c) for c in "xyz"]]
    owner = points_in_boxes(xyz, frame.boxes.params)
    assert np.array_equal(sample["target/instance"][image.mask], owner)
    assert (owner >= 0).sum() > 1000


def test_per_frame_sample_matches_the_dataset(segment_path):
    frame = WaymoSegment(segment_path, lasers=("TOP",))[1]
    direct = frame.sample()
    via_dataset = WaymoDataset([segment_path]).sample(1)
    assert set(direct.tensors) == set(via_dataset.tensors)
    for name in direct.tensors:
        assert np.array_equal(direct[name], via_dataset[name]), name
