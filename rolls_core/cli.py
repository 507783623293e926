"""The ``rolls`` command (DESIGN.md section 8).

Each subcommand lives next to the code it drives, in a module exposing
``add_arguments(parser)`` and ``run(args) -> int``; this file only dispatches, so ``rolls
--help`` stays instant (torch is imported only by the commands that need it).
Errors a user can cause (:class:`RollsError`, :class:`msg_adapters.AdapterError`) are printed
as one line ``rolls <command>: error: <reason>`` with exit status 1.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("rolls_core.sim.cli", "simulate paired 4D radar / LiDAR scans into a rosbag2"),
    "labels": ("rolls_core.data.cli", "turn bags into a cached, labelled training set"),
    "bag-check": ("rolls_core.data.bag_check", "a bag's topics, counts, time span and damage, without processing it"),
    "train": ("rolls_core.train.cli", "train a model (stage1, teacher, stage2, baselines, heads)"),
    "eval": ("rolls_core.eval.cli", "evaluate checkpoints on bags: CD / NFCD / AR / L2, report"),
    "replay": ("rolls_ros.replay", "run the node's pipeline over a bag (offline or --live over DDS)"),
    "bench": ("rolls_core.benchmarks", "latency benchmarks (adapters, predictor)"),
    "info": ("rolls_core.checkpoint", "print a checkpoint's model card"),
}


def _user_errors() -> tuple[type[BaseException], ...]:
    from msg_adapters import AdapterError

    from .errors import RollsError

    return (RollsError, AdapterError)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = argparse.ArgumentParser(prog="rolls", description="rolls: all-weather occupancy from 4D radar")
    sub = top.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    if not argv or argv[0] not in COMMANDS:
        top.parse_args(argv or ["--help"])
        return 2
    name = argv[0]
    module_name, help_ = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            print(f"rolls {name}: error: this command is not built yet ({module_name} missing)", file=sys.stderr)
            return 2
        raise
    parser = argparse.ArgumentParser(prog=f"rolls {name}", description=help_)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except _user_errors() as exc:
        print(f"rolls {name}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"rolls {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
