"""Review of the Waymo v2 reader on files laid out as real v2 downloads are: several row groups, rows in any order,
several contexts in one split folder, the validation and testing splits (testing ships no ``lidar_box``).

Each tree is the shared v2 split folder (the official extractors' output for the two frames of
``../shared/data/waymo/segment.tfrecord``) rewritten by pyarrow; the expected values are the v1 reader's frames
of that segment, which tests/test_waymo_conformance.py holds to the official utilities.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import require_shared
from rangekit.errors import InputError
from rangekit.io.waymo import WaymoSegment
from rangekit.waymo import open_segment

CONTEXT = "1024360143612057520_3580_000_3600_000"
TIMESTAMPS = (1553735853462203, 1553735853562203)
COMPONENTS = ("lidar", "lidar_pose", "lidar_calibration", "lidar_box", "vehicle_pose")
FRAME_KEY = "key.frame_timestamp_micros"


@pytest.fixture(scope="module")
def v1_frames(waymo_dir):
    segment = WaymoSegment(waymo_dir / "segment.tfrecord")
    return [segment[i] for i in range(len(segment))]


def copy_split(tmp_path: Path, name: str) -> Path:
    """A writable copy of the shared v2 split folder under the split name ``name``."""
    source = require_shared("waymo_v2/training/lidar").parent
    return Path(shutil.copytree(source, tmp_path / name))


def component(split: Path, name: str, context: str = CONTEXT) -> Path:
    return split / name / f"{context}.parquet"


def frames_interleaved(table: pa.Table) -> pa.Table:
    """The rows reordered so that the later frame comes first and the two frames alternate (each frame's own rows
    keep their order, so its boxes keep theirs)."""
    if FRAME_KEY not in table.column_names:
        return table.take(pa.array(np.arange(table.num_rows)[::-1]))
    frames = np.asarray(table.column(FRAME_KEY).to_numpy())
    late, early = np.flatnonzero(frames == TIMESTAMPS[1]), np.flatnonzero(frames == TIMESTAMPS[0])
    order = [row for pair in zip(late, early) for row in pair]
    order += [*late[len(early):], *early[len(late):]]
    return table.take(pa.array(order))


def rewrite_in_row_groups(split: Path, reorder=frames_interleaved, context: str = CONTEXT) -> dict[str, int]:
    """Every component file of ``context`` rewritten with rows ``reorder``-ed, in small row groups (2 rows; 16 for
    the boxes): each frame's rows spread over several row groups that hold the other frame's rows too."""
    groups = {}
    for name in COMPONENTS:
        path = component(split, name, context)
        table = reorder(pq.read_table(path))
        pq.write_table(table, path, row_group_size=16 if name == "lidar_box" else 2)
        groups[name] = pq.ParquetFile(path).num_row_groups
    return groups


def add_context(split: Path, other: str) -> None:
    """A second context in ``split``: the shared frames under the name ``other``."""
    for name in COMPONENTS:
        if not (split / name).is_dir():
            continue
        table = pq.read_table(component(split, name))
        index = table.schema.get_field_index("key.segment_context_name")
        renamed = table.set_column(index, table.schema.field(index), pa.array([other] * table.num_rows, pa.string()))
        pq.write_table(renamed, component(split, name, other))


def assert_same_frame(got, expected, boxes: bool = True) -> None:
    """Every image, point, pose and (``boxes``) box of a v2 frame bit for bit the v1 frame's."""
    assert (got.timestamp_micros, got.context_name) == (expected.timestamp_micros, expected.context_name)
    assert sorted(got.range_images) == sorted(expected.range_images)
    for key, image in expected.range_images.items():
        other = got.range_images[key]
        assert np.array_equal(other.tensor.view(np.uint32), image.tensor.view(np.uint32)), key
        assert np.array_equal(other.mask, image.mask) and np.array_equal(other.point_index, image.point_index), key
    assert np.array_equal(got.points, expected.points) and np.array_equal(got.pose, expected.pose)
    if boxes:
        assert np.array_equal(got.boxes.params, expected.boxes.params)
        assert np.array_equal(got.boxes.attrs["id"], expected.boxes.attrs["id"])
    for name, calibration in expected.calibrations.items():
        assert np.array_equal(got.calibrations[name].extrinsic, calibration.extrinsic), name


def shard_sums(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("shard-*.mcap"))}


def cli(*words: str):
    from typer.testing import CliRunner

    from rangekit.cli.main import app

    result = CliRunner().invoke(app, [*words], env={"COLUMNS": "400"})
    return result, " ".join(result.output.split())


# ---- several row groups, rows in any order --------------------------------------------------------------------


def test_frames_interleaved_over_row_groups_give_the_v1_frames_in_timestamp_order(tmp_path, v1_frames):
    """The later frame first in every file, the two frames alternating across 2-row groups: the frames still come
    in timestamp order, each bit for bit the v1 frame, its boxes in the v1 order."""
    split = copy_split(tmp_path, "training")
    groups = rewrite_in_row_groups(split)
    assert groups == {"lidar": 5, "lidar_pose": 1, "lidar_calibration": 3, "lidar_box": 10, "vehicle_pose": 1}
    first = pq.read_table(component(split, "lidar"), columns=[FRAME_KEY]).column(0).to_pylist()
    assert first[0] == TIMESTAMPS[1]  # file order is not timestamp order
    segment = open_segment(split)
    assert segment.timestamps == list(TIMESTAMPS)
    assert [len(segment.files["lidar"].groups_of(t)) for t in TIMESTAMPS] == [5, 5]  # every group holds both frames
    for index, expected in enumerate(v1_frames):
        assert_same_frame(segment[index], expected)
    for index, frame in enumerate(open_segment(split, skip_bad=True)):  # iteration, and the checks of skip_bad
        assert_same_frame(frame, v1_frames[index])


def test_rows_in_random_order_give_the_v1_points_and_the_v1_boxes_as_a_set(tmp_path, v1_frames):
    """Rows shuffled within and across frames: images and points are the v1 ones; the boxes come in file order,
    which is then another order, of the same boxes."""
    split = copy_split(tmp_path, "training")
    shuffle = np.random.default_rng(15)
    rewrite_in_row_groups(split, lambda table: table.take(pa.array(shuffle.permutation(table.num_rows))))
    segment = open_segment(split)
    for index, expected in enumerate(v1_frames):
        got = segment[index]
        assert_same_frame(got, expected, boxes=False)
        order = np.argsort(got.boxes.attrs["id"])
        expected_order = np.argsort(expected.boxes.attrs["id"])
        assert np.array_equal(got.boxes.attrs["id"][order], expected.boxes.attrs["id"][expected_order])
        assert np.array_equal(got.boxes.params[order], expected.boxes.params[expected_order])
        assert np.array_equal(got.boxes.class_names[order], expected.boxes.class_names[expected_order])


def test_each_lidar_row_group_a_frame_needs_is_decoded_once(tmp_path, v1_frames, monkeypatch):
    """Rows in random order over 2-row groups: a frame's lasers sit in row groups in no particular order, and
    reading them laser by laser with one row group kept would decode a group again each time the next laser's row
    is in another group (a real v2 lidar row group is ~100 MB of values). Each group is decoded once a frame."""
    from rangekit.io.waymo_v2 import components

    split = copy_split(tmp_path, "training")
    shuffle = np.random.default_rng(3)
    rewrite_in_row_groups(split, lambda table: table.take(pa.array(shuffle.permutation(table.num_rows))))
    decoded: list[int] = []
    read_group = components.ComponentFile._read_group

    def counting(self, group, columns, record=None):
        if self.component.name == "lidar" and len(columns) > 3:  # value columns, not the key index
            decoded.append(group)
        return read_group(self, group, columns, record)

    monkeypatch.setattr(components.ComponentFile, "_read_group", counting)
    segment = open_segment(split, workers=1)
    lidar = pq.read_table(component(split, "lidar"), columns=[FRAME_KEY, "key.laser_name"]).to_pylist()
    for index, expected in enumerate(v1_frames):
        groups = [row // 2 for row, key in enumerate(lidar) if key[FRAME_KEY] == TIMESTAMPS[index]]
        laser_order = [key["key.laser_name"] for key in lidar if key[FRAME_KEY] == TIMESTAMPS[index]]
        assert laser_order != sorted(laser_order) and len(set(groups)) >= 3  # the lasers are spread and out of order
        decoded.clear()
        assert_same_frame(segment[index], expected, boxes=False)
        assert sorted(decoded) == sorted(set(groups)), (decoded, groups)


def test_a_validation_split_of_several_contexts_in_row_groups_converts_to_the_v1_bytes(tmp_path, waymo_dir):
    """A ``validation/`` folder of two contexts, each in interleaved row groups: the split is named validation, the
    contexts convert in name order, and each context's shard is the v1 segment's (a copy named as the context, in a
    folder named validation), both by the CLI, which names the split after the folder."""
    split = copy_split(tmp_path, "validation")
    other = "9_later_context"  # sorts after CONTEXT
    add_context(split, other)
    for context in (CONTEXT, other):
        rewrite_in_row_groups(split, context=context)
    result, text = cli("convert", "waymo", str(split), "--out", str(tmp_path / "v2"), "--workers", "1",
                       "--frames-per-shard", "2")
    assert result.exit_code == 0, text
    manifest = json.loads((tmp_path / "v2" / "manifest.json").read_text())
    assert manifest["source"]["split"] == "validation"
    assert [f["frame_id"] for f in manifest["frames"]] == [f"{c}_{t}" for c in (CONTEXT, other) for t in TIMESTAMPS]
    v1_copy = tmp_path / "validation-v1" / "validation" / CONTEXT
    v1_copy.parent.mkdir(parents=True)
    shutil.copyfile(waymo_dir / "segment.tfrecord", v1_copy)
    result, text = cli("convert", "waymo", str(v1_copy), "--out", str(tmp_path / "v1"), "--workers", "1",
                       "--frames-per-shard", "2")
    assert result.exit_code == 0, text
    assert json.loads((tmp_path / "v1" / "manifest.json").read_text())["source"]["split"] == "validation"
    v1_sums, v2_sums = shard_sums(tmp_path / "v1"), shard_sums(tmp_path / "v2")
    assert len(v2_sums) == 2 and v2_sums["shard-00000.mcap"] == v1_sums["shard-00000.mcap"]


# ---- the testing split: no lidar_box ----------------------------------------------------------------------------


def test_a_testing_split_without_lidar_box_reads_unlabelled_with_a_note(tmp_path, v1_frames):
    """WOD's testing split ships no labels (no ``lidar_box/`` folder): its frames read, every array the v1 one, with
    no boxes; the conversion says so on the console and in the manifest, and its targets are all background."""
    from rangekit.shards import ShardDataset

    split = copy_split(tmp_path, "testing")
    shutil.rmtree(split / "lidar_box")
    segment = open_segment(split)
    assert segment.labelled is False
    for index, expected in enumerate(v1_frames):
        frame = segment[index]
        assert_same_frame(frame, expected, boxes=False)
        assert len(frame.boxes.params) == 0 and frame.boxes.params.shape == (0, 7)
    assert "lidar_box" not in {Path(s.path).parent.name for s in segment.frame_spans(0)}
    result, text = cli("convert", "waymo", str(split), "--out", str(tmp_path / "out"), "--workers", "1")
    assert result.exit_code == 0, text
    assert f"note: {split} has no lidar_box/ folder: the frames of context {CONTEXT} are unlabelled" in text
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["source"]["split"] == "testing"
    assert [s["labels"] for s in manifest["sensor"]["segments"]] == [False]
    sample = ShardDataset(tmp_path / "out").sample(1)
    assert sample["boxes"].shape == (0, 7) and not sample["target/class"].any()
    assert int(sample["mask"].sum()) == int(v1_frames[1].range_images[("TOP", 1)].mask.sum())


def test_boxes_added_to_a_testing_split_are_not_taken_as_unchanged(tmp_path):
    """Converting the unlabelled split, then again once ``lidar_box/`` is there: the shards are written again, with
    the boxes (the unlabelled state is part of what a resumed run compares)."""
    from rangekit.convert import ConvertConfig, RunOptions, convert

    split = copy_split(tmp_path, "testing")
    boxes = Path(shutil.move(split / "lidar_box", tmp_path / "lidar_box"))
    config = ConvertConfig("waymo", [str(split)], frames_per_shard=1)
    first = convert(config, tmp_path / "out", RunOptions(workers=1))
    assert first.written == 2 and all(f.stats.get("boxes/Vehicle", 0) == 0 for f in first.manifest.frames)
    shutil.move(boxes, split / "lidar_box")
    again = convert(config, tmp_path / "out", RunOptions(workers=1))
    assert (again.written, again.reused) == (2, 0)
    assert all(f.stats["boxes/Vehicle"] > 0 for f in again.manifest.frames)


def test_a_lidar_box_folder_without_the_contexts_file_is_still_refused(tmp_path):
    """A split that has labels for some contexts but not this one is a partial download, not a testing split."""
    split = copy_split(tmp_path, "training")
    component(split, "lidar_box").unlink()
    with pytest.raises(InputError) as caught:
        open_segment(split)
    assert caught.value.path == str(component(split, "lidar_box"))
    assert "missing component file: the lidar_box component of context" in caught.value.reason
