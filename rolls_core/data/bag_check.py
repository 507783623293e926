"""``rolls bag-check BAG [--json]``: a bag's topics, counts, time span and damage, without
processing a message (:func:`rolls_core.data.recovery.bag_report`).

Exit status: 0 for a ``healthy`` bag and for a ``recoverable`` one (damaged, but messages up to
the damage can be read: ``rolls replay`` and ``rolls labels`` use them); 1 for an unreadable
bag (nothing could be read), with the reason on one line.
"""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", metavar="BAG", help="a rosbag2 directory / .mcap / .db3, or a ROS 1 .bag")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")


def format_report(report: dict) -> str:
    """The report as lines: status, storage and span; the damage when there is one; a topic table."""
    span = (report["end_ns"] - report["start_ns"]) / 1e9
    lines = [f"{report['bag']}: {report['status']} {report['storage']} bag, {report['messages']:,} messages over "
             f"{span:.3f} s ({report['start_ns'] / 1e9:.3f} to {report['end_ns'] / 1e9:.3f})"]
    if report["damage"]:
        lines.append(f"damage: {report['damage']}")
    width = max([len("topic")] + [len(t) for t in report["topics"]])
    type_width = max([len("type")] + [len(t["type"]) for t in report["topics"].values()])
    lines.append(f"{'topic':<{width}}  {'type':<{type_width}}  messages")
    lines.extend(f"{name:<{width}}  {t['type']:<{type_width}}  {t['messages']:>8,}"
                 for name, t in sorted(report["topics"].items()))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json

    from .recovery import bag_report

    report = bag_report(args.bag)
    print(json.dumps(report) if args.json else format_report(report))
    return 0
