"""The Waymo v2 (parquet) reader against the official reference and against the v1 reader, frame for frame.

``../shared/data/waymo_v2/training`` holds the two frames of
``../shared/data/waymo/segment.tfrecord``, written by the official
v1-to-v2 extractors; the official v2 utilities give exactly
``reference_points.npz`` for them (its README). So every point of every
laser and return must match the reference as the v1 reader's do, and every
array of a frame must equal the v1 reader's bit for bit.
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
from rangekit.errors import ConfigError, InputError
from rangekit.io.waymo import LASER_NAMES, WaymoSegment
from rangekit.waymo import open_segment

CONTEXT = "1024360143612057520_3580_000_3600_000"
COLUMNS = [CHANNELS.index(c) for c in ("range", "intensity", "elongation", "x", "y", "z")]
XYZ_TOLERANCE = 1e-4  # metres, as the v1 conformance test


@pytest.fixture(scope="session")
def v2_split() -> Path:
    """The shared v2 split folder (``training/`` with the five lidar components)."""
    return require_shared("waymo_v2/training/lidar")


@pytest.fixture(scope="module")
def both(v2_split, waymo_dir):
    v2 = open_segment(v2_split.parent)
    v1 = WaymoSegment(waymo_dir / "segment.tfrecord")
    reference = np.load(waymo_dir / "reference_points.npz")
    return [v2[i] for i in range(len(v2))], [v1[i] for i in range(len(v1))], {k: reference[k] for k in reference.files}


def test_v2_frames_give_the_official_points(both):
    """Every reference key is decoded, every point in order: range/intensity/elongation exact, x/y/z within 1e-4 m."""
    v2_frames, _, reference = both
    assert len(v2_frames) == 2
    decoded = {f"frame{i}_laser{laser_id}_return{r}" for i, frame in enumerate(v2_frames)
               for laser_id, name in LASER_NAMES.items() for r in (1, 2) if (name, r) in frame.range_images}
    assert decoded == set(reference)
    for key, expected in reference.items():
        frame_index, laser_id, ret = int(key[5]), int(key.split("laser")[1][0]), int(key[-1])
        got = v2_frames[frame_index].range_images[(LASER_NAMES[laser_id], ret)].unproject()[:, COLUMNS]
        assert got.shape == expected.shape, key
        assert np.array_equal(got[:, :3], expected[:, :3]), key
        assert float(np.abs(got[:, 3:] - expected[:, 3:]).max()) <= XYZ_TOLERANCE, key


def test_v2_frames_equal_the_v1_frames_bit_for_bit(both):
    v2_frames, v1_frames, _ = both
    for v2, v1 in zip(v2_frames, v1_frames, strict=True):
        assert (v2.frame_id, v2.context_name, v2.timestamp_micros, v2.record) == (v1.frame_id, v1.context_name,
                                                                                  v1.timestamp_micros, v1.record)
        assert sorted(v2.range_images) == sorted(v1.range_images)
        for key, image in v1.range_images.items():
            other = v2.range_images[key]
            assert np.array_equal(other.tensor.view(np.uint32), image.tensor.view(np.uint32)), key  # bits: -0.0 too
            assert np.array_equal(other.mask, image.mask) and np.array_equal(other.point_index, image.point_index)
            assert np.array_equal(other.fields["no_label_zone"], image.fields["no_label_zone"]) and other.stats == image.stats
        assert np.array_equal(v2.points, v1.points) and v2.points.dtype == v1.points.dtype
        assert np.array_equal(v2.pose, v1.pose)
        assert np.array_equal(v2.boxes.params, v1.boxes.params)
        assert np.array_equal(v2.boxes.class_names, v1.boxes.class_names)
        assert np.array_equal(v2.boxes.difficulty, v1.boxes.difficulty)
        assert sorted(v2.boxes.attrs) == sorted(v1.boxes.attrs)
        for name, values in v1.boxes.attrs.items():
            assert v2.boxes.attrs[name].dtype == values.dtype and np.array_equal(v2.boxes.attrs[name], values), name
        assert list(v2.calibrations) == list(v1.calibrations)
        for name, calibration in v1.calibrations.items():
            other = v2.calibrations[name]
            assert np.array_equal(other.extrinsic, calibration.extrinsic)
            assert (other.beam_inclination_min, other.beam_inclination_max) == (calibration.beam_inclination_min,
                                                                                calibration.beam_inclination_max)
            if calibration.beam_inclinations is None:
                assert other.beam_inclinations is None
            else:
                assert np.array_equal(other.beam_inclinations, calibration.beam_inclinations)


def test_v2_options_and_iteration_give_the_same_frames(both, v2_split):
    """One thread, TOP only, and iteration decode what the default reader decodes."""
    v2_frames, _, _ = both
    split = v2_split.parent
    serial = open_segment(split, CONTEXT, workers=1)
    top = open_segment(split, lasers=("TOP",), returns=(1,))
    iterated = list(open_segment(split))
    for i, expected in enumerate(v2_frames):
        assert np.array_equal(serial[i].points, expected.points)
        assert np.array_equal(iterated[i].points, expected.points)
        frame = top[i]
        assert list(frame.range_images) == [("TOP", 1)]
        assert np.array_equal(frame.range_images[("TOP", 1)].tensor, expected.range_images[("TOP", 1)].tensor)


def test_v2_frame_sample_is_the_v1_frame_sample_but_its_source(both):
    """``frame.sample()`` goes through the same adapter step; only the source name differs (a context, not a file)."""
    v2_frames, v1_frames, _ = both
    v2, v1 = v2_frames[0].sample(split="training"), v1_frames[0].sample(split="training")
    assert sorted(v2.tensors) == sorted(v1.tensors)
    for name, value in v1.tensors.items():
        np.testing.assert_array_equal(v2.tensors[name], value, err_msg=name)
    assert v2.meta["source"] == CONTEXT and v1.meta["source"] == "segment.tfrecord"
    assert {**v2.meta, "source": None} == {**v1.meta, "source": None}
    assert v2_frames[0].sample().meta["split"] == "training"  # default: the split folder's name


def test_open_segment_takes_either_form(v2_split, waymo_dir):
    from rangekit.io.waymo_v2 import WaymoV2Segment

    v1 = open_segment(waymo_dir / "segment.tfrecord")
    assert type(v1) is WaymoSegment and len(v1) == 2
    v2 = open_segment(v2_split.parent, CONTEXT)
    assert type(v2) is WaymoV2Segment and v2.context_name == CONTEXT and len(v2) == 2
    with pytest.raises(ConfigError, match="context_name is for v2 split folders"):
        open_segment(waymo_dir / "segment.tfrecord", CONTEXT)
    with pytest.raises(InputError, match=f"has no context 'nope' \\(it holds: {CONTEXT}\\)"):
        open_segment(v2_split.parent, "nope")


# ---- conversion: the v2 tree writes the v1 segment's shard bytes ----------------------------------


def _shard_sums(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("shard-*.mcap"))}


def _cli(*words: str):
    from typer.testing import CliRunner

    from rangekit.cli.main import app

    return CliRunner().invoke(app, [*words], env={"COLUMNS": "200"})


def test_convert_of_the_v2_tree_writes_the_v1_shard_bytes(tmp_path, v2_split, waymo_dir):
    """Same frames, same config: byte-identical shards, by the CLI named or detected, and by the API.

    A sample's metadata names its source (the v1 file name; for v2 the
    context) and split (the v1 segment's folder; the v2 split folder): so
    the v1 segment is converted from a copy named as the context, in a
    folder named as the split.
    """
    from rangekit.convert import ConvertConfig, RunOptions, convert

    v1_copy = tmp_path / "training" / CONTEXT
    v1_copy.parent.mkdir()
    shutil.copyfile(waymo_dir / "segment.tfrecord", v1_copy)
    convert(ConvertConfig("waymo", [str(v1_copy)]), tmp_path / "v1", RunOptions(workers=1))
    v1_sums = _shard_sums(tmp_path / "v1")
    assert len(v1_sums) == 1
    for name, words in (("named", ["waymo"]), ("detected", [])):
        result = _cli("convert", *words, str(v2_split.parent), "--out", str(tmp_path / name), "--workers", "1")
        assert result.exit_code == 0, result.output
        assert _shard_sums(tmp_path / name) == v1_sums, name
    v1, v2 = (json.loads((tmp_path / name / "manifest.json").read_text()) for name in ("v1", "named"))
    assert v2["source"]["dataset"] == "waymo" and v2["source"]["split"] == "training"
    assert [f["frame_id"] for f in v2["frames"]] == [f["frame_id"] for f in v1["frames"]]
    assert [f["stats"] for f in v2["frames"]] == [f["stats"] for f in v1["frames"]]
    assert [s["calibrations"] for s in v2["sensor"]["segments"]] == [s["calibrations"] for s in v1["sensor"]["segments"]]
    assert v2["frames"][0]["source"] == str(v2_split.resolve() / f"{CONTEXT}.parquet")
    spans = {(Path(i["path"]).parent.name, i["length"] is None) for i in v2["frames"][0]["inputs"]}
    assert spans == {("lidar", False), ("lidar_pose", False), ("vehicle_pose", False), ("lidar_box", False),
                     ("lidar_calibration", True)}  # row groups, and the small calibration file whole


def test_converting_the_v2_tree_again_reuses_its_shards(tmp_path, v2_split):
    """The row-group fingerprints are stable: a second run finds every input unchanged."""
    from rangekit.convert import ConvertConfig, RunOptions, convert

    config = ConvertConfig("waymo", [str(v2_split.parent)], frames_per_shard=1)
    first = convert(config, tmp_path, RunOptions(workers=1))
    again = convert(config, tmp_path, RunOptions(workers=1))
    assert (first.written, first.reused) == (2, 0) and (again.written, again.reused) == (0, 2)


def test_inspect_and_view_take_a_v2_split_folder(tmp_path, v2_split):
    from rangekit.convert import ConvertConfig, RunOptions, convert
    from rangekit.shards import ShardDataset
    from rangekit.viz import ViewOptions, open_view

    result = _cli("inspect", str(v2_split.parent))
    assert result.exit_code == 0, result.output
    assert f"{CONTEXT}_1553735853462203" in result.output and "(2 frames)" in result.output
    convert(ConvertConfig("waymo", [str(v2_split.parent)], fov="front90"), tmp_path, RunOptions(workers=1))
    stored = ShardDataset(tmp_path).sample(1)
    viewed = open_view(v2_split.parent, 1, ViewOptions(fov="front90")).sample
    assert sorted(viewed.tensors) == sorted(stored.tensors) and viewed.meta == stored.meta
    for name, value in stored.tensors.items():
        np.testing.assert_array_equal(viewed.tensors[name], value, err_msg=name)


def test_the_folder_above_the_split_folders_is_refused_naming_them(tmp_path, v2_split):
    """A conversion is one split: the download's top folder gets a clear error that names its split folders."""
    result = _cli("convert", str(v2_split.parents[1]), "--out", str(tmp_path / "out"))
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "Traceback" not in text
    assert "not a Waymo v2 split folder" in text and "it holds the split folders training: pass one of them" in text
    assert not (tmp_path / "out").exists()


def test_a_pickled_v2_segment_decodes_the_same_frames(both, v2_split):
    """Data loaders pickle datasets into their workers: the copy opens the files again."""
    import pickle

    v2_frames, _, _ = both
    segment = open_segment(v2_split.parent)
    segment[0]  # threads, cached row groups and slabs exist now
    copy = pickle.loads(pickle.dumps(segment))
    assert np.array_equal(copy[1].points, v2_frames[1].points)


def test_a_row_group_that_frames_share_is_hashed_once_per_conversion(tmp_path, v2_split, monkeypatch):
    """Both frames lie in one row group of each file: converting them hashes it once; verifying hashes it again."""
    from rangekit import fingerprints
    from rangekit.convert import ConvertConfig, RunOptions, convert
    from rangekit.fingerprints import changed_inputs
    from rangekit.shards.manifest import Manifest

    fingerprints._shared_span_sha256.cache_clear()
    hashed = []
    original = fingerprints._span_sha256
    monkeypatch.setattr(fingerprints, "_span_sha256", lambda span: hashed.append(span) or original(span))
    convert(ConvertConfig("waymo", [str(v2_split.parent)]), tmp_path, RunOptions(workers=1))
    manifest = Manifest.load(tmp_path)
    frame_spans = [(i["path"], i["offset"], i["length"]) for f in manifest.frames for i in f.inputs]
    assert len(frame_spans) == 10 and len(set(frame_spans)) == 5  # the two frames read the same five spans
    lidar = [s for s in hashed if Path(s.path).parent.name == "lidar"]
    assert len(lidar) == 1
    hashed.clear()
    assert changed_inputs(manifest) == []
    assert len([s for s in hashed if Path(s.path).parent.name == "lidar"]) == 2  # verify trusts no earlier hash
