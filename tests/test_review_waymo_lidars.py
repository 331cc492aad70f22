"""Review of the five Waymo lidars and of any width: each lidar's targets against its own image, data loading and
augmentation of five-lidar shards, widths below and above the native ones, and v2 against v1 with every option.

Expected values come from the segment's own points and boxes with an oriented-box test written here (float64),
never from the targets code; the v1 reader is held to the official points by tests/test_waymo_conformance.py.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import require_shared
from rangekit import CHANNELS
from rangekit.augment import flip, shift, shift_step
from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.datasets.waymo import ADAPTER, frame_sample
from rangekit.datasets.waymo_width import parse_widths
from rangekit.errors import ConfigError
from rangekit.io.waymo import WaymoSegment
from rangekit.multi_image import split_images
from rangekit.shards import ShardDataset, collate
from rangekit.tensors import tagged

ALL = ("TOP", "FRONT", "SIDE_LEFT", "SIDE_RIGHT", "REAR")
OTHERS = ALL[1:]
CONTEXT = "1024360143612057520_3580_000_3600_000"
X, Y, Z, AZIMUTH = (CHANNELS.index(c) for c in ("x", "y", "z", "azimuth"))
XYZ = [X, Y, Z]
FACE_TOLERANCE = 1e-3  # metres: float32 points on a box face may fall either side of it


def tag_of(lidar: str) -> str | None:
    return None if lidar == "TOP" else lidar


@pytest.fixture(scope="module")
def segment(waymo_dir) -> Path:
    return waymo_dir / "segment.tfrecord"


@pytest.fixture(scope="module")
def frames(segment):
    decoded = WaymoSegment(segment)
    return [decoded[i] for i in range(len(decoded))]


@pytest.fixture(scope="module")
def five(tmp_path_factory, segment) -> Path:
    out = tmp_path_factory.mktemp("five")
    convert(ConvertConfig("waymo", [str(segment)], lidars=list(ALL)), out, RunOptions(workers=1))
    return out


def shard_sums(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("shard-*.mcap"))}


def inside(points: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """(N, M) whether each point lies in each (x, y, z, l, w, h, heading) box grown by ``margin`` (float64)."""
    p, b = points.astype(np.float64), boxes.astype(np.float64)
    dx, dy, dz = (p[:, None, i] - b[None, :, i] for i in range(3))
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    along, across = dx * c + dy * s, -dx * s + dy * c
    return ((np.abs(along) <= b[:, 3] / 2 + margin) & (np.abs(across) <= b[:, 4] / 2 + margin)
            & (np.abs(dz) <= b[:, 5] / 2 + margin))


def wrapped(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def assert_targets_fit_the_image(part) -> int:
    """One lidar's targets against its own image's points and the box list: instance, class, n_points, top and left
    neighbours, box and box_relative. Returns its box pixels."""
    image, mask, boxes = part["range_image"], part["mask"], part["boxes"]
    instance = part["target/instance"]
    row, col = np.nonzero(mask)
    points = image[XYZ][:, mask].T
    owner = instance[mask]
    grown, shrunk = inside(points, boxes, FACE_TOLERANCE), inside(points, boxes, -FACE_TOLERANCE)
    labelled = owner >= 0
    assert grown[np.flatnonzero(labelled), owner[labelled]].all()  # each box pixel's point lies in its box
    assert not shrunk[~labelled].any()  # no background point lies well inside a box
    first_box = np.where(shrunk.any(axis=1), shrunk.argmax(axis=1), -1)  # overlapping boxes: the lower index
    clear = shrunk.sum(axis=1) <= 1
    assert np.array_equal(owner[clear & (first_box >= 0)], first_box[clear & (first_box >= 0)])
    classes = np.where(instance >= 0, part["box_class"][np.maximum(instance, 0)], 0)
    assert np.array_equal(part["target/class"][mask], classes[mask]) and not part["target/class"][~mask].any()
    counts = np.bincount(owner[labelled], minlength=len(boxes))
    assert np.array_equal(part["box_pixels"], counts)
    assert np.array_equal(part["target/n_points"][mask], np.where(labelled, counts[np.maximum(owner, 0)], 0))
    for name, (drow, dcol) in (("target/top_same", (-1, 0)), ("target/left_same", (0, -1))):
        same = part[name]
        r, c = row + drow, (col + dcol) % mask.shape[1]  # every image here is a full sweep: column 0's left wraps
        has = (r >= 0) & mask[np.maximum(r, 0), c]
        expected = np.where(has, (owner >= 0) & (owner == instance[np.maximum(r, 0), c]), -1)
        assert np.array_equal(same[row, col], expected.astype(np.int8)), name
    box = part["target/box"][:, mask][:, labelled]
    assert np.array_equal(box, boxes[owner[labelled]].T)
    relative = part["target/box_relative"][:, mask][:, labelled].astype(np.float64)
    centre, azimuth = boxes[owner[labelled]].astype(np.float64), image[AZIMUTH][mask][labelled].astype(np.float64)
    offset = centre[:, :2] - points[labelled, :2].astype(np.float64)
    along = offset[:, 0] * np.cos(azimuth) + offset[:, 1] * np.sin(azimuth)
    left = -offset[:, 0] * np.sin(azimuth) + offset[:, 1] * np.cos(azimuth)
    assert np.abs(relative[0] - along).max() < 1e-4 and np.abs(relative[1] - left).max() < 1e-4
    assert np.abs(relative[2] - (centre[:, 2] - points[labelled, 2])).max() < 1e-4
    assert np.array_equal(relative[3:6], centre[:, 3:6].T.astype(np.float32).astype(np.float64))
    assert np.abs(wrapped(relative[6] - wrapped(centre[:, 6] - azimuth))).max() < 1e-4
    return int(labelled.sum())


# ---- the five-lidar sample --------------------------------------------------------------------------------------


def test_each_lidars_targets_fit_its_own_image(five):
    """Every lidar's class, instance, n_points, same-object neighbours, box and box_relative targets, checked
    against its own image's points and the frame's one box list."""
    shards = ShardDataset(five)
    for index in range(len(shards)):
        parts = split_images(shards.sample(index))
        assert sorted(parts, key=str) == sorted([None, *OTHERS], key=str)
        pixels = {lidar: assert_targets_fit_the_image(parts[tag_of(lidar)]) for lidar in ALL}
        assert all(count > 100 for count in pixels.values()), pixels
        assert parts["FRONT"].meta["full_width"] == 600 and parts[None].meta["full_width"] == 2650


def test_dataset_items_of_five_lidars_batch_in_a_torch_data_loader(five):
    """Items hold every lidar's tensors; torch's DataLoader batches them with rangekit's collate (frames hold
    different boxes), and one item a batch with torch's own."""
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    shards = ShardDataset(five)
    item = shards[0]
    for lidar in OTHERS:
        assert item[f"range_image/{lidar}"].shape == (8, 200, 600) and item[f"target/{lidar}/class"].shape == (200, 600)
        assert item[f"layers/{lidar}/points"].shape[1] == 8
    batch = next(iter(DataLoader(shards, batch_size=2, collate_fn=collate)))
    assert batch["range_image/REAR"].shape == (2, 8, 200, 600) and batch["mask"].shape == (2, 64, 2650)
    assert np.array_equal(batch["target/SIDE_LEFT/instance"][1], shards[1]["target/SIDE_LEFT/instance"])
    assert isinstance(batch["layers/FRONT/points"], list) and len(batch["layers/FRONT/points"]) == 2
    streamed = next(iter(DataLoader(shards.stream(), batch_size=None)))
    assert isinstance(streamed["range_image/FRONT"], torch.Tensor) and streamed["range_image/FRONT"].shape == (8, 200, 600)
    single = next(iter(DataLoader(shards.stream(), batch_size=1)))
    assert single["mask/REAR"].shape == (1, 200, 600)


def test_flip_twice_and_a_shift_and_back_give_the_five_lidar_sample_again(five):
    """flip(flip(s)) is s bit for bit; shift(shift(s, k), -k) puts every pixel, target and layer point back (x, y
    within float32 rounding of two rotations), for every lidar. Azimuths come back modulo 2 pi: WOD stores column
    azimuths in the laser frame, beyond [-pi, pi) by the lidar's yaw, and a rotation wraps them into it."""
    sample = ShardDataset(five).sample(1)
    step = shift_step(sample)
    assert step == 53
    twice = flip(flip(sample))
    assert sorted(twice.tensors) == sorted(sample.tensors)
    for name, value in sample.tensors.items():
        assert np.array_equal(twice[name].view(np.uint8), value.view(np.uint8)), name
    for k in (step, 10 * step, -7 * step):
        back = shift(shift(sample, k), -k)
        for name, value in sample.tensors.items():
            if name.startswith("range_image") or name.startswith("layers/") and name.endswith("points"):
                channels = 0 if name.startswith("range_image") else 1
                got, expected = (np.moveaxis(v.astype(np.float64), channels, 0) for v in (back[name], value))
                got[AZIMUTH] = wrapped(got[AZIMUTH] - expected[AZIMUTH])
                expected[AZIMUTH] = 0.0
                assert np.allclose(got, expected, atol=2e-4, rtol=0), (k, name)
            elif name == "boxes" or "box" in name.split("/")[-1] and name.startswith("target/"):
                assert np.allclose(back[name], value, atol=2e-4, rtol=0), (k, name)
            else:
                assert np.array_equal(back[name], value), (k, name)
        for lidar in ALL:
            meta = back.meta if lidar == "TOP" else back.meta["lidars"][lidar]
            assert meta["column_offset"] == 0


def test_the_viewer_shows_a_five_lidar_shard_at_2048(tmp_path, segment):
    """A five-lidar shard with TOP at 2048: the viewer's TOP image is 2048 wide, every other lidar has its own,
    and it shows every point of every lidar."""
    from rangekit.viz import open_view

    convert(ConvertConfig("waymo", [str(segment)], lidars=list(ALL), width=2048, limit=1), tmp_path,
            RunOptions(workers=1))
    content = open_view(tmp_path, 0)
    assert sorted(content.lidars) == sorted(OTHERS)
    assert content.sample["mask"].shape == (64, 2048) and content.sample["mask/REAR"].shape == (200, 600)
    stored = ShardDataset(tmp_path).sample(0)
    every = sum(int(stored[tagged("mask", tag_of(l))].sum()) + len(stored[tagged("layers/points", tag_of(l))])
                for l in ALL)
    assert len(content.points) == every


# ---- any width --------------------------------------------------------------------------------------------------


def point_bits(sample, tag=None) -> np.ndarray:
    """Every stored point of one lidar (image and layers) as sorted rows of float32 bits of all 8 channels."""
    image, mask = sample[tagged("range_image", tag)], sample[tagged("mask", tag)]
    rows = np.concatenate([image[:, mask].T, sample[tagged("layers/points", tag)]])
    bits = np.ascontiguousarray(rows, dtype=np.float32).view(np.uint32)
    return bits[np.lexsort(bits.T[::-1])]


def native_bits(frame, lidar: str) -> np.ndarray:
    """x, y, z, range, intensity, elongation of both native returns of ``lidar`` as sorted float32 bit rows."""
    columns = [CHANNELS.index(c) for c in ("range", "intensity", "elongation", "x", "y", "z")]
    rows = np.concatenate([frame.range_images[(lidar, r)].tensor[columns][:, frame.range_images[(lidar, r)].mask].T
                           for r in (1, 2)])
    bits = np.ascontiguousarray(rows, dtype=np.float32).view(np.uint32)
    return bits[np.lexsort(bits.T[::-1])]


def measured_bits(sample, tag=None) -> np.ndarray:
    columns = [CHANNELS.index(c) for c in ("range", "intensity", "elongation", "x", "y", "z")]
    image, mask = sample[tagged("range_image", tag)], sample[tagged("mask", tag)]
    rows = np.concatenate([image[columns][:, mask].T, sample[tagged("layers/points", tag)][:, columns]])
    bits = np.ascontiguousarray(rows, dtype=np.float32).view(np.uint32)
    return bits[np.lexsort(bits.T[::-1])]


@pytest.mark.parametrize("width", [512, 1024, 4096])
def test_top_below_and_above_its_native_width_keeps_every_point_on_its_beam(frames, width):
    """TOP at 512 and 1024 (many collisions) and at 4096 (more columns than shots): every point of both returns back
    bit for bit, each in the row of its own beam, its targets fitting the image."""
    options = ADAPTER.sample_options(split="training", width=width)
    frame = frames[0]
    sample, stats = frame_sample(frame, options)
    assert sample["mask"].shape == (64, width) and sample.meta["full_width"] == width
    assert np.array_equal(measured_bits(sample), native_bits(frame, "TOP"))
    assert stats["input"] == stats["layer0"] + stats["extra_layers"] == len(native_bits(frame, "TOP"))
    native = frame.range_images[("TOP", 1)]
    beam_of = {float(v): r for r, v in enumerate(native.tensor[CHANNELS.index("inclination"), :, 0])}
    row, _ = np.nonzero(sample["mask"])
    inclination_of_row = sample["range_image"][CHANNELS.index("inclination"), :, 0]
    assert all(beam_of[float(inclination_of_row[r])] == r for r in range(64))  # rows are the beams, in order
    native_rows = {tuple(p): r for r, p in zip(np.nonzero(native.mask)[0],
                                               native.tensor[XYZ][:, native.mask].T.view(np.uint32).tolist())}
    got = sample["range_image"][XYZ][:, sample["mask"]].T.view(np.uint32).tolist()
    placed = [(native_rows[tuple(p)], r) for p, r in zip(got, row) if tuple(p) in native_rows]
    assert len(placed) > 0.5 * len(got) and all(a == b for a, b in placed)  # return-1 points on their own beam
    assert assert_targets_fit_the_image(sample) > 1000
    if width == 4096:
        assert stats["extra_layers"] < 0.05 * stats["input"]  # more columns than shots: few collisions left


@pytest.mark.parametrize("lidar, width", [("FRONT", 300), ("REAR", 4096)])
def test_short_range_lidars_at_another_width_keep_every_point_on_its_own_beam(frames, lidar, width):
    """The short-range lidars' beams reach -90 degrees, beyond the row table's 63: at 300 and 4096 columns every
    point of both returns (image and layers) sits in its native beam's row."""
    frame = frames[1]
    options = ADAPTER.sample_options(split="training", width=parse_widths(f"{lidar}={width}"))
    sample, _ = frame_sample(frame, options, lidar)
    rows_of: dict[tuple, set] = {}
    for ret in (1, 2):
        native = frame.range_images[(lidar, ret)]
        for point, row in zip(native.tensor[XYZ][:, native.mask].T.view(np.uint32).tolist(), np.nonzero(native.mask)[0]):
            rows_of.setdefault(tuple(point), set()).add(int(row))
    image_rows = np.nonzero(sample["mask"])[0]
    placed = [*zip(sample["range_image"][XYZ][:, sample["mask"]].T.view(np.uint32).tolist(), image_rows),
              *zip(sample["layers/points"][:, XYZ].view(np.uint32).tolist(), sample["layers/row"])]
    assert len(placed) == sum(int(frame.range_images[(lidar, r)].mask.sum()) for r in (1, 2)) > 90_000
    assert all(int(row) in rows_of[tuple(point)] for point, row in placed)
    steep = np.abs(sample["range_image"][CHANNELS.index("inclination"), :, 0]) > np.arctan(2.0)
    assert int(sample["mask"][steep].sum()) > 1000  # points beyond the table's edge were placed too


def test_per_lidar_widths_and_a_crop_together(frames):
    """--lidars all five, --width TOP=1024,FRONT=1200,REAR=300 and --fov front90: every lidar cropped to the same 90
    degrees in front of the vehicle, at its own width; the points in the crop are those of the native returns whose
    column azimuth lies in it."""
    from rangekit.datasets.waymo import lidars_sample

    options = ADAPTER.sample_options(split="training", width=parse_widths("TOP=1024,FRONT=1200,REAR=300"),
                                     fov="front90")
    frame = frames[0]
    sample, stats = lidars_sample(frame, options, ALL)
    widths = {"TOP": 1024, "FRONT": 1200, "SIDE_LEFT": 600, "SIDE_RIGHT": 600, "REAR": 300}
    for lidar, full in widths.items():
        tag = tag_of(lidar)
        meta = sample.meta if tag is None else sample.meta["lidars"][tag]
        assert meta["full_width"] == full and meta["width"] == full // 4, lidar
        assert sample[tagged("mask", tag)].shape[1] == full // 4
        in_crop = 0
        for ret in (1, 2):
            native = frame.range_images[(lidar, ret)]
            azimuth = native.tensor[AZIMUTH][native.mask].astype(np.float64)
            yaw = np.arctan2(frame.calibrations[lidar].extrinsic[1, 0], frame.calibrations[lidar].extrinsic[0, 0])
            in_crop += int((np.abs(wrapped(azimuth + yaw)) < np.pi / 4 - 1e-6).sum())
        kept = len(measured_bits(sample, tag))
        prefix = "" if tag is None else f"{lidar}/"
        assert kept == stats[f"{prefix}layer0"] + stats[f"{prefix}extra_layers"]
        assert stats[f"{prefix}input"] == kept + stats[f"{prefix}outside_crop"]
        assert abs(kept - in_crop) <= 0.01 * in_crop, (lidar, kept, in_crop)  # edge columns: binning differs


def test_a_resume_with_another_width_is_refused_and_a_conversion_is_deterministic(tmp_path, segment):
    config = ConvertConfig("waymo", [str(segment)], lidars="TOP,FRONT", width="TOP=2048,FRONT=512", limit=1)
    convert(config, tmp_path / "a", RunOptions(workers=1))
    convert(config, tmp_path / "b", RunOptions(workers=2))
    assert shard_sums(tmp_path / "a") == shard_sums(tmp_path / "b") and len(shard_sums(tmp_path / "a")) == 1
    for other in ("TOP=2048,FRONT=1024", "2048", "native"):
        with pytest.raises(ConfigError, match="width"):
            convert(ConvertConfig("waymo", [str(segment)], lidars="TOP,FRONT", width=other, limit=1), tmp_path / "a",
                    RunOptions(workers=1))


# ---- v2 with every option equals v1 -----------------------------------------------------------------------------


def test_v2_with_five_lidars_at_2048_writes_the_v1_shard_bytes(tmp_path, segment):
    """--lidars all five --width 2048 from the v2 split folder and from the v1 segment (a copy named as the
    context, in a folder named as the split): the same shard bytes."""
    v2_split = require_shared("waymo_v2/training/lidar").parent
    v1_copy = tmp_path / "training" / CONTEXT
    v1_copy.parent.mkdir()
    shutil.copyfile(segment, v1_copy)
    options = {"lidars": list(ALL), "width": 2048, "split": "training"}
    convert(ConvertConfig("waymo", [str(v1_copy)], **options), tmp_path / "v1", RunOptions(workers=1))
    convert(ConvertConfig("waymo", [str(v2_split)], **options), tmp_path / "v2", RunOptions(workers=1))
    v1_sums = shard_sums(tmp_path / "v1")
    assert len(v1_sums) == 1 and shard_sums(tmp_path / "v2") == v1_sums
    v1, v2 = (json.loads((tmp_path / name / "manifest.json").read_text()) for name in ("v1", "v2"))
    assert [f["stats"] for f in v2["frames"]] == [f["stats"] for f in v1["frames"]]
    for described in (v1["sensor"], v2["sensor"]):  # the manifests differ in the sources' paths only
        for entry in described["segments"]:
            entry.pop("path")
    assert v2["sensor"] == v1["sensor"] and v2["sensor"]["lidars"] == list(ALL)
    sample = ShardDataset(tmp_path / "v2").sample(0)
    assert sample["mask"].shape == (64, 2048) and sample["mask/FRONT"].shape == (200, 600)


def test_the_viewer_of_a_v2_split_makes_the_stored_five_lidar_sample(tmp_path):
    """`rangekit view frame SPLIT --lidars ... --width ...` on a v2 split folder makes exactly the sample its
    conversion stored, with per-lidar widths."""
    from rangekit.viz import ViewOptions, open_view

    v2_split = require_shared("waymo_v2/training/lidar").parent
    width = "TOP=2048,FRONT=512"
    convert(ConvertConfig("waymo", [str(v2_split)], lidars=list(ALL), width=width, split="training"), tmp_path,
            RunOptions(workers=1))
    stored = ShardDataset(tmp_path).sample(1)
    viewed = open_view(v2_split, 1, ViewOptions(lidars=",".join(ALL), width=width)).sample
    assert stored["mask/FRONT"].shape == (200, 512) and stored["mask"].shape == (64, 2048)
    assert sorted(viewed.tensors) == sorted(stored.tensors) and viewed.meta == stored.meta
    for name, value in stored.tensors.items():
        np.testing.assert_array_equal(viewed.tensors[name], value, err_msg=name)
