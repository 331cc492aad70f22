"""Training and evaluation of the RCD-RPN on a shard folder (what ``examples/train_rcd.py`` runs).

:func:`train` reads frames through :class:`rangekit.shards.ShardDataset` and
a torch ``DataLoader`` (worker processes, flips and shifts from
:class:`rangekit.augment.AugmentPolicy`, a new draw every epoch), optimises
:func:`rangekit.torch.losses.rpn_losses` with Adam and writes checkpoints.
:func:`evaluate` runs the model on every frame of a folder, decodes its
outputs with :func:`rangekit.decode.detect` and scores the boxes with
:mod:`rangekit.metrics` (KITTI or Waymo, by the shards' dataset). Everything is seeded: the same
shards and config give the same weights on the same machine.
"""
from __future__ import annotations

import io
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..atomic import write_atomic
from ..augment import AugmentPolicy
from ..decode import detect, is_full_sweep
from ..errors import ConfigError, InputError
from ..metrics import kitti_detection, waymo_detection
from ..metrics.predictions import WAYMO_TYPES
from ..shards import ShardDataset, collate
from ..targets import BOX_CLASS, BOX_DIFFICULTY, BOXES, MASK, RANGE_IMAGE
from .batch import INPUT_FEATURES, geometry, to_device
from .losses import rpn_losses
from .rpn import RCDRPN, RPNConfig, decode_box

LOSS_NAMES = ("total", "class", "top", "left", "box")


@dataclass(frozen=True)
class TrainConfig:
    """How to train; the defaults are the memorisation run on the two fixture frames (docs/model.md)."""

    epochs: int = 600
    batch_size: int = 1
    """Frames per step. One: twice the steps of two for the same CPU time, which memorisation needs more than
    smoother gradients (fixtures' front 90 degrees, 150 epochs: Car BEV AP 0.114 against 0.064 with two)."""
    learning_rate: float = 5e-3
    workers: int = 1
    threads: int = 2
    """torch CPU threads. Two: the memorisation run on 2 cores took 563 s against about 710 s with one (idle
    machine, same hour). The weights depend on the thread count (summation order), not on anything else."""
    seed: int = 0
    augment: bool = True
    device: str = "cpu"
    checkpoint_every: int = 0
    """Write ``checkpoint-EEEE.pt`` every this many epochs (0: only ``last.pt``)."""
    widths: tuple[int, ...] = (16, 24, 32, 48, 64, 64, 64)
    """Channels per encoder level, each at half the columns of the one above. Seven levels reach 1/64 of the
    columns, so a pixel sees a whole near car (60+ columns at 512 per 90 degrees) and can place its centre;
    five (1/16) left the centres of the fixture frames' cars 0.3-1 m off after 150 epochs."""
    rcd_channels: int = 8
    score_weight: float = 10.0
    """Weight of the three focal losses against the box loss (:func:`rangekit.torch.losses.rpn_losses`)."""


@dataclass(frozen=True)
class DetectConfig:
    """Options of :func:`rangekit.decode.detect` used by :func:`evaluate`."""

    method: str = "group"
    score_threshold: float = 0.3
    same_threshold: float = 0.5
    min_pixels: int = 10
    """Groups of fewer pixels give no box: stray pixels of a car split off its body otherwise score as high as
    the body and rank as false positives (memorisation run: Car BEV AP 0.88 against 0.42 with 1)."""
    merge_iou: float | None = 0.1
    """Groups of one class whose boxes overlap by this BEV IoU are one object. Every pixel regresses the whole
    box, so the fragments that unsure same-object scores split an object into still predict overlapping boxes,
    but a fragment's box is rougher than the object's and often overlaps the others by less than 0.5; each
    unmerged fragment is a false positive (memorisation run: BEV AP 0.967 against 0.792 with 0.5, the
    pedestrian 1.0 against 0.5)."""


class _EpochFrames(torch.utils.data.Dataset):
    """Items keyed (epoch, frame): each worker sets the epoch itself, so persistent workers draw anew."""

    def __init__(self, dataset: ShardDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> dict[str, Any]:
        epoch, index = key
        self.dataset.set_epoch(epoch)
        return self.dataset[index]


def _batches(frames: int, epochs: int, batch_size: int, seed: int) -> list[list[tuple[int, int]]]:
    """Per epoch a seeded permutation of the frames, cut into batches (the last one may be short)."""
    out = []
    for epoch in range(epochs):
        order = np.random.default_rng([seed, epoch]).permutation(frames)
        out += [[(epoch, int(i)) for i in order[k:k + batch_size]] for k in range(0, frames, batch_size)]
    return out


def num_classes(dataset: ShardDataset) -> int:
    """Training classes of a shard folder: the largest id of its class map."""
    return max(int(i) for i in dataset.manifest.class_map["ids"].values())


def build_model(dataset: ShardDataset, config: TrainConfig) -> RCDRPN:
    """An untrained RCD-RPN for the frames of ``dataset`` (geometry from its first frame), seeded."""
    resolution, wraps = geometry(dataset[0])
    torch.manual_seed(config.seed)
    return RCDRPN(RPNConfig(len(INPUT_FEATURES), num_classes(dataset), resolution.horizontal, resolution.vertical,
                            wraps, rcd_channels=config.rcd_channels, widths=tuple(config.widths)))


def check_device(device: str) -> None:
    """A :class:`ConfigError` unless torch can run on ``device`` (``cpu``, ``cuda``, ``cuda:N``)."""
    if device == "cpu":
        return
    if not device.startswith("cuda"):
        raise ConfigError(f"--device must be cpu or cuda, got {device!r}")
    if not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: this torch has no CUDA device (torch.cuda.is_available() is False); use --device cpu")


def check_geometry(model: RCDRPN, dataset: ShardDataset) -> None:
    """A :class:`ConfigError` when ``dataset``'s frames are not the geometry or classes the model was built for.

    The RCD blocks turn angles into pixels with the training images'
    resolution and wrap columns only on a full sweep, so a model trained on
    crops gives wrong receptive fields on full sweeps (and the other way).
    """
    resolution, wraps = geometry(dataset[0])
    config = model.config
    problems = []
    if wraps != config.wrap_columns:
        problems.append(f"{'full 360 degree sweeps' if wraps else 'crops'} but the model was trained on "
                        f"{'full sweeps' if config.wrap_columns else 'crops'}")
    if not math.isclose(resolution.horizontal, config.horizontal_resolution, rel_tol=1e-6):
        problems.append(f"{resolution.horizontal:.6g} rad per column, the model {config.horizontal_resolution:.6g}")
    if not math.isclose(resolution.vertical, config.vertical_resolution, rel_tol=0.05):
        problems.append(f"{resolution.vertical:.6g} rad per row, the model {config.vertical_resolution:.6g}")
    if num_classes(dataset) != config.num_classes:
        problems.append(f"{num_classes(dataset)} training classes, the model {config.num_classes}")
    if problems:
        raise ConfigError(f"{dataset.root}: the frames do not fit the model: " + "; ".join(problems))


def train(dataset: ShardDataset, config: TrainConfig, out: Path | None = None,
          log: Callable[[str], None] = print) -> tuple[RCDRPN, list[dict[str, float]]]:
    """Train a new RCD-RPN on ``dataset``; returns it and the per-step losses. Checkpoints go to ``out``."""
    check_device(config.device)
    torch.set_num_threads(config.threads)
    model = build_model(dataset, config).to(config.device)
    policy = [AugmentPolicy(flip_probability=0.5, max_shift=None, seed=config.seed)] if config.augment else None
    frames = ShardDataset(dataset.root, augment=policy, seed=dataset.seed)  # the caller's dataset stays as it is
    loader = torch.utils.data.DataLoader(
        _EpochFrames(frames), batch_sampler=_batches(len(dataset), config.epochs, config.batch_size, config.seed),
        num_workers=config.workers, collate_fn=collate, persistent_workers=config.workers > 0)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    steps_per_epoch = -(-len(dataset) // config.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, config.learning_rate, total_steps=config.epochs * steps_per_epoch,
                                                   pct_start=0.1)
    history: list[dict[str, float]] = []
    start = time.perf_counter()
    model.train()
    for step, items in enumerate(loader):
        batch = to_device(items, config.device)
        losses = rpn_losses(model(batch["features"], batch["range"]), batch, score_weight=config.score_weight)
        optimiser.zero_grad(set_to_none=True)
        losses["total"].backward()
        optimiser.step()
        schedule.step()
        epoch = step // steps_per_epoch
        history.append({"step": step, "epoch": epoch, **{k: float(losses[k].detach()) for k in LOSS_NAMES}})
        last_of_epoch = (step + 1) % steps_per_epoch == 0
        if last_of_epoch and (epoch % 10 == 0 or epoch == config.epochs - 1):
            log(f"epoch {epoch}: loss {history[-1]['total']:.4f} ({time.perf_counter() - start:.0f} s)")
        if out is not None and last_of_epoch and config.checkpoint_every and (epoch + 1) % config.checkpoint_every == 0:
            save_checkpoint(out / f"checkpoint-{epoch + 1:04d}.pt", model, optimiser, epoch + 1, config)
    if out is not None:
        save_checkpoint(out / "last.pt", model, optimiser, config.epochs, config)
    return model, history


def save_checkpoint(path: Path, model: RCDRPN, optimiser: torch.optim.Optimizer, epochs: int, config: TrainConfig) -> None:
    """Write a checkpoint atomically (a killed run leaves the previous one whole)."""
    state = {"model_config": model.config.to_dict(), "train_config": asdict(config), "epochs": epochs,
             "model": model.state_dict(), "optimiser": optimiser.state_dict()}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_atomic(path, buffer.getvalue(), make_parents=True)


def load_model(path: str | Path, device: str = "cpu") -> RCDRPN:
    """An RCD-RPN from a checkpoint written by :func:`train`; an :class:`InputError` naming the file if it is
    none, or if its weights do not fit this version's network (a checkpoint of an older rangekit)."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise InputError("no such checkpoint", path) from None
    except Exception as error:  # torch raises pickle, zip and runtime errors alike on a damaged file
        raise InputError(f"not a readable torch checkpoint ({type(error).__name__}: {_one_line(error, 200)})", path) from None
    if not isinstance(state, dict) or not {"model_config", "model"} <= state.keys():
        raise InputError("not a checkpoint of rangekit.torch.train (no model_config and model)", path)
    try:
        model = RCDRPN(RPNConfig.from_dict(state["model_config"]))
    except (TypeError, ValueError) as error:
        raise InputError(f"its model_config does not describe this version's RCD-RPN ({error})", path) from None
    misfit = "its weights do not fit this version's RCD-RPN (a checkpoint of another rangekit?)"
    try:
        result = model.load_state_dict(state["model"], strict=False)
    except RuntimeError as error:  # a weight of another shape
        raise InputError(f"{misfit}: {_one_line(error, 300)}", path) from None
    if result.missing_keys or result.unexpected_keys:
        raise InputError(f"{misfit}: missing {result.missing_keys[:3]}, unexpected {result.unexpected_keys[:3]}", path)
    return model.to(device)


def _one_line(error: Exception, limit: int) -> str:
    """The first ``limit`` characters of an error's text on one line (torch's messages span many)."""
    return " ".join(str(error).split())[:limit]


@torch.no_grad()
def predict(model: RCDRPN, item: dict[str, Any], device: str = "cpu") -> dict[str, np.ndarray]:
    """``rangekit.decode`` outputs (probabilities and ``box_relative``) of one shard item."""
    model.eval()
    batch = to_device(collate([item]), device)
    raw = model(batch["features"], batch["range"])
    return {
        "class_scores": torch.sigmoid(raw["class_logits"])[0].cpu().numpy(),
        "top_same": torch.sigmoid(raw["top_logits"])[0].cpu().numpy(),
        "left_same": torch.sigmoid(raw["left_logits"])[0].cpu().numpy(),
        "box_relative": decode_box(raw["box"])[0].cpu().numpy(),
    }


def evaluate(model: RCDRPN, dataset: ShardDataset, device: str = "cpu", options: DetectConfig = DetectConfig()) -> dict[str, Any]:
    """Decode every frame of ``dataset`` with the model and score the boxes (:func:`score_outputs`)."""
    check_geometry(model, dataset)
    return score_outputs(dataset, lambda item: predict(model, item, device), options)


def score_outputs(dataset: ShardDataset, outputs_of: Callable[[dict[str, Any]], dict[str, np.ndarray]],
                  options: DetectConfig = DetectConfig()) -> dict[str, Any]:
    """Score the boxes :func:`rangekit.decode.detect` finds in ``outputs_of(item)`` against each frame's ground truth.

    KITTI (and any non-Waymo) shards: ``bev_ap`` is the moderate BEV AP at 40
    recall points read off the true precision-recall curve
    (``kitti_detection(..., recall_sampling="curve")``), the
    mean over the classes present (with at least one easy or moderate box),
    ``per_class`` each; ``devkit_bev_ap`` / ``devkit_per_class`` are
    :func:`rangekit.metrics.kitti_detection`'s figures with the stored
    difficulty. Waymo shards: :func:`rangekit.metrics.waymo_detection`;
    ``bev_ap`` is then the official 3D AP at LEVEL_2, the mean over the types
    present (``metric`` says which).
    """
    names = _class_names(dataset.manifest.class_map)
    pred_box, pred_class, pred_score, pred_frame, gt_box, gt_class, gt_frame, gt_difficulty = ([] for _ in range(8))
    for index in range(len(dataset)):
        item = dataset[index]
        found = detect(outputs_of(item), item[RANGE_IMAGE], item[MASK], full_sweep=is_full_sweep(item["meta"]),
                       **asdict(options))
        pred_box.append(found["boxes"].astype(np.float64).reshape(-1, 7))
        pred_class.append(found["classes"].astype(np.int64))
        pred_score.append(found["scores"].astype(np.float64))
        pred_frame.append(np.full(len(found["scores"]), index, np.int64))
        gt_box.append(np.asarray(item[BOXES], np.float64).reshape(-1, 7))
        gt_class.append(np.asarray(item[BOX_CLASS], np.int64))
        gt_difficulty.append(np.asarray(item[BOX_DIFFICULTY], np.int64))
        gt_frame.append(np.full(len(item[BOX_CLASS]), index, np.int64))
    flat = [np.concatenate(part) for part in (pred_box, pred_class, pred_score, pred_frame, gt_box, gt_class, gt_frame,
                                              gt_difficulty)]
    if dataset.manifest.source.get("dataset") == "waymo":
        return _waymo_summary(names, *flat)
    return _kitti_summary(names, *flat)


def _kitti_summary(names, pred_box, pred_class, pred_score, pred_frame, gt_box, gt_class, gt_frame, gt_difficulty) -> dict:
    def named(ids: np.ndarray) -> np.ndarray:
        return np.array([names.get(int(i), "Ignored") for i in ids], dtype=object).astype(str)

    arrays = (pred_box, named(pred_class), pred_score, pred_frame, gt_box, named(gt_class), gt_frame)
    curve = kitti_detection(*arrays, gt_difficulty=gt_difficulty, recall_sampling="curve")
    table = kitti_detection(*arrays, gt_difficulty=gt_difficulty)
    present = [name for ident, name in sorted(names.items())
               if np.any((gt_class == ident) & (gt_difficulty >= 0) & (gt_difficulty <= 1))]
    per_class = {name: curve[f"{name}/bev/moderate/R40"] for name in present}
    devkit = {name: table[f"{name}/bev/moderate/R40"] for name in present}
    return {"bev_ap": float(np.mean(list(per_class.values()))) if per_class else 0.0, "per_class": per_class,
            "metric": "rangekit.metrics.kitti_detection Car|Pedestrian|Cyclist/bev/moderate/R40, recall_sampling='curve'",
            "devkit_bev_ap": float(np.mean(list(devkit.values()))) if devkit else 0.0, "devkit_per_class": devkit,
            "devkit_metric": "rangekit.metrics.kitti_detection Car|Pedestrian|Cyclist/bev/moderate/R40"}


def _waymo_summary(names, pred_box, pred_class, pred_score, pred_frame, gt_box, gt_class, gt_frame, gt_difficulty) -> dict:
    def typed(ids: np.ndarray) -> np.ndarray:
        return np.array([WAYMO_TYPES.get(names.get(int(i), ""), 0) for i in ids], dtype=np.int64)

    table = waymo_detection(pred_box, typed(pred_class), pred_score, pred_frame, gt_box, typed(gt_class), gt_frame,
                            gt_difficulty)
    present = [name for ident, name in sorted(names.items()) if name in WAYMO_TYPES and np.any(gt_class == ident)]
    per_class = {name: table[f"OBJECT_TYPE_TYPE_{name.upper()}_LEVEL_2"]["AP"] for name in present}
    return {"bev_ap": float(np.mean(list(per_class.values()))) if per_class else 0.0, "per_class": per_class,
            "metric": "Waymo 3D AP LEVEL_2 (rangekit.metrics.waymo_detection)"}


def _class_names(class_map: dict) -> dict[int, str]:
    """Training id -> the first class name (sorted) that maps to it."""
    names: dict[int, str] = {}
    for name, ident in sorted(class_map["ids"].items()):
        if int(ident) >= 1:
            names.setdefault(int(ident), name)
    return names
