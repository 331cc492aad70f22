"""Waymo range images against the official utilities' output (reference_points.npz).

The reference holds, per frame, laser and return, what
``frame_utils.convert_range_image_to_point_cloud(..., keep_polar_features=True)``
produced: one (range, intensity, elongation, x, y, z) row per pixel with
range > 0, row-major. Required: every row, x/y/z within 1e-4 m (vehicle
frame), range/intensity/elongation exactly.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from rangekit import CHANNELS, RangeImage, conventions
from rangekit.io.waymo import LASER_NAMES, WaymoSegment

XYZ_TOLERANCE = 1e-4  # metres
COLUMNS = [CHANNELS.index(c) for c in ("range", "intensity", "elongation", "x", "y", "z")]


@pytest.fixture(scope="module")
def decoded(waymo_dir):
    segment = WaymoSegment(waymo_dir / "segment.tfrecord")
    frames = [segment[i] for i in range(len(segment))]
    reference = np.load(waymo_dir / "reference_points.npz")
    return segment, frames, {key: reference[key] for key in reference.files}


def test_every_reference_key_is_decoded(decoded):
    _, frames, reference = decoded
    assert len(frames) == 2
    ours = {
        f"frame{i}_laser{laser_id}_return{r}"
        for i, frame in enumerate(frames)
        for laser_id, name in LASER_NAMES.items()
        for r in (1, 2)
        if (name, r) in frame.range_images
    }
    assert ours == set(reference)


def test_points_match_official_utilities(decoded):
    _, frames, reference = decoded
    worst: dict[str, float] = {}
    failures = []
    for key, expected in reference.items():
        frame_index, laser_id, ret = int(key[5]), int(key.split("laser")[1][0]), int(key[-1])
        image = frames[frame_index].range_images[(LASER_NAMES[laser_id], ret)]
        got = image.unproject()[:, COLUMNS]
        if got.shape != expected.shape:
            failures.append(f"{key}: {got.shape[0]} points, official {expected.shape[0]}")
            continue
        if not np.array_equal(got[:, :3], expected[:, :3]):
            failures.append(f"{key}: range/intensity/elongation differ at {int((got[:, :3] != expected[:, :3]).any(1).sum())} points")
        error = float(np.abs(got[:, 3:] - expected[:, 3:]).max()) if len(got) else 0.0
        family = f"{LASER_NAMES[laser_id]} return {ret}"
        worst[family] = max(worst.get(family, 0.0), error)
        if error > XYZ_TOLERANCE:
            failures.append(f"{key}: max |xyz error| {error:.3g} m > {XYZ_TOLERANCE}")
    print("max |xyz - official| per laser / return (m):", {k: f"{v:.2e}" for k, v in sorted(worst.items())})
    assert not failures, "\n".join(failures)


def test_iteration_gives_the_indexed_frames(decoded, waymo_dir):
    """Iterating reads each record into one reused buffer: earlier frames must not change."""
    _, frames, _ = decoded
    iterated = list(WaymoSegment(waymo_dir / "segment.tfrecord"))
    assert len(iterated) == len(frames)
    for got, expected in zip(iterated, frames):
        assert got.frame_id == expected.frame_id
        assert np.array_equal(got.boxes.params, expected.boxes.params)
        assert np.array_equal(got.points, expected.points)
        assert np.array_equal(got.pose, expected.pose)


def test_threads_do_not_change_the_output(decoded, waymo_dir):
    _, frames, _ = decoded
    serial = WaymoSegment(waymo_dir / "segment.tfrecord", workers=1)
    again = serial[1]
    for key, image in frames[1].range_images.items():
        assert np.array_equal(image.tensor, again.range_images[key].tensor), key
        assert np.array_equal(image.point_index, again.range_images[key].point_index), key
    assert np.array_equal(frames[1].points, again.points)
    top_only = WaymoSegment(waymo_dir / "segment.tfrecord", lasers=("TOP",), workers=2)  # pose job beside the TOP job
    assert top_only.workers == 2
    for ret in (1, 2):
        assert np.array_equal(top_only[1].range_images[("TOP", ret)].tensor, again.range_images[("TOP", ret)].tensor)


def test_image_layout_and_masks(decoded):
    _, frames, reference = decoded
    frame = frames[0]
    assert isinstance(frame.range_images[("TOP", 1)], RangeImage)
    for (name, ret), image in frame.range_images.items():
        assert image.tensor.dtype == np.float32 and image.tensor.shape[0] == len(CHANNELS)
        assert np.array_equal(image.mask, image.range > 0)
        # point_index numbers the valid pixels in row-major order, -1 elsewhere
        expected_index = np.where(image.mask, np.cumsum(image.mask).reshape(image.shape) - 1, -1)
        assert np.array_equal(image.point_index, expected_index)
        empty = ~image.mask
        for channel in ("range", "intensity", "elongation", "x", "y", "z"):
            assert not image.channel(channel)[empty].any(), (name, ret, channel)
        assert image.fields["no_label_zone"].shape == image.shape
        assert image.fields["no_label_zone"].dtype == bool
    top = frame.range_images[("TOP", 1)]
    assert top.shape == (64, 2650)
    inclination = top.channel("inclination")[:, 0]
    assert np.all(np.diff(inclination) < 0), "row 0 must be the highest beam"
    assert np.array_equal(frame.calibrations["TOP"].beam_inclinations[::-1].astype(np.float32), inclination)


def _laser_frame(image: RangeImage, extrinsic: np.ndarray) -> np.ndarray:
    xyz = image.unproject()[:, [CHANNELS.index(c) for c in "xyz"]].astype(np.float64)
    inverse = np.linalg.inv(extrinsic)
    return xyz @ inverse[:3, :3].T + inverse[:3, 3]


@pytest.mark.parametrize("laser", ["FRONT", "SIDE_LEFT", "SIDE_RIGHT", "REAR"])
def test_angle_channels_describe_the_points(decoded, laser):
    """Inclination / azimuth channels are the points' angles in the laser frame; columns follow conventions."""
    _, frames, _ = decoded
    frame = frames[0]
    image = frame.range_images[(laser, 1)]
    calibration = frame.calibrations[laser]
    local = _laser_frame(image, calibration.extrinsic)
    rows, cols = np.nonzero(image.mask)
    far = image.range[rows, cols] > 2.0  # nearer, float32 rounding of x, y, z dominates the angles
    local, rows, cols = local[far], rows[far], cols[far]
    inclination = np.arctan2(local[:, 2], np.hypot(local[:, 0], local[:, 1]))
    azimuth = np.arctan2(local[:, 1], local[:, 0])
    assert np.abs(inclination - image.channel("inclination")[rows, cols]).max() < 1e-5
    wrapped = np.angle(np.exp(1j * (azimuth - image.channel("azimuth")[rows, cols])))
    assert np.abs(wrapped).max() < 1e-5
    # column c looks along vehicle azimuth pi - (c + 0.5) 2 pi / W (rangekit.conventions)
    yaw = math.atan2(calibration.extrinsic[1, 0], calibration.extrinsic[0, 0])
    vehicle_azimuth = image.channel("azimuth")[0].astype(np.float64) + yaw
    expected = conventions.column_to_azimuth(np.arange(image.width), image.width)
    assert np.abs(np.angle(np.exp(1j * (vehicle_azimuth - expected)))).max() < 1e-5


def test_top_rolling_shutter_correction_is_applied(decoded):
    """TOP points differ from the uncorrected extrinsic-only points by the vehicle's motion during the sweep."""
    _, frames, _ = decoded
    frame = frames[0]
    image = frame.range_images[("TOP", 1)]
    calibration = frame.calibrations["TOP"]
    rows, cols = np.nonzero(image.mask)
    inc = image.channel("inclination")[rows, cols].astype(np.float64)
    az = image.channel("azimuth")[rows, cols].astype(np.float64)
    r = image.range[rows, cols].astype(np.float64)
    local = np.stack([r * np.cos(inc) * np.cos(az), r * np.cos(inc) * np.sin(az), r * np.sin(inc)], axis=1)
    uncorrected = local @ calibration.extrinsic[:3, :3].T + calibration.extrinsic[:3, 3]
    got = image.unproject()[:, [CHANNELS.index(c) for c in "xyz"]]
    shift = np.linalg.norm(got - uncorrected, axis=1)
    assert shift.max() > 0.05  # metres: the vehicle moves during the 0.1 s sweep
    assert shift.max() < 5.0


def test_frame_points_concatenate_all_images(decoded):
    _, frames, _ = decoded
    frame = frames[0]
    points = frame.points
    assert points.dtype == np.float32
    assert len(points) == sum(int(image.mask.sum()) for image in frame.range_images.values())
    top2 = points[(points[:, 6] == 1) & (points[:, 7] == 2)]
    expected = frame.range_images[("TOP", 2)].unproject()
    assert np.array_equal(top2[:, :3], expected[:, [CHANNELS.index(c) for c in "xyz"]])
    assert np.array_equal(top2[:, 3], expected[:, CHANNELS.index("intensity")])


def test_per_pixel_pose_path_equals_per_column_path(decoded, waymo_dir, monkeypatch):
    """Pose images that vary down a column take the per-pixel path; on WOD's (column-constant) ones both agree."""
    from rangekit.io.waymo import images

    _, frames, _ = decoded
    original = images.PixelPoses.__init__

    def per_pixel(self, image):
        original(self, image)
        assert self.per_column  # WOD pose images are constant down each column
        self.per_column = False

    monkeypatch.setattr(images.PixelPoses, "__init__", per_pixel)
    again = WaymoSegment(waymo_dir / "segment.tfrecord", lasers=("TOP",), workers=1)[0]
    for ret in (1, 2):
        assert np.array_equal(again.range_images[("TOP", ret)].tensor, frames[0].range_images[("TOP", ret)].tensor)


def test_exact_path_without_blas_matches_too(decoded, waymo_dir, monkeypatch):
    """Where np.matmul does not round like TensorFlow, the explicit FMA chains give the same TOP points."""
    from rangekit.io.waymo import f32math

    _, frames, _ = decoded
    monkeypatch.setattr(f32math, "matmul_is_fma_chain", lambda: False)
    again = WaymoSegment(waymo_dir / "segment.tfrecord", lasers=("TOP",), workers=1)[0]
    for ret in (1, 2):
        assert np.array_equal(again.range_images[("TOP", ret)].tensor, frames[0].range_images[("TOP", ret)].tensor)


@pytest.mark.parametrize("laser", ["TOP", "FRONT"])
def test_dense_and_sparse_paths_agree(decoded, laser):
    """Whole-grid and valid-pixels-only construction give identical images (either is an optimisation)."""
    from rangekit.io.waymo import f32math, images

    segment, frames, _ = decoded
    record = segment.read_record(0)
    raw = {ret: images.inflate_return(record, laser, ret) for ret in (1, 2)}
    pixel_pose = images.top_pixel_poses(record) if laser == "TOP" else None
    calibration = record.calibrations[laser]
    world_to_vehicle = f32math.inverse(record.pose) if laser == "TOP" else None
    for ret, image in raw.items():
        dense = images.build_range_image(image, calibration, pixel_pose, world_to_vehicle, dense=True)
        sparse = images.build_range_image(image, calibration, pixel_pose, world_to_vehicle, dense=False)
        reference = frames[0].range_images[(laser, ret)]
        for built in (dense, sparse):
            assert np.array_equal(built.tensor, reference.tensor)
            assert np.array_equal(built.mask, reference.mask)
            assert np.array_equal(built.point_index, reference.point_index)
            assert np.array_equal(built.fields["no_label_zone"], reference.fields["no_label_zone"])
            assert built.stats == reference.stats


def test_no_label_zone_is_channel_3_equal_to_one(decoded):
    """WOD's channel 3 holds 1 at pixels in a no label zone and -1 elsewhere (the official filter keeps != 1)."""
    from rangekit.io.waymo import images

    segment, frames, _ = decoded
    record = segment.read_record(0)
    raw = {ret: images.inflate_return(record, "FRONT", ret) for ret in (1, 2)}
    for ret, image in raw.items():
        flag = image[..., 3]
        assert set(np.unique(flag).tolist()) <= {-1.0, 1.0}
        zone = frames[0].range_images[("FRONT", ret)].fields["no_label_zone"]
        assert np.array_equal(zone, flag == 1.0)
        assert 0 < zone.mean() < 0.5  # a few zones, not the whole image


@pytest.mark.parametrize("height, width", [(64, 2650), (3, 5), (7, 1)])
def test_output_arrays_are_aligned_and_disjoint(height, width):
    """One allocation holds an image's outputs; each array is aligned for its type and owns its own bytes."""
    from rangekit.io.waymo import images

    arrays = images.output_arrays(height, width)
    tensor, mask, index, zone = arrays
    assert tensor.shape == (len(CHANNELS), height, width) and tensor.dtype == np.float32
    assert mask.shape == index.shape == zone.shape == (height, width)
    assert (mask.dtype, index.dtype, zone.dtype) == (bool, np.int32, bool)
    for i, array in enumerate(arrays):
        assert array.flags.aligned and array.flags.c_contiguous
        assert not any(np.shares_memory(array, other) for other in arrays[i + 1 :])


@pytest.mark.parametrize("laser", ["TOP", "FRONT"])
@pytest.mark.parametrize("dense", [True, False])
def test_stale_output_memory_is_fully_overwritten(decoded, laser, dense):
    """Built into arrays full of garbage (as a reused slab is), every element comes out as from fresh memory."""
    from rangekit.io.waymo import f32math, images

    segment, frames, _ = decoded
    record = segment.read_record(0)
    raw = {ret: images.inflate_return(record, laser, ret) for ret in (1, 2)}
    pixel_pose = images.top_pixel_poses(record) if laser == "TOP" else None
    world_to_vehicle = f32math.inverse(record.pose) if laser == "TOP" else None
    for ret, image in raw.items():
        out = images.output_arrays(*image.shape[:2])
        for array in out:
            array.view(np.uint8)[...] = 0x7F  # NaN-like floats, True flags, large indices
        built = images.build_range_image(image, record.calibrations[laser], pixel_pose, world_to_vehicle, dense, out)
        reference = frames[0].range_images[(laser, ret)]
        assert np.array_equal(built.tensor.view(np.uint32), reference.tensor.view(np.uint32))  # bits: +0.0, not -0.0
        assert np.array_equal(built.mask, reference.mask)
        assert np.array_equal(built.point_index, reference.point_index)
        assert np.array_equal(built.fields["no_label_zone"], reference.fields["no_label_zone"])
