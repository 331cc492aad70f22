"""Proof that the reference RCD-RPN learns from rangekit shards, and what its RCD block costs on a CPU.

1. Memorisation: the default run of ``examples/train_rcd.py`` (TrainConfig()
   defaults) on the two fixture frames, converted with ``--fov front90`` and
   the true intrinsics; moderate BEV AP (R40) on those same frames, and the
   wall time.
2. Generalisation: train on ``--train-frames`` simulator frames (seeds 10, 11,
   ...), score on ``--heldout-frames`` others (seeds 1000, ...): the trained
   model against the same network untrained (same seed).
3. The RCD block forward + backward on a (2, 8, 64, 512) batch against a 3 x 3
   convolution of the same channels, best of ``--repeat``, in the same run.

Prints figures and ratios; asserts nothing.

    python bench/bench_rcd_train.py [--train-frames 32] [--heldout-frames 8] [--epochs 75] [--skip-memorisation]
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from rangekit.rcd import AngularResolution
from rangekit.shards import ShardDataset
from rangekit.torch import RCDBlock
from rangekit.torch.experiments import synthetic_shards
from rangekit.torch.train import TrainConfig, build_model, evaluate, train
from timing import best_of

REPO = Path(__file__).resolve().parents[1]



def memorisation(scratch: Path) -> dict:
    shards = scratch / "fixtures"
    subprocess.run([sys.executable, "-m", "rangekit.cli.main", "convert", "kitti", str(REPO / "fixtures/kitti"),
                    "--out", str(shards), "--fov", "front90", "--intrinsics", str(REPO / "fixtures/kitti/intrinsics_true.json"),
                    "--workers", "1"], check=True, capture_output=True)
    dataset = ShardDataset(shards)
    start, cpu = time.perf_counter(), time.process_time()
    model, _ = train(dataset, TrainConfig(), log=lambda line: None)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
    return {"bev_ap": evaluate(model, dataset), "train_seconds": seconds, "train_cpu_seconds": cpu_seconds}


def generalisation(scratch: Path, train_frames: int, heldout_frames: int, epochs: int) -> dict:
    training = ShardDataset(synthetic_shards(scratch / "train", range(10, 10 + train_frames)))
    heldout = ShardDataset(synthetic_shards(scratch / "heldout", range(1000, 1000 + heldout_frames)))
    config = replace(TrainConfig(), epochs=epochs)
    untrained = build_model(training, config)
    start = time.perf_counter()
    model, _ = train(training, config, log=lambda line: None)
    seconds = time.perf_counter() - start
    return {"trained": evaluate(model, heldout), "untrained": evaluate(untrained, heldout), "train_seconds": seconds,
            "train_frames": train_frames, "heldout_frames": heldout_frames, "epochs": epochs}


def block_speed(repeat: int) -> dict:
    torch.manual_seed(0)
    batch, channels, height, width = 2, 8, 64, 512
    features = torch.randn(batch, channels, height, width, requires_grad=True)
    range_m = 2.0 + 60.0 * torch.rand(batch, height, width)
    block = RCDBlock(channels, channels, AngularResolution(2 * math.pi / 2048, 0.0073), wrap_columns=False)
    conv = torch.nn.Conv2d(channels, channels, 3, padding=1)

    def rcd_step():
        block(features, range_m).sum().backward()

    def conv_step():
        conv(features).sum().backward()

    rcd_s, conv_s = best_of(repeat, rcd_step), best_of(repeat, conv_step)
    return {"shape": [batch, channels, height, width], "rcd_ms": rcd_s * 1e3, "conv3x3_ms": conv_s * 1e3,
            "ratio": rcd_s / conv_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-frames", type=int, default=32)
    parser.add_argument("--heldout-frames", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=75, help="epochs of the generalisation run")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--skip-memorisation", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    figures = {"block": block_speed(args.repeat)}
    print(f"RCD block fwd+bwd {figures['block']['rcd_ms']:.1f} ms, 3x3 conv {figures['block']['conv3x3_ms']:.1f} ms "
          f"({figures['block']['ratio']:.1f}x) on {figures['block']['shape']}, 1 CPU thread", flush=True)
    with tempfile.TemporaryDirectory() as scratch:
        if not args.skip_memorisation:
            figures["memorisation"] = memorisation(Path(scratch))
            m = figures["memorisation"]
            print(f"memorisation: BEV AP {m['bev_ap']['bev_ap']:.3f} {m['bev_ap']['per_class']} "
                  f"in {m['train_seconds']:.0f} s ({m['train_cpu_seconds']:.0f} s CPU in the training process)", flush=True)
        figures["generalisation"] = generalisation(Path(scratch), args.train_frames, args.heldout_frames, args.epochs)
        g = figures["generalisation"]
        print(f"held-out BEV AP: trained {g['trained']['bev_ap']:.3f} {g['trained']['per_class']}, untrained "
              f"{g['untrained']['bev_ap']:.3f} ({g['train_frames']} training frames, {g['epochs']} epochs, "
              f"{g['train_seconds']:.0f} s)", flush=True)
    print(json.dumps(figures, sort_keys=True, default=float))


if __name__ == "__main__":
    main()
