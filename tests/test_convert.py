"""rangekit convert: real KITTI-format scans -> shards; determinism, resume after kills, bad frames, engines."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rangekit.cli.main import app
from rangekit.assembly import assemble
from rangekit.datasets.kitti import CLASS_MAP as KITTI_CLASSES
from rangekit.convert import ConvertConfig, RunOptions, convert
from rangekit.errors import ConfigError, InputError
from rangekit.io.kitti import KittiDataset
from rangekit.sensor import LaserIntrinsics
from rangekit.boxes import points_in_boxes
from rangekit.shards import Manifest, ShardDataset, ShardReader, sha256_file
from rangekit.targets import LAYER_NAMES, build_sample

from conftest import FIXTURES, REPO

FIXTURE_ROOT = FIXTURES / "kitti"
INTRINSICS = FIXTURE_ROOT / "intrinsics_true.json"


def kitti_copy(root: Path, n: int, source: Path = FIXTURE_ROOT / "training") -> Path:
    """A KITTI root of ``n`` frames, each a copy of one of ``source``'s scans (with its calib and labels)."""
    ids = sorted(p.stem for p in (source / "velodyne").glob("*.bin"))
    for sub, ext in (("velodyne", "bin"), ("calib", "txt"), ("label_2", "txt")):
        (root / "training" / sub).mkdir(parents=True)
        for i in range(n):
            shutil.copyfile(source / sub / f"{ids[i % len(ids)]}.{ext}", root / "training" / sub / f"{i:06d}.{ext}")
    return root


def config(root: Path, **kw) -> ConvertConfig:
    kw.setdefault("intrinsics", str(INTRINSICS))
    kw.setdefault("frames_per_shard", 1)
    return ConvertConfig("kitti", [str(root)], **kw)


def tree(out: Path) -> dict[str, bytes]:
    """Every file under ``out`` (state folder included) by relative path."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.fixture
def fixture_root(tmp_path) -> Path:
    """A private copy of the shipped fixtures (they may be regenerated while tests run)."""
    return kitti_copy(tmp_path / "fixtures", 2)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted conversion of a 6-frame copy of the fixtures, 1 frame per shard, one worker."""
    base = tmp_path_factory.mktemp("ref")
    root = kitti_copy(base / "kitti", 6)
    result = convert(config(root), base / "out", RunOptions(workers=1))
    return root, base / "out", result


def test_shards_hold_the_pipeline_output_of_each_frame(tmp_path, fixture_root):
    out = tmp_path / "out"
    result = convert(config(fixture_root, frames_per_shard=2), out, RunOptions(workers=1))
    ds_in = KittiDataset(fixture_root)
    intrinsics = LaserIntrinsics.from_json(INTRINSICS)
    ds = ShardDataset(out)
    assert len(ds) == len(ds_in) == result.manifest.num_frames
    for i in range(len(ds_in)):
        frame = ds_in[i]
        points = frame.points  # (N, 4) x, y, z, reflectance of the file
        item = ds[i]
        assert item["meta"]["frame_id"] == frame.frame_id
        # every stored point is one of the file's points, bit for bit, each stored once
        mask = item["mask"]
        index = item["point_index"][mask]
        assert np.array_equal(np.moveaxis(item["range_image"][5:8], 0, -1)[mask], points[index, :3])
        assert np.array_equal(item["range_image"][1][mask], points[index, 3])
        np.testing.assert_allclose(item["range_image"][0][mask], np.linalg.norm(points[index, :3], axis=1), rtol=1e-6)
        layer_index = item["layers/point_index"]
        assert np.array_equal(item["layers/points"][:, 5:8], points[layer_index, :3])
        stored = np.concatenate([index, layer_index])
        assert len(np.unique(stored)) == len(stored)
        stats = result.manifest.frames[i].stats
        assert stats["input"] == len(points) == os.path.getsize(ds_in.velodyne_path(i)) // 16
        assert stats["layer0"] == int(mask.sum()) and stats["extra_layers"] == len(layer_index)
        assert stats["layer0"] + stats["extra_layers"] == len(points) - sum(
            v for k, v in stats.items() if k in ("dropped", "outside_crop", "outside_vertical_fov", "zero_range", "nonfinite"))
        # the labels' boxes, and the instance of each pixel is the box holding its point
        assert len(item["boxes"]) == len(frame.boxes) == sum(v for k, v in stats.items() if k.startswith("boxes/"))
        np.testing.assert_allclose(item["boxes"][:, :6], frame.boxes.params[:, :6], rtol=1e-6, atol=1e-6)
        instance = np.full(mask.shape, -1)
        instance[mask] = points_in_boxes(points[index, :3], item["boxes"])
        assert np.array_equal(item["target/instance"], instance) and (instance >= 0).any()
    m = Manifest.load(out)
    assert m.sensor["intrinsics"] == LaserIntrinsics.from_json(INTRINSICS).to_dict()
    assert m.config == config(fixture_root, frames_per_shard=2).to_dict()
    assert m.channels[:2] == ["range", "intensity"] and m.class_map["ids"]["Car"] == 1
    for entry in m.shards:
        assert sha256_file(out / entry.file) == entry.sha256
    assert m.tensors["range_image"] == {"dtype": "float32", "shape": [8, intrinsics.num_lasers, 2048]}
    assert m.tensors["boxes"]["shape"] == [None, 7]


def test_documented_decoder_reads_a_converted_shard(reference):
    _, out, _ = reference
    text = (REPO / "docs" / "format.md").read_text()
    code = re.search(r"## Decoder.*?```python\n(.*?)```", text, re.S).group(1)
    assert len(code.strip().splitlines()) <= 25
    namespace: dict = {"__name__": "decoder"}
    exec(compile(code, "docs/format.md", "exec"), namespace)
    reader = ShardReader(out / "shard-00002.mcap")
    decoded = list(namespace["decode_shard"](out / "shard-00002.mcap"))
    assert len(decoded) == len(reader) == 1
    meta, tensors = decoded[0]
    want = reader[0]
    assert meta == want.meta and meta["frame_id"] == "000002"
    assert sorted(tensors) == sorted(want.tensors)
    for name in tensors:
        np.testing.assert_array_equal(tensors[name], want[name])


def test_same_input_and_config_give_the_same_bytes_with_any_worker_count(tmp_path, reference):
    root, ref_out, _ = reference
    convert(config(root), tmp_path / "two", RunOptions(workers=2))
    assert tree(tmp_path / "two") == tree(ref_out)


def test_resume_rewrites_only_missing_or_damaged_shards(tmp_path, reference):
    root, ref_out, _ = reference
    out = tmp_path / "out"
    convert(config(root), out, RunOptions(workers=1))
    (out / "shard-00001.mcap").unlink()
    (out / "manifest.json").unlink()
    damaged = bytearray((out / "shard-00004.mcap").read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF
    (out / "shard-00004.mcap").write_bytes(bytes(damaged))
    result = convert(config(root), out, RunOptions(workers=1))
    assert (result.reused, result.written) == (4, 2)
    assert tree(out) == tree(ref_out)
    again = convert(config(root), out, RunOptions(workers=1))
    assert (again.reused, again.written) == (6, 0)
    assert tree(out) == tree(ref_out)


def test_another_config_in_the_same_folder_is_refused(tmp_path, fixture_root):
    out = tmp_path / "out"
    convert(config(fixture_root, limit=1), out, RunOptions(workers=1))
    with pytest.raises(ConfigError, match="different config"):
        convert(config(fixture_root, limit=1, fov="front90"), out, RunOptions(workers=1))
    result = convert(config(fixture_root, limit=1, fov="front90"), out, RunOptions(workers=1, overwrite=True))
    assert result.manifest.config["fov"] == "front90"
    assert ShardDataset(out)[0]["range_image"].shape[2] == 512  # 90 of 360 degrees of 2048 columns
    assert sorted(p.name for p in out.glob("shard-*")) == ["shard-00000.mcap"]


def test_a_run_that_failed_before_converting_does_not_pin_its_config(tmp_path, fixture_root):
    out = tmp_path / "out"
    with pytest.raises(InputError, match="intrinsics file not found"):
        convert(config(fixture_root, intrinsics=str(tmp_path / "missing.json")), out, RunOptions(workers=1))
    result = convert(config(fixture_root), out, RunOptions(workers=1))
    assert result.manifest.num_frames == 2


def _default_sigint() -> None:
    """In the child before exec: SIGINT back to its default, which Python turns into KeyboardInterrupt
    (a child started from a shell's background job inherits SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run_cli_until_shards(root: Path, out: Path, min_shards: int, sig: int) -> tuple[subprocess.Popen, str]:
    """Start ``rangekit convert``, send ``sig`` once ``min_shards`` shards are written; (process, its stderr)."""
    cmd = [sys.executable, "-m", "rangekit.cli.main", "convert", "kitti", str(root), "--out", str(out), "--intrinsics",
           str(INTRINSICS), "--frames-per-shard", "1", "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=_default_sigint)
    deadline = time.monotonic() + 60
    while len(list(out.glob("shard-*.mcap"))) < min_shards and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    if proc.poll() is not None:
        _, stderr = proc.communicate()
        pytest.fail("the conversion finished before it could be interrupted:\n" + stderr.decode())
    os.killpg(proc.pid, sig)
    _, stderr = proc.communicate(timeout=30)
    return proc, stderr.decode()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_killed_conversion_leaves_no_partial_shard_and_resumes_to_the_same_bytes(tmp_path, reference, sig):
    root, ref_out, _ = reference
    out = tmp_path / "out"
    for attempt in range(3):  # under load the signal can land after the last shard: then try again afresh
        proc, stderr = _run_cli_until_shards(root, out, 2, sig)
        if not (out / "manifest.json").exists():
            break
        shutil.rmtree(out)
    if sig == signal.SIGINT:
        assert proc.returncode == 130, f"exit {proc.returncode}, stderr:\n{stderr}"
        assert "run the same command again to resume" in stderr, stderr
    else:
        assert proc.returncode == -signal.SIGKILL, f"exit {proc.returncode}, stderr:\n{stderr}"
    assert not (out / "manifest.json").exists()
    finished = sorted(p.name for p in out.glob("shard-*.mcap"))
    assert 2 <= len(finished) < 6
    reference_files = tree(ref_out)
    for name in finished:  # a file under a final name is complete: the uninterrupted run's bytes
        assert (out / name).read_bytes() == reference_files[name], name
    result = CliRunner().invoke(app, ["convert", "kitti", str(root), "--out", str(out), "--intrinsics", str(INTRINSICS),
                                      "--frames-per-shard", "1", "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert tree(out) == reference_files


def test_bad_frame_fails_naming_file_and_frame_or_is_skipped(tmp_path):
    root = kitti_copy(tmp_path / "kitti", 4)
    bad = root / "training" / "velodyne" / "000002.bin"
    data = bad.read_bytes()
    bad.unlink()
    bad.write_bytes(data[: len(data) - 6])  # truncated mid-point
    with pytest.raises(InputError) as info:
        convert(config(root, frames_per_shard=4), tmp_path / "out", RunOptions(workers=2))
    assert info.value.path == str(bad) and info.value.record == "000002"
    assert not list((tmp_path / "out").glob("shard-*"))  # frames 0 and 1 went with their shard
    assert "multiple of 16" in str(info.value) and "--skip-bad" in str(info.value)
    cli = CliRunner().invoke(app, ["convert", "kitti", str(root), "--out", str(tmp_path / "cli"),
                                   "--intrinsics", str(INTRINSICS)])
    assert cli.exit_code == 2 and "000002.bin [000002]" in cli.output
    assert not (tmp_path / "out" / "manifest.json").exists()

    result = convert(config(root, skip_bad=True), tmp_path / "skip", RunOptions(workers=2))
    m = result.manifest
    assert [f.frame_id for f in m.frames] == ["000000", "000001", "000003"]
    assert [(s.frame_id, s.source) for s in m.skipped] == [("000002", str(bad))]
    assert "multiple of 16" in m.skipped[0].reason
    assert [s.file for s in m.shards] == ["shard-00000.mcap", "shard-00001.mcap", "shard-00003.mcap"]
    assert ShardDataset(tmp_path / "skip")[2]["meta"]["frame_id"] == "000003"


def test_float16_storage(tmp_path, reference):
    root, ref_out, _ = reference
    convert(config(root, dtype="float16", limit=2), tmp_path / "h", RunOptions(workers=1))
    half, full = ShardDataset(tmp_path / "h")[1], ShardDataset(ref_out)[1]
    assert half["range_image"].dtype == np.float16 and half["layers/points"].dtype == np.float16
    np.testing.assert_array_equal(half["layers/points"], full["layers/points"].astype(np.float16))
    np.testing.assert_array_equal(half["range_image"], full["range_image"].astype(np.float16))
    for name in ("mask", "point_index", "target/class", "target/instance", "boxes", "box_class"):
        assert half[name].dtype == full[name].dtype
        np.testing.assert_array_equal(half[name], full[name])
    assert sha256_file(tmp_path / "h" / "shard-00000.mcap") != sha256_file(ref_out / "shard-00000.mcap")


def test_info_summarises_a_shard_folder(reference):
    _, out, result = reference
    cli = CliRunner().invoke(app, ["info", str(out), "--verify"])
    assert cli.exit_code == 0, cli.output
    totals = result.manifest.totals()
    assert re.search(r"frames\s*│\s*6 \(0 skipped\)", cli.output)
    assert f"{totals['layer0']:,}" in cli.output
    assert re.search(rf"Car\s*│\s*1\s*│\s*{totals.get('boxes/Car', 0)}\b", cli.output)
    assert "all 6 shard checksums match" in cli.output


def test_point_counts_put_every_input_point_in_one_category(tmp_path, fixture_root):
    """A front-90 crop's points outside the crop are counted as such, not as dropped."""
    result = convert(config(fixture_root, fov="front90"), tmp_path / "f", RunOptions(workers=1))
    points = result.manifest.point_counts()
    files = sorted((fixture_root / "training" / "velodyne").glob("*.bin"))
    assert points["input"] == sum(f.stat().st_size // 16 for f in files)
    assert points["dropped"] == 0  # no --layers cap
    # Roughly three quarters of a 360 degree scan lie outside the front 90 degrees.
    assert 0.6 < points["outside_crop"] / points["input"] < 0.9
    assert sum(v for k, v in points.items() if k != "input") == points["input"]
    cli = CliRunner().invoke(app, ["info", str(tmp_path / "f")])
    assert re.search(rf"points outside the --fov crop\s*│\s*{points['outside_crop']:,}", cli.output), cli.output
    assert re.search(r"points dropped \(over --layers\)\s*│\s*0\b", cli.output), cli.output


def test_ray_engine_gives_the_local_bytes(tmp_path, reference):
    pytest.importorskip("ray")
    root, ref_out, _ = reference
    result = convert(config(root), tmp_path / "ray", RunOptions(engine="ray", workers=2))
    assert result.written == 6
    assert tree(tmp_path / "ray") == tree(ref_out)


def test_waymo_segment_shards_hold_the_official_points(tmp_path, waymo_dir):
    segment = waymo_dir / "segment.tfrecord"
    cli = CliRunner().invoke(app, ["convert", "waymo", str(segment), "--out", str(tmp_path / "w"), "--workers", "1"])
    assert cli.exit_code == 0, cli.output
    reference = np.load(waymo_dir / "reference_points.npz")
    ds = ShardDataset(tmp_path / "w")
    assert len(ds) == 2
    channels = [0, 1, 2, 5, 6, 7]  # range, intensity, elongation, x, y, z: the reference's columns
    for f in range(2):
        item = ds[f]
        points = np.stack([item["range_image"][c][item["mask"]] for c in channels], axis=1)
        np.testing.assert_array_equal(points, reference[f"frame{f}_laser1_return1"])
        # return 2: the extra layer's point list, row-major like the reference
        assert np.all(item["layers/layer"] == 1)
        np.testing.assert_array_equal(item["layers/points"][:, channels], reference[f"frame{f}_laser1_return2"])
        stats = ds.manifest.frames[f].stats
        assert stats["layer0"] == len(reference[f"frame{f}_laser1_return1"])
        assert stats["extra_layers"] == len(reference[f"frame{f}_laser1_return2"])
    m = ds.manifest
    assert m.source["dataset"] == "waymo" and m.tensors["range_image"]["shape"] == [8, 64, 2650]
    top = m.sensor["segments"][0]["calibrations"]["TOP"]
    assert len(top["beam_inclinations"]) == 64 and np.asarray(top["extrinsic"]).shape == (4, 4)
    assert set(m.class_map["ids"]) >= {"Vehicle", "Pedestrian", "Cyclist"}
    assert sum(m.totals().get(f"boxes/{c}", 0) for c in ("Vehicle", "Pedestrian", "Cyclist", "Sign", "Unknown")) == sum(
        len(ds[f]["boxes"]) for f in range(2))

    front = convert(ConvertConfig("waymo", [str(segment)], width="native", fov="front90", limit=1), tmp_path / "f",
                    RunOptions(workers=1))
    item = ShardDataset(tmp_path / "f")[0]
    assert item["range_image"].shape == (8, 64, round(2650 / 4))
    # column c looks along azimuth pi - (c + 0.5) 2 pi / W: +45 degrees is the boundary before column 993.75 -> 994
    full = ds[0]
    for name in ("range_image", "mask", "target/class"):
        np.testing.assert_array_equal(item[name], full[name][..., 994 : 994 + 662], err_msg=name)
    inside = (full["layers/col"] >= 994) & (full["layers/col"] < 994 + 662)
    assert 0 < inside.sum() < len(inside)
    np.testing.assert_array_equal(item["layers/col"], full["layers/col"][inside] - 994)
    for name in ("layers/points", "layers/row", "layers/layer", "layers/point_index"):
        np.testing.assert_array_equal(item[name], full[name][inside], err_msg=name)
    assert item["meta"]["column_offset"] == 994 and item["meta"]["full_width"] == 2650
    assert front.manifest.frames[0].stats["outside_crop"] > 0


def test_truncated_waymo_segment_fails_or_keeps_its_good_frames(tmp_path, waymo_dir):
    data = (waymo_dir / "segment.tfrecord").read_bytes()
    broken = tmp_path / "broken.tfrecord"
    broken.write_bytes(data[: len(data) - 1000])
    with pytest.raises(InputError) as info:
        convert(ConvertConfig("waymo", [str(broken)], width="native"), tmp_path / "a", RunOptions(workers=1))
    assert info.value.path == str(broken) and "1" in str(info.value.record)
    result = convert(ConvertConfig("waymo", [str(broken)], width="native", skip_bad=True), tmp_path / "b",
                     RunOptions(workers=1))
    assert result.manifest.num_frames == 1
    assert [s.source for s in result.manifest.skipped] == [str(broken)]


def test_real_kitti_with_estimated_intrinsics(tmp_path, kitti_root):
    result = convert(ConvertConfig("kitti", [str(kitti_root)], frames_per_shard=2), tmp_path / "k", RunOptions(workers=2))
    m = result.manifest
    assert m.sensor["origin"] == "estimated from the first 3 frames"
    intrinsics = LaserIntrinsics.from_dict(m.sensor["intrinsics"])
    assert intrinsics.num_lasers == 64
    ds_in, ds = KittiDataset(kitti_root), ShardDataset(tmp_path / "k")
    assert ds.frame_ids == ds_in.frame_ids == ["000000", "000001", "000002"]
    assert [s.frames for s in m.shards] == [2, 1]
    for i in range(3):
        frame = ds_in[i]
        want = build_sample(assemble(frame.points, intrinsics, width=2048, fov="full"), frame.boxes, KITTI_CLASSES,
                            {"frame_id": frame.frame_id, "dataset": "kitti"})
        for name in ("range_image", "mask", "point_index", *LAYER_NAMES, "target/class", "boxes"):
            np.testing.assert_array_equal(ds[i][name], want[name], err_msg=name)
        stats = m.frames[i].stats
        assert stats["input"] == len(frame.points) == os.path.getsize(ds_in.velodyne_path(i)) // 16
        assert stats["layer0"] + stats["extra_layers"] + stats["dropped"] + stats["outside_vertical_fov"] + \
            stats["nonfinite"] + stats["zero_range"] + stats["outside_crop"] == stats["input"]


def test_dataset_applies_augment_policies_per_frame_and_epoch(reference):
    from rangekit.augment import AugmentPolicy, transform

    _, out, _ = reference
    policy = AugmentPolicy(flip_probability=0.5, max_shift=64, seed=7)
    ds, plain = ShardDataset(out, augment=policy), ShardDataset(out)
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        for i in (0, 3, 5):
            flip, columns = policy.draw(2048, index=epoch * len(ds) + i)
            want = transform(plain.sample(i), flip=flip, columns=columns)
            item = ds[i]
            for name in ("range_image", "mask", "target/class", "boxes"):
                np.testing.assert_array_equal(item[name], want[name], err_msg=name)
            assert item["meta"]["index"] == i
    changed = [not np.array_equal(ds[i]["range_image"], plain[i]["range_image"]) for i in range(len(ds))]
    assert any(changed)


def test_waymo_frames_run_through_the_segments_in_order(tmp_path, waymo_dir):
    first, second = tmp_path / "a.tfrecord", tmp_path / "b.tfrecord"
    shutil.copyfile(waymo_dir / "segment.tfrecord", first)
    shutil.copyfile(waymo_dir / "segment.tfrecord", second)
    result = convert(ConvertConfig("waymo", [str(first), str(second)], width="native", frames_per_shard=3),
                     tmp_path / "out", RunOptions(workers=2))
    m = result.manifest
    assert [f.source for f in m.frames] == [str(first), str(first), str(second), str(second)]
    assert [s.frames for s in m.shards] == [3, 1]
    assert [seg["frames"] for seg in m.sensor["segments"]] == [2, 2]
    ds = ShardDataset(tmp_path / "out")
    np.testing.assert_array_equal(ds[2]["range_image"], ds[0]["range_image"])  # the same record of each copy
    assert ds[2]["meta"]["record"] == 0 and ds[3]["meta"]["record"] == 1


def test_progress_reports_every_frame_once(tmp_path, reference):
    root, _, _ = reference
    events = []
    convert(config(root, frames_per_shard=3), tmp_path / "out", RunOptions(workers=2), on_plan=lambda n: events.append(("plan", n)),
            on_progress=lambda n, converted: events.append((n, converted)))
    assert events[0] == ("plan", 6) and events[1:] == [(1, True)] * 6  # frame by frame from the pool workers
    (tmp_path / "out" / "shard-00001.mcap").unlink()
    events.clear()
    convert(config(root, frames_per_shard=3), tmp_path / "out", RunOptions(workers=1),
            on_progress=lambda n, converted: events.append((n, converted)))
    assert events == [(3, False)] + [(1, True)] * 3


def test_decode_threads_share_the_cores_between_side_by_side_workers(monkeypatch):
    from rangekit.convert import decode_threads

    monkeypatch.setattr("os.cpu_count", lambda: 8)
    assert decode_threads(RunOptions(workers=1), tasks=10) == 8
    assert decode_threads(RunOptions(workers=2), tasks=10) == 4
    assert decode_threads(RunOptions(workers=8), tasks=10) == 1
    assert decode_threads(RunOptions(workers=8), tasks=2) == 4  # only two processes run: each gets half
    assert decode_threads(RunOptions(workers=3), tasks=10) == 2
    assert decode_threads(RunOptions(workers=4, engine="ray"), tasks=10) == 1


def test_waymo_shards_do_not_depend_on_workers_or_decoding_threads(tmp_path, waymo_dir, monkeypatch):
    from test_waymo_records import read_payloads, replace_range_image, write_tfrecord, _with_bad_label

    monkeypatch.setattr("os.cpu_count", lambda: 2)  # 1 worker decodes on 2 threads, 2 workers on 1 each
    inputs = []
    for name in "ab":
        inputs.append(str(tmp_path / f"{name}.tfrecord"))
        shutil.copyfile(waymo_dir / "segment.tfrecord", inputs[-1])
    payloads = read_payloads(waymo_dir / "segment.tfrecord")  # and a record with two problems, skipped alike
    damaged = _with_bad_label(replace_range_image(payloads[0], b"bad", laser=1, ri_field=2))
    inputs.append(str(tmp_path / "c.tfrecord"))
    write_tfrecord(inputs[-1], [damaged, payloads[1]])
    folders = []
    for workers in (1, 2):
        folders.append(tmp_path / f"out{workers}")
        convert(ConvertConfig("waymo", inputs, width="native", frames_per_shard=2, skip_bad=True), folders[-1],
                RunOptions(workers=workers))
    files = sorted(p.name for p in folders[0].glob("shard-*.mcap"))
    assert len(files) == 3
    skipped = Manifest.load(folders[0]).skipped
    assert len(skipped) == 1 and "malformed laser label" in skipped[0].reason
    for name in [*files, "manifest.json"]:
        assert (folders[0] / name).read_bytes() == (folders[1] / name).read_bytes(), name
