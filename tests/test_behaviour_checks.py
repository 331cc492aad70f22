"""Behaviour checks that need no shared data, each written against a bug the rest of the suite once let through.

Every test here was checked by planting its bug by hand once (see the issue
"Tests that catch real bugs") and seeing it fail; the expected values come
from definitions (a frame is yielded once, a face point is inside its box),
not from the code under test.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest

from rangekit import Boxes, ConfigError, LaserIntrinsics
from rangekit import augment as A
from rangekit import box_search
from rangekit import targets as T
from rangekit.assembly import assemble
from rangekit.datasets.kitti import CLASS_MAP as KITTI_CLASSES
from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.io import kitti
from rangekit.sample import Sample
from rangekit.shards import ShardDataset, collate
from rangekit.synth import Scene, simulate
from rangekit.targets import build_sample

from conftest import FIXTURES
from test_assembly import symmetric_spec
from test_shards import make_folder

KITTI_FIXTURE = FIXTURES / "kitti"


# -- shards: collate order, shuffled multi-consumer streams ------------------------------------
def _tiny_sample(k: int) -> Sample:
    return Sample({"value": np.full((2, 3), k, dtype=np.float32), "boxes": np.zeros((k % 3, 7), np.float32)},
                  {"frame_id": f"{k:06d}", "dataset": "test"})


def _folder(root: Path, frames: int, per_shard: int) -> Path:
    """A shard folder of ``frames`` tiny frames (frame k holds the value k), ``per_shard`` frames a shard."""
    root.mkdir(parents=True)
    make_folder(root, [_tiny_sample(k) for k in range(frames)], per_shard=per_shard)
    return root


def test_collate_stacks_items_in_their_order(tmp_path):
    ds = ShardDataset(_folder(tmp_path / "ds", 5, 5))
    items = [ds[k] for k in (3, 0, 4)]
    batch = collate(items)
    assert [float(v[0, 0]) for v in batch["value"]] == [3.0, 0.0, 4.0]
    assert [m["frame_id"] for m in batch["meta"]] == ["000003", "000000", "000004"]
    assert [len(b) for b in batch["boxes"]] == [0, 0, 1]  # ragged box lists stay per item, in order


@pytest.mark.parametrize("frames, per_shard, consumers", [(12, 2, 3), (12, 6, 4), (10, 10, 3)],
                         ids=["whole-shards", "frame-split", "one-shard"])
def test_shuffled_streams_split_every_frame_once_per_epoch_and_follow_the_seed(tmp_path, frames, per_shard, consumers):
    root = _folder(tmp_path / "ds", frames, per_shard)

    def epoch_order(seed: int, epoch: int) -> list[list[int]]:
        ds = ShardDataset(root, seed=seed)
        ds.set_epoch(epoch)
        parts = [ds.stream(shuffle=True, rank=r, world_size=consumers).indices() for r in range(consumers)]
        values = [[int(item["value"][0, 0]) for item in ds.stream(shuffle=True, rank=r, world_size=consumers)]
                  for r in range(consumers)]
        assert values == parts  # the stream yields the frames its indices name
        return parts

    orders = {}
    for seed in (0, 1, 2):
        for epoch in (0, 1):
            parts = epoch_order(seed, epoch)
            flat = [i for part in parts for i in part]
            assert sorted(flat) == list(range(frames)), (seed, epoch)  # each frame once, by exactly one consumer
            orders[seed, epoch] = flat
    assert orders[0, 0] == [i for part in epoch_order(0, 0) for i in part]  # reproducible
    assert len({tuple(o) for o in orders.values()}) == len(orders)  # every seed and epoch its own order


def test_stream_without_shuffle_is_in_manifest_order(tmp_path):
    ds = ShardDataset(_folder(tmp_path / "ds", 6, 3))
    assert ds.stream().indices() == list(range(6))
    assert ds.stream(rank=1, world_size=2).indices() == [3, 4, 5] and len(ds.stream(rank=1, world_size=2)) == 3


# -- augmentation --------------------------------------------------------------------------------
def test_indexed_policy_draws_follow_the_policy_seed():
    draws = {seed: [A.AugmentPolicy(seed=seed).draw(2048, index=i) for i in range(20)] for seed in (0, 1, 7)}
    assert draws[0] == [A.AugmentPolicy(seed=0).draw(2048, index=i) for i in range(20)]
    assert draws[0] != draws[1] and draws[1] != draws[7] and draws[0] != draws[7]
    assert len(set(draws[0])) > 10  # and the index matters too


@pytest.fixture(scope="module")
def sim():
    spec = symmetric_spec(1024)
    return spec, simulate(spec, Scene.random(6), seed=5)


def test_flip_keeps_headings_of_exactly_pi_in_range(sim):
    """Stored headings of exactly -pi (float32) read +pi once negated, which is outside [-pi, pi): it must wrap."""
    spec, scan = sim
    built = build_sample(assemble(scan.points, spec.intrinsics(), width=1024), scan.boxes, KITTI_CLASSES, meta={"frame_id": "sim"})
    pi32 = np.float32(math.pi)
    tensors = dict(built.tensors)
    tensors["boxes"] = built["boxes"].copy()
    tensors["boxes"][:, 6] = np.where(np.arange(len(scan.boxes)) % 2, pi32, -pi32)
    foreground = built["target/instance"] >= 0
    tensors["target/box"] = built["target/box"].copy()
    tensors["target/box"][6][foreground] = -pi32
    flipped = A.flip(Sample(tensors, dict(built.meta)))
    # mirrored about the x-z plane, -pi and pi are both the heading -pi of [-pi, pi)
    assert np.array_equal(flipped["boxes"][:, 6], np.full(len(scan.boxes), -pi32))
    assert foreground.any() and np.array_equal(flipped["target/box"][6][flipped["target/instance"] >= 0],
                                                np.full(int(foreground.sum()), -pi32))


# -- targets: face points at a box's azimuth edges ----------------------------------------------------
def _inside_brute_force(xyz: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(K,) lowest box index holding each point (faces included), float64 on the float32 coordinates."""
    owner = np.full(len(xyz), -1)
    p = np.asarray(params, dtype=np.float64)
    for m in range(len(p) - 1, -1, -1):
        d = xyz.astype(np.float64) - p[m, :3]
        c, s = math.cos(p[m, 6]), math.sin(p[m, 6])
        along, across = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        inside = (np.abs(along) <= p[m, 3] / 2) & (np.abs(across) <= p[m, 4] / 2) & (np.abs(d[:, 2]) <= p[m, 5] / 2)
        owner[inside] = m
    return owner


def _face_points(params: np.ndarray, per_edge: int, rng) -> np.ndarray:
    """float32 points on the faces of each box, corners and edges included (many exactly at the corners)."""
    out = []
    for cx, cy, cz, length, width, height, heading in params.astype(np.float64):
        t = np.concatenate([np.linspace(-0.5, 0.5, per_edge), [-0.5, 0.5] * 4])
        z = cz + rng.uniform(-0.45, 0.45, len(t)) * height
        c, s = math.cos(heading), math.sin(heading)
        for along, across in ((t * length, np.full_like(t, width / 2)), (t * length, np.full_like(t, -width / 2)),
                              (np.full_like(t, length / 2), t * width), (np.full_like(t, -length / 2), t * width)):
            out.append(np.stack([cx + c * along - s * across, cy + s * along + c * across, z], axis=1))
        grid = np.linspace(-0.5, 0.5, 9)
        along, across = (v.ravel() for v in np.meshgrid(grid * length, grid * width))
        for top in (cz + height / 2, cz - height / 2):  # the top and bottom faces
            out.append(np.stack([cx + c * along - s * across, cy + s * along + c * across, np.full_like(along, top)], 1))
    return np.concatenate(out).astype(np.float32)


def _boxes_near_the_seam() -> np.ndarray:
    """Boxes behind the sensor (azimuth near +-pi) and elsewhere, none holding the z axis, none overlapping."""
    rows = []
    for k, (r, azimuth) in enumerate([(8, math.pi - 0.05), (11, -math.pi + 0.08), (15, math.pi), (6, 2.9), (9, -2.8),
                                      (20, 0.3), (14, -1.2), (7, 1.7), (25, -math.pi + 0.01), (12, 2.2)]):
        rows.append([r * math.cos(azimuth), r * math.sin(azimuth), -0.5, 3.0 + 0.3 * k, 1.6 + 0.1 * k, 1.5, 0.37 * k - 1.5])
    return np.array(rows, dtype=np.float32)


def test_face_points_on_every_side_of_boxes_near_the_seam_are_owned():
    """Dense images (pixel_owners) and sparse points (point_owners, > _FEW_BOXES boxes) give every face point inside."""
    rng = np.random.default_rng(11)
    params = _boxes_near_the_seam()
    assert len(params) > box_search._FEW_BOXES
    xyz = _face_points(params, 41, rng)
    want = _inside_brute_force(xyz, params)
    assert (want >= 0).sum() > 0.4 * len(xyz) and set(want[want >= 0]) == set(range(len(params)))
    assert np.array_equal(box_search.point_owners(xyz.T, params), want)
    # the same points as a range image: columns in azimuth order (column 0 at +pi), 16 rows a column
    order = np.argsort(-np.arctan2(xyz[:, 1], xyz[:, 0]), kind="stable")
    rows = 16
    width = -(-len(xyz) // rows)
    image = np.zeros((8, rows, width), dtype=np.float32)
    mask = np.zeros((rows, width), dtype=bool)
    col, row = np.divmod(np.arange(len(xyz)), rows)
    image[5:8, row, col] = xyz[order].T
    mask[row, col] = True
    owners = box_search.pixel_owners(image, mask, params)
    assert np.array_equal(owners[row, col], want[order])
    assert np.all(owners[~mask] == -1)


# -- assembly: the vertical margin at its boundary ------------------------------------------------------
def test_vertical_margin_keeps_points_within_it_and_drops_the_rest():
    inclination = np.array([0.10, 0.05, 0.0, -0.05])  # row 0 the top beam; spacing 0.05 rad at both edges
    intrinsics = LaserIntrinsics(inclination, np.zeros(4), azimuth_steps=64)
    beyond = np.array([0.2, 0.45, 0.55, 0.9, 1.4])  # beam spacings past the edge beam
    seen = np.concatenate([0.10 + 0.05 * beyond, -0.05 - 0.05 * beyond])
    r = 20.0
    points = np.stack([r * np.cos(seen), np.zeros_like(seen), r * np.sin(seen), np.zeros_like(seen)], 1).astype(np.float32)
    for margin, kept_per_edge in ((0.5, 2), (1.0, 4), (0.0, 0), (2.0, 5)):
        image = assemble(points, intrinsics, width=64, vertical_margin=margin)
        assert image.stats["outside_vertical_fov"] == 2 * (5 - kept_per_edge), margin
        kept_rows = image.point_row[image.point_layer >= 0]
        assert sorted(kept_rows.tolist()) == [0] * kept_per_edge + [3] * kept_per_edge, margin


# -- conversion: the layer cap and the config checks ---------------------------------------------------
def _kitti_one_frame(root: Path) -> Path:
    for sub, ext in (("velodyne", "bin"), ("calib", "txt"), ("label_2", "txt")):
        (root / "training" / sub).mkdir(parents=True)
        shutil.copyfile(KITTI_FIXTURE / "training" / sub / f"000000.{ext}", root / "training" / sub / f"000000.{ext}")
    return root


def test_layer_cap_reaches_the_conversion(tmp_path):
    root = _kitti_one_frame(tmp_path / "kitti")
    outputs = {}
    for cap in (None, 1, 2):
        config = ConvertConfig("kitti", [str(root)], intrinsics=str(KITTI_FIXTURE / "intrinsics_true.json"),
                               width=1024, layers=cap)
        result = convert(config, tmp_path / f"out-{cap}", RunOptions(workers=1))
        outputs[cap] = ShardDataset(tmp_path / f"out-{cap}")[0], result.manifest.frames[0].stats
    (full, full_stats), (one, one_stats), (two, two_stats) = outputs[None], outputs[1], outputs[2]
    layer_counts = np.bincount(full["layers/layer"])
    assert len(layer_counts) > 2 and layer_counts[2:].sum() > 0  # uncapped, some pixels hold 3+ points
    assert len(one["layers/points"]) == 0 and one_stats["dropped"] == full_stats["extra_layers"]
    assert two["layers/layer"].max() == 1 and len(two["layers/points"]) == layer_counts[1]
    assert two_stats["dropped"] == layer_counts[2:].sum() and two_stats["layers"] == 2
    assert np.array_equal(one["range_image"], full["range_image"])  # layer 0 is untouched


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"width": 0}, "width must be a number of columns from 1 to 65536"),
        ({"width": "wide"}, "width must be a positive number of columns or 'native'"),
        ({"fov": "left"}, "unknown fov 'left'"),
        ({"dtype": "int8"}, "dtype must be one of"),
        ({"frames_per_shard": 0}, "frames_per_shard must be positive"),
        ({"layers": 0}, "layers must be positive or None"),
        ({"intrinsics_frames": 0}, "intrinsics_frames must be positive"),
        ({"compression": "gzip"}, "compression must be one of"),
        ({"gates": {"no_such_gate": 1}}, "unknown quality gates"),
        ({"inputs": []}, "no inputs given"),
    ],
)
def test_convert_config_refuses_bad_values(tmp_path, changes, words):
    kw = {"dataset": "kitti", "inputs": [str(tmp_path)], **changes}
    with pytest.raises(ConfigError, match=words):
        ConvertConfig(**kw)


def test_convert_config_accepts_its_documented_values(tmp_path):
    config = ConvertConfig("kitti", [str(tmp_path)], width="512", layers=1, frames_per_shard=1, fov="front90")
    assert config.width == 512 and config.layers == 1
    assert ConvertConfig("kitti", [str(tmp_path)], width="native").width == "native"


# -- KITTI: difficulty from the 2D box height, on a hand-written label file ------------------------------
def test_kitti_difficulty_comes_from_the_2d_box_height(tmp_path):
    calib = kitti.read_calib(KITTI_FIXTURE / "training" / "calib" / "000000.txt")
    rest = "1.50 1.60 3.90 2.00 1.50 20.00 0.10"
    rows = [  # left top right bottom: (width, height) px
        "Car 0.00 0 0.00 100.00 100.00 110.00 140.00",  # 10 x 40: easy (height >= 40)
        "Car 0.00 0 0.00 100.00 100.00 190.00 139.50",  # 90 x 39.5: moderate
        "Car 0.00 0 0.00 100.00 100.00 300.00 124.90",  # 200 x 24.9: too small for any level
        "Car 0.10 1 0.00 100.00 200.00 105.00 225.00",  # 5 x 25, occluded 1: moderate
        "Car 0.40 2 0.00 100.00 200.00 160.00 250.00",  # truncated 0.4, occluded 2: hard
    ]
    path = tmp_path / "label.txt"
    path.write_text("".join(f"{row} {rest}\n" for row in rows))
    boxes, _ = kitti.read_labels(path, calib)
    assert list(boxes.difficulty) == [0, 1, -1, 1, 2]


# -- rangekit inspect kitti ---------------------------------------------------------------------------
def _official_difficulty(fields: list[str]) -> str:
    truncation, occlusion, height = float(fields[1]), int(fields[2]), float(fields[7]) - float(fields[5])
    for name, min_height, max_occlusion, max_truncation in (("easy", 40, 0, 0.15), ("moderate", 25, 1, 0.30),
                                                            ("hard", 25, 2, 0.50)):
        if height >= min_height and occlusion <= max_occlusion and truncation <= max_truncation:
            return name
    return "unknown"


def test_inspect_kitti_summarises_each_frame_from_its_files(monkeypatch):
    from collections import Counter

    from typer.testing import CliRunner

    import rangekit.cli.common
    from rangekit.cli.main import app

    monkeypatch.setattr(rangekit.cli.common.console, "_width", 300)  # one table row a line (restored to auto after)
    result = CliRunner().invoke(app, ["inspect", "kitti", str(KITTI_FIXTURE)])
    assert result.exit_code == 0, result.output
    rows = {cells[0]: cells for cells in ([c.strip() for c in line.split("│")[1:-1]] for line in result.output.splitlines()
                                          if line.startswith("│"))}
    training = KITTI_FIXTURE / "training"
    assert "(2 frames)" in result.output and sorted(rows) == ["000000", "000001"]
    for frame_id, cells in rows.items():
        points = np.fromfile(training / "velodyne" / f"{frame_id}.bin", dtype="<f4").reshape(-1, 4)
        labels = [line.split() for line in (training / "label_2" / f"{frame_id}.txt").read_text().splitlines()
                  if line.strip() and not line.startswith("DontCare")]
        classes = Counter(f[0] for f in labels)
        levels = Counter(_official_difficulty(f) for f in labels)
        order = ["unknown", "easy", "moderate", "hard"]
        assert cells[1] == str(len(points))
        assert cells[2] == f"{np.linalg.norm(points[:, :3].astype(np.float64), axis=1).max():.1f}"
        assert cells[3] == str(len(labels))
        assert cells[4] == ", ".join(f"{name} {classes[name]}" for name in sorted(classes))
        assert cells[5] == ", ".join(f"{name} {levels[name]}" for name in order if levels[name])
    limited = CliRunner().invoke(app, ["inspect", "kitti", str(KITTI_FIXTURE), "--limit", "1"])
    assert "000000" in limited.output and "000001" not in limited.output


# -- gaps the mutation bench found (bench/mutation.py) ------------------------------------------------
def test_intrinsics_compare_unequal_to_other_types_and_save_with_the_usual_permissions(tmp_path, monkeypatch):
    intrinsics = LaserIntrinsics(np.array([0.1, 0.0]), np.zeros(2), azimuth_steps=64)
    assert (intrinsics == "intrinsics") is False and (intrinsics != 3) is True
    # written next to the target (atomic rename), so an unusable system temp folder does not matter
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path / "no-such-temp"))
    path = tmp_path / "out" / "intrinsics.json"
    intrinsics.to_json(path)
    assert LaserIntrinsics.from_json(path) == intrinsics
    assert [p.name for p in path.parent.iterdir()] == ["intrinsics.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


def test_shard_metadata_is_canonical_json(tmp_path):
    """The shard's metadata strings are sorted, compact JSON: the same frames give the same bytes in any version."""
    from mcap.reader import make_reader

    make_folder(tmp_path, [_tiny_sample(k) for k in range(3)], per_shard=3)
    with open(tmp_path / "shard-00000.mcap", "rb") as f:
        records = list(make_reader(f).iter_metadata())
    assert records
    for record in records:
        for value in record.metadata.values():
            if value[:1] in ("[", "{"):
                assert value == json.dumps(json.loads(value), sort_keys=True, separators=(",", ":")), value


def test_kitti_labels_may_mix_rows_with_and_without_a_score(tmp_path):
    calib = kitti.read_calib(KITTI_FIXTURE / "training" / "calib" / "000000.txt")
    row = "Car 0.00 0 0.00 100.00 100.00 110.00 140.00 1.50 1.60 3.90 2.00 1.50 20.00 0.10"
    path = tmp_path / "label.txt"
    path.write_text(f"{row} 0.75\n{row}\n")
    boxes, _ = kitti.read_labels(path, calib)
    score = boxes.attrs["score"]
    assert score[0] == 0.75 and np.isnan(score[1])


def test_narrow_fovs_down_to_one_column_are_accepted(sim):
    spec, scan = sim
    intrinsics = spec.intrinsics()
    one_degree = assemble(scan.points, intrinsics, width=1024, fov="front1")
    assert one_degree.width == round(1024 / 360)  # 1 degree of 1024 columns: 3 columns
    one_column = assemble(scan.points, intrinsics, width=1024, fov="front0.4")  # 1.1 columns
    assert one_column.width == 1 and one_column.mask.any()
    assert one_column.point_status.dtype == np.int8
    with pytest.raises(ConfigError, match="narrower than one of 1024 columns"):
        assemble(scan.points, intrinsics, width=1024, fov="front0.1")


def test_class_ids_must_fit_int8_and_crops_record_their_edges(sim):
    assert T.ClassMap({"Car": 127}).lookup(["Car"]).tolist() == [127]
    with pytest.raises(ConfigError, match="ids are 1..127"):
        T.ClassMap({"Car": 128})  # would read back as -128 in the int8 targets
    spec, scan = sim
    full = build_sample(assemble(scan.points, spec.intrinsics(), width=1024), scan.boxes, KITTI_CLASSES)
    crop = build_sample(assemble(scan.points, spec.intrinsics(), width=1024, fov="front90"), scan.boxes, KITTI_CLASSES)
    assert full.meta["fov"] is None
    np.testing.assert_allclose(crop.meta["fov"], [math.pi / 4, -math.pi / 4], atol=1e-9)


def test_a_zero_shift_returns_the_same_pixels_and_samples_without_layers_augment(sim):
    spec, scan = sim
    sample = build_sample(assemble(scan.points, spec.intrinsics(), width=1024), scan.boxes, KITTI_CLASSES, meta={"frame_id": "sim"})
    for columns in (0, 1024):
        same = A.shift(sample, columns)
        assert isinstance(same, Sample) and same.meta["column_offset"] == 0
        assert all(np.array_equal(same[k], sample[k]) for k in sample.tensors)
    bare = Sample({k: v for k, v in sample.tensors.items() if not k.startswith("layers/")}, dict(sample.meta))
    flipped = A.flip(bare)
    assert not any(k.startswith("layers/") for k in flipped.tensors)
    assert np.array_equal(flipped["mask"], bare["mask"][:, ::-1])  # column c mirrors to W - 1 - c


def test_moved_layer_points_keep_their_own_azimuth_and_follow_the_rotation(sim):
    """Extra-layer points (a 1024-shot scan in 512 columns collides) after shifts and flips:
    the azimuth channel is atan2(y, x) of the moved point, and x, y are the original point rotated / mirrored;
    the pixels move as reversed (flip: column c -> W - 1 - c) then rolled columns."""
    spec, scan = sim
    sample = build_sample(assemble(scan.points, spec.intrinsics(), width=512), scan.boxes, KITTI_CLASSES, meta={"frame_id": "sim"})
    before = sample["layers/points"]
    assert len(before) > 1000
    by_index = dict(zip(sample["layers/point_index"].tolist(), range(len(before))))
    for flip, columns in ((False, 37), (False, -200), (True, 0), (True, 1), (True, 91)):
        moved = A.transform(sample, flip=flip, columns=columns)
        mask = sample["mask"][:, ::-1] if flip else sample["mask"]
        assert np.array_equal(moved["mask"], np.roll(mask, columns, axis=1)), (flip, columns)
        points = moved["layers/points"]
        az, x, y = points[:, 4].astype(np.float64), points[:, 5].astype(np.float64), points[:, 6].astype(np.float64)
        assert np.abs(T.wrap_angle(az - np.arctan2(y, x))).max() < 1e-5, (flip, columns)
        old = before[[by_index[i] for i in moved["layers/point_index"].tolist()]].astype(np.float64)
        old_y = -old[:, 6] if flip else old[:, 6]
        angle = A.shift_angle(columns, 512)
        np.testing.assert_allclose(x, np.cos(angle) * old[:, 5] - np.sin(angle) * old_y, atol=1e-4)
        np.testing.assert_allclose(y, np.sin(angle) * old[:, 5] + np.cos(angle) * old_y, atol=1e-4)


def test_a_policy_may_always_or_never_flip():
    always, never = A.AugmentPolicy(flip_probability=1.0, max_shift=0), A.AugmentPolicy(flip_probability=0.0)
    assert all(always.draw(512, index=i)[0] for i in range(50))
    assert not any(never.draw(512, index=i)[0] for i in range(50))


def test_full_sweep_shifts_draw_every_column_zero_included():
    policy = A.AugmentPolicy(max_shift=None, seed=3)
    assert {policy.draw(4, index=i)[1] for i in range(100)} == {0, 1, 2, 3}


def test_dataset_indices_from_the_end_and_past_it(tmp_path):
    ds = ShardDataset(_folder(tmp_path / "ds", 4, 2))
    assert float(ds.sample(-4)["value"][0, 0]) == 0.0 and float(ds.sample(3)["value"][0, 0]) == 3.0
    for bad in (4, -5):
        with pytest.raises(IndexError, match="out of range for 4 frames"):
            ds.sample(bad)
    assert ds.seed == 0 and ds.stream(shuffle=True).indices() == ShardDataset(ds.root, seed=0).stream(shuffle=True).indices()


def test_drop_nonfinite_also_covers_the_scans_the_intrinsics_are_estimated_from(tmp_path):
    root = _kitti_one_frame(tmp_path / "kitti")
    scan = root / "training" / "velodyne" / "000000.bin"
    points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
    points[5, 0] = np.nan
    points.tofile(scan)
    options = dict(intrinsics="auto", intrinsics_frames=1, accept_low_quality=True, width=512)
    with pytest.raises(kitti.InputError, match="000000.bin"):
        convert(ConvertConfig("kitti", [str(root)], **options), tmp_path / "refused", RunOptions(workers=1))
    result = convert(ConvertConfig("kitti", [str(root)], drop_nonfinite=True, **options), tmp_path / "out",
                     RunOptions(workers=1))
    assert result.manifest.num_frames == 1
    stats = result.manifest.frames[0].stats
    assert stats["input"] == len(points) - 1  # the NaN point was dropped when read, before assembly


def test_a_finished_conversion_reads_back_where_the_lock_cannot_be_created(tmp_path, monkeypatch):
    """On a read-only file system (EROFS creating the lock) a re-run of a finished conversion goes on unlocked."""
    import errno

    root = _kitti_one_frame(tmp_path / "kitti")
    config = ConvertConfig("kitti", [str(root)], intrinsics=str(KITTI_FIXTURE / "intrinsics_true.json"), width=512)
    first = convert(config, tmp_path / "out", RunOptions(workers=1))
    real_open = os.open

    lock = tmp_path / "out" / ".rangekit" / "lock"
    assert lock.exists()

    def read_only_open(path, flags, *args):
        if Path(path) == lock and flags & os.O_CREAT:
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", read_only_open)
    again = convert(config, tmp_path / "out", RunOptions(workers=1))
    assert again.manifest.shards == first.manifest.shards


def test_an_off_centre_box_around_the_sensor_owns_its_points_on_every_side():
    """A box holding the z axis covers every azimuth, also when its centre and heading are not zero."""
    rng = np.random.default_rng(2)
    around = np.array([[1.5, 1.2, 0.0, 5.0, 3.0, 2.0, 0.7]], dtype=np.float32)
    params = np.vstack([around, _boxes_near_the_seam()]).astype(np.float32)
    xyz = rng.uniform([-4, -4, -0.9], [4, 4, 0.9], size=(20000, 3)).astype(np.float32)
    want = _inside_brute_force(xyz, params)
    behind = (want == 0) & (np.abs(np.arctan2(xyz[:, 1], xyz[:, 0])) > 2.8)
    assert behind.sum() > 50  # points of the box behind the sensor, opposite its centre's azimuth
    assert np.array_equal(box_search.point_owners(xyz.T, params), want)


def test_the_policy_applies_the_flip_it_draws(sim):
    spec, scan = sim
    sample = build_sample(assemble(scan.points, spec.intrinsics(), width=1024), scan.boxes, KITTI_CLASSES, meta={"frame_id": "sim"})
    flipped = A.AugmentPolicy(flip_probability=1.0, max_shift=0)(sample, index=3)
    assert np.array_equal(flipped["mask"], A.flip(sample)["mask"]) and not np.array_equal(flipped["mask"], sample["mask"])
