"""Metrics of a shard folder against a predictions folder (one .npz per frame)."""
from __future__ import annotations

import numpy as np
import pytest
from test_shards import make_folder

from rangekit.errors import InputError
from rangekit.metrics.predictions import evaluate_shards
from rangekit.sample import Sample

WAYMO_MAP = {"ids": {"Vehicle": 1, "Pedestrian": 2, "Cyclist": 3, "Sign": 4, "Unknown": -1}, "unknown": None}
KITTI_MAP = {"ids": {"Car": 1, "Pedestrian": 2, "Cyclist": 3, "Van": -1, "Truck": -1}, "unknown": None}


def _sample(k: int, dataset: str, boxes: np.ndarray, classes, difficulty, class_map) -> Sample:
    tensors = {"value": np.zeros((2, 3), np.float32), "boxes": boxes.astype(np.float32),
               "box_class": np.asarray(classes, np.int8), "box_difficulty": np.asarray(difficulty, np.int8)}
    return Sample(tensors, {"frame_id": f"{k:06d}", "dataset": dataset, "class_map": class_map})


def _grid(n: int, size=(4.0, 1.8, 1.5)) -> np.ndarray:
    i = np.arange(n)
    return np.column_stack([5 + 10.0 * (i % 10), -40 + 10.0 * (i // 10), np.zeros(n), np.tile(size, (n, 1)), np.zeros(n)])


def _write_predictions(folder, frames: dict[str, tuple]) -> None:
    folder.mkdir()
    for frame_id, (boxes, scores, classes) in frames.items():
        np.savez(folder / f"{frame_id}.npz", boxes=boxes, scores=scores, classes=np.asarray(classes, np.int64))


def test_waymo_shards_map_training_ids_to_waymo_types(tmp_path):
    # Training ids: Vehicle 1, Pedestrian 2, Cyclist 3, Sign 4; Waymo types: sign 3, cyclist 4.
    boxes = _grid(2, (1.8, 0.7, 1.7))
    samples = [_sample(0, "waymo", boxes, [3, 1], [1, 2], WAYMO_MAP), _sample(1, "waymo", boxes[:0], [], [], WAYMO_MAP)]
    make_folder(tmp_path / "shards", samples)
    _write_predictions(tmp_path / "pred", {"000000": (boxes[:1], np.array([0.9]), [3]), "000001": (np.zeros((0, 7)), [], [])})
    result = evaluate_shards(tmp_path / "shards", tmp_path / "pred")
    assert result["OBJECT_TYPE_TYPE_CYCLIST_LEVEL_1"]["AP"] == pytest.approx(1.0, abs=1e-6)
    assert result["OBJECT_TYPE_TYPE_SIGN_LEVEL_2"]["AP"] == 0.0
    assert result["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2"]["AP"] == 0.0  # its box was not predicted (and LEVEL_2)


def _kitti_folder(tmp_path, with_ignored: bool):
    boxes = _grid(81)
    classes = [1] * 80 + [-1]
    difficulty = [0] * 80 + [-1]
    samples = [_sample(0, "kitti", boxes[:40], classes[:40], difficulty[:40], KITTI_MAP),
               _sample(1, "kitti", boxes[40:], classes[40:], difficulty[40:], KITTI_MAP)]
    make_folder(tmp_path / "shards", samples)
    scores = np.linspace(0.9, 0.5, 81)
    scores[-1] = 0.95
    last = 41 if with_ignored else 40
    _write_predictions(tmp_path / "pred", {"000000": (boxes[:40], scores[:40], [1] * 40),
                                           "000001": (boxes[40:40 + last], scores[40:40 + last], [1] * last)})
    return tmp_path / "shards", tmp_path / "pred"


def test_kitti_shards(tmp_path):
    shards, pred = _kitti_folder(tmp_path, with_ignored=False)
    result = evaluate_shards(shards, pred)
    assert result["Car/bev/easy/R40"] == pytest.approx(1.0)  # 80 boxes found in two frames: 41 recall points
    assert result["Car/3d/hard/R11"] == pytest.approx(1.0)


def test_kitti_shards_count_a_detection_on_an_ignored_class_as_false_positive(tmp_path):
    shards, pred = _kitti_folder(tmp_path, with_ignored=True)
    assert evaluate_shards(shards, pred)["Car/bev/moderate/R40"] == pytest.approx(80 / 81)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda d: (d / "000001.npz").unlink(), "missing predictions file"),
        (lambda d: np.savez(d / "000009.npz", boxes=np.zeros((0, 7)), scores=[], classes=[]), "name no frame"),
        (lambda d: np.savez(d / "000001.npz", boxes=np.zeros((2, 6)), scores=[1, 2], classes=[1, 1]), r"boxes must be \(K, 7\)"),
        (lambda d: np.savez(d / "000001.npz", boxes=np.zeros((1, 7)), scores=[1.0]), "missing array"),
        (lambda d: (d / "000001.npz").write_bytes(b"not a zip"), "not a readable .npz"),
        (lambda d: np.savez(d / "000001.npz", boxes=np.ones((1, 7)), scores=[0.5], classes=[7]), r"class ids \[7\]"),
        (lambda d: np.savez(d / "000001.npz", boxes=np.ones((1, 7)), scores=[np.nan], classes=[1]), "non-finite"),
    ],
)
def test_bad_prediction_files_name_file_and_frame(tmp_path, damage, message):
    shards, pred = _kitti_folder(tmp_path, with_ignored=False)
    damage(pred)
    with pytest.raises(InputError, match=message) as info:
        evaluate_shards(shards, pred)
    assert str(pred) in str(info.value)


FIXTURE_SPLIT = __import__("pathlib").Path(__file__).resolve().parents[1] / "fixtures" / "kitti" / "training"


def _results_from_labels(folder, scored: bool = True) -> None:
    """The fixture's own labels as devkit result rows (every object detected), scores falling row by row."""
    folder.mkdir()
    row = 0
    for frame_id in ("000000", "000001"):
        lines = []
        for line in (FIXTURE_SPLIT / "label_2" / f"{frame_id}.txt").read_text().splitlines():
            if line.split()[0] == "DontCare":
                continue
            lines.append(f"{line} {1 - 0.01 * row:.2f}" if scored else line)
            row += 1
        (folder / f"{frame_id}.txt").write_text("\n".join(lines) + "\n")


def test_devkit_files_perfect_detections_of_the_fixture(tmp_path):
    from rangekit.metrics import kitti_detection
    from rangekit.metrics.kitti_labels import kitti_ground_truth, kitti_results

    _results_from_labels(tmp_path / "results")
    frames = ["000000", "000001"]
    result = kitti_detection(**kitti_results(tmp_path / "results", FIXTURE_SPLIT, frames), **kitti_ground_truth(FIXTURE_SPLIT, frames))
    # By hand from the two label files: 16 cars are valid at moderate (occlusion <= 1, truncation <= 0.3,
    # height > 25 px); the others are ignored, and so are the detections under 25 px. 16 TPs, no FP:
    # 16 thresholds with precision 1, so R40 = 15 / 40 and R11 = 4 / 11 (points 0, 4, 8, 12).
    for metric in ("bev", "3d", "image"):
        assert result[f"Car/{metric}/moderate/R40"] == pytest.approx(15 / 40)
        assert result[f"Car/{metric}/moderate/R11"] == pytest.approx(4 / 11)


def test_devkit_result_rows_need_a_score(tmp_path):
    from rangekit.metrics.kitti_labels import kitti_results

    _results_from_labels(tmp_path / "results", scored=False)
    with pytest.raises(InputError, match="without a score") as info:
        kitti_results(tmp_path / "results", FIXTURE_SPLIT, ["000000", "000001"])
    assert "000000.txt" in str(info.value)
