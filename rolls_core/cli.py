"""The ``rolls`` command (DESIGN.md section 8).

Each subcommand lives next to the code it drives, in a module exposing
``add_arguments(parser)`` and ``run(args) -> int``; this file only dispatches, so ``rolls
--help`` stays instant (torch is imported only by the commands that need it). The core's own
commands are listed in :data:`COMMANDS`; packages above the core (the ROS layer's ``rolls
replay``) register theirs in the ``rolls.commands`` entry-point group (``name = module``, the
module's ``HELP`` its one-line help), so the core never names them.
Errors a user can cause (:class:`RollsError`, :class:`msg_adapters.AdapterError`) are printed
as one line ``rolls <command>: error: <reason>`` with exit status 1.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import sys

ENTRY_POINT_GROUP = "rolls.commands"

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("rolls_core.sim.cli", "simulate paired 4D radar / LiDAR scans into a rosbag2"),
    "labels": ("rolls_core.data.cli", "turn bags into a cached, labelled training set"),
    "bag-check": ("rolls_core.data.bag_check", "a bag's topics, counts, time span and damage, without processing it"),
    "train": ("rolls_core.train.cli", "train a model (stage1, teacher, stage2, baselines, heads)"),
    "eval": ("rolls_core.eval.cli", "evaluate checkpoints on bags: navigation metrics, reference rows, CD / NFCD / AR / L2"),
    "bench": ("rolls_core.benchmarks", "latency benchmarks against a naive reference (--suite all: every suite)"),
    "info": ("rolls_core.checkpoint", "print a checkpoint's model card"),
    "calibrate": ("rolls_core.calibration", "fit a temperature and bias that calibrate a checkpoint's occupancy"),
    "export": ("rolls_core.export", "export a checkpoint's dense inference graph to ONNX (--onnx OUT.onnx)"),
}


def commands() -> dict[str, tuple[str, str]]:
    """:data:`COMMANDS` plus the ``rolls.commands`` entry points: name -> (module, help)."""
    out = dict(COMMANDS)
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in out:
            out[ep.name] = (ep.value, getattr(importlib.import_module(ep.value), "HELP", ""))
    return out


def _user_errors() -> tuple[type[BaseException], ...]:
    from msg_adapters import AdapterError

    from .errors import RollsError

    return (RollsError, AdapterError)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = argparse.ArgumentParser(prog="rolls", description="rolls: all-weather occupancy from 4D radar")
    sub = top.add_subparsers(dest="command", metavar="COMMAND")
    table = commands()
    for name, (_, help_) in table.items():
        sub.add_parser(name, help=help_, add_help=False)
    if not argv or argv[0] not in table:
        top.parse_args(argv or ["--help"])
        return 2
    name = argv[0]
    module_name, help_ = table[name]
    module = importlib.import_module(module_name)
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
