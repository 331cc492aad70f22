"""Decoding: pixel_boxes inverts the relative targets, detect gives back the ground-truth boxes of real and
simulated frames, groups wrap at the 360 degree seam only on a full sweep, NMS drops duplicates, bad input is named."""
from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from skimage.measure import label

from rangekit import Boxes, LaserIntrinsics, datasets
from rangekit.assembly import assemble
from rangekit.box_iou import bev_iou, iou_3d
from rangekit.datasets import kitti as kitti_adapter
from rangekit.datasets import waymo as waymo_adapter
from rangekit.datasets.kitti import CLASS_MAP as KITTI_CLASSES
from rangekit.decode import (
    _components,
    detect,
    is_full_sweep,
    looks_like_full_sweep,
    pixel_boxes,
    target_outputs,
)
from rangekit.errors import ConfigError, InputError
from rangekit.io import kitti
from rangekit.io.waymo import WaymoSegment
from rangekit.synth import Scene, simulate
from rangekit.targets import build_sample

from conftest import FIXTURES
from test_assembly import storage_order_intrinsics, symmetric_spec

METHODS = ("group", "nms")


def kitti_samples(root, intrinsics_of, fovs=("full", "front90")):
    adapter = datasets.get("kitti")
    dataset = kitti.KittiDataset(root)
    samples = []
    for index in range(len(dataset)):
        frame = dataset[index]
        for fov in fovs:
            options = adapter.sample_options(split="training", fov=fov)
            sample, _ = kitti_adapter.frame_sample(frame, intrinsics_of(frame), options, frame.frame_id)
            samples.append((f"kitti {frame.frame_id} {fov}", sample, 3))
    return samples


@pytest.fixture(scope="module")
def shared_kitti(kitti_root):
    return kitti_samples(kitti_root, lambda frame: storage_order_intrinsics(frame.points)[0])


@pytest.fixture(scope="module")
def shared_waymo(waymo_dir):
    segment = WaymoSegment(waymo_dir / "segment.tfrecord")
    options = datasets.get("waymo").sample_options(split="validation", width="native")
    return [(f"waymo {i}", waymo_adapter.frame_sample(segment[i], options)[0], 4) for i in range(len(segment))]


@pytest.fixture(scope="module")
def simulated():
    """The shipped fixture frames (true intrinsics) and two more simulated streets at 2048 columns."""
    truth = LaserIntrinsics.from_json(FIXTURES / "kitti" / "intrinsics_true.json")
    samples = kitti_samples(FIXTURES / "kitti", lambda frame: truth)
    spec = symmetric_spec()
    for seed in (11, 12):
        scan = simulate(spec, Scene.random(seed), seed=seed)
        samples.append((f"street {seed}", build_sample(assemble(scan.points, spec.intrinsics()), scan.boxes, KITTI_CLASSES,
                                                       meta={"frame_id": f"street {seed}"}), 3))
    return samples


def decodable(sample) -> np.ndarray:
    """Indices of the boxes a perfect detector can find: a training class and at least one pixel."""
    return np.flatnonzero((sample["box_class"] >= 1) & (sample["box_pixels"] >= 1))


def assert_gives_back_the_boxes(name, sample, num_classes, method):
    wanted = decodable(sample)
    found = detect(target_outputs(sample.tensors, num_classes), sample["range_image"], sample["mask"], method=method,
                   full_sweep=is_full_sweep(sample.meta))
    truth = sample["boxes"][wanted]
    assert found["boxes"].dtype == np.float32 and found["boxes"].shape == (len(wanted), 7), name
    bev, volume = bev_iou(truth, found["boxes"]), iou_3d(truth, found["boxes"])
    match = bev.argmax(axis=1)
    assert len(set(match.tolist())) == len(wanted), f"{name}: two boxes decoded into one"
    rows = np.arange(len(wanted))
    assert bev[rows, match].min(initial=1.0) >= 0.999, name
    assert volume[rows, match].min(initial=1.0) >= 0.999, name
    assert np.array_equal(found["classes"][match], sample["box_class"][wanted]), name
    assert np.all(found["scores"] == 1.0), name
    return len(wanted)


@pytest.mark.parametrize("method", METHODS)
def test_ground_truth_of_every_shared_kitti_frame_decodes_to_its_boxes(shared_kitti, method):
    assert sum(assert_gives_back_the_boxes(*entry, method) for entry in shared_kitti) == 2 * 4  # 1 + 2 + 1 per fov


@pytest.mark.parametrize("method", METHODS)
def test_ground_truth_of_every_shared_waymo_frame_decodes_to_its_boxes(shared_waymo, method):
    assert sum(assert_gives_back_the_boxes(*entry, method) for entry in shared_waymo) == 68


@pytest.mark.parametrize("method", METHODS)
def test_ground_truth_of_simulated_frames_decodes_to_their_boxes(simulated, method):
    assert sum(assert_gives_back_the_boxes(*entry, method) for entry in simulated) > 40


def test_pixel_boxes_give_target_box_on_real_and_simulated_frames(shared_kitti, shared_waymo, simulated):
    for name, sample, _ in [*shared_kitti, *shared_waymo, *simulated]:
        relative, truth = sample["target/box_relative"], sample["target/box"]
        boxes = pixel_boxes(sample["range_image"], relative)
        assert boxes.dtype == np.float32 and boxes.shape == truth.shape, name
        owned = sample["target/instance"] >= 0
        assert np.array_equal(boxes[:, ~owned], truth[:, ~owned]), name  # background: all zero
        assert np.array_equal(boxes[3:6], truth[3:6]), name  # sizes bit for bit
        # The centre: within one float32 rounding of the larger of the centre and the offset it was rebuilt from.
        scale = np.maximum(np.abs(truth[0:3]), np.abs(relative[0:3]))
        assert np.all(np.abs(boxes[0:3] - truth[0:3]) <= np.spacing(scale)), name
        turn = np.abs(np.mod(boxes[6].astype(np.float64) - truth[6] + math.pi, 2 * math.pi) - math.pi)
        assert turn.max() <= 2 * np.spacing(np.float32(math.pi)), name
        assert np.all((boxes[6] >= -math.pi) & (boxes[6] < math.pi)), name


def test_pixel_boxes_hand_values():
    image = np.zeros((8, 1, 2), dtype=np.float32)
    # Pixel 0: a point 10 m to the left (azimuth 90 deg), z -1; pixel 1: behind-left at azimuth 135 deg.
    image[[4, 5, 6, 7], 0, 0] = [math.pi / 2, 0.0, 10.0, -1.0]
    a = 3 * math.pi / 4
    image[[4, 5, 6], 0, 1] = [a, 10 * math.cos(a), 10 * math.sin(a)]
    relative = np.zeros((7, 1, 2), dtype=np.float32)
    relative[:, 0, 0] = [2.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]  # 2 m further out along the ray, heading along it
    relative[:, 0, 1] = [1.0, 0.5, 0.0, 1.0, 1.0, 1.0, -2 * a + 2 * math.pi]
    boxes = pixel_boxes(image, relative)
    np.testing.assert_allclose(boxes[:, 0, 0], [0.0, 12.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2], atol=1e-6)
    # 0.5 m to the left of the ray at 135 deg is (-0.5 sin a, 0.5 cos a) further; heading a + (2 pi - 2a) = -a.
    expected = [11 * math.cos(a) - 0.5 * math.sin(a), 11 * math.sin(a) + 0.5 * math.cos(a), 0.0, 1.0, 1.0, 1.0, -a]
    np.testing.assert_allclose(boxes[:, 0, 1], expected, atol=1e-6)


def scene_sample(params, names, fov=None):
    """A sample of a scene holding only the ground and the given objects (2048 columns).

    The labels are the objects grown by 0.1 m on every side, so that range
    noise never puts a return from an object's face outside its label.
    """
    spec = symmetric_spec()
    params = np.asarray(params, dtype=np.float64)
    solids = Boxes(params, np.array(names), np.zeros(len(names)))
    scan = simulate(spec, Scene(objects=solids, object_albedo=np.full(len(names), 0.5)), seed=0)
    labels = Boxes(params + [0, 0, 0, 0.2, 0.2, 0.2, 0], solids.class_names, solids.difficulty)
    image = assemble(scan.points, spec.intrinsics(), fov=fov)
    return build_sample(image, labels, KITTI_CLASSES, meta={"frame_id": "scene"})


def test_a_box_across_the_seam_is_one_box_on_a_full_sweep():
    sample = scene_sample([[-8.0, 0.0, -0.7, 4.0, 2.0, 1.6, 0.3], [12.0, -4.0, -0.7, 4.2, 1.8, 1.6, 0.2]], ["Car", "Car"])
    instance = sample["target/instance"]
    assert (instance[:, 0] == 0).any() and (instance[:, -1] == 0).any()  # the box straddles columns 0 / W-1
    assert is_full_sweep(sample.meta) and looks_like_full_sweep(sample["range_image"], sample["mask"])
    outputs = target_outputs(sample.tensors, 3)
    joined = detect(outputs, sample["range_image"], sample["mask"], merge_iou=None)  # the sweep is recognised
    assert len(joined["boxes"]) == 2
    assert np.sort(bev_iou(sample["boxes"], joined["boxes"]).max(axis=1)).min() >= 0.999
    cut = detect(outputs, sample["range_image"], sample["mask"], merge_iou=None, full_sweep=False)
    assert len(cut["boxes"]) == 3 and np.count_nonzero(bev_iou(sample["boxes"][:1], cut["boxes"])[0] >= 0.999) == 2
    merged = detect(outputs, sample["range_image"], sample["mask"], full_sweep=False)  # its halves overlap: merged
    assert len(merged["boxes"]) == 2


def test_the_edges_of_a_crop_never_join():
    # A 350 degree crop: its edges at azimuth +-175 deg, behind; a car on each side of the gap.
    params = [[-10.0, 1.5, -0.7, 4.0, 1.8, 1.6, 0.0], [-10.0, -1.5, -0.7, 4.0, 1.8, 1.6, 0.0]]
    sample = scene_sample(params, ["Car", "Car"], fov="front350")
    instance = sample["target/instance"]
    assert (instance[:, 0] == 0).any() and (instance[:, -1] == 1).any()
    assert not is_full_sweep(sample.meta) and not looks_like_full_sweep(sample["range_image"], sample["mask"])
    outputs = target_outputs(sample.tensors, 3)
    outputs["left_same"][:, 0] = 1.0  # a network claiming column 0 continues the last column
    found = detect(outputs, sample["range_image"], sample["mask"], merge_iou=None)
    assert len(found["boxes"]) == 2 and bev_iou(sample["boxes"], found["boxes"]).max(axis=1).min() >= 0.999
    wrongly = detect(outputs, sample["range_image"], sample["mask"], merge_iou=None, full_sweep=True)
    assert len(wrongly["boxes"]) == 1  # what wrapping a crop would do


def test_looks_like_full_sweep_agrees_with_the_metadata(shared_kitti, shared_waymo, simulated):
    for name, sample, _ in [*shared_kitti, *shared_waymo, *simulated]:
        assert looks_like_full_sweep(sample["range_image"], sample["mask"]) == is_full_sweep(sample.meta), name


def test_looks_like_full_sweep_tells_crops_a_degree_short():
    frame = kitti.KittiDataset(FIXTURES / "kitti")[0]
    truth = LaserIntrinsics.from_json(FIXTURES / "kitti" / "intrinsics_true.json")
    for fov, full in (("full", True), ("front359", False), ("front350", False), ("front90", False)):
        image = assemble(frame.points, truth, fov=fov)
        assert looks_like_full_sweep(image.tensor, image.mask) == full, fov
    assert not looks_like_full_sweep(np.zeros((8, 4, 16), np.float32), np.zeros((4, 16), bool))


def one_pixel_outputs(boxes_relative, scores, classes=None, num_classes=1):
    """Outputs of a 1 x K image whose pixels sit at the origin looking along +x (boxes as regressed)."""
    count = len(scores)
    class_scores = np.zeros((num_classes, 1, count), np.float32)
    classes = np.zeros(count, int) if classes is None else np.asarray(classes) - 1
    class_scores[classes, 0, np.arange(count)] = scores
    outputs = {"class_scores": class_scores, "top_same": np.zeros((1, count), np.float32),
               "left_same": np.zeros((1, count), np.float32),
               "box_relative": np.asarray(boxes_relative, np.float32).T[:, None, :]}
    return outputs, np.zeros((8, 1, count), np.float32), np.ones((1, count), bool)


def test_nms_keeps_the_best_of_overlapping_boxes_per_class():
    boxes = [[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],   # score 0.7
             [0.2, 0.0, 0.0, 4.0, 2.0, 1.5, 0.05],  # score 0.9: overlaps the first by IoU ~0.86
             [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],  # apart
             [0.1, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]   # class 2: never suppressed by class 1
    outputs, image, mask = one_pixel_outputs(boxes, [0.7, 0.9, 0.8, 0.6], classes=[1, 1, 1, 2], num_classes=2)
    found = detect(outputs, image, mask, method="nms")
    np.testing.assert_allclose(found["scores"], [0.9, 0.8, 0.6])
    assert found["classes"].tolist() == [1, 1, 2]
    np.testing.assert_allclose(found["boxes"], np.array(boxes, np.float32)[[1, 2, 3]], atol=1e-6)
    loose = detect(outputs, image, mask, method="nms", nms_iou=0.9)
    assert len(loose["boxes"]) == 4


def test_nms_leaves_one_box_per_object_of_noisy_pixel_boxes(simulated):
    name, sample, _ = simulated[-1]
    rng = np.random.default_rng(8)
    outputs = target_outputs(sample.tensors, 3)
    owned = sample["target/instance"] >= 0
    noise = rng.normal(0.0, 0.03, size=(7, np.count_nonzero(owned))).astype(np.float32)
    noise[3:6] = 0.0
    outputs["box_relative"][:, owned] += noise
    outputs["class_scores"] *= rng.uniform(0.6, 1.0, size=outputs["class_scores"].shape[1:]).astype(np.float32)
    found = detect(outputs, sample["range_image"], sample["mask"], method="nms", nms_iou=0.3)
    wanted = decodable(sample)
    assert len(found["boxes"]) == len(wanted) > 10
    assert bev_iou(sample["boxes"][wanted], found["boxes"]).max(axis=1).min() >= 0.5  # 3 cm noise on 0.6 m pedestrians
    assert np.all(np.diff(found["scores"]) <= 0)


def test_a_group_is_the_score_weighted_mean_with_headings_on_the_circle():
    # Three joined pixels: x 1, 2, 4 with class-1 probabilities 1.0, 0.5, 0.5; headings pi - 0.1 and -pi + 0.1.
    boxes = [[1.0, 0.0, 0.0, 4.0, 2.0, 1.0, math.pi - 0.1],
             [2.0, 0.0, 0.0, 4.0, 2.0, 2.0, -math.pi + 0.1],
             [4.0, 0.0, 0.0, 4.0, 2.0, 3.0, math.pi - 0.1]]
    outputs, image, mask = one_pixel_outputs(boxes, [1.0, 0.5, 0.5], num_classes=2)
    outputs["class_scores"][1, 0, 1:] = 0.4  # class 2 nearly as likely on two pixels: the sum still says class 1
    outputs["left_same"][0, 1:] = 0.9
    found = detect(outputs, image, mask, full_sweep=False)
    assert found["classes"].tolist() == [1]
    np.testing.assert_allclose(found["scores"], [2.0 / 3.0], rtol=1e-6)
    # x: (1 + 1 + 2) / 2; height: (1 + 1 + 1.5) / 2; heading: mean of unit vectors (1.5 at pi - 0.1, 0.5 at -pi + 0.1).
    heading = math.atan2(1.5 * math.sin(math.pi - 0.1) + 0.5 * math.sin(-math.pi + 0.1), -2 * math.cos(0.1))
    np.testing.assert_allclose(found["boxes"][0], [2.0, 0.0, 0.0, 4.0, 2.0, 1.75, heading], atol=1e-6)
    apart = detect(outputs, image, mask, same_threshold=0.95, merge_iou=None)
    assert len(apart["boxes"]) == 3
    assert len(detect(outputs, image, mask, same_threshold=0.95, merge_iou=None, score_threshold=0.75)["boxes"]) == 1
    assert len(detect(outputs, image, mask, same_threshold=0.95, merge_iou=None, min_pixels=2)["boxes"]) == 0


def components_by_search(count, first, second):
    """Connected components by breadth-first search: labels 0.. in order of the smallest member."""
    neighbours = [[] for _ in range(count)]
    for u, v in zip(first.tolist(), second.tolist()):
        neighbours[u].append(v)
        neighbours[v].append(u)
    labels, next_label = np.full(count, -1), 0
    for start in range(count):
        if labels[start] < 0:
            labels[start], queue = next_label, deque([start])
            while queue:
                for n in neighbours[queue.popleft()]:
                    if labels[n] < 0:
                        labels[n] = next_label
                        queue.append(n)
            next_label += 1
    return labels


@pytest.mark.parametrize("seed", range(6))
def test_union_find_equals_breadth_first_search(seed):
    rng = np.random.default_rng(seed)
    count = int(rng.integers(1, 400))
    edges = int(rng.integers(0, 2 * count))
    first, second = rng.integers(0, count, edges), rng.integers(0, count, edges)
    assert np.array_equal(_components(count, first, second), components_by_search(count, first, second))


def test_grouping_a_random_mask_equals_skimage_labels_without_wrapping():
    rng = np.random.default_rng(4)
    foreground = rng.random((16, 40)) < 0.55
    outputs, image, mask = one_pixel_outputs(np.tile([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0], (640, 1)), np.ones(640))
    outputs = {key: value.reshape(*value.shape[:-2], 16, 40) for key, value in outputs.items()}
    outputs["top_same"][:] = outputs["left_same"][:] = 1.0
    image = np.zeros((8, 16, 40), np.float32)
    image[5] = np.arange(40)[None, :] * 10.0  # every column its own place, so no groups merge by overlap
    image[6] = np.arange(16)[:, None] * 10.0
    regions = label(foreground, connectivity=1)
    found = detect(outputs, image, foreground, full_sweep=False)
    assert len(found["boxes"]) == regions.max() > 20


def test_target_outputs_hand_values():
    tensors = {"target/class": np.array([[0, 1, 2, -1]], np.int8),
               "target/top_same": np.array([[-1, 1, 0, -1]], np.int8),
               "target/left_same": np.array([[-1, 0, 1, -1]], np.int8),
               "target/box_relative": np.arange(28, dtype=np.float32).reshape(7, 1, 4)}
    outputs = target_outputs(tensors, 2)
    assert outputs["class_scores"].tolist() == [[[0, 1, 0, 0]], [[0, 0, 1, 0]]]
    assert outputs["top_same"].tolist() == [[0, 1, 0, 0]] and outputs["left_same"].tolist() == [[0, 0, 1, 0]]
    assert np.array_equal(outputs["box_relative"], tensors["target/box_relative"])


def test_bad_outputs_are_named():
    outputs, image, mask = one_pixel_outputs([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]] * 3, [0.9, 0.9, 0.9])
    with pytest.raises(InputError, match="no 'top_same'"):
        detect({k: v for k, v in outputs.items() if k != "top_same"}, image, mask)
    with pytest.raises(InputError, match=r"'box_relative' must have shape \(7, 1, 3\); got \(6, 1, 3\)"):
        detect({**outputs, "box_relative": outputs["box_relative"][:6]}, image, mask)
    with pytest.raises(InputError, match=r"'class_scores' must have shape \(C, H, W\)"):
        detect({**outputs, "class_scores": outputs["class_scores"][0]}, image, mask)
    with pytest.raises(InputError, match=r"range_image must be \(8, H, W\)"):
        detect(outputs, image[:7], mask)
    with pytest.raises(InputError, match="mask must be a bool"):
        detect(outputs, image, mask.astype(np.uint8))
    broken = {**outputs, "box_relative": outputs["box_relative"].copy()}
    broken["box_relative"][2, 0, 1] = np.nan
    with pytest.raises(InputError, match=r"'box_relative' has 1 non-finite values on valid pixels \(first at row 0, column 1\)"):
        detect(broken, image, mask)
    assert len(detect(broken, image, mask & (np.arange(3) != 1))["boxes"]) == 1  # an empty pixel's value is never read


@pytest.mark.parametrize("option, value", [("method", "mean-shift"), ("score_threshold", 1.5), ("same_threshold", -0.1),
                                           ("merge_iou", "high"), ("nms_iou", float("nan")), ("min_pixels", 0)])
def test_bad_detect_options_are_config_errors(option, value):
    outputs, image, mask = one_pixel_outputs([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]], [0.9])
    with pytest.raises(ConfigError, match=f"detect: {option}"):
        detect(outputs, image, mask, **{option: value})
