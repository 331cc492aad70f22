"""Dataset adapters: shards are byte-identical across the refactor, and the viewer shows what a shard holds.

The checksums below were recorded at commit 50e56d1 (before the dataset
adapters existed) by converting the same inputs with the same configs; a
change of any shard byte for these valid inputs fails here.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.shards import ShardDataset
from rangekit.viz import ViewOptions, open_view

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "kitti"
TRUE_INTRINSICS = FIXTURES / "intrinsics_true.json"

FIXTURE_SHARDS = {"shard-00000.mcap": "71b4f71fdd19fab5a0d10ab9ef7612eab039b73c3af7a5c32b5edbfb6ecbea43"}
KITTI_SHARDS = {
    "shard-00000.mcap": "713c7a23992c5333c8460b6dd14809c52bfb65e3786042829b9a8878e4d402a6",
    "shard-00001.mcap": "5cd291f80167ed09ad5295c107bd7475647be3db6cebc6b733781e345f88c9a1",
}
WAYMO_SHARDS = {"shard-00000.mcap": "2d88dc0ea909f7e1e54e70d51c83004bec2b4c1af204f477edb4b440b256e8f8"}


def shard_sums(config: ConvertConfig, out: Path) -> dict[str, str]:
    convert(config, out, RunOptions(workers=1))
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("shard-*.mcap"))}


def test_fixture_shards_are_byte_identical(tmp_path):
    config = ConvertConfig("kitti", [str(FIXTURES)], intrinsics=str(TRUE_INTRINSICS))
    assert shard_sums(config, tmp_path) == FIXTURE_SHARDS


def test_real_kitti_shards_are_byte_identical(tmp_path, kitti_root):
    config = ConvertConfig("kitti", [str(kitti_root)], frames_per_shard=2)
    assert shard_sums(config, tmp_path) == KITTI_SHARDS


def test_waymo_shards_are_byte_identical(tmp_path, waymo_dir):
    config = ConvertConfig("waymo", [str(waymo_dir / "segment.tfrecord")], width="native")
    assert shard_sums(config, tmp_path) == WAYMO_SHARDS


def assert_same_sample(viewed, stored) -> None:
    """Every tensor (names, dtypes, values) and the whole metadata agree."""
    assert sorted(viewed.tensors) == sorted(stored.tensors)
    for name, value in stored.tensors.items():
        assert viewed.tensors[name].dtype == value.dtype, name
        np.testing.assert_array_equal(viewed.tensors[name], value, err_msg=name)
    assert viewed.meta == stored.meta


@pytest.mark.parametrize("index", [0, 1])
def test_viewer_shows_the_kitti_shards_sample(tmp_path, index):
    config = ConvertConfig("kitti", [str(FIXTURES)], intrinsics=str(TRUE_INTRINSICS), layers=2)
    convert(config, tmp_path, RunOptions(workers=1))
    stored = ShardDataset(tmp_path).sample(index)
    content = open_view(FIXTURES, index, ViewOptions(intrinsics=TRUE_INTRINSICS, layers=2))
    assert_same_sample(content.sample, stored)


def test_viewer_shows_the_waymo_shards_sample(tmp_path, waymo_dir):
    segment = waymo_dir / "segment.tfrecord"
    config = ConvertConfig("waymo", [str(segment)], split=segment.resolve().parent.name, width="native", fov="front90")
    convert(config, tmp_path, RunOptions(workers=1))
    stored = ShardDataset(tmp_path).sample(0)
    content = open_view(segment, 0, ViewOptions(width="native", fov="front90"))
    assert_same_sample(content.sample, stored)


def test_library_waymo_sample_is_the_shards(tmp_path, waymo_dir):
    from rangekit.io.waymo import WaymoSegment

    segment = waymo_dir / "segment.tfrecord"
    convert(ConvertConfig("waymo", [str(segment)], split=segment.resolve().parent.name, width="native"), tmp_path,
            RunOptions(workers=1))
    assert_same_sample(WaymoSegment(segment)[0].sample(), ShardDataset(tmp_path).sample(0))


# ---- one CLI shape: the dataset detected through the registry, or named first ------------------


def test_convert_detects_the_dataset_and_writes_the_same_bytes(tmp_path):
    from typer.testing import CliRunner

    from rangekit.cli.main import app

    for name, words in (("detected", []), ("named", ["kitti"])):
        out = tmp_path / name
        result = CliRunner().invoke(app, ["convert", *words, str(FIXTURES), "--out", str(out),
                                          "--intrinsics", str(TRUE_INTRINSICS)])
        assert result.exit_code == 0, result.output
        assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.glob("shard-*.mcap")} == FIXTURE_SHARDS


def test_convert_of_an_unknown_folder_names_it_and_the_datasets(tmp_path):
    from typer.testing import CliRunner

    from rangekit.cli.main import app

    other = tmp_path / "photos"
    other.mkdir()
    (other / "cat.png").write_bytes(b"\x89PNG")
    result = CliRunner().invoke(app, ["convert", str(other), "--out", str(tmp_path / "out")])
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "Traceback" not in text
    assert str(other) in text and "KITTI object root" in text and "Waymo .tfrecord segment" in text
    assert not (tmp_path / "out").exists()


def test_inspect_and_calibrate_take_the_registered_datasets(tmp_path, waymo_dir):
    from typer.testing import CliRunner

    from rangekit.cli.main import app

    segment = str(waymo_dir / "segment.tfrecord")
    result = CliRunner().invoke(app, ["inspect", segment, "--limit", "1"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    from rangekit.io.waymo import WaymoSegment

    levels = np.bincount(WaymoSegment(segment)[0].boxes.difficulty, minlength=3)
    assert levels[1] > 0 and levels[2] > 0  # both WOD levels, in the words of the Waymo adapter
    assert f"LEVEL_1 {levels[1]}, LEVEL_2 {levels[2]}" in result.output
    result = CliRunner().invoke(app, ["calibrate", segment, "--out", str(tmp_path / "i.json")])
    assert result.exit_code == 2 and "not raw scans" in result.output and not (tmp_path / "i.json").exists()


# ---- option checks run when the config is built -----------------------------------------------


def test_waymo_options_fail_when_the_config_is_built(waymo_dir):
    from rangekit.errors import ConfigError

    segment = [str(waymo_dir / "segment.tfrecord")]
    for options, words in (({"width": "LEFT=2048"}, "unknown lidar"), ({"intrinsics": str(TRUE_INTRINSICS)}, "calibration"),
                           ({"num_lasers": 64}, "raw KITTI scans"), ({"drop_nonfinite": True}, "raw KITTI scans")):
        with pytest.raises(ConfigError, match=words):
            ConvertConfig("waymo", segment, **options)
    with pytest.raises(ConfigError, match="one dataset root"):
        ConvertConfig("kitti", [str(FIXTURES), str(FIXTURES)])


def test_conversion_takes_every_crop_assemble_takes(tmp_path):
    config = ConvertConfig("kitti", [str(FIXTURES)], intrinsics=str(TRUE_INTRINSICS), fov="front120", limit=1)
    convert(config, tmp_path, RunOptions(workers=1))
    sample = ShardDataset(tmp_path).sample(0)
    assert sample["mask"].shape[1] == round(2048 * 120 / 360)
    one_column = 2 * np.pi / 2048  # the edges snap to column boundaries
    assert sample.meta["fov"] == pytest.approx([np.radians(60), -np.radians(60)], abs=one_column)
    from rangekit.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown fov"):
        ConvertConfig("kitti", [str(FIXTURES)], fov="sideways")
