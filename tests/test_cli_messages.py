"""The CLI prints the library's messages unchanged (rich markup must not eat ``[line 1]``), and its
tables keep their units in 80 columns."""
from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

import rangekit
from rangekit.cli.main import app
from rangekit import InputError, kitti

from conftest import FIXTURES

WIDE = {"COLUMNS": "300"}


def _one_line(text: str) -> str:
    return " ".join(text.split())


@pytest.fixture()
def copy(kitti_root, tmp_path) -> Path:
    root = tmp_path / "kitti"
    shutil.copytree(kitti_root, root)
    return root


def test_error_with_a_line_number_is_printed_as_the_library_says_it(copy):
    label = copy / "training" / "label_2" / "000001.txt"
    lines = label.read_text().splitlines()
    lines[0] = "Bus " + lines[0].split(" ", 1)[1]
    label.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as err:
        kitti.KittiDataset(copy)[1]
    message = str(err.value)
    assert f"{label} [line 1]: unknown class 'Bus'" in message
    result = CliRunner().invoke(app, ["inspect", "kitti", str(copy)], env=WIDE)
    assert result.exit_code == 2
    assert _one_line(result.output) == _one_line(f"error: {message}")


def test_error_stays_whole_in_a_narrow_terminal(copy):
    """Errors are not wrapped: a long path stays on one line, as the library wrote it."""
    scan = copy / "training" / "velodyne" / "000000.bin"
    scan.write_bytes(scan.read_bytes()[:165])  # truncated mid-point
    message = str(pytest.raises(InputError, kitti.read_velodyne, scan).value)
    result = CliRunner().invoke(app, ["inspect", "kitti", str(copy)], env={"COLUMNS": "40"})
    assert result.exit_code == 2
    assert result.output.rstrip("\n") == f"error: {message}"


def test_bracketed_package_extra_survives(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray missing, whether or not it is installed here
    fixture = FIXTURES / "kitti"
    result = CliRunner().invoke(
        app,
        ["convert", "kitti", str(fixture), "--out", str(tmp_path / "out"), "--intrinsics",
         str(fixture / "intrinsics_true.json"), "--engine", "ray"],
        env=WIDE,
    )
    assert result.exit_code == 2
    assert "pip install 'rangekit[ray]'" in result.output


def test_calibrate_table_keeps_units_and_fits_80_columns(kitti_root, tmp_path):
    out = tmp_path / "intr.json"
    result = CliRunner().invoke(app, ["calibrate", "kitti", str(kitti_root), "--out", str(out), "--frames", "1"],
                                env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert max(len(line) for line in lines) <= 80
    assert "…" not in result.stdout
    header = " ".join(lines[1:3]).split()
    for unit in ("[deg]", "[m]", "[mdeg]", "[mm]"):
        assert unit in header, header
    data = json.loads(out.read_text())
    written = rangekit.LaserIntrinsics.from_json(out)
    rows = [line.split() for line in lines if re.match(r"\s*\d+\s+[+-]\d+\.\d{4}\s", line)]
    assert [int(r[0]) for r in rows] == list(range(data["num_lasers"]))
    for row, incl, height in zip(rows, written.inclination, written.height):
        assert row[1] == f"{incl * 180 / 3.141592653589793:+.4f}" and row[2] == f"{height:.4f}"


def test_version():
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output == f"rangekit {rangekit.__version__}\n"
