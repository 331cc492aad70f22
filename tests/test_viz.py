"""The viewer's .rrd recordings, read back with Rerun's own loader (rerun.chunk.RrdReader).

Counts and values are checked against the input frame (its .bin file, its
label_2 rows) and the Sample it became, not against what the logging code
reports.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from rangekit.cli.main import app
from rangekit.conventions import CHANNEL_INDEX
from rangekit.io.kitti import KittiDataset
from rangekit.rcd import horizontal_resolution, vertical_resolution
from rangekit.sensor import LaserIntrinsics
from rangekit.viz import RcdOverlay, ViewOptions, open_view, save_recording

FIXTURE_KITTI = Path(__file__).resolve().parents[1] / "fixtures" / "kitti"
FIXTURE_INTRINSICS = FIXTURE_KITTI / "intrinsics_true.json"


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """Entity path -> component column -> the logged value (first row), from the recording store."""
    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        columns = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if ":" in name and not name.startswith("rerun."):
                columns[name] = batch.column(name)[0].as_py()
    return out


def read_views(path: Path) -> list[tuple[str, str]]:
    """(view kind, space origin) of every view of the recording's blueprint."""
    reader = RrdReader(path)
    views = []
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            if "ViewBlueprint:class_identifier" in batch.schema.names:
                kind = batch.column("ViewBlueprint:class_identifier")[0].as_py()[0]
                origin = batch.column("ViewBlueprint:space_origin")[0].as_py()[0]
                views.append((kind, origin))
    return views


def image_of(columns: dict[str, list], archetype: str) -> np.ndarray:
    fmt = columns[f"{archetype}:format"][0]
    dtype = {34: np.float32, 8: np.uint16, 6: np.uint8}[fmt["channel_datatype"]]  # rerun.ChannelDatatype codes
    buffer = bytes(columns[f"{archetype}:buffer"][0])
    return np.frombuffer(buffer, dtype=dtype).reshape(fmt["height"], fmt["width"])


def label_rows(label_file: Path) -> list[list[str]]:
    """The non-DontCare objects of a KITTI label_2 file, read as plain text."""
    rows = [line.split() for line in label_file.read_text().splitlines() if line.strip()]
    return [r for r in rows if r[0] != "DontCare"]


EXPECTED_ENTITIES = {
    "/world/points",
    "/world/boxes",
    "/world/boxes/heading",
    "/range/range",
    "/range/intensity",
    "/range/mask",
    "/range/rcd/taps",
    "/range/rcd/centres",
    "/world/rcd",
    "/labels/class",
    "/labels/instance",
    "/estimator/points",
    "/estimator/inclination",
    "/estimator/residual_rms",
    "/range/residual",
}


def check_kitti_recording(rrd: Path, split: Path, index: int, overlay_pixels: int) -> None:
    """Compare a recording of raw KITTI frame ``index`` with its files."""
    frame_id = sorted(p.stem for p in (split / "velodyne").glob("*.bin"))[index]
    raw = np.fromfile(split / "velodyne" / f"{frame_id}.bin", dtype="<f4").reshape(-1, 4)
    objects = label_rows(split / "label_2" / f"{frame_id}.txt")
    data = read_rrd(rrd)
    assert EXPECTED_ENTITIES <= set(data), EXPECTED_ENTITIES - set(data)

    positions = np.array(data["/world/points"]["Points3D:positions"], dtype=np.float32)
    assert positions.shape == (len(raw), 3)
    np.testing.assert_array_equal(positions, raw[:, :3])

    boxes = data["/world/boxes"]
    assert len(boxes["Boxes3D:centers"]) == len(objects)
    assert boxes["Boxes3D:labels"] == [r[0] for r in objects]
    # KITTI dimensions are h, w, l (fields 8-10); half sizes are l/2, w/2, h/2.
    hwl = np.array([[float(v) for v in r[8:11]] for r in objects])
    np.testing.assert_allclose(np.array(boxes["Boxes3D:half_sizes"]), hwl[:, [2, 1, 0]] / 2, rtol=1e-6)
    quats = np.array(boxes["Boxes3D:quaternions"])
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(quats[:, :2], 0.0, atol=1e-7)  # yaw only
    # KITTI's rotation_y (field 15) is the yaw about the camera's downward y axis, measured from
    # the camera's x (the velodyne's -y): heading = -rotation_y - pi/2 up to the calibration's small tilt.
    yaw = 2 * np.arctan2(quats[:, 2], quats[:, 3])
    expected = -np.array([float(r[14]) for r in objects]) - np.pi / 2
    assert np.all(np.abs(np.angle(np.exp(1j * (yaw - expected)))) < 0.03)
    assert len(data["/world/boxes/heading"]["Arrows3D:vectors"]) == len(objects)

    rng = image_of(data["/range/range"], "DepthImage")
    mask = image_of(data["/range/mask"], "SegmentationImage").astype(bool)
    assert rng.shape == mask.shape
    assert np.all(rng[mask] > 0) and np.all(rng[~mask] == 0)
    # Every pixel's range is the norm of one of the frame's points (the closest in that pixel).
    norms = np.sort(np.linalg.norm(raw[:, :3].astype(np.float64), axis=1))
    at = np.clip(np.searchsorted(norms, rng[mask]), 1, len(norms) - 1)
    nearest = np.minimum(np.abs(norms[at] - rng[mask]), np.abs(norms[at - 1] - rng[mask]))
    assert np.all(nearest <= 1e-6 * rng[mask])
    assert mask.sum() <= len(raw)

    # Estimator: one inclination per row of the image, every point coloured.
    assert data["/estimator/inclination"]["BarChart:values"][0]["shape"] == [rng.shape[0]]
    assert len(data["/estimator/points"]["Points3D:positions"]) == len(raw)

    taps = np.array(data["/range/rcd/taps"]["Points2D:positions"])
    centres = np.array(data["/range/rcd/centres"]["Points2D:positions"])
    assert len(centres) == overlay_pixels and taps.shape == (64 * overlay_pixels, 2)
    for k, (u, v) in enumerate(centres):
        grid = taps[64 * k : 64 * (k + 1)]
        np.testing.assert_allclose(grid.mean(axis=0), [u, v], atol=1e-3)
        r = float(rng[int(v), int(u)])
        width = grid[:, 0].max() - grid[:, 0].min()
        # 8 taps span 7 dilations; one dilation is arctan(1 m / r) over 2 pi / W radians per column.
        assert width == pytest.approx(7 * math.atan(1.0 / r) / (2 * math.pi / rng.shape[1]), rel=1e-4)

    # The same grids in 3D: vertically neighbouring taps (same column) are a chord of sigma apart
    # on the sphere of the centre's range, i.e. about lambda = 1 m at any range.
    patches = np.array(data["/world/rcd"]["Points3D:positions"]).reshape(overlay_pixels, 64, 3)
    for k, (u, v) in enumerate(centres):
        r = float(rng[int(v), int(u)])
        chord = np.linalg.norm(patches[k, 8] - patches[k, 0])
        assert chord == pytest.approx(2 * r * math.sin(math.atan(1.0 / r) / 2), rel=1e-4)

    # Class names colour the class image and the boxes only; masks say empty / return.
    def context_labels(entity):
        (context,) = data[entity]["AnnotationContext:context"]
        return [c["class_description"]["info"]["label"] for c in context]

    assert "Car" in context_labels("/labels/class") and "Car" in context_labels("/world/boxes")
    assert context_labels("/range/mask") == ["empty", "return"]
    assert "/" not in data or "AnnotationContext:context" not in data["/"]

    views = read_views(rrd)
    assert ("3D", "world") in views
    assert ("2D", "range") in views
    assert ("2D", "labels/class") in views


def test_rrd_of_shipped_fixture_frame(tmp_path):
    rrd = tmp_path / "frame.rrd"
    content = open_view(FIXTURE_KITTI, 0, ViewOptions(intrinsics=FIXTURE_INTRINSICS))
    save_recording(content, rrd, RcdOverlay())
    assert not (tmp_path / "frame.rrd.partial").exists()
    check_kitti_recording(rrd, FIXTURE_KITTI / "training", 0, overlay_pixels=5)
    # RCD vertical spacing comes from the true intrinsics' mean beam spacing.
    data = read_rrd(rrd)
    taps = np.array(data["/range/rcd/taps"]["Points2D:positions"])[:64]
    true = LaserIntrinsics.from_json(FIXTURE_INTRINSICS)
    rng = image_of(data["/range/range"], "DepthImage")
    u, v = np.array(data["/range/rcd/centres"]["Points2D:positions"])[0]
    sigma = math.atan(1.0 / float(rng[int(v), int(u)]))
    assert taps[8, 1] - taps[0, 1] == pytest.approx(sigma / vertical_resolution(true.inclination), rel=1e-5)
    assert taps[1, 0] - taps[0, 0] == pytest.approx(sigma / horizontal_resolution(rng.shape[1]), rel=1e-5)
    bars = data["/estimator/inclination"]["BarChart:values"][0]["buffer"]
    np.testing.assert_allclose(bars, np.degrees(true.inclination), rtol=1e-12)


def test_view_cli_saves_real_kitti_frame(kitti_root, tmp_path):
    rrd = tmp_path / "real.rrd"
    result = CliRunner().invoke(
        app, ["view", "frame", str(kitti_root), "--index", "1", "--save", str(rrd), "--rcd-pixels", "", "--targets"]
    )
    assert result.exit_code == 0, result.output
    data = read_rrd(rrd)
    raw = np.fromfile(kitti_root / "training" / "velodyne" / "000001.bin", dtype="<f4").reshape(-1, 4)
    assert len(data["/world/points"]["Points3D:positions"]) == len(raw)
    assert len(data["/world/boxes"]["Boxes3D:centers"]) == len(label_rows(kitti_root / "training" / "label_2" / "000001.txt"))
    assert not any(p.startswith("/range/rcd") for p in data)  # '' draws no RCD field
    # --targets: the per-pixel box target, one image per box field, non-zero only on box pixels.
    cls = image_of(data["/labels/class"], "SegmentationImage")
    length = image_of(data["/targets/box/length"], "Image")
    assert (cls > 0).any()
    assert np.all(length[cls == 0] == 0) and np.all(length[(cls > 0) & (cls < 255)] > 0)
    # Estimated here, so the Hough accumulator is shown, one marker per laser row, each on a vote peak.
    votes = image_of(data["/estimator/accumulator"], "Image")
    lasers = np.array(data["/estimator/accumulator/lasers"]["Points2D:positions"])
    assert len(lasers) == cls.shape[0]
    at = votes[lasers[:, 1].astype(int), lasers[:, 0].astype(int)]
    assert np.median(at) > np.quantile(votes, 0.99)


def test_rcd_pixels_option_and_bad_pixels(tmp_path):
    runner = CliRunner()
    base = ["view", "frame", str(FIXTURE_KITTI), "--intrinsics", str(FIXTURE_INTRINSICS)]
    ds = KittiDataset(FIXTURE_KITTI)
    content = open_view(FIXTURE_KITTI, 0, ViewOptions(intrinsics=FIXTURE_INTRINSICS))
    rows, cols = np.nonzero(content.mask)
    near, far = np.argmin(content.tensor[0][content.mask]), np.argmax(content.tensor[0][content.mask])
    pixels = f"{rows[near]},{cols[near]};{rows[far]},{cols[far]}"
    rrd = tmp_path / "two.rrd"
    result = runner.invoke(app, [*base, "--save", str(rrd), "--rcd-pixels", pixels, "--rcd-lambda", "2.0"])
    assert result.exit_code == 0, result.output
    data = read_rrd(rrd)
    centres = np.array(data["/range/rcd/centres"]["Points2D:positions"])
    np.testing.assert_allclose(centres, [[cols[near] + 0.5, rows[near] + 0.5], [cols[far] + 0.5, rows[far] + 0.5]])
    taps = np.array(data["/range/rcd/taps"]["Points2D:positions"]).reshape(2, 64, 2)
    spans = taps[:, :, 0].max(axis=1) - taps[:, :, 0].min(axis=1)
    assert spans[0] > spans[1]  # the near pixel samples a wider patch than the far one
    assert len(data["/world/points"]["Points3D:positions"]) == len(ds[0].points)

    empty_r, empty_c = np.argwhere(~content.mask)[0]
    result = runner.invoke(app, [*base, "--save", str(tmp_path / "x.rrd"), "--rcd-pixels", f"{empty_r},{empty_c}"])
    assert result.exit_code == 2
    assert "holds no return" in result.output
    assert not (tmp_path / "x.rrd").exists() and not list(tmp_path.glob("*.partial"))
    result = runner.invoke(app, [*base, "--save", str(tmp_path / "x.rrd"), "--rcd-pixels", "5000,3"])
    assert result.exit_code == 2 and "outside" in result.output


def test_view_of_converted_fixture_shards(tmp_path):
    """The README's path: convert the shipped fixtures, then view a frame of the shards folder."""
    from rangekit.shards import ShardDataset

    shards = tmp_path / "shards"
    result = CliRunner().invoke(
        app, ["convert", "kitti", str(FIXTURE_KITTI), "--out", str(shards), "--intrinsics", str(FIXTURE_INTRINSICS), "--workers", "1"]
    )
    assert result.exit_code == 0, result.output
    rrd = tmp_path / "frame.rrd"
    result = CliRunner().invoke(app, ["view", "frame", str(shards), "--index", "1", "--save", str(rrd)])
    assert result.exit_code == 0, result.output

    data = read_rrd(rrd)
    sample = ShardDataset(shards).sample(1)
    raw = np.fromfile(FIXTURE_KITTI / "training" / "velodyne" / "000001.bin", dtype="<f4").reshape(-1, 4)
    stats = sample.meta["stats"]
    not_stored = sum(stats[k] for k in ("nonfinite", "zero_range", "outside_vertical_fov", "outside_crop", "dropped"))
    positions = np.array(data["/world/points"]["Points3D:positions"], dtype=np.float32)
    assert len(positions) == len(raw) - not_stored
    # Each shown point is one of the scan's points (assembly keeps x, y, z bit-exactly).
    raw_rows = {tuple(p) for p in raw[:, :3]}
    assert all(tuple(p) in raw_rows for p in positions[:: max(1, len(positions) // 2000)])

    objects = label_rows(FIXTURE_KITTI / "training" / "label_2" / "000001.txt")
    trained = {"Car", "Pedestrian", "Cyclist"}  # KITTI default class map; the rest are ignored (-1)
    assert data["/world/boxes"]["Boxes3D:labels"] == [r[0] if r[0] in trained else "ignore" for r in objects]
    rng = image_of(data["/range/range"], "DepthImage")
    mask = sample["mask"].astype(bool)
    np.testing.assert_array_equal(rng[mask], sample["range_image"][CHANNEL_INDEX["range"]][mask])
    assert len(data["/range/rcd/centres"]["Points2D:positions"]) > 0
    assert "/estimator/points" not in data  # shards hold no raw scan to fit


def test_view_of_waymo_segment(waymo_dir, tmp_path):
    rrd = tmp_path / "waymo.rrd"
    result = CliRunner().invoke(app, ["view", "frame", str(waymo_dir / "segment.tfrecord"), "--index", "1", "--save", str(rrd)])
    assert result.exit_code == 0, result.output
    data = read_rrd(rrd)
    reference = np.load(waymo_dir / "reference_points.npz")
    # Every return of every laser, as the official utilities count them.
    expected = sum(len(reference[k]) for k in reference.files if k.startswith("frame1_"))
    assert len(data["/world/points"]["Points3D:positions"]) == expected
    top = len(reference["frame1_laser1_return1"])
    assert int(image_of(data["/range/mask"], "SegmentationImage").sum()) == top
    assert int(image_of(data["/layers/0/mask"], "SegmentationImage").sum()) == len(reference["frame1_laser1_return2"])
    labels = data["/world/boxes"]["Boxes3D:labels"]
    assert len(labels) == len(data["/world/boxes"]["Boxes3D:centers"]) > 0
    assert set(labels) <= {"Vehicle", "Pedestrian", "Sign", "Cyclist", "Unknown"}


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _proxy_contents(port: int, path: Path) -> dict[str, dict[str, list]]:
    """What the gRPC proxy on ``port`` holds, as ``read_rrd`` gives it: the rerun CLI streams it into ``path``
    (it never ends by itself; stopped once the points are in, or after 60 s)."""
    proc = subprocess.Popen(["rerun", f"rerun+http://127.0.0.1:{port}/proxy", "--save", str(path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    got: dict[str, dict[str, list]] = {}
    try:
        deadline = time.monotonic() + 60
        while "/world/points" not in got and time.monotonic() < deadline:
            time.sleep(0.5)
            if path.exists():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # a file still being written has no footer yet
                    try:
                        got = read_rrd(path)
                    except Exception:  # a chunk half written: read again
                        continue
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)
    return got


def test_connect_to_a_running_viewer_and_to_none(tmp_path):
    import rerun as rr

    port = free_port()
    server = rr.RecordingStream("rangekit-test-viewer")  # stands in for `rerun`: a gRPC proxy that buffers what it gets
    server.serve_grpc(grpc_port=port)
    base = ["view", "frame", str(FIXTURE_KITTI), "--intrinsics", str(FIXTURE_INTRINSICS)]
    result = CliRunner().invoke(app, [*base, "--connect", f"127.0.0.1:{port}"])
    assert result.exit_code == 0, result.output
    received = _proxy_contents(port, tmp_path / "received.rrd")
    server.disconnect()
    saved = tmp_path / "saved.rrd"
    assert CliRunner().invoke(app, [*base, "--save", str(saved)]).exit_code == 0
    want = read_rrd(saved)
    assert set(received) == set(want)  # the viewer got every entity that --save writes, and the same points
    assert received["/world/points"]["Points3D:positions"] == want["/world/points"]["Points3D:positions"]

    closed = free_port()
    result = CliRunner().invoke(app, [*base, "--connect", f"127.0.0.1:{closed}"])
    text = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert f"rerun+http://127.0.0.1:{closed}/proxy" in text and "--save FILE.rrd" in text


def test_range_image_without_targets(tmp_path):
    """A bare RangeImage (no Sample) logs its channels and every stored point, main image and layers."""
    from rangekit.assembly import assemble
    from rangekit.viz import content_from_range_image

    frame = KittiDataset(FIXTURE_KITTI)[1]
    image = assemble(frame, LaserIntrinsics.from_json(FIXTURE_INTRINSICS), width=1024, fov="front90")
    rrd = save_recording(content_from_range_image(image, "bare"), tmp_path / "bare.rrd", RcdOverlay(count=3))
    data = read_rrd(rrd)
    assert len(data["/world/points"]["Points3D:positions"]) == image.stats["layer0"] + image.stats["extra_layers"]
    assert image_of(data["/range/range"], "DepthImage").shape == (64, 256)  # a quarter of 1024 columns
    assert "/labels/class" not in data and "/estimator/points" not in data
    # The crop keeps the full sweep's angular resolution: one dilation is arctan(1/r) / (2 pi / 1024).
    taps = np.array(data["/range/rcd/taps"]["Points2D:positions"])[:64]
    u, v = np.array(data["/range/rcd/centres"]["Points2D:positions"])[0]
    r = float(image.range[int(v), int(u)])
    assert taps[1, 0] - taps[0, 0] == pytest.approx(math.atan(1.0 / r) / (2 * math.pi / 1024), rel=1e-5)


def test_view_of_a_bin_file_in_and_out_of_its_kitti_layout(tmp_path):
    scan = FIXTURE_KITTI / "training" / "velodyne" / "000001.bin"
    raw = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
    objects = label_rows(FIXTURE_KITTI / "training" / "label_2" / "000001.txt")
    base = ["view", "frame", "--intrinsics", str(FIXTURE_INTRINSICS), "--rcd-pixels", ""]
    result = CliRunner().invoke(app, [*base, str(scan), "--save", str(tmp_path / "in.rrd")])
    assert result.exit_code == 0, result.output
    data = read_rrd(tmp_path / "in.rrd")
    assert len(data["/world/points"]["Points3D:positions"]) == len(raw)
    assert data["/world/boxes"]["Boxes3D:labels"] == [r[0] for r in objects]  # labels found beside the scan

    alone = tmp_path / "scan.bin"
    alone.write_bytes(scan.read_bytes())
    result = CliRunner().invoke(app, [*base, str(alone), "--save", str(tmp_path / "alone.rrd")])
    assert result.exit_code == 0, result.output
    data = read_rrd(tmp_path / "alone.rrd")
    assert len(data["/world/points"]["Points3D:positions"]) == len(raw)
    assert data["/world/boxes"]["Boxes3D:labels"] == []


def test_same_frame_same_recording_content(tmp_path):
    """Rerun stamps chunk and row ids, so the bytes differ, but every logged value is the same."""
    content = open_view(FIXTURE_KITTI, 1, ViewOptions(intrinsics=FIXTURE_INTRINSICS))
    a = read_rrd(save_recording(content, tmp_path / "a.rrd", RcdOverlay()))
    b = read_rrd(save_recording(open_view(FIXTURE_KITTI, 1, ViewOptions(intrinsics=FIXTURE_INTRINSICS)), tmp_path / "b.rrd", RcdOverlay()))
    for recording in (a, b):
        recording.pop("/__properties", None)  # the recording's start time
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    ids = [store.recording_id for store in RrdReader(tmp_path / "a.rrd").recordings()]
    assert ids == [store.recording_id for store in RrdReader(tmp_path / "b.rrd").recordings()]  # same source, same id
