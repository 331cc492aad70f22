"""Augmentation exactness: augmenting a sample equals assembling the mirrored / rotated scan.

The sensor is the simulator's HDL-64E geometry with every laser's shots on the column
centres (a symmetric sensor model), so mirroring or rotating the points by whole columns
maps the pixel grid onto itself.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from rangekit import Boxes, ConfigError
from rangekit.datasets.kitti import CLASS_MAP as KITTI_CLASSES
from rangekit import augment as A
from rangekit.assembly import assemble
from rangekit.sample import Sample
from rangekit.synth import Scene, simulate
from rangekit.range_image import LayerPoints
from rangekit.targets import LAYER_NAMES, build_sample, compute_targets

from test_assembly import symmetric_spec

WIDTH = 2048
# Rotation-invariant or rotated float values are recomputed by the reference from
# float32 coordinates: they agree to float32 rounding, not bit for bit.
FLOAT_TOLERANCE = {"range_image": 2e-5, "layers/points": 2e-5, "boxes": 1e-5, "target/box": 1e-5, "target/box_relative": 1e-5}


@pytest.fixture(scope="module")
def scene():
    spec = symmetric_spec(WIDTH)
    scan = simulate(spec, Scene.random(8), seed=4)
    # Simulated returns lie on the object faces; labels 20 cm larger keep every point well
    # inside, clear of the float32 rounding of rotated coordinates at a face.
    boxes = Boxes(scan.boxes.params + [0, 0, 0, 0.2, 0.2, 0.2, 0], scan.boxes.class_names, scan.boxes.difficulty)
    return spec, scan, boxes


def make_sample(spec, points, boxes, fov=None, width=WIDTH) -> Sample:
    return build_sample(assemble(points, spec.intrinsics(), width=width, fov=fov), boxes, KITTI_CLASSES, meta={"frame_id": "sim"})


def assert_samples_equal(got: Sample, want: Sample, exact_floats: bool) -> None:
    assert set(got.tensors) == set(want.tensors)
    for name, value in want.tensors.items():
        assert got[name].dtype == value.dtype and got[name].shape == value.shape, name
        if value.dtype.kind == "f" and not exact_floats and name in FLOAT_TOLERANCE:
            np.testing.assert_allclose(got[name], value, rtol=0, atol=FLOAT_TOLERANCE[name], err_msg=name)
            # x, y, z come from the same rotation of the same float32 values: bit-exact.
            if name == "range_image":
                assert np.array_equal(got[name][5:8], value[5:8])
            if name == "layers/points":
                assert np.array_equal(got[name][:, 5:8], value[:, 5:8])
        else:
            assert np.array_equal(got[name], value), name
    for key in ("column_offset", "full_width", "width"):
        assert got.meta[key] == want.meta[key], key
    if want.meta["fov"] is not None:
        np.testing.assert_allclose(got.meta["fov"], want.meta["fov"], atol=1e-9)


def mirrored(boxes: Boxes) -> Boxes:
    return Boxes(boxes.params * [1, -1, 1, 1, 1, 1, -1], boxes.class_names, boxes.difficulty)


def rotated(boxes: Boxes, angle: float) -> Boxes:
    params = boxes.params.copy()
    params[:, 0], params[:, 1] = A.rotate_xy(params[:, 0], params[:, 1], angle)
    params[:, 6] += angle
    return Boxes(params, boxes.class_names, boxes.difficulty)


def assert_targets_recompute(sample: Sample) -> None:
    again = compute_targets(sample.tensors, sample.meta["full_width"])
    for name, value in again.items():
        if name == "target/box_relative":
            np.testing.assert_allclose(sample[name], value, rtol=0, atol=1e-5)
        else:
            assert np.array_equal(sample[name], value), name


@pytest.mark.parametrize("fov", [None, "front90", "front30"])  # front30: 171 columns, an odd width off-centre
def test_flip_equals_assembling_the_mirrored_scan(scene, fov):
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points, boxes, fov)
    flipped = A.flip(sample)
    mirror_fov = None if fov is None else tuple(-a for a in sample.meta["fov"][::-1])
    reference = make_sample(spec, A.mirror_points(scan.points), mirrored(boxes), mirror_fov)
    assert_samples_equal(flipped, reference, exact_floats=False)
    assert np.array_equal(flipped["target/instance"], reference["target/instance"])
    assert_targets_recompute(flipped)
    assert flipped.meta["augment"] == [{"flip": True}]


def test_flip_is_exact_and_an_involution(scene):
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points, boxes, width=512)  # four shots a column: extra layers too
    assert sample["layers/layer"].max() >= 2  # several extra layers
    flipped = A.flip(sample)
    reference = make_sample(spec, A.mirror_points(scan.points), mirrored(boxes), width=512)
    # A mirror only negates: the image floats agree bit for bit.
    for name in ("range_image", "mask", "point_index", *LAYER_NAMES, "target/left_same"):
        assert np.array_equal(flipped[name], reference[name]), name
    twice = A.flip(flipped)
    for name, value in sample.tensors.items():
        if name != "boxes":  # a heading of exactly -pi comes back as -pi, others exactly
            assert np.array_equal(twice[name], value), name


@pytest.mark.parametrize("fov", [None, "front90", (-3 * math.pi / 4, 3 * math.pi / 4)])
@pytest.mark.parametrize("columns", [1, 300, -777])
def test_shift_equals_assembling_the_rotated_scan(scene, fov, columns):
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points, boxes, fov)
    shifted = A.shift(sample, columns)
    angle = A.shift_angle(columns, WIDTH)
    shifted_fov = None if fov is None else tuple(a + angle for a in sample.meta["fov"])
    reference = make_sample(spec, A.rotate_points(scan.points, angle), rotated(boxes, angle), shifted_fov)
    assert_samples_equal(shifted, reference, exact_floats=False)
    assert_targets_recompute(shifted)
    if fov is not None:  # a crop keeps its pixels; its window moves
        assert shifted.meta["column_offset"] == (sample.meta["column_offset"] + columns) % WIDTH
        assert np.array_equal(shifted["point_index"], sample["point_index"])


def test_shift_rolls_a_full_sweep_with_wrap_around(scene):
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points, boxes, width=512)
    shifted = A.shift(sample, 10)
    assert np.array_equal(shifted["point_index"], np.roll(sample["point_index"], 10, axis=1))
    dense, shifted_dense = (LayerPoints(*(s[name] for name in LAYER_NAMES)).images((64, 512)) for s in (sample, shifted))
    assert len(dense) == len(shifted_dense) >= 2
    for before, after in zip(dense, shifted_dense):
        assert np.array_equal(after.mask, np.roll(before.mask, 10, axis=1))
        assert np.array_equal(after.point_index, np.roll(before.point_index, 10, axis=1))
    back = A.shift(shifted, -10)
    for name in ("mask", "point_index", "target/instance", "target/left_same", "layers/point_index", "layers/col"):
        assert np.array_equal(back[name], sample[name]), name
    np.testing.assert_allclose(back["range_image"], sample["range_image"], atol=2e-5)
    np.testing.assert_allclose(back["layers/points"], sample["layers/points"], atol=2e-5)
    assert back.meta["augment"] == [{"shift": 10}, {"shift": 502}]


def test_untouched_tensors_are_shared_and_the_input_is_not_modified(scene):
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points, boxes, "front90")
    before = sample.copy()
    shifted = A.shift(sample, 5)
    A.flip(sample)
    assert shifted["target/box_relative"] is sample["target/box_relative"]
    for name, value in before.tensors.items():
        assert np.array_equal(sample[name], value), name


def test_policy_is_seedable_and_per_index_reproducible(scene):
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points, boxes, "front90")
    draws = [A.AugmentPolicy(seed=3).draw(WIDTH) for _ in range(2)]
    assert draws[0] == draws[1]
    policy = A.AugmentPolicy(flip_probability=0.5, max_shift=40, seed=11)
    seq = [policy.draw(WIDTH) for _ in range(200)]
    assert 60 < sum(f for f, _ in seq) < 140 and {s for _, s in seq} <= set(range(-40, 41)) and len({s for _, s in seq}) > 30
    policy.reseed(11)
    assert [policy.draw(WIDTH) for _ in range(200)] == seq
    a, b = A.AugmentPolicy(seed=5), A.AugmentPolicy(seed=5)
    b.draw(WIDTH)  # a different stream position does not matter for indexed draws
    out_a, out_b = a(sample, index=17), b(sample, index=17)
    assert out_a.meta["augment"] == out_b.meta["augment"]
    assert all(np.array_equal(out_a[k], out_b[k]) for k in out_a.tensors)
    never = A.AugmentPolicy(flip_probability=0.0, max_shift=0)
    assert never(sample) is sample
    with pytest.raises(ConfigError):
        A.AugmentPolicy(flip_probability=1.5)
    with pytest.raises(ConfigError):
        A.AugmentPolicy(max_shift=-1)


def test_unknown_tensors_and_missing_geometry_are_errors(scene):
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points[:5000], boxes)
    odd = Sample({**sample.tensors, "my/feature": np.zeros(sample["mask"].shape)}, sample.meta)
    with pytest.raises(ConfigError, match="my/feature"):
        A.flip(odd)
    with pytest.raises(ConfigError, match="full_width"):
        A.shift(Sample(sample.tensors, {}), 3)
    no_instance = {k: v for k, v in sample.tensors.items() if k != "target/instance"}
    with pytest.raises(ConfigError, match="target/instance"):
        A.flip(Sample(no_instance, sample.meta))
    no_layer_cols = {k: v for k, v in sample.tensors.items() if k != "layers/col"}
    with pytest.raises(ConfigError, match="layers/col"):
        A.shift(Sample(no_layer_cols, sample.meta), 3)


@pytest.mark.parametrize("fov", [None, "front90"])
def test_one_pass_transform_equals_flip_then_shift(scene, fov):
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points, boxes, fov)
    once = A.transform(sample, flip=True, columns=123)
    twice = A.shift(A.flip(sample), 123)
    assert_samples_equal(once, twice, exact_floats=True)
    assert once.meta["augment"] == [{"flip": True, "shift": 123}]
    assert_targets_recompute(once)


def stored_as_half(name: str, value: np.ndarray) -> bool:
    """What ``--dtype float16`` shards store as float16: per-pixel float images and the layers' point values."""
    return value.dtype == np.float32 and (value.ndim >= 3 or name == "layers/points")


def test_float16_samples_keep_their_dtypes(scene):
    """Shards may store per-pixel floats as float16; augmenting such a sample keeps float16 and agrees."""
    spec, scan, boxes = scene
    sample = make_sample(spec, scan.points, boxes, width=512)
    half = Sample(
        {k: v.astype(np.float16) if stored_as_half(k, v) else v for k, v in sample.tensors.items()},
        sample.meta,
    )
    for augmented, reference in ((A.flip(half), A.flip(sample)), (A.shift(half, 37), A.shift(sample, 37))):
        for name, value in reference.tensors.items():
            assert augmented[name].dtype == half[name].dtype, name
            if stored_as_half(name, value):
                np.testing.assert_allclose(augmented[name], value, rtol=2e-3, atol=2e-2, err_msg=name)
            else:
                assert np.array_equal(augmented[name], value), name


def test_kitti_augmented_targets_recompute(kitti_root):
    """On a real scan (a sensor with per-laser azimuth offsets) the moved targets still equal recomputed ones."""
    from rangekit.io import kitti

    from test_assembly import storage_order_intrinsics

    frame = kitti.KittiDataset(kitti_root)[1]
    intr, _ = storage_order_intrinsics(frame.points)
    for fov in (None, "front90"):
        sample = make_sample_from(frame, intr, fov)
        assert (sample["target/instance"] >= 0).sum() > 50
        for augmented in (A.flip(sample), A.shift(sample, 411), A.transform(sample, flip=True, columns=-90)):
            assert_targets_recompute(augmented)
        back = A.shift(A.shift(A.flip(A.flip(sample)), 5), -5)
        for name in ("mask", "point_index", "target/instance", "target/left_same", "layers/point_index"):
            assert np.array_equal(back[name], sample[name]), name


def make_sample_from(frame, intr, fov) -> Sample:
    return build_sample(assemble(frame.points, intr, width=2048, fov=fov), frame.boxes, KITTI_CLASSES, meta={"frame_id": frame.frame_id})
