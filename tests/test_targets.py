"""Box targets against points_in_boxes, brute-force definitions, hand values and simulator truth."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from rangekit import Boxes, ConfigError, InputError, LaserIntrinsics, points_in_boxes
from rangekit.assembly import assemble
from rangekit.io import kitti
from rangekit.synth import Scene, simulate
from rangekit import datasets
from rangekit import box_search
from rangekit import targets as T
from rangekit.datasets import waymo as waymo_adapter
from rangekit.datasets.kitti import CLASS_MAP as KITTI_CLASSES
from rangekit.targets import ClassMap, build_sample, compute_targets, relative_boxes

from test_assembly import storage_order_intrinsics, symmetric_spec

DOCS = Path(__file__).resolve().parents[1] / "docs" / "targets.md"


@pytest.fixture(scope="module")
def sim():
    spec = symmetric_spec()
    scan = simulate(spec, Scene.random(5), seed=3)
    return spec, scan


def pixel_points(sample):
    """(K, 3) x, y, z of the valid pixels in row-major order and their flat pixel index."""
    mask = sample["mask"]
    return np.moveaxis(sample["range_image"][5:8], 0, -1)[mask], np.flatnonzero(mask)


def test_instances_are_points_in_boxes_of_the_pixels(sim):
    spec, scan = sim
    for fov in (None, "front90"):
        sample = build_sample(assemble(scan.points, spec.intrinsics(), fov=fov), scan.boxes, KITTI_CLASSES)
        xyz, flat = pixel_points(sample)
        expected = np.full(sample["mask"].size, -1, dtype=np.int32)
        expected[flat] = points_in_boxes(xyz, sample["boxes"])
        assert np.array_equal(sample["target/instance"].reshape(-1), expected)
        assert (expected >= 0).sum() > 500


def test_boxes_behind_across_the_seam_and_around_the_sensor():
    """Boxes straddling azimuth +-pi and one holding the sensor, on full and wrapped-crop images."""
    spec = symmetric_spec()
    scene = Scene.random(6)
    scan = simulate(spec, scene, seed=1)
    params = np.array(
        [
            [-8.0, 0.0, -1.0, 4.0, 2.0, 1.6, 0.3],  # behind: spans the column seam
            [-5.0, 0.5, -1.0, 2.0, 30.0, 2.0, 0.0],  # wide and behind
            [1.0, 0.0, -1.0, 14.0, 10.0, 2.0, 0.1],  # holds the sensor (and overlaps box 1)
            [15.0, -3.0, -0.8, 4.5, 1.9, 1.5, 2.0],
        ]
    )
    boxes = Boxes(params, np.array(["Car", "Van", "Misc", "Cyclist"]), np.zeros(4))
    for fov in (None, (-3 * math.pi / 4, 3 * math.pi / 4)):
        sample = build_sample(assemble(scan.points, spec.intrinsics(), fov=fov), boxes, KITTI_CLASSES)
        xyz, flat = pixel_points(sample)
        expected = np.full(sample["mask"].size, -1, dtype=np.int32)
        expected[flat] = points_in_boxes(xyz, sample["boxes"])
        assert np.array_equal(sample["target/instance"].reshape(-1), expected)
        assert set(np.unique(expected)) >= {0, 1, 2}


def test_box_columns_equal_the_brute_force_test():
    """The binary-searched visits equal |wrap(middle - span)| <= half + span_half over every (box, column)."""
    rng = np.random.default_rng(7)
    for trial in range(40):
        width = int(rng.integers(1, 400))
        middle = rng.uniform(-2 * math.pi, 2 * math.pi, width)  # arcs' middles may leave [-pi, pi)
        half = rng.uniform(0, 0.3 if trial % 2 else 0.01, width)
        half[rng.random(width) < 0.2] = -np.inf  # empty columns
        span_middle = np.concatenate([rng.uniform(-2 * math.pi, 2 * math.pi, 12), [math.pi, -math.pi]])
        span_half = np.concatenate([rng.uniform(0, 1.0, 12), [0.05, 4.0]])  # 4.0: a box around the sensor
        brute = np.abs(T.wrap_angle(middle[None, :] - span_middle[:, None])) <= half[None, :] + span_half[:, None]
        visits = box_search._box_columns(middle, half, span_middle, span_half)
        assert [v.tolist() for v in visits] == [np.flatnonzero(row).tolist() for row in brute]
    # A window just short of a full turn once met itself across the wrap and listed a column twice.
    middle, half = np.array([-math.pi + 3e-10, 0.5]), np.array([0.1, 0.1])
    assert [v.tolist() for v in box_search._box_columns(middle, half, np.array([0.0]), np.array([math.pi - 0.1 - 1e-10]))] == [[0, 1]]


def test_owners_need_only_the_xyz_channels(sim):
    """Waymo-like images: x, y, z in a frame whose origin is 1.4 m behind the sensor, the
    azimuth channel the column's angle in the sensor frame (as Waymo stores it)."""
    spec, scan = sim
    sample = build_sample(assemble(scan.points, spec.intrinsics()), Boxes.empty(), KITTI_CLASSES)
    image = sample["range_image"].copy()
    mask = sample["mask"]
    image[5] = np.where(mask, image[5] + 1.4, 0.0)
    image[4] = np.linspace(math.pi, -math.pi, image.shape[2], endpoint=False)[None, :]
    xyz = np.moveaxis(image[5:8], 0, -1)[mask]
    params = scan.boxes.params.astype(np.float32) + np.float32([1.4, 0, 0, 0, 0, 0, 0])
    # On the ground 4.5 m from the sensor: azimuths 6 degrees (35 columns) apart in the two frames.
    params = np.vstack([params, [[5.4, 2.0, -1.73, 2.0, 1.0, 0.5, 0.0]]]).astype(np.float32)
    owners = box_search.pixel_owners(image, mask, params)
    expected = np.full(mask.size, -1, dtype=np.int32)
    expected[np.flatnonzero(mask)] = points_in_boxes(xyz, params)
    assert np.array_equal(owners.reshape(-1), expected)
    assert (expected >= 0).sum() > 500 and (expected == len(params) - 1).sum() > 20


def test_point_owners_of_sparse_points():
    rng = np.random.default_rng(0)
    xyz = rng.uniform([-30, -30, -3], [30, 30, 3], size=(100000, 3)).astype(np.float32)
    params = np.array(
        [
            [-10.0, 0.2, 0.0, 6.0, 3.0, 2.0, 0.4],  # across the +-pi seam
            [0.0, 0.0, 0.0, 4.0, 4.0, 1.0, 1.0],  # holds the z axis
            [12.0, 5.0, 0.5, 8.0, 2.5, 3.0, -2.0],
            [11.0, 5.5, 0.5, 3.0, 3.0, 3.0, 0.0],  # overlaps box 2: box 2 wins
        ],
        dtype=np.float32,
    )
    got = box_search.point_owners(xyz.T, params)
    assert np.array_equal(got, points_in_boxes(xyz, params))
    assert all((got == m).sum() > 10 for m in range(4))
    assert (points_in_boxes(xyz, params[3:]) == 0).sum() > (got == 3).sum()  # the overlap went to box 2
    # Many boxes: the azimuth-sorted search.
    more = np.vstack([params, rng.uniform([-25, -25, -1, 1, 1, 1, -3], [25, 25, 1, 6, 3, 2, 3], size=(20, 7))]).astype(np.float32)
    assert len(more) > box_search._FEW_BOXES
    assert np.array_equal(box_search.point_owners(xyz.T, more), points_in_boxes(xyz, more))


def test_instances_follow_simulator_truth(sim):
    spec, scan = sim
    # Simulated returns lie on the faces (+- range noise): labels 10 cm larger hold every object point.
    grown = scan.boxes.params + [0, 0, 0, 0.2, 0.2, 0.2, 0]
    boxes = Boxes(grown, scan.boxes.class_names, scan.boxes.difficulty)
    ri = assemble(scan.points, spec.intrinsics())
    sample = build_sample(ri, boxes, KITTI_CLASSES)
    truth = scan.box_index[ri.point_index[ri.mask]]
    got = sample["target/instance"][ri.mask]
    on_object = truth >= 0
    assert on_object.sum() > 1000 and np.array_equal(got[on_object], truth[on_object])
    classes = KITTI_CLASSES.lookup(scan.boxes.class_names)
    assert np.array_equal(sample["target/class"][ri.mask][on_object], classes[truth[on_object]])
    assert np.all(sample["target/class"][sample["target/instance"] < 0] == 0)


def test_same_object_neighbours_brute_force(sim):
    spec, scan = sim
    for fov, wraps in (("front90", False), (None, True)):
        sample = build_sample(assemble(scan.points, spec.intrinsics(), width=1024, fov=fov), scan.boxes, KITTI_CLASSES)
        inst, mask = sample["target/instance"], sample["mask"]
        top, left = sample["target/top_same"], sample["target/left_same"]
        h, w = mask.shape
        rows = range(0, h, 3) if wraps else range(h)
        for r in rows:
            for c in range(w):
                for (rr, cc), got in (((r - 1, c), top[r, c]), ((r, c - 1), left[r, c])):
                    if cc < 0 and wraps:
                        cc = w - 1
                    if rr < 0 or cc < 0 or not (mask[r, c] and mask[rr, cc]):
                        assert got == -1
                    else:
                        assert got == int(inst[r, c] >= 0 and inst[r, c] == inst[rr, cc])
        assert (top == 1).sum() > 100 and (left == 1).sum() > 100 and (top == 0).sum() > 100


def test_pixel_counts_and_box_targets(sim):
    spec, scan = sim
    sample = build_sample(assemble(scan.points, spec.intrinsics(), width=700), scan.boxes, KITTI_CLASSES)
    inst = sample["target/instance"]
    ids, counts = np.unique(inst[inst >= 0], return_counts=True)
    per_box = np.zeros(len(scan.boxes), dtype=np.int64)
    per_box[ids] = counts
    assert np.array_equal(sample["box_pixels"], per_box)
    assert np.array_equal(sample["target/n_points"], np.where(inst >= 0, per_box[np.maximum(inst, 0)], 0))
    assert sample["target/num_valid"][0] == sample["mask"].sum()
    # Every point of the image (all layers) in a box, counted per box.
    layers_xyz = sample["layers/points"][:, 5:8]
    xyz, _ = pixel_points(sample)
    owners = points_in_boxes(np.concatenate([xyz, layers_xyz]), sample["boxes"])
    assert len(layers_xyz) > 0
    assert np.array_equal(sample["box_points"], np.bincount(owners[owners >= 0], minlength=len(scan.boxes)))
    box = sample["target/box"]
    assert np.array_equal(box[:, inst >= 0], sample["boxes"][inst[inst >= 0]].T)
    assert np.all(box[:, inst < 0] == 0) and np.all(sample["target/box_relative"][:, inst < 0] == 0)


def test_relative_boxes_hand_values():
    def channels(x, y, z):
        ch = np.zeros((8, 1))
        ch[5:8, 0] = x, y, z
        ch[4, 0] = math.atan2(y, x)
        return ch

    ahead = relative_boxes(np.array([[12.0, 1.0, 0.5, 4.0, 2.0, 1.5, math.pi / 2]]), channels(10.0, 0.0, 0.0))
    np.testing.assert_allclose(ahead[0], [2.0, 1.0, 0.5, 4.0, 2.0, 1.5, math.pi / 2], atol=1e-12)
    left = relative_boxes(np.array([[0.0, 12.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2]]), channels(0.0, 10.0, -1.0))
    np.testing.assert_allclose(left[0], [2.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0], atol=1e-12)
    # Seen from behind-left (azimuth 135 deg), a box 1 m further out along the ray, heading -135 deg.
    a = 3 * math.pi / 4
    back = relative_boxes(np.array([[11 * math.cos(a), 11 * math.sin(a), 0.0, 1.0, 1.0, 1.0, -a]]), channels(10 * math.cos(a), 10 * math.sin(a), 0.0))
    np.testing.assert_allclose(back[0], [1.0, 0.0, 0.0, 1.0, 1.0, 1.0, -2 * a + 2 * math.pi], atol=1e-9)


def test_relative_targets_rebuild_the_boxes(sim):
    spec, scan = sim
    sample = build_sample(assemble(scan.points, spec.intrinsics()), scan.boxes, KITTI_CLASSES)
    owned = sample["target/instance"] >= 0
    rel = sample["target/box_relative"][:, owned].astype(np.float64)
    ch = sample["range_image"][:, owned].astype(np.float64)
    az = ch[4]
    cx = ch[5] + np.cos(az) * rel[0] - np.sin(az) * rel[1]
    cy = ch[6] + np.sin(az) * rel[0] + np.cos(az) * rel[1]
    box = sample["target/box"][:, owned]
    np.testing.assert_allclose(cx, box[0], atol=2e-5)
    np.testing.assert_allclose(cy, box[1], atol=2e-5)
    np.testing.assert_allclose(ch[7] + rel[2], box[2], atol=2e-5)
    np.testing.assert_allclose(T.wrap_angle(rel[6] + az - box[6]), 0.0, atol=2e-6)
    assert np.all(rel[6] >= -math.pi) and np.all(rel[6] < math.pi)


def test_kitti_frames(kitti_root):
    ds = kitti.KittiDataset(kitti_root)
    frame = ds[1]  # Truck, Car, Cyclist
    intr, _ = storage_order_intrinsics(frame.points)
    ri = assemble(frame.points, intr)
    sample = build_sample(ri, frame.boxes, KITTI_CLASSES, meta={"frame_id": frame.frame_id, "dataset": "kitti"})
    assert list(frame.boxes.class_names) == ["Truck", "Car", "Cyclist"]
    assert list(sample["box_class"]) == [-1, 1, 3]
    assert np.array_equal(sample["box_difficulty"], frame.boxes.difficulty)
    assert sample["boxes"].dtype == np.float32 and sample["boxes"].shape == (3, 7)
    # box_points: every stored input point inside each box, straight from the raw cloud.
    kept = ri.point_layer >= 0
    owners = points_in_boxes(frame.points[kept], sample["boxes"])
    assert np.array_equal(sample["box_points"], np.bincount(owners[owners >= 0], minlength=3))
    assert np.all(sample["box_points"] >= 5)  # every labelled object, even the car at 61 m, has returns
    assert np.all(sample["box_pixels"] <= sample["box_points"])
    cls = sample["target/class"]
    assert set(np.unique(cls[sample["target/instance"] == 0])) == {-1}
    assert set(np.unique(cls[sample["target/instance"] == 1])) == {1}
    meta = sample.meta
    assert meta["frame_id"] == "000001" and meta["dataset"] == "kitti" and meta["width"] == 2048
    assert meta["stats"] == ri.stats and ClassMap.from_dict(meta["class_map"]) == KITTI_CLASSES


def test_class_maps():
    assert waymo_adapter.CLASS_MAP.lookup(["Vehicle", "Pedestrian", "Cyclist", "Sign"]).tolist() == [1, 2, 3, 4]
    assert KITTI_CLASSES.lookup(["Car", "Van", "Pedestrian", "Person_sitting", "Cyclist"]).tolist() == [1, -1, 2, -1, 3]
    assert KITTI_CLASSES.names == {1: "Car", 2: "Pedestrian", 3: "Cyclist"}
    with pytest.raises(ConfigError, match="Boat"):
        KITTI_CLASSES.lookup(["Boat"])
    assert ClassMap({"Car": 1}, unknown=-1).lookup(["Boat", "Car"]).tolist() == [-1, 1]
    for bad in ({"Car": 0}, {"Car": 200}, {"Car": "1"}):
        with pytest.raises(ConfigError):
            ClassMap(bad)
    with pytest.raises(ConfigError):
        datasets.get("nuscenes")
    custom = ClassMap({"Car": 1, "Van": 1, "Pedestrian": 2})
    assert ClassMap.from_dict(custom.to_dict()) == custom and custom.names == {1: "Car", 2: "Pedestrian"}


def test_waymo_difficulty_by_point_count(sim):
    spec, scan = sim
    params = np.array([[10.0, 0.0, -1.0, 4.0, 2.0, 1.6, 0.0], [30.0, 5.0, -1.0, 4.0, 2.0, 1.6, 0.0], [200.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    boxes = Boxes(params, np.array(["Vehicle", "Vehicle", "Sign"]), np.array([0, 2, 0]), {"num_lidar_points_in_box": np.array([50, 80, 3])})
    sample = build_sample(assemble(scan.points, spec.intrinsics()), boxes, waymo_adapter.CLASS_MAP, difficulty=waymo_adapter.difficulty)
    assert sample["box_difficulty"].tolist() == [1, 2, 2]
    assert sample["box_class"].tolist() == [1, 1, 4]


def test_bad_boxes_raise(sim):
    spec, scan = sim
    ri = assemble(scan.points[:1000], spec.intrinsics())
    for bad in ([1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0], [1.0, 0.0, 0.0, 1.0, -1.0, 1.0, 0.0], [np.nan, 0, 0, 1, 1, 1, 0]):
        boxes = Boxes(np.array([[5.0, 0, 0, 1, 1, 1, 0], bad]), np.array(["Car", "Car"]), np.zeros(2))
        with pytest.raises(InputError, match="box 1"):
            build_sample(ri, boxes, KITTI_CLASSES, meta={"frame_id": "f7"})


def test_no_boxes_and_empty_image(sim):
    spec, scan = sim
    sample = build_sample(assemble(scan.points, spec.intrinsics()), Boxes.empty(), KITTI_CLASSES)
    assert sample["boxes"].shape == (0, 7) and np.all(sample["target/instance"] == -1) and np.all(sample["target/class"] == 0)
    empty = build_sample(assemble(np.zeros((0, 4), np.float32), spec.intrinsics()), scan.boxes, KITTI_CLASSES)
    assert np.all(empty["box_points"] == 0) and empty["target/num_valid"][0] == 0


def test_recomputed_targets_equal_the_built_ones(sim):
    """compute_targets from a sample's inputs alone (targets deleted, box list edited) follows the new boxes."""
    spec, scan = sim
    for fov in (None, "front90"):
        sample = build_sample(assemble(scan.points, spec.intrinsics(), width=1500, fov=fov), scan.boxes, KITTI_CLASSES)
        inputs = {k: v for k, v in sample.tensors.items() if k not in T.TARGET_NAMES}
        order = np.arange(len(scan.boxes))[::-1]  # boxes reversed: every box gets another index
        inputs["boxes"], inputs["box_class"] = sample["boxes"][order], sample["box_class"][order]
        again = compute_targets(inputs, sample.meta["full_width"])
        assert set(again) == set(T.TARGET_NAMES)
        xyz, flat = pixel_points(sample)
        expected = np.full(sample["mask"].size, -1, dtype=np.int32)
        expected[flat] = points_in_boxes(xyz, inputs["boxes"])
        assert np.array_equal(again["target/instance"].reshape(-1), expected) and (expected >= 0).sum() > 500
        inst = again["target/instance"]
        assert np.array_equal(again["target/class"], np.where(inst >= 0, inputs["box_class"][np.maximum(inst, 0)], 0))
        for name in ("target/box", "target/n_points", "target/top_same", "target/left_same"):
            assert again[name].dtype == sample[name].dtype, name
        assert np.array_equal(again["target/box"][:, inst >= 0], inputs["boxes"][inst[inst >= 0]].T)


def test_documented_tensor_names(sim):
    """docs/targets.md lists exactly the tensors a sample holds, with their dtypes."""
    spec, scan = sim
    sample = build_sample(assemble(scan.points, spec.intrinsics(), width=512), scan.boxes, KITTI_CLASSES)
    documented = dict(re.findall(r"^\| `([a-z_/]+)` \| [^|]+ \| (\w+) \|", DOCS.read_text(), flags=re.M))
    assert documented == {name: str(value.dtype) for name, value in sample.tensors.items()}
