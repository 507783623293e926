"""The occupancy pipeline's health (no rclpy here): what it counts (:class:`PipelineStats`) and
the /diagnostics level of those numbers (:func:`assess`).

The level is written by hand after the habits of diagnostic_updater's ``FrequencyStatus``
(event rate over a sliding window against an expected rate with a tolerance) and
``TimeStampStatus`` / heartbeat checks (how long since the last event), which have no wheel for
this environment. :func:`assess` turns a :meth:`PipelineStats.snapshot` into a level and a
message that names each problem once, joined by ``"; "``:

ERROR
    no radar cloud for ``diagnostics.timeout`` s (since the start, when none came at all);
    every cloud of the window was rejected (none published).
WARN
    no cloud yet (within the timeout); the share of clouds dropped over the window (the newest
    cloud wins while the worker is busy) above ``diagnostics.max_drop_rate``; the window's p99
    latency above ``diagnostics.latency_budget_ms``; the window's input rate below
    ``diagnostics.expected_rate_hz`` x (1 - ``diagnostics.rate_tolerance``); bad inputs counted
    since the previous report; more than half of the window's clouds (at least
    :data:`MIN_WINDOW_CLOUDS`) holding the radar's detection limit (``detection_limit``,
    :meth:`PipelineStats.saturated`): such a radar reported its strongest returns only, so far, weak
    obstacles can be missing from the grid and published free.

The drop rate needs :data:`MIN_WINDOW_CLOUDS` clouds in the window (one dropped cloud of two
says nothing), the input rate a whole window since the start.
"""
from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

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
    saturated, limit = snap.get("window.saturated", 0), snap.get("detection_limit", 0)
    if limit and received >= MIN_WINDOW_CLOUDS and 2 * saturated > received:
        problems.append((WARN, f"{saturated} of the {received} radar clouds of the last {window:g} s hold {limit} "
                               "points, the radar's detection limit (detection_limit): it kept its "
                               "strongest returns, so far, weak obstacles can be missing and published free"))
    if new_errors and not all_rejected:
        problems.append((WARN, f"{new_errors} bad input(s) since last report; last: {snap['last_error']}"))
    if not problems:
        return OK, "ok"
    return max(level for level, _ in problems), "; ".join(message for _, message in problems)


@dataclass
class PipelineStats:
    """Counters and latency windows shown on /diagnostics (thread-safe).

    Besides the totals, the events of the last ``window_s`` seconds of :attr:`clock` (received,
    dropped, rejected and published clouds, and the published clouds' latencies) feed the
    ``window.*`` values of :meth:`snapshot`, from which :func:`assess` sets the
    /diagnostics level. ``clock``: seconds, ``time.monotonic`` in the node; offline replay uses
    bag time (:meth:`use_clock`). A ``blind`` error (a published all-unknown grid) is no rejection.
    """

    window: int = 1000
    counters: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)
    last_error: str = ""
    window_s: float = 5.0
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self):
        self._lock = threading.Lock()
        self.latency_ms: deque = deque(maxlen=self.window)  # end-to-end, set by the caller
        self.predict_ms: deque = deque(maxlen=self.window)
        self.outside_ms: deque = deque(maxlen=self.window)
        self.wait_ms: deque = deque(maxlen=self.window)  # arrival -> the worker takes the cloud
        self.arrivals: deque = deque(maxlen=self.window)  # monotonic seconds of received clouds
        # (clock s, value) of the recent events; bounded so that no snapshot for a while cannot grow them
        self._recent = {k: deque(maxlen=100 * self.window)
                        for k in ("received", "dropped", "rejected", "published", "saturated")}
        self.detection_limit = 0  # the radar's detections per scan (0: not checked), set by the pipeline
        self.started = self.clock()
        self.last_arrival: float | None = None

    def use_clock(self, clock: Callable[[], float]) -> None:
        """Measure windows, rates and timeouts on ``clock`` (seconds) from now on."""
        with self._lock:
            self.clock = clock
            self.started = clock()

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n
            if name == "clouds_dropped":
                self._recent["dropped"].append((self.clock(), n))

    def error(self, kind: str, message: str) -> None:
        with self._lock:
            self.errors[kind] += 1
            self.last_error = message
            if kind != "blind":
                self._recent["rejected"].append((self.clock(), message))

    def saturated(self) -> None:
        """A received cloud holds :attr:`detection_limit` points or more."""
        with self._lock:
            self.counters["clouds_saturated"] += 1
            self._recent["saturated"].append((self.clock(), 1))

    def arrival(self, t: float) -> None:
        with self._lock:
            self.counters["clouds_received"] += 1
            self.arrivals.append(t)
            self.last_arrival = t
            self._recent["received"].append((t, 1))

    def latency(self, total_ms: float, predict_ms: float, wait_ms: float = 0.0) -> None:
        """One published cloud: end-to-end ms, of which ``predict_ms`` in the Predictor and
        ``wait_ms`` waiting for the worker (busy with the previous cloud)."""
        with self._lock:
            self.wait_ms.append(wait_ms)
            self.latency_ms.append(total_ms)
            self.predict_ms.append(predict_ms)
            self.outside_ms.append(total_ms - predict_ms)
            self._recent["published"].append((self.clock(), total_ms))

    def _window(self, now: float) -> dict:
        """``window.*`` values over the last ``window_s`` s (caller holds the lock)."""
        for events in self._recent.values():
            while events and now - events[0][0] >= self.window_s:  # the window is (now - window_s, now]
                events.popleft()
        received = sum(n for _, n in self._recent["received"])
        dropped = sum(n for _, n in self._recent["dropped"])
        lat = np.asarray([ms for _, ms in self._recent["published"]], dtype=np.float64)
        span = min(self.window_s, now - self.started)
        return {
            "window.seconds": float(self.window_s), "window.received": int(received),
            "window.dropped": int(dropped), "window.rejected": len(self._recent["rejected"]),
            "window.saturated": len(self._recent["saturated"]), "detection_limit": int(self.detection_limit),
            "window.published": int(lat.size),
            "window.drop_rate": dropped / received if received else 0.0,
            "window.rate_hz": received / span if span > 0 else 0.0,
            "window.latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "window.last_rejection": self._recent["rejected"][-1][1] if self._recent["rejected"] else "",
            "seconds_since_start": float(now - self.started),
            "seconds_since_last_cloud": float(now - self.last_arrival) if self.last_arrival is not None
            else float("nan"),
        }

    def snapshot(self, now: float | None = None) -> dict:
        """Plain numbers: latency p50/p99 (ms), input rate (Hz over the last 5 s), counters, and
        the ``window.*`` values of the last ``window_s`` s (``now``: on :attr:`clock`)."""
        with self._lock:
            lat, pred, out, wait = (np.asarray(d, dtype=np.float64) for d in (self.latency_ms, self.predict_ms,
                                                                               self.outside_ms, self.wait_ms))
            now = self.clock() if now is None else now
            recent = [t for t in self.arrivals if now - t <= 5.0]
            rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 and recent[-1] > recent[0] \
                else 0.0
            snap = {
                "latency_p50_ms": float(np.median(lat)) if lat.size else float("nan"),
                "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
                "predict_p50_ms": float(np.median(pred)) if pred.size else float("nan"),
                "outside_predictor_p50_ms": float(np.median(out)) if out.size else float("nan"),
                "queue_wait_p50_ms": float(np.median(wait)) if wait.size else float("nan"),
                "input_rate_hz": float(rate),
                "errors_total": int(sum(self.errors.values())),
                "last_error": self.last_error,
            }
            snap.update({k: int(v) for k, v in self.counters.items()})
            if self.counters.get("cells_visible"):  # of the field of view, published -1 behind obstacles
                snap["shadow_share"] = self.counters["cells_in_shadow"] / self.counters["cells_visible"]
            snap.update({f"errors.{k}": int(v) for k, v in self.errors.items()})
            snap.update(self._window(now))
        return snap
