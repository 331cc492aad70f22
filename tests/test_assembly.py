"""Assembly against simulator ground truth, the three real KITTI frames, and bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rangekit
from rangekit import ConfigError, Frame, InputError, LaserIntrinsics
from rangekit.assembly import POINT_STATUS, assemble, fov_columns
from rangekit.conventions import CHANNEL_INDEX
from rangekit.io import kitti
from rangekit.synth import Scene, SensorSpec, simulate

STATUS_KEYS = [name for code, name in POINT_STATUS.items() if code != 0]


def symmetric_spec(azimuth_steps: int = 2048, **measurement) -> SensorSpec:
    """HDL-64E-like geometry with every laser's shots on the column centres of a ``azimuth_steps`` image."""
    base = SensorSpec.hdl64e(azimuth_steps=azimuth_steps)
    offsets = np.full(base.num_lasers, math.pi / azimuth_steps)  # half a shot: column centres
    return SensorSpec(base.inclination, base.height, offsets, azimuth_steps=azimuth_steps, **measurement)


@pytest.fixture(scope="module")
def sim():
    spec = symmetric_spec()
    return spec, simulate(spec, Scene.random(4), seed=2)


def truth_columns(scan, width: int) -> np.ndarray:
    """Column of every point from its true shot: shot k fires at azimuth (k + 0.5) * 2 pi / steps."""
    steps = scan.spec.azimuth_steps
    u = (steps / 2 - scan.shot - 0.5) * (width / steps)
    return np.floor(np.mod(u, width)).astype(np.int64)


def storage_order_intrinsics(points: np.ndarray, azimuth_steps: int = 2048) -> tuple[LaserIntrinsics, np.ndarray]:
    """Intrinsics fitted from KITTI storage order, independent of the estimator.

    Each laser's points are stored contiguously, azimuth increasing from just
    left of straight ahead through +-pi; a laser's run ends where the
    unwrapped azimuth passes a multiple of 2 pi. Per run, z = h + d tan(i) by
    least squares. Returns the intrinsics and each point's true row.
    """
    az = np.arctan2(points[:, 1], points[:, 0]).astype(np.float64)
    unwrapped = az + 2 * np.pi * np.concatenate([[0], np.cumsum(np.diff(az) < -np.pi)])
    run = np.floor(unwrapped / (2 * np.pi)).astype(np.int64)
    run -= run.min()
    assert run.max() + 1 == 64 and np.all(np.diff(run) >= 0)
    d = np.hypot(points[:, 0], points[:, 1]).astype(np.float64)
    z = points[:, 2].astype(np.float64)
    fits = [np.linalg.lstsq(np.stack([np.ones(int(s.sum())), d[s]], 1), z[s], rcond=None)[0] for s in (run == r for r in range(64))]
    height, slope = np.array(fits).T
    order = np.argsort(-slope)
    rows = np.argsort(order)[run]
    return LaserIntrinsics(np.arctan(slope[order]), height[order], None, azimuth_steps), rows


@pytest.fixture(scope="module")
def kitti_frames(kitti_root):
    ds = kitti.KittiDataset(kitti_root)
    return [ds[i] for i in range(len(ds))]


def check_accounting(ri, n: int) -> None:
    """Every input point is counted once, and the per-point arrays agree with the images."""
    stats = ri.stats
    assert stats["input"] == n
    assert stats["layer0"] + stats["extra_layers"] + sum(stats[k] for k in STATUS_KEYS) == n
    assert stats["layer0"] == int(ri.mask.sum())
    assert stats["extra_layers"] == sum(int(layer.mask.sum()) for layer in ri.layers)
    assert stats["layers"] == ri.num_layers
    stored = np.flatnonzero(ri.point_layer >= 0)
    assert np.array_equal(np.sort(ri.unproject_index()), stored)
    assert np.all(ri.point_status[stored] == 0) and np.all(ri.point_status[ri.point_layer < 0] != 0)
    images = [ri, *ri.layers]
    for i in stored[:: max(1, len(stored) // 5000)]:
        layer = images[ri.point_layer[i]]
        assert layer.point_index[ri.point_row[i], ri.point_col[i]] == i


def test_sim_rows_and_columns_match_ground_truth(sim):
    spec, scan = sim
    ri = assemble(scan.points, spec.intrinsics(), width=2048)
    assert ri.shape == (64, 2048) and ri.tensor.dtype == np.float32
    np.testing.assert_array_equal(ri.point_row, scan.laser)
    np.testing.assert_array_equal(ri.point_col, truth_columns(scan, 2048))
    # One shot per pixel at the native width: nothing collides.
    assert ri.stats["layer0"] == len(scan.points) and ri.num_layers == 1
    check_accounting(ri, len(scan.points))


def test_channels_are_the_points_own_values(sim):
    spec, scan = sim
    ri = assemble(scan.points, spec.intrinsics())
    idx = ri.point_index[ri.mask]
    p = scan.points[idx].astype(np.float64)
    ch = {name: ri.channel(name)[ri.mask] for name in rangekit.CHANNELS}
    for k, name in enumerate("xyz"):
        assert np.array_equal(ch[name], scan.points[idx, k])
    assert np.array_equal(ch["intensity"], scan.points[idx, 3])
    assert np.all(ch["elongation"] == 0)
    np.testing.assert_allclose(ch["range"], np.linalg.norm(p[:, :3], axis=1), rtol=3e-7)
    np.testing.assert_allclose(ch["azimuth"], np.arctan2(p[:, 1], p[:, 0]), atol=1e-6)
    np.testing.assert_allclose(ch["inclination"], np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])), atol=1e-6)
    # Empty pixels are all zero, point_index -1.
    assert np.all(ri.tensor[:, ~ri.mask] == 0) and np.all(ri.point_index[~ri.mask] == -1)


def test_collisions_keep_the_closest_point_and_layer_the_rest(sim):
    spec, scan = sim
    width = 512  # four shots per column
    ri = assemble(scan.points, spec.intrinsics(), width=width)
    # Expected layers from the true pixel: rank by (range, input index) within each pixel.
    pix = scan.laser.astype(np.int64) * width + truth_columns(scan, width)
    rng = np.linalg.norm(scan.points[:, :3].astype(np.float64), axis=1).astype(np.float32)
    order = np.lexsort((np.arange(len(pix)), rng, pix))
    first = np.r_[True, pix[order][1:] != pix[order][:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(len(pix)), 0))
    expected = np.empty(len(pix), dtype=np.int64)
    expected[order] = np.arange(len(pix)) - start
    np.testing.assert_array_equal(ri.point_layer, expected)
    assert ri.num_layers == expected.max() + 1 >= 4
    # The main image holds the minimum range of every pixel.
    min_range = np.full(64 * width, np.inf, dtype=np.float32)
    np.minimum.at(min_range, pix, rng)
    assert np.array_equal(ri.range.reshape(-1)[ri.mask.reshape(-1)], min_range[np.isfinite(min_range)])
    # Extra layers get farther: range grows layer by layer wherever both hold a point.
    for near, far in zip([ri, *ri.layers[:-1]], ri.layers):
        both = near.mask & far.mask
        assert np.all(far.mask <= near.mask) and np.all(far.range[both] >= near.range[both])
    check_accounting(ri, len(scan.points))


def test_layer_cap_drops_and_counts(sim):
    spec, scan = sim
    full = assemble(scan.points, spec.intrinsics(), width=512)
    capped = assemble(scan.points, spec.intrinsics(), width=512, layers=2)
    assert capped.num_layers == 2
    assert capped.stats["dropped"] == int((full.point_layer >= 2).sum()) > 0
    assert np.array_equal(capped.tensor, full.tensor) and np.array_equal(capped.layers[0].tensor, full.layers[0].tensor)
    assert np.all(capped.point_status[full.point_layer >= 2] == 5) and np.all(capped.point_layer[full.point_layer >= 2] == -1)
    check_accounting(capped, len(scan.points))


def test_unproject_gives_back_every_point_bit_exactly(sim):
    spec, scan = sim
    ri = assemble(scan.points, spec.intrinsics(), width=700)
    assert ri.num_layers > 1
    back, index = ri.unproject(), ri.unproject_index()
    assert back.dtype == np.float32 and back.shape == (len(scan.points), 8)
    assert np.array_equal(np.sort(index), np.arange(len(scan.points)))
    xyz = back[:, CHANNEL_INDEX["x"] : CHANNEL_INDEX["z"] + 1]
    assert xyz.tobytes() == scan.points[index, :3].tobytes()
    assert back[:, CHANNEL_INDEX["intensity"]].tobytes() == scan.points[index, 3].tobytes()
    main_only = ri.unproject(layers=False)
    assert len(main_only) == ri.stats["layer0"]


def test_layer_points_list_every_extra_point_and_give_back_the_dense_layers(sim):
    """The point-list form of the extra layers (what samples and shards store) loses nothing."""
    spec, scan = sim
    ri = assemble(scan.points, spec.intrinsics(), width=700)
    listed = ri.layer_points()
    assert listed.num_layers == len(ri.layers) >= 2
    main = ri.stats["layer0"]
    assert len(listed.points) == ri.stats["extra_layers"] == len(scan.points) - main
    # the rows of unproject() after the main image's, bit for bit, in the same order
    assert listed.points.dtype == np.float32 and listed.points.tobytes() == ri.unproject()[main:].tobytes()
    assert np.array_equal(listed.point_index, ri.unproject_index()[main:])
    i = listed.point_index
    assert np.array_equal(listed.row, ri.point_row[i]) and np.array_equal(listed.col, ri.point_col[i])
    assert np.array_equal(listed.layer, ri.point_layer[i])
    key = (listed.layer.astype(np.int64) * ri.height + listed.row) * ri.width + listed.col
    assert np.all(np.diff(key) > 0)  # sorted by (layer, row, col), one point per layer and pixel
    for dense, layer in zip(listed.images(ri.shape), ri.layers, strict=True):
        assert np.array_equal(dense.tensor, layer.tensor) and np.array_equal(dense.mask, layer.mask)
        assert np.array_equal(dense.point_index, layer.point_index)
    assert len(assemble(scan.points, spec.intrinsics(), width=2048).layer_points().points) == 0


def test_fov_front90_is_the_front_columns_of_the_full_image(sim):
    spec, scan = sim
    full = assemble(scan.points, spec.intrinsics(), width=2048)
    front = assemble(scan.points, spec.intrinsics(), width=2048, fov="front90")
    assert fov_columns("front90", 2048) == (768, 512)
    assert front.shape == (64, 512) and front.column_offset == 768 and front.full_width == 2048
    assert np.array_equal(front.tensor, full.tensor[:, :, 768:1280])
    assert np.array_equal(front.point_index, full.point_index[:, 768:1280])
    az = front.channel("azimuth")[front.mask]
    assert az.min() > -math.pi / 4 - 1e-3 and az.max() < math.pi / 4 + 1e-3
    assert front.stats["outside_crop"] == int(full.mask.sum() - front.mask.sum())
    check_accounting(front, len(scan.points))
    explicit = assemble(scan.points, spec.intrinsics(), fov=(math.pi / 4, -math.pi / 4))
    assert np.array_equal(explicit.tensor, front.tensor)


def test_fov_wrapping_past_the_back(sim):
    spec, scan = sim
    full = assemble(scan.points, spec.intrinsics(), width=2048)
    rear = assemble(scan.points, spec.intrinsics(), width=2048, fov=(-3 * math.pi / 4, 3 * math.pi / 4))
    assert rear.column_offset == 1792 and rear.width == 512
    expected = np.concatenate([full.tensor[:, :, 1792:], full.tensor[:, :, :256]], axis=2)
    assert np.array_equal(rear.tensor, expected)


def test_fov_names_and_errors():
    assert fov_columns(None, 2048) == (0, 2048) and fov_columns("full", 100) == (0, 100)
    assert fov_columns("front120", 2048) == (2048 // 2 - 341, 683)
    for bad in ("side", "front0", (1.0,), (math.nan, 0.0), (0.1, 0.1 - 1e-6)):
        with pytest.raises(ConfigError):
            fov_columns(bad, 2048)


def test_bad_points_are_counted_or_raise(sim):
    spec, scan = sim
    points = scan.points[:20000].copy()
    points[5, 0] = np.nan
    points[7, 3] = np.inf
    points[9, :3] = 0.0
    points[11, :3] = [10.0, 0.0, 8.0]  # 38 degrees up: far above the top beam
    points[13, :3] = [2.0, 0.0, -40.0]  # straight down
    ri = assemble(points, spec.intrinsics())
    st = ri.stats
    assert (st["nonfinite"], st["zero_range"], st["outside_vertical_fov"]) == (2, 1, 2)
    assert list(ri.point_status[[5, 7, 9, 11, 13]]) == [1, 1, 2, 3, 3]
    assert np.all(ri.point_row[[5, 7, 9, 11, 13]] == -1)
    check_accounting(ri, len(points))
    with pytest.raises(InputError, match="non-finite.*point 5"):
        assemble(points, spec.intrinsics(), invalid="raise")
    points[[5, 7], :] = scan.points[[5, 7]]
    with pytest.raises(InputError, match="zero range.*point 9"):
        assemble(points, spec.intrinsics(), invalid="raise")
    points[9] = scan.points[9]
    with pytest.raises(InputError, match="vertical field of view.*point 11"):
        assemble(points, spec.intrinsics(), invalid="raise")


def test_empty_cloud_gives_an_empty_image(sim):
    spec, _ = sim
    ri = assemble(np.zeros((0, 4), dtype=np.float32), spec.intrinsics(), width=1024)
    assert ri.shape == (64, 1024) and not ri.mask.any() and np.all(ri.point_index == -1)
    assert ri.stats["input"] == 0 and ri.stats["layer0"] == 0 and ri.unproject().shape == (0, 8)


def test_argument_errors(sim):
    spec, scan = sim
    intr = spec.intrinsics()
    with pytest.raises(InputError, match="shape"):
        assemble(scan.points[:, :2], intr)
    with pytest.raises(InputError, match="point_fields"):
        assemble(scan.points, intr, point_fields=("x", "y", "z"))
    for kwargs in ({"width": 0}, {"width": "wide"}, {"layers": 0}, {"invalid": "ignore"}, {"fov": "back"}):
        with pytest.raises(ConfigError):
            assemble(scan.points, intr, **kwargs)
    with pytest.raises(ConfigError):
        assemble(scan.points, "not intrinsics")


def test_frames_fields_and_dtypes(sim):
    spec, scan = sim
    frame = Frame("sim", scan.points, scan.boxes)
    a = assemble(frame, spec.intrinsics())
    # Columns in another order, an elongation column, float64 input.
    reordered = np.column_stack([scan.points[:, 3], scan.points[:, :3], np.full(len(scan.points), 0.25)]).astype(np.float64)
    b = assemble(reordered, spec.intrinsics(), point_fields=("intensity", "x", "y", "z", "elongation"))
    assert np.array_equal(a.point_index, b.point_index)
    for name in ("range", "intensity", "x", "y", "z"):
        assert np.array_equal(a.channel(name), b.channel(name))
    assert np.all(b.channel("elongation")[b.mask] == 0.25)
    assert np.array_equal(assemble(scan.points, spec.intrinsics(), width="native").tensor, a.tensor)


def test_kitti_frames_rows_accounting_and_round_trip(kitti_frames):
    for frame in kitti_frames:
        intr, rows = storage_order_intrinsics(frame.points)
        ri = assemble(frame.points, intr, width=2048)
        assert ri.shape == (64, 2048)
        check_accounting(ri, len(frame.points))
        assert ri.stats["nonfinite"] == ri.stats["zero_range"] == 0
        # The row of a point is the laser that stored it (a handful of noisy returns sit nearer a neighbour's cone).
        kept = ri.point_row >= 0
        assert kept.mean() > 0.999 and np.count_nonzero(ri.point_row[kept] != rows[kept]) <= 5
        back, index = ri.unproject(), ri.unproject_index()
        assert back[:, 5:8].tobytes() == frame.points[index, :3].tobytes()
        assert back[:, 1].tobytes() == frame.points[index, 3].tobytes()
        # Layer 0 holds the closest point of each pixel.
        for layer in ri.layers:
            both = layer.mask
            assert np.all(ri.range[both] <= layer.range[both])


def test_kitti_native_width_puts_almost_every_point_in_layer0(kitti_frames):
    from rangekit.calibration import hough

    intr = hough.estimate_intrinsics([f.points for f in kitti_frames])
    for frame in kitti_frames:
        ri = assemble(frame.points, intr, width="native")
        assert ri.full_width == intr.azimuth_steps
        check_accounting(ri, len(frame.points))
        assert ri.stats["layer0"] / len(frame.points) >= 0.999, (frame.frame_id, ri.stats)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), width=st.sampled_from([16, 64, 101, 512]), cap=st.sampled_from([None, 1, 2, 3]))
def test_layers_match_a_brute_force_reference(seed, width, cap):
    """Random clouds with exact duplicates (range ties), NaNs and zeros against a per-pixel sort in Python."""
    rng = np.random.default_rng(seed)
    intr = LaserIntrinsics(np.radians(np.linspace(4.0, -24.0, 8)), np.zeros(8))
    n = 300
    inc, az, r = np.radians(rng.uniform(-24.0, 4.0, n)), rng.uniform(-math.pi, math.pi, n), rng.uniform(1.0, 40.0, n)
    xyz = np.stack([r * np.cos(inc) * np.cos(az), r * np.cos(inc) * np.sin(az), r * np.sin(inc)], axis=1)
    points = np.column_stack([xyz, rng.uniform(0, 1, n)]).astype(np.float32)
    points = np.concatenate([points, points[rng.integers(0, n, 60)]])  # exact duplicates: ties broken by index
    points[rng.integers(0, len(points), 5), 2] = np.nan
    points[rng.integers(0, len(points), 3), :3] = 0.0
    ri = assemble(points, intr, width=width, layers=cap)
    check_accounting(ri, len(points))

    valid = np.isfinite(points).all(axis=1) & (np.abs(points[:, :3]).sum(axis=1) > 0)
    row, col = intr.assign(np.nan_to_num(points), width)
    distance = np.linalg.norm(points[:, :3].astype(np.float64), axis=1).astype(np.float32)
    groups: dict[tuple[int, int], list[int]] = {}
    for i in np.flatnonzero(valid):
        groups.setdefault((int(row[i]), int(col[i])), []).append(int(i))
    expected = np.full(len(points), -1)
    for members in groups.values():
        for layer, i in enumerate(sorted(members, key=lambda i: (distance[i], i))):
            expected[i] = layer if cap is None or layer < cap else -1
    np.testing.assert_array_equal(ri.point_layer, expected)
    assert ri.stats["dropped"] == sum(max(0, len(m) - cap) for m in groups.values()) if cap else ri.stats["dropped"] == 0
    assert ri.stats["nonfinite"] + ri.stats["zero_range"] == int((~valid).sum())
