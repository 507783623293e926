"""The /diagnostics level of the occupancy pipeline, from its recent numbers (no rclpy here).

Written by hand after the habits of diagnostic_updater's ``FrequencyStatus`` (event rate over a
sliding window against an expected rate with a tolerance) and ``TimeStampStatus`` /
heartbeat checks (how long since the last event), which have no wheel for this environment.
:func:`assess` turns a :meth:`~rolls_ros.pipeline.PipelineStats.snapshot` into a level and
a message that names each problem once, joined by ``"; "``:

ERROR
    no radar cloud for ``diagnostics.timeout`` s (since the start, when none came at all);
    every cloud of the window was rejected (none published).
WARN
    no cloud yet (within the timeout); the share of clouds dropped over the window (the newest
    cloud wins while the worker is busy) above ``diagnostics.max_drop_rate``; the window's p99
    latency above ``diagnostics.latency_budget_ms``; the window's input rate below
    ``diagnostics.expected_rate_hz`` x (1 - ``diagnostics.rate_tolerance``); bad inputs counted
    since the previous report.

The drop rate needs :data:`MIN_WINDOW_CLOUDS` clouds in the window (one dropped cloud of two
says nothing), the input rate a whole window since the start.
"""
from __future__ import annotations

import math

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels
MIN_WINDOW_CLOUDS = 5


def assess(snap: dict, config, new_errors: int = 0) -> tuple[int, str]:
    """``(level, message)`` for a snapshot (the ``window.*``, ``seconds_since_*`` and
    ``last_error`` keys of :meth:`PipelineStats.snapshot`), the node's parameters ``config``
    (``diagnostics.*``, ``input_topic``) and ``new_errors``: errors counted since the last report."""
    topic, window = config["input_topic"], snap["window.seconds"]
    timeout = config["diagnostics.timeout"]
    problems: list[tuple[int, str]] = []
    since_last, since_start = snap["seconds_since_last_cloud"], snap["seconds_since_start"]
    silent = False
    if math.isnan(since_last):
        silent = True
        if since_start >= timeout:
            problems.append((ERROR, f"no radar cloud on {topic} since the start {since_start:.1f} s ago "
                                    f"(timeout {timeout:g} s)"))
        else:
            problems.append((WARN, f"no radar cloud on {topic} yet"))
    elif since_last >= timeout:
        silent = True
        problems.append((ERROR, f"no radar cloud on {topic} for {since_last:.1f} s (timeout {timeout:g} s)"))
    rejected, published = snap["window.rejected"], snap["window.published"]
    all_rejected = rejected > 0 and published == 0
    if all_rejected:
        problems.append((ERROR, f"every radar cloud of the last {window:g} s was rejected ({rejected}); "
                                f"last: {snap['window.last_rejection']}"))
    received = snap["window.received"]
    if received >= MIN_WINDOW_CLOUDS and snap["window.drop_rate"] > config["diagnostics.max_drop_rate"]:
        problems.append((WARN, f"dropped {snap['window.drop_rate']:.0%} of the {received} radar clouds of the last "
                               f"{window:g} s (limit {config['diagnostics.max_drop_rate']:.0%}): inference is "
                               "slower than the input"))
    p99, budget = snap["window.latency_p99_ms"], config["diagnostics.latency_budget_ms"]
    if not math.isnan(p99) and p99 > budget:
        problems.append((WARN, f"latency p99 {p99:.0f} ms over the last {window:g} s exceeds the budget of "
                               f"{budget:g} ms"))
    expected = config["diagnostics.expected_rate_hz"]
    low = expected * (1.0 - config["diagnostics.rate_tolerance"])
    if expected > 0 and not silent and since_start >= window and snap["window.rate_hz"] < low:
        problems.append((WARN, f"input rate {snap['window.rate_hz']:.1f} Hz on {topic} is below the expected "
                               f"{expected:g} Hz"))
    if new_errors and not all_rejected:
        problems.append((WARN, f"{new_errors} bad input(s) since last report; last: {snap['last_error']}"))
    if not problems:
        return OK, "ok"
    return max(level for level, _ in problems), "; ".join(message for _, message in problems)
