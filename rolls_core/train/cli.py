"""``rolls train --config params/train_<stage>.yaml --out RUN [--resume] [key.path=value ...]``.

Scales out unchanged: ``torchrun --nproc_per_node N $(which rolls) train ...`` (DDP).
"""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="training config YAML (params/train_<stage>.yaml)")
    parser.add_argument("--out", required=True, help="run directory: checkpoints, metrics.jsonl, loss_curves.png")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("overrides", nargs="*", metavar="key.path=value",
                        help="config overrides, e.g. optim.lr=1e-4 epochs=2 'data.cache=[cache/a]'")


def run(args: argparse.Namespace) -> int:
    from .config import load_train_config
    from .loop import train

    cfg = load_train_config(args.config, args.overrides)
    result = train(cfg, args.out, resume=args.resume)
    if result.checkpoint is not None:
        print(f"rolls train: {result.step} steps, checkpoint {result.checkpoint}")
    return 0
