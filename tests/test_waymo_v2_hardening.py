"""Bad Waymo v2 input: a clear ``InputError`` naming the file and the frame, skipped with ``skip_bad`` where it is one frame's.

Each bad tree is a copy of the shared v2 split folder with one component
file rewritten by pyarrow (or replaced, or removed).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import require_shared
from rangekit.errors import InputError
from rangekit.waymo import open_segment

CONTEXT = "1024360143612057520_3580_000_3600_000"
TIMESTAMPS = (1553735853462203, 1553735853562203)
RETURN1 = "[LiDARComponent].range_image_return1"


@pytest.fixture
def split(tmp_path) -> Path:
    """A writable copy of the shared v2 split folder."""
    source = require_shared("waymo_v2/training/lidar").parent
    return Path(shutil.copytree(source, tmp_path / "training"))


def component(split: Path, name: str) -> Path:
    return split / name / f"{CONTEXT}.parquet"


def rewrite(path: Path, change: Callable[[pa.Table], pa.Table]) -> None:
    """Replace a component file by ``change`` of its table (written by pyarrow, as the official files are)."""
    pq.write_table(change(pq.read_table(path)), path)


def without_rows(table: pa.Table, keep: Callable[[dict], bool]) -> pa.Table:
    rows = table.to_pylist()
    return pa.Table.from_pylist([row for row in rows if keep(row)], schema=table.schema)


def with_cell(table: pa.Table, column: str, row: int, value) -> pa.Table:
    values = table.column(column).to_pylist()
    values[row] = value
    index = table.schema.get_field_index(column)
    return table.set_column(index, table.schema.field(index), pa.array(values, type=table.schema.field(index).type))


def where(split: Path, name: str, frame: int) -> str:
    """How an error names the component file and the frame."""
    return f"{component(split, name)} [frame {frame}, timestamp {TIMESTAMPS[frame]}]: "


def cli(*words: str):
    from typer.testing import CliRunner

    from rangekit.cli.main import app

    result = CliRunner().invoke(app, [*words], env={"COLUMNS": "400"})
    return result, " ".join(result.output.split())


def test_a_missing_component_file_is_named(split, tmp_path):
    component(split, "vehicle_pose").unlink()
    with pytest.raises(InputError) as caught:
        open_segment(split)
    assert caught.value.path == str(component(split, "vehicle_pose"))
    assert "missing component file: the vehicle_pose component of context" in caught.value.reason
    result, text = cli("convert", "waymo", str(split), "--out", str(tmp_path / "out"), "--skip-bad")
    assert result.exit_code == 2 and "Traceback" not in text  # a whole context's file: not one frame's, not skipped
    assert f"{component(split, 'vehicle_pose')}: missing component file" in text


def test_a_frame_missing_from_one_component_is_named_and_skipped(split, tmp_path):
    rewrite(component(split, "vehicle_pose"), lambda t: without_rows(t, lambda r: r["key.frame_timestamp_micros"] != TIMESTAMPS[1]))
    segment = open_segment(split)
    assert len(segment) == 2 and segment[0].timestamp_micros == TIMESTAMPS[0]  # frame 0 is intact
    with pytest.raises(InputError) as caught:
        segment[1]
    assert str(caught.value) == (where(split, "vehicle_pose", 1) + "frame has no vehicle pose in the vehicle_pose "
                                 "component (the frame is in lidar, lidar_pose, lidar_box)")
    skipping = open_segment(split, skip_bad=True)
    assert len(skipping) == 1 and skipping[0].timestamp_micros == TIMESTAMPS[0]
    assert skipping.skipped == [(1, str(caught.value))]
    result, text = cli("convert", "waymo", str(split), "--out", str(tmp_path / "out"))
    assert result.exit_code == 2 and "Traceback" not in text and str(caught.value) in text
    result, _ = cli("convert", "waymo", str(split), "--out", str(tmp_path / "skipped"), "--skip-bad")
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "skipped" / "manifest.json").read_text())
    assert [f["frame_id"] for f in manifest["frames"]] == [f"{CONTEXT}_{TIMESTAMPS[0]}"]
    assert [(s["frame_id"], s["reason"]) for s in manifest["skipped"]] == [(f"{CONTEXT}:1", str(caught.value))]


def test_a_laser_missing_from_a_frame_is_named(split):
    rewrite(component(split, "lidar"), lambda t: without_rows(
        t, lambda r: (r["key.frame_timestamp_micros"], r["key.laser_name"]) != (TIMESTAMPS[0], 2)))
    with pytest.raises(InputError) as caught:
        open_segment(split)[0]
    assert str(caught.value) == where(split, "lidar", 0) + "frame has no FRONT laser (has: TOP, SIDE_LEFT, SIDE_RIGHT, REAR)"
    assert open_segment(split, lasers=("TOP",))[0].timestamp_micros == TIMESTAMPS[0]  # what is not read is not asked for


def test_a_frame_only_in_the_boxes_is_named(split):
    """A timestamp that one component holds and the others do not is a frame, and its problem is named."""
    def extra_box_frame(table: pa.Table) -> pa.Table:
        rows = table.to_pylist()
        return pa.Table.from_pylist(rows + [{**rows[0], "key.frame_timestamp_micros": TIMESTAMPS[1] + 100_000}],
                                    schema=table.schema)

    rewrite(component(split, "lidar_box"), extra_box_frame)
    segment = open_segment(split, skip_bad=True)
    assert len(segment) == 2 and [i for i, _ in segment.skipped] == [2]
    assert segment.skipped[0][1] == (f"{component(split, 'vehicle_pose')} [frame 2, timestamp {TIMESTAMPS[1] + 100_000}]: "
                                     "frame has no vehicle pose in the vehicle_pose component (the frame is in lidar_box)")


def test_range_image_values_that_do_not_fit_their_shape_are_named_and_skipped(split):
    rewrite(component(split, "lidar"), lambda t: with_cell(t, f"{RETURN1}.shape", 0, [64, 2651, 4]))
    with pytest.raises(InputError) as caught:
        open_segment(split)[0]
    assert str(caught.value) == (where(split, "lidar", 0) + "TOP return 1 range image holds 678400 floats, its shape "
                                 "[64, 2651, 4] needs 678656")
    skipping = open_segment(split, skip_bad=True)
    assert len(skipping) == 1 and skipping[0].timestamp_micros == TIMESTAMPS[1]


def test_a_shape_of_the_wrong_rank_or_channels_is_named(split):
    rewrite(component(split, "lidar_pose"), lambda t: with_cell(t, "[LiDARPoseComponent].range_image_return1.shape", 1,
                                                                [64, 4240, 4]))
    with pytest.raises(InputError) as caught:
        open_segment(split)[1]
    assert str(caught.value) == where(split, "lidar_pose", 1) + "TOP range image pose has shape [64, 4240, 4], expected [H, W, 6]"


def test_null_range_image_values_are_named(split):
    def null_value(table: pa.Table) -> pa.Table:
        column = f"{RETURN1}.values"
        values = table.column(column).to_pylist()
        values[3][7] = None
        index = table.schema.get_field_index(column)
        return table.set_column(index, table.schema.field(index), pa.array(values, type=table.schema.field(index).type))

    rewrite(component(split, "lidar"), null_value)
    with pytest.raises(InputError) as caught:
        open_segment(split)[0]
    assert str(caught.value) == where(split, "lidar", 0) + "SIDE_RIGHT return 1 range image holds 1 null values"


def test_a_non_finite_range_is_named_with_the_file(split):
    """Values behind a valid file go through the v1 reader's limits, named with the v2 file and frame."""
    def infinite(table: pa.Table) -> pa.Table:
        column = f"{RETURN1}.values"
        values = table.column(column).to_pylist()
        values[6][0] = float("inf")  # frame 1, FRONT, row 0, column 0, range
        index = table.schema.get_field_index(column)
        return table.set_column(index, table.schema.field(index), pa.array(values, type=table.schema.field(index).type))

    rewrite(component(split, "lidar"), infinite)
    with pytest.raises(InputError) as caught:
        open_segment(split)[1]
    assert str(caught.value) == (where(split, "lidar", 1) + "FRONT return 1 range image holds 1 non-finite values "
                                 "(first: range inf at row 0, column 0)")


def test_a_bad_box_value_is_named_with_the_box_file(split):
    rewrite(component(split, "lidar_box"), lambda t: with_cell(t, "[LiDARBoxComponent].box.size.x", 80, -1.0))
    with pytest.raises(InputError) as caught:
        open_segment(split)[1]
    assert str(caught.value) == where(split, "lidar_box", 1) + "laser_labels[5].box.length is -1.0 m, expected in (0, 100]"


def test_duplicate_rows_of_a_laser_are_named(split):
    rewrite(component(split, "lidar"), lambda t: pa.concat_tables([t, t.slice(7, 1)]))
    segment = open_segment(split, skip_bad=True)
    assert len(segment) == 1 and segment.skipped[0][0] == 1
    assert segment.skipped[0][1] == where(split, "lidar", 1) + "2 rows hold the SIDE_LEFT laser"


@pytest.mark.parametrize("name, column, cast, official", [
    ("lidar", "key.laser_name", pa.int32(), "int8"),
    ("lidar_box", "[LiDARBoxComponent].box.center.x", pa.float32(), "double"),
    ("lidar", f"{RETURN1}.values", pa.list_(pa.float64()), "list<float>"),
    ("vehicle_pose", "[VehiclePoseComponent].world_from_vehicle.transform", pa.list_(pa.float64()),
     "fixed_size_list<double>[16]"),
])
def test_a_column_of_another_type_than_the_official_schema_is_named(split, name, column, cast, official):
    def recast(table: pa.Table) -> pa.Table:
        index = table.schema.get_field_index(column)
        return table.set_column(index, pa.field(column, cast), table.column(column).cast(cast))

    rewrite(component(split, name), recast)
    with pytest.raises(InputError) as caught:
        open_segment(split)
    assert caught.value.path == str(component(split, name))
    written = str(cast).replace("item: ", "")
    assert caught.value.reason == f"column {column!r} is {written}, the official v2 schema has {official}"


def test_a_missing_column_is_named(split):
    rewrite(component(split, "lidar_calibration"), lambda t: t.drop_columns(
        ["[LiDARCalibrationComponent].beam_inclination.values"]))
    with pytest.raises(InputError) as caught:
        open_segment(split)
    assert str(caught.value) == (f"{component(split, 'lidar_calibration')}: lidar_calibration component has no column "
                                 "'[LiDARCalibrationComponent].beam_inclination.values' (the official v2 schema's)")


@pytest.mark.parametrize("content", [b"not parquet at all\n" * 10, b""])
def test_a_file_that_is_not_parquet_is_named(split, content):
    component(split, "lidar_box").write_bytes(content)
    with pytest.raises(InputError) as caught:
        open_segment(split)
    assert caught.value.path == str(component(split, "lidar_box"))
    assert caught.value.reason.startswith("not a readable parquet file (")


def test_a_truncated_parquet_file_is_named(split):
    path = component(split, "lidar")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError) as caught:
        open_segment(split)
    assert caught.value.path == str(path) and caught.value.reason.startswith("not a readable parquet file (")


def test_rows_of_another_context_are_named(split):
    rewrite(component(split, "vehicle_pose"), lambda t: with_cell(t, "key.segment_context_name", 1, "other_context"))
    with pytest.raises(InputError) as caught:
        open_segment(split)
    assert str(caught.value) == (f"{component(split, 'vehicle_pose')}: holds rows of context 'other_context'; a "
                                 f"component file holds its own context ({CONTEXT}) only")


def test_a_bad_calibration_fails_every_frame_naming_the_calibration_file(split, tmp_path):
    def tilted(table: pa.Table) -> pa.Table:
        column = "[LiDARCalibrationComponent].extrinsic.transform"
        values = table.column(column).to_pylist()
        values[4] = [2.0 * v for v in values[4][:12]] + values[4][12:]  # TOP: not a rotation
        index = table.schema.get_field_index(column)
        return table.set_column(index, table.schema.field(index), pa.array(values, type=table.schema.field(index).type))

    rewrite(component(split, "lidar_calibration"), tilted)
    with pytest.raises(InputError) as caught:
        open_segment(split)[0]
    assert caught.value.path == str(component(split, "lidar_calibration")) and caught.value.record is None
    assert caught.value.reason.startswith("TOP calibration extrinsic: rotation is not a rotation")
    result, text = cli("convert", "waymo", str(split), "--out", str(tmp_path / "out"))
    assert result.exit_code == 2 and "Traceback" not in text and "TOP calibration extrinsic" in text


def test_a_split_folder_of_several_contexts_asks_for_one(split):
    for name in ("lidar", "lidar_pose", "lidar_calibration", "lidar_box", "vehicle_pose"):
        shutil.copyfile(component(split, name), split / name / "other.parquet")
    with pytest.raises(InputError) as caught:
        open_segment(split)
    assert str(caught.value) == f"{split}: holds 2 contexts; pass context_name, one of: {CONTEXT}, other"
    assert len(open_segment(split, CONTEXT)) == 2


def test_a_page_whose_crc_does_not_match_is_named_for_the_frames_that_need_it(split):
    """Where a file carries page CRCs (pyarrow's ``write_page_checksum``), a flipped bit is found, not decoded."""
    path = component(split, "lidar_box")
    pq.write_table(pq.read_table(path), path, write_page_checksum=True, use_dictionary=False)
    chunk = pq.ParquetFile(path).metadata.row_group(0).column(3)  # box.center.x
    damaged = bytearray(path.read_bytes())
    damaged[chunk.data_page_offset + chunk.total_compressed_size // 2] ^= 0x04
    path.write_bytes(bytes(damaged))
    with pytest.raises(InputError) as caught:
        open_segment(split)[0]
    assert str(caught.value).startswith(where(split, "lidar_box", 0) + "row group 0 does not read (")
    assert "CRC checksum verification failed" in caught.value.reason
    skipping = open_segment(split, skip_bad=True)
    assert len(skipping) == 0 and [i for i, _ in skipping.skipped] == [0, 1]  # the row group holds both frames


def test_a_split_folder_converts_every_context_in_name_order(split, tmp_path):
    """A second context (the same frames under another name) converts after the first; one shard per context here."""
    from rangekit.convert import ConvertConfig, RunOptions, convert
    from rangekit.errors import ConfigError
    from rangekit.shards import ShardDataset

    other = "0_other_context"  # sorts first
    for name in ("lidar", "lidar_pose", "lidar_calibration", "lidar_box", "vehicle_pose"):
        table = pq.read_table(component(split, name))
        index = table.schema.get_field_index("key.segment_context_name")
        renamed = table.set_column(index, table.schema.field(index), pa.array([other] * table.num_rows, pa.string()))
        pq.write_table(renamed, split / name / f"{other}.parquet")
    result = convert(ConvertConfig("waymo", [str(split)], frames_per_shard=2), tmp_path / "out", RunOptions(workers=1))
    frames = result.manifest.frames
    assert [f.frame_id for f in frames] == [f"{c}_{t}" for c in (other, CONTEXT) for t in TIMESTAMPS]
    shards = ShardDataset(tmp_path / "out")
    for i in (0, 1):
        first, second = shards.sample(i), shards.sample(i + 2)
        assert (first.meta["source"], second.meta["source"]) == (other, CONTEXT)
        for name, value in second.tensors.items():
            np.testing.assert_array_equal(first.tensors[name], value, err_msg=name)
    with pytest.raises(ConfigError, match="either Waymo .tfrecord segments or v2 split folders, not both"):
        ConvertConfig("waymo", [str(split), str(require_shared("waymo/segment.tfrecord"))])


@settings(derandomize=True, max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(["lidar_box", "vehicle_pose", "lidar_calibration"]),
       flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 7)), min_size=1, max_size=3))
def test_flipped_bits_in_a_component_give_an_input_error_or_the_frames(split, which, flips):
    """Whatever a flipped bit does to a small component file, reading gives frames or an ``InputError``."""
    path = component(split, which)
    original = path.read_bytes()
    damaged = bytearray(original)
    for where_in_file, bit in flips:
        damaged[int(where_in_file * len(damaged))] ^= 1 << bit
    path.write_bytes(bytes(damaged))
    try:
        segment = open_segment(split, lasers=("FRONT",), returns=(1,), workers=1)
        for index in range(len(segment)):
            segment[index]
    except InputError as exc:
        assert exc.path is not None  # names a file (the damaged one, or the one a damaged key points at)
    finally:
        path.write_bytes(original)


def test_null_pose_values_and_box_fields_are_named(split):
    """Nulls inside the frame pose, or in a box field with no proto default, are errors of that frame."""
    def null_pose_value(table: pa.Table) -> pa.Table:
        column = "[VehiclePoseComponent].world_from_vehicle.transform"
        values = table.column(column).to_pylist()
        values[1][3] = None
        index = table.schema.get_field_index(column)
        return table.set_column(index, table.schema.field(index), pa.array(values, type=table.schema.field(index).type))

    rewrite(component(split, "vehicle_pose"), null_pose_value)
    rewrite(component(split, "lidar_box"), lambda t: with_cell(t, "[LiDARBoxComponent].box.heading", 3, None))
    segment = open_segment(split, skip_bad=True)
    assert len(segment) == 0
    assert segment.skipped == [
        (0, where(split, "lidar_box", 0) + "[LiDARBoxComponent].box.heading is null in 1 rows"),
        (1, where(split, "vehicle_pose", 1) + "frame pose holds 1 null values"),
    ]
