"""The command line as a new user meets it: help for every command, clear errors for bad paths."""
from __future__ import annotations

from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from rangekit.cli.main import app

runner = CliRunner()


def all_commands():
    """(path, click command) of every command and group of ``rangekit``."""
    out = []

    def walk(command, path):
        out.append((path, command))
        for name, sub in sorted(getattr(command, "commands", {}).items()):
            walk(sub, (*path, name))

    walk(typer.main.get_command(app), ())
    return out


COMMANDS = all_commands()


def test_top_level_help_lists_the_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for name in ("inspect", "calibrate", "convert", "info", "view"):
        assert name in result.output
    # No arguments: the help, not a traceback.
    bare = runner.invoke(app, [])
    assert "Usage" in bare.output and "Traceback" not in bare.output


@pytest.mark.parametrize("path,command", COMMANDS, ids=[" ".join(("rangekit", *p)) for p, _ in COMMANDS])
def test_every_command_and_option_has_help(path, command):
    result = runner.invoke(app, [*path, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage: " in result.output
    assert (command.help or "").strip(), f"rangekit {' '.join(path)} has no help text"
    for param in getattr(command, "params", []):
        if param.name == "help":
            continue
        assert (getattr(param, "help", None) or "").strip(), f"rangekit {' '.join(path)}: {param.name} has no help text"


PATH_COMMANDS = {
    "view": lambda p, tmp: ["view", "frame", str(p), "--save", str(tmp / "out.rrd")],
    "inspect": lambda p, tmp: ["inspect", "kitti", str(p)],
    "convert": lambda p, tmp: ["convert", "kitti", str(p), "--out", str(tmp / "shards")],
    "info": lambda p, tmp: ["info", str(p)],
    "calibrate": lambda p, tmp: ["calibrate", "kitti", str(p), "--out", str(tmp / "intrinsics.json")],
}


def assert_clear_error(result, path, *hints: str) -> None:
    """Exit status 2, one error naming the path and saying what to pass, no traceback."""
    text = " ".join(result.output.split())  # rich wraps long lines
    assert result.exit_code == 2, result.output
    assert "error:" in text and str(path) in text
    assert "Traceback" not in text
    for hint in hints:
        assert hint in text, f"missing {hint!r} in: {text}"


@pytest.mark.parametrize("command", sorted(PATH_COMMANDS))
def test_wrong_path(command, tmp_path):
    missing = tmp_path / "no_such_dir"
    result = runner.invoke(app, PATH_COMMANDS[command](missing, tmp_path))
    assert_clear_error(result, missing, "no such")
    assert not (tmp_path / "out.rrd").exists() and not (tmp_path / "shards" / "manifest.json").exists()
    assert not (tmp_path / "intrinsics.json").exists()


@pytest.mark.parametrize("command", sorted(PATH_COMMANDS))
def test_empty_folder(command, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    hints = {
        "view": ("empty", "manifest.json", "training/velodyne"),
        "inspect": ("velodyne",),
        "convert": ("velodyne",),
        "calibrate": ("velodyne",),
        "info": ("manifest.json", "rangekit convert"),
    }[command]
    assert_clear_error(runner.invoke(app, PATH_COMMANDS[command](empty, tmp_path)), empty, *hints)


@pytest.mark.parametrize("command", ["view", "inspect", "convert", "calibrate"])
def test_non_kitti_folder(command, tmp_path):
    other = tmp_path / "photos"
    other.mkdir()
    (other / "cat.png").write_bytes(b"\x89PNG")
    (other / "notes.txt").write_text("hello")
    hints = {"view": ("cat.png", "KITTI object root"), **{c: ("not a KITTI object root",) for c in ("inspect", "convert", "calibrate")}}
    assert_clear_error(runner.invoke(app, PATH_COMMANDS[command](other, tmp_path)), other, *hints[command])


def test_view_rejects_unknown_file_type_and_bad_options(tmp_path):
    odd = tmp_path / "scan.xyz"
    odd.write_text("1 2 3\n")
    assert_clear_error(runner.invoke(app, ["view", "frame", str(odd)]), odd, "unsupported file type", ".bin", ".tfrecord")
    result = runner.invoke(app, ["view", "frame", str(odd), "--save", "a.rrd", "--connect", "127.0.0.1:9876"])
    assert result.exit_code == 2 and "not both" in result.output
    result = runner.invoke(app, ["view", "frame", str(odd), "--rcd-pixels", "3;4"])
    assert result.exit_code == 2 and "ROW,COL" in result.output


def test_view_unfinished_conversion_says_rerun(tmp_path):
    (tmp_path / "shard-00000.mcap").write_bytes(b"")
    assert_clear_error(runner.invoke(app, ["view", "frame", str(tmp_path)]), tmp_path, "manifest.json", "rangekit convert")


def test_view_index_out_of_range(kitti_root, tmp_path):
    deep = tmp_path / ("a-long-folder-name-" * 6) / "kitti"  # a long path: rich wraps the message
    deep.parent.mkdir()
    deep.symlink_to(kitti_root)
    result = runner.invoke(app, ["view", "frame", str(deep), "--index", "3", "--save", str(tmp_path / "x.rrd")])
    text = " ".join(result.output.split())  # rich wraps long lines
    assert result.exit_code == 2, result.output
    assert "--index 3 is out of range" in text and "3 frames" in text, result.output


def test_view_without_a_display_says_save(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "kitti"
    result = runner.invoke(app, ["view", "frame", str(fixture), "--intrinsics", str(fixture / "intrinsics_true.json")])
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "no display" in text and "--save FILE.rrd" in text


def test_convert_waymo_wrong_path_and_folder(tmp_path):
    missing = tmp_path / "segment.tfrecord"
    result = runner.invoke(app, ["convert", "waymo", str(missing), "--out", str(tmp_path / "shards")])
    assert_clear_error(result, missing, "not found")
    folder = tmp_path / "segments"
    folder.mkdir()
    result = runner.invoke(app, ["convert", "waymo", str(folder), "--out", str(tmp_path / "shards")])
    assert_clear_error(result, folder, ".tfrecord")  # say what to pass, not only "not a regular file"
