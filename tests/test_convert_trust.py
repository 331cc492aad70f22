"""Resume that notices changed inputs, one run per folder, and only rangekit's own files touched.

Each test is a case where a conversion used to exit 0 with stale or lost
data (shards kept after an input changed, a user's files deleted, two runs
racing) or fail with a raw traceback.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rangekit.cli.main import app

from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.errors import ConfigError, InputError, OutputError
from rangekit.fingerprints import InputSpan, changed_inputs, fingerprint, unchanged, verify
from rangekit.shards import Manifest

from conftest import REPO
from test_convert import FIXTURE_ROOT, INTRINSICS, kitti_copy, tree

FIXTURE_SCAN = FIXTURE_ROOT / "training" / "velodyne" / "000000.bin"


def cfg(root: Path, **kw) -> ConvertConfig:
    kw.setdefault("intrinsics", str(INTRINSICS))
    kw.setdefault("frames_per_shard", 1)
    return ConvertConfig("kitti", [str(root)], **kw)


def written(out: Path) -> dict[str, tuple[int, int]]:
    """(inode, mtime_ns) of every file under ``out``: what a run rewrote changes them."""
    return {str(p.relative_to(out)): (p.stat().st_ino, p.stat().st_mtime_ns) for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.fixture
def converted(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 4)
    out = tmp_path / "out"
    convert(cfg(root), out, RunOptions(workers=1))
    return root, out


def test_editing_a_label_in_place_rewrites_exactly_its_shard(converted):
    root, out = converted
    before = written(out)
    label = root / "training" / "label_2" / "000002.txt"
    text = label.read_text()
    label.write_text(text.splitlines()[0] + "\n")  # keep only the first object
    result = convert(cfg(root), out, RunOptions(workers=1))
    assert (result.reused, result.written) == (3, 1)
    after = written(out)
    changed = sorted(k for k in after if k.startswith("shard-") and after[k] != before.get(k))
    assert changed == ["shard-00002.mcap"]
    frame = next(f for f in result.manifest.frames if f.frame_id == "000002")
    assert sum(v for k, v in frame.stats.items() if k.startswith("boxes/")) == 1


def test_replacing_a_scan_with_another_rewrites_its_shard_and_a_touch_rewrites_nothing(converted):
    root, out = converted
    scans = root / "training" / "velodyne"
    os.utime(scans / "000001.bin")  # same bytes, new mtime: hashed again, found unchanged
    again = convert(cfg(root), out, RunOptions(workers=1))
    assert (again.reused, again.written) == (4, 0)
    other = (scans / "000000.bin").read_bytes()
    (scans / "000001.bin").write_bytes(other)  # another scan under frame 000001's name
    result = convert(cfg(root), out, RunOptions(workers=1))
    assert (result.reused, result.written) == (3, 1)
    assert result.shard_records[1]["frames"][0]["inputs"][0]["sha256"] == fingerprint(InputSpan(str(scans / "000000.bin")))["sha256"]


def test_a_changed_estimation_frame_recomputes_the_sensor(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 2)
    out = tmp_path / "out"
    first = convert(cfg(root, intrinsics="auto", intrinsics_frames=1), out, RunOptions(workers=1))
    scans = root / "training" / "velodyne"
    (scans / "000000.bin").write_bytes((scans / "000001.bin").read_bytes())  # the estimate's frame replaced
    second = convert(cfg(root, intrinsics="auto", intrinsics_frames=1), out, RunOptions(workers=1))
    assert second.manifest.source["sensor_inputs"][0]["sha256"] != first.manifest.source["sensor_inputs"][0]["sha256"]
    assert second.manifest.sensor != first.manifest.sensor  # estimated again, from the new bytes
    assert (second.reused, second.written) == (0, 2)  # every shard depends on the sensor


def test_adding_a_label_file_counts_as_a_change(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 2)
    label = root / "training" / "label_2" / "000001.txt"
    kept = label.read_text()
    label.unlink()
    span = InputSpan(str(label))
    stored = fingerprint(span)
    assert stored["missing"] and unchanged(stored, span)
    label.write_text(kept)
    assert not unchanged(stored, span)
    assert verify(stored) == "was missing when converted, exists now"


def test_two_spellings_of_one_folder_are_one_config(converted, monkeypatch):
    root, out = converted
    monkeypatch.chdir(root.parent)
    result = convert(cfg(Path(root.name)), out, RunOptions(workers=1))
    assert (result.reused, result.written) == (4, 0)
    assert result.manifest.config["inputs"] == [str(root.resolve())]


def test_a_different_config_is_refused_listing_the_keys_that_differ(converted):
    root, out = converted
    with pytest.raises(ConfigError) as info:
        convert(cfg(root, fov="front90", dtype="float16"), out, RunOptions(workers=1))
    assert 'dtype: "float32" -> "float16"' in str(info.value) and 'fov: "full" -> "front90"' in str(info.value)
    assert "width" not in str(info.value)


def test_stray_shards_and_a_foreign_manifest_get_their_own_messages(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 1)
    stray = tmp_path / "stray"
    stray.mkdir()
    (stray / "shard-00000.mcap").write_bytes(b"someone else's")
    with pytest.raises(ConfigError, match="no rangekit record names"):
        convert(cfg(root), stray, RunOptions(workers=1))
    assert (stray / "shard-00000.mcap").read_bytes() == b"someone else's"
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "manifest.json").write_text('{"dataset": "mine"}')
    with pytest.raises(ConfigError, match="not a rangekit shard manifest"):
        convert(cfg(root), foreign, RunOptions(workers=1))
    assert (foreign / "manifest.json").read_text() == '{"dataset": "mine"}'


def test_overwrite_deletes_only_files_rangekits_records_name(converted):
    root, out = converted
    mine = {"shard-backup.mcap": b"backup", "shard-00000-mycopy.mcap": b"copy", "data.partial": b"notes"}
    for name, data in mine.items():
        (out / name).write_bytes(data)
    result = convert(cfg(root, limit=2), out, RunOptions(workers=1, overwrite=True))
    assert result.manifest.num_frames == 2
    for name, data in mine.items():
        assert (out / name).read_bytes() == data, name
    assert sorted(p.name for p in out.glob("shard-0000?.mcap")) == ["shard-00000.mcap", "shard-00001.mcap"]


def test_fewer_frames_drop_the_shards_past_the_new_plan(converted):
    root, out = converted
    for frame in ("000003",):
        for sub, ext in (("velodyne", "bin"), ("calib", "txt"), ("label_2", "txt")):
            (root / "training" / sub / f"{frame}.{ext}").unlink()
    result = convert(cfg(root), out, RunOptions(workers=1))
    assert (result.reused, result.written) == (3, 0)
    assert not (out / "shard-00003.mcap").exists() and not (out / ".rangekit" / "shard-00003.json").exists()


def test_a_second_run_on_a_locked_folder_fails_at_once(converted):
    root, out = converted
    with open(out / ".rangekit" / "lock", "r+") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        started = time.monotonic()
        with pytest.raises(ConfigError, match="in use by another rangekit conversion"):
            convert(cfg(root), out, RunOptions(workers=1))
        assert time.monotonic() - started < 5
    assert convert(cfg(root), out, RunOptions(workers=1)).reused == 4


def test_a_finished_conversion_runs_again_without_writing(converted):
    root, out = converted
    before = written(out)
    again = convert(cfg(root), out, RunOptions(workers=1))
    assert (again.reused, again.written) == (4, 0)
    assert written(out) == before


def test_a_full_disk_is_a_clear_error_and_leaves_no_partial(converted, monkeypatch, tmp_path):
    root, _ = converted
    out = tmp_path / "full"
    real_replace = os.replace

    def no_space(src, dst, *args, **kwargs):
        if str(dst).endswith(".mcap"):
            raise OSError(errno.ENOSPC, "No space left on device", str(src))
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", no_space)
    with pytest.raises(OutputError) as info:
        convert(cfg(root), out, RunOptions(workers=1))
    assert "No space left on device" in str(info.value) and "free some space" in str(info.value)
    monkeypatch.undo()
    assert not list(out.rglob("*.partial")) if out.exists() else True
    assert convert(cfg(root), out, RunOptions(workers=1)).written == 4


def test_out_naming_a_file_and_negative_workers_are_refused(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 1)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="is a file"):
        convert(cfg(root), tmp_path / "file", RunOptions(workers=1))
    with pytest.raises(ConfigError, match="workers must be"):
        RunOptions(workers=-3)


def test_info_verify_finds_an_edited_input(converted):
    root, out = converted
    runner = CliRunner()
    clean = runner.invoke(app, ["info", str(out), "--verify"], env={"COLUMNS": "400"})
    assert clean.exit_code == 0, clean.output
    assert "all 13 inputs hold the bytes they were converted from" in clean.output  # 4 x (scan, calib, label) + intrinsics
    calib = root / "training" / "calib" / "000001.txt"
    stat = calib.stat()
    calib.write_text(calib.read_text().replace("P0:", "P0: ", 1))
    os.utime(calib, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # an edit resume cannot see: same mtime
    dirty = runner.invoke(app, ["info", str(out), "--verify"], env={"COLUMNS": "400"})
    assert dirty.exit_code == 1
    assert f"changed input: {calib} [000001]: content changed" in dirty.output
    assert changed_inputs(Manifest.load(out)) == [line.split("changed input: ")[1] for line in dirty.output.splitlines()
                                                  if "changed input" in line]


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        children = (task / "children").read_text().split()
        out += [int(c) for c in children]
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signals are Linux's")
def test_workers_exit_when_the_driver_is_killed(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 24)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "rangekit.cli.main", "convert", "kitti", str(root), "--out", str(out), "--intrinsics",
           str(INTRINSICS), "--frames-per-shard", "4", "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    workers: list[int] = []
    while time.monotonic() < deadline and proc.poll() is None:
        workers = _children(proc.pid)
        if len(workers) >= 2 and list(out.glob("shard-*.mcap")) and list(out.glob("shard-*.mcap.partial")):
            break  # both workers started, and one is writing a shard
        time.sleep(0.01)
    assert proc.poll() is None and len(workers) >= 2, proc.stderr.read().decode() if proc.poll() is not None else workers
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    shards_at_kill = sorted(p.name for p in out.glob("shard-*.mcap"))
    time.sleep(2)  # an orphaned worker would finish its shard (4 frames, well under 2 s) and rename it
    assert sorted(p.name for p in out.glob("shard-*.mcap")) == shards_at_kill, "a worker renamed a shard after the kill"
    deadline = time.monotonic() + 10
    alive = workers
    while alive and time.monotonic() < deadline:
        alive = [w for w in workers if Path(f"/proc/{w}").exists() and "Z" not in _state(w)]
        time.sleep(0.05)
    assert alive == [], f"workers {alive} outlived their killed driver"


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return "Z"


def test_a_read_only_output_is_a_clear_error(converted, monkeypatch, tmp_path):
    root, _ = converted

    def read_only(path, *args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(path))

    monkeypatch.setattr(os, "mkdir", read_only)  # what creating --out meets on a read-only mount
    with pytest.raises(OutputError, match="read-only: choose a writable --out folder"):
        convert(cfg(root), tmp_path / "ro", RunOptions(workers=1))


def test_drop_nonfinite_is_an_option_of_the_cli(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 1)
    scan = root / "training" / "velodyne" / "000000.bin"
    points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
    points[:5, :3] = np.nan
    points.tofile(scan)
    runner = CliRunner()
    base = ["convert", "kitti", str(root), "--intrinsics", str(INTRINSICS), "--workers", "1"]
    refused = runner.invoke(app, base + ["--out", str(tmp_path / "a")], env={"COLUMNS": "400"})
    assert refused.exit_code == 2 and "--drop-nonfinite" in refused.output
    dropped = runner.invoke(app, base + ["--out", str(tmp_path / "b"), "--drop-nonfinite"], env={"COLUMNS": "400"})
    assert dropped.exit_code == 0, dropped.output
    assert Manifest.load(tmp_path / "b").frames[0].stats["input"] == len(points) - 5


def test_a_frame_added_among_the_estimation_frames_estimates_again(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 3)
    for sub, ext in (("velodyne", "bin"), ("calib", "txt"), ("label_2", "txt")):
        (root / "training" / sub / f"000001.{ext}").rename(root / "training" / sub / f"000009.{ext}")
    out = tmp_path / "out"
    first = convert(cfg(root, intrinsics="auto", intrinsics_frames=2), out, RunOptions(workers=1))
    assert first.manifest.sensor["origin"] == "estimated from the first 2 frames"
    for sub, ext in (("velodyne", "bin"), ("calib", "txt"), ("label_2", "txt")):  # a frame among the first two
        (root / "training" / sub / f"000009.{ext}").rename(root / "training" / sub / f"000001.{ext}")
    resumed = convert(cfg(root, intrinsics="auto", intrinsics_frames=2), out, RunOptions(workers=1))
    fresh = convert(cfg(root, intrinsics="auto", intrinsics_frames=2), tmp_path / "fresh", RunOptions(workers=1))
    assert resumed.manifest.sensor == fresh.manifest.sensor
    assert [s.sha256 for s in resumed.manifest.shards] == [s.sha256 for s in fresh.manifest.shards]


def test_a_waymo_segment_that_grew_is_converted_whole_on_resume(tmp_path, waymo_dir):
    from rangekit.io.waymo.tfrecord import TFRecordFile

    whole = (waymo_dir / "segment.tfrecord").read_bytes()
    offset, length = TFRecordFile(waymo_dir / "segment.tfrecord").offsets()[0]
    segment = tmp_path / "a.tfrecord"
    segment.write_bytes(whole[: offset + length + 4])  # its first record only
    config = ConvertConfig("waymo", [str(segment)], width="native", frames_per_shard=1)
    out = tmp_path / "out"
    assert convert(config, out, RunOptions(workers=1)).manifest.num_frames == 1
    segment.write_bytes(whole)  # the segment grew a second record
    resumed = convert(config, out, RunOptions(workers=1)).manifest
    assert resumed.num_frames == 2 and [f.shard for f in resumed.frames] == [0, 1]
    assert [seg["frames"] for seg in resumed.sensor["segments"]] == [2]


def test_drop_nonfinite_keeps_a_scan_of_many_no_return_rows(tmp_path):
    from rangekit.io.kitti import read_velodyne

    points = np.fromfile(FIXTURE_SCAN, dtype="<f4").reshape(-1, 4).copy()
    points[::10, :3] = np.nan  # 10 % of the rows: an organised cloud's no-return pixels
    path = tmp_path / "organised.bin"
    points.tofile(path)
    assert len(read_velodyne(path, drop_nonfinite=True)) == len(points) - len(points[::10])


def test_a_fingerprint_never_reads_a_device(tmp_path):
    stored = {"path": "/dev/zero", "offset": 0, "length": None, "size": 123, "mtime_ns": 1, "sha256": "0" * 64}
    started = time.monotonic()
    assert verify(stored) == "not a regular file (never read)"
    assert not unchanged(stored, InputSpan("/dev/zero"))
    assert fingerprint(InputSpan("/dev/zero"))["irregular"] is True
    assert time.monotonic() - started < 5
    assert verify({**stored, "path": str(tmp_path), "offset": "x"}).startswith("malformed fingerprint")


def test_malformed_intrinsics_diagnostics_and_absurd_widths_are_clear_errors(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 1)
    data = json.loads(INTRINSICS.read_text())
    for diagnostics, what in (("x", "must be an object"), ({"per_laser": {"flags": []}}, "residual_rms_mm"),
                              ({"per_laser": {"residual_rms_mm": []}}, "one finite number per laser")):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps({**data, "diagnostics": diagnostics}))
        with pytest.raises(InputError, match=what) as info:
            convert(cfg(root, intrinsics=str(bad)), tmp_path / "out", RunOptions(workers=1))
        assert info.value.path == str(bad)
    with pytest.raises(ConfigError, match="from 1 to 65536"):
        cfg(root, width=99999999999)


def test_a_run_whose_every_frame_was_skipped_fails(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 2)
    for scan in (root / "training" / "velodyne").glob("*.bin"):
        scan.write_bytes(scan.read_bytes()[:-6])  # truncated mid-point
    with pytest.raises(InputError, match="all 2 frames were skipped"):
        convert(cfg(root, skip_bad=True), tmp_path / "out", RunOptions(workers=1))
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_a_fingerprint_is_the_sha256_of_exactly_the_bytes_read(tmp_path):
    import hashlib

    data = bytes(range(256)) * 40
    path = tmp_path / "input.bin"
    path.write_bytes(data)
    assert fingerprint(InputSpan(str(path)))["sha256"] == hashlib.sha256(data).hexdigest()
    assert fingerprint(InputSpan(str(path), 100, 50))["sha256"] == hashlib.sha256(data[100:150]).hexdigest()
    whole = fingerprint(InputSpan(str(path)))
    path.write_bytes(b"\xff" + data[1:])  # the first byte only
    os.utime(path, ns=(whole["mtime_ns"] + 1, whole["mtime_ns"] + 1))
    assert not unchanged(whole, InputSpan(str(path)))


def test_fingerprints_only_match_their_own_span_and_count(tmp_path):
    from rangekit.fingerprints import all_unchanged

    path = tmp_path / "segment.bin"
    path.write_bytes(b"a" * 100)
    first = fingerprint(InputSpan(str(path), 0, 50))
    assert unchanged(first, InputSpan(str(path), 0, 50))
    assert not unchanged(first, InputSpan(str(path), 50, 50))  # same bytes, another record
    assert not all_unchanged([first], [InputSpan(str(path), 0, 50), InputSpan(str(path), 50, 50)])
    assert not all_unchanged(None, [InputSpan(str(path), 0, 50)])
    path.unlink()
    assert verify(first) == "missing"


def test_a_damaged_sensor_state_is_computed_again(converted):
    root, out = converted
    state = out / ".rangekit" / "sensor.json"
    stored = json.loads(state.read_text())
    stored["inputs"][0]["offset"] = "x"  # not a byte offset
    state.write_text(json.dumps(stored))
    again = convert(cfg(root), out, RunOptions(workers=1))
    assert (again.reused, again.written) == (4, 0)  # the same sensor, so every shard stays
    assert json.loads(state.read_text())["inputs"][0]["offset"] == 0
