"""Train the reference RCD-RPN on a rangekit shard folder, then decode and score it.

    python examples/train_rcd.py --shards SHARDS [--val VAL] [--epochs N] [--device cpu|cuda] --out RUN/

With no --epochs the defaults are the memorisation run of docs/model.md (the
two fixture frames, converted with ``--fov front90``). Writes RUN/last.pt
(and RUN/checkpoint-EEEE.pt with --checkpoint-every), RUN/losses.json,
RUN/loss_curve.png and RUN/metrics.json; the last line printed is the
metrics as one JSON object with ``bev_ap``: moderate BEV AP at 40 recall
points, the mean over the classes present, on --val or else on the
training frames.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from rangekit.errors import RangekitError
from rangekit.shards import ShardDataset


def main(argv: list[str] | None = None) -> int:
    from rangekit.torch.plot import save_loss_curve
    from rangekit.torch.train import TrainConfig, evaluate, train

    defaults = TrainConfig()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=Path, required=True, help="shard folder to train on (rangekit convert --out)")
    parser.add_argument("--val", type=Path, help="shard folder to score (default: the training frames)")
    parser.add_argument("--out", type=Path, required=True, help="run folder for checkpoints, losses and the loss curve")
    parser.add_argument("--epochs", type=int, default=defaults.epochs)
    parser.add_argument("--device", default=defaults.device, help="cpu or cuda")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.learning_rate, help="peak learning rate (one-cycle)")
    parser.add_argument("--workers", type=int, default=defaults.workers, help="DataLoader worker processes")
    parser.add_argument("--threads", type=int, default=defaults.threads, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--no-augment", action="store_true", help="train without flips and shifts")
    parser.add_argument("--checkpoint-every", type=int, default=0, help="also keep a checkpoint every N epochs")
    args = parser.parse_args(argv)
    config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.lr, workers=args.workers,
                         threads=args.threads, seed=args.seed, augment=not args.no_augment, device=args.device,
                         checkpoint_every=args.checkpoint_every)
    try:
        training = ShardDataset(args.shards)
        scoring = ShardDataset(args.val if args.val else args.shards)
        args.out.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        model, history = train(training, config, args.out, log=lambda line: print(line, file=sys.stderr))
        train_s = time.perf_counter() - start
        metrics = evaluate(model, scoring, config.device)
    except RangekitError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    metrics.update(train_seconds=round(train_s, 1), epochs=config.epochs, steps=len(history),
                   frames=len(training), scored_on=str(args.val or args.shards), final_loss=history[-1]["total"])
    (args.out / "losses.json").write_text(json.dumps(history) + "\n")
    (args.out / "metrics.json").write_text(json.dumps(metrics, sort_keys=True) + "\n")
    save_loss_curve(history, args.out / "loss_curve.png")
    print(json.dumps(metrics, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
