"""/diagnostics levels: the window numbers of PipelineStats on a hand-driven clock, the levels
:func:`rolls_ros.health.assess` gives them, and the live node over real DDS (5x rate: WARN with
the drop rate; no input: ERROR from the node's own timer; the normal rate: OK)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from rolls_ros.health import ERROR, OK, WARN, PipelineStats, assess
from rolls_ros.params import NodeConfig

CONFIG = NodeConfig().replace({"diagnostics.window": 5.0, "diagnostics.timeout": 3.0,
                               "diagnostics.latency_budget_ms": 100.0, "diagnostics.expected_rate_hz": 10.0})


class Clock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def stats_at_rate(hz: float, seconds: float, drop_every: int = 0, latency_ms: float = 40.0):
    """PipelineStats fed ``hz`` clouds a second for ``seconds`` on a manual clock; every
    ``drop_every``-th cloud dropped, the others published with ``latency_ms``."""
    clock = Clock()
    stats = PipelineStats(clock=clock)
    for k in range(int(round(hz * seconds))):
        clock.t = 100.0 + (k + 1) / hz
        stats.arrival(clock.t)
        if drop_every and k % drop_every == 0:
            stats.count("clouds_dropped")
        else:
            stats.latency(latency_ms, 30.0)
    return stats, clock


def test_window_numbers_are_counted_over_the_last_seconds_only():
    stats, clock = stats_at_rate(10.0, 8.0, drop_every=4)  # 80 clouds, 20 dropped, 8 s
    snap = stats.snapshot()
    # the last 5 s hold clouds 31..80 (t = 103.1 .. 108.0): 50 received, 12 dropped (k = 32, 36, .. 76)
    assert (snap["window.received"], snap["window.dropped"], snap["window.published"]) == (50, 12, 38)
    assert snap["window.drop_rate"] == pytest.approx(12 / 50)
    assert snap["window.rate_hz"] == pytest.approx(10.0)
    assert snap["seconds_since_last_cloud"] == 0.0 and snap["clouds_received"] == 80


def test_levels_name_each_problem():
    stats, clock = stats_at_rate(10.0, 8.0)
    assert assess(stats.snapshot(), CONFIG) == (OK, "ok")

    stats, _ = stats_at_rate(10.0, 8.0, drop_every=4)  # 24% dropped > 20%
    level, message = assess(stats.snapshot(), CONFIG)
    assert level == WARN and message.startswith("dropped 24% of the 50 radar clouds of the last 5 s (limit 20%)")

    stats, _ = stats_at_rate(10.0, 8.0, latency_ms=150.0)
    assert assess(stats.snapshot(), CONFIG) == (WARN, "latency p99 150 ms over the last 5 s exceeds the budget of "
                                                      "100 ms")

    stats, _ = stats_at_rate(8.0, 8.0)  # 8 Hz < 10 Hz - 10 %
    assert assess(stats.snapshot(), CONFIG) == (WARN, "input rate 8.0 Hz on /radar/points is below the expected "
                                                      "10 Hz")
    stats, _ = stats_at_rate(9.5, 8.0)  # within the tolerance
    assert assess(stats.snapshot(), CONFIG)[0] == OK

    stats, clock = stats_at_rate(10.0, 8.0)
    clock.t += 3.5  # silence longer than the timeout: ERROR, and no rate warning on top
    assert assess(stats.snapshot(), CONFIG) == (ERROR, "no radar cloud on /radar/points for 3.5 s (timeout 3 s)")

    clock = Clock()
    stats = PipelineStats(clock=clock)
    assert assess(stats.snapshot(), CONFIG) == (WARN, "no radar cloud on /radar/points yet")
    clock.t += 4.0
    assert assess(stats.snapshot(), CONFIG) == (ERROR, "no radar cloud on /radar/points since the start 4.0 s ago "
                                                       "(timeout 3 s)")

    for k in range(6):  # every cloud rejected: ERROR naming the last reason, once
        clock.t += 0.1
        stats.arrival(clock.t)
        stats.error("wrong_frame", f"radar cloud in frame 'camera' ({k})")
    level, message = assess(stats.snapshot(), CONFIG, new_errors=6)
    assert level == ERROR and message == ("every radar cloud of the last 5 s was rejected (6); last: radar cloud in "
                                          "frame 'camera' (5)")
    stats.latency(40.0, 30.0)  # one published: no longer all rejected, the bad inputs still WARN
    level, message = assess(stats.snapshot(), CONFIG, new_errors=6)
    assert level == WARN and message.startswith("6 bad input(s) since last report")


def test_blind_scans_are_published_not_rejected():
    clock = Clock()
    stats = PipelineStats(clock=clock)
    for _ in range(6):
        clock.t += 0.1
        stats.arrival(clock.t)
        stats.error("blind", "no usable point")
        stats.latency(5.0, 0.0)
    snap = stats.snapshot()
    assert snap["window.rejected"] == 0 and assess(snap, CONFIG)[0] != ERROR


def test_a_full_detection_list_warns_when_it_is_most_of_the_window():
    config = CONFIG.replace({"diagnostics.expected_rate_hz": 0.0})  # no rate check across the gap
    clock = Clock()
    stats = PipelineStats(clock=clock)
    stats.detection_limit = 800
    for k in range(10):  # 10 clouds in 1 s, the first 6 saturated
        clock.t += 0.1
        stats.arrival(clock.t)
        stats.latency(40.0, 30.0)
        if k < 6:
            stats.saturated()
    snap = stats.snapshot()
    assert (snap["window.saturated"], snap["clouds_saturated"], snap["detection_limit"]) == (6, 6, 800)
    assert assess(snap, config) == (WARN, "6 of the 10 radar clouds of the last 5 s hold 800 points, the radar's "
                                          "detection limit (detection_limit): it kept its strongest "
                                          "returns, so far, weak obstacles can be missing and published free")
    for _ in range(2):  # 6 of 12: not more than half
        clock.t += 0.1
        stats.arrival(clock.t)
        stats.latency(40.0, 30.0)
    assert assess(stats.snapshot(), config) == (OK, "ok")
    clock.t += 5.0  # the saturated clouds leave the window; 4 new clouds are too few to judge
    for _ in range(4):
        clock.t += 0.1
        stats.arrival(clock.t)
        stats.latency(40.0, 30.0)
        stats.saturated()
    assert stats.snapshot()["window.saturated"] == 4 and assess(stats.snapshot(), config) == (OK, "ok")
    stats.detection_limit = 0  # not checked
    for _ in range(6):
        clock.t += 0.1
        stats.arrival(clock.t)
        stats.latency(40.0, 30.0)
        stats.saturated()
    assert assess(stats.snapshot(), config) == (OK, "ok")


# ---- live, over DDS ---------------------------------------------------------------------------------
pytest.importorskip("rclpy")


class SlowPredictor:
    """A real Predictor that takes at least ``delay_s`` per prediction: a fixed, known throughput."""

    def __init__(self, inner, delay_s: float):
        self._inner, self._delay = inner, delay_s

    def predict(self, *args, **kwargs):
        t = time.perf_counter()
        out = self._inner.predict(*args, **kwargs)
        time.sleep(max(0.0, self._delay - (time.perf_counter() - t)))
        return out

    def __getattr__(self, name):
        return getattr(self._inner, name)


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    from test_node_support import random_checkpoint, real_predictor

    return real_predictor(random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt"))


def _publish(h, hz: float, seconds: float) -> int:
    from test_node_support import publish_paced, radar_points

    return publish_paced(h, [h.cloud(radar_points(300, seed=s)) for s in range(4)], hz, seconds, 2000)


LIVE = {"diagnostics.window": 2.0, "diagnostics.latency_budget_ms": 5000.0, "diagnostics.timeout": 1.0}


def test_live_5x_rate_warns_with_the_drop_rate(predictor):
    """65 Hz (5x the simulator's radar) into a node that needs >= 60 ms a cloud (at most ~16 Hz):
    most clouds are dropped, which the level says."""
    from test_node_support import NodeHarness

    h = NodeHarness(SlowPredictor(predictor, 0.06), LIVE)
    try:
        _publish(h, 65.0, 2.5)
        diag = h.last_diagnostics(after=time.monotonic())
    finally:
        h.close()
    assert diag["level"] == b"\x01", diag["message"]
    assert "dropped" in diag["message"] and "of the last 2 s (limit 20%)" in diag["message"]
    assert float(diag["window.drop_rate"]) > 0.5
    assert f"dropped {float(diag['window.drop_rate']):.0%}" in diag["message"]


def test_live_no_input_is_an_error_from_the_timer(predictor):
    from test_node_support import NodeHarness

    h = NodeHarness(predictor, {**LIVE, "diagnostics_period": 0.2})
    try:
        # the node's own timer: no cloud at all for longer than the timeout
        assert h.wait(lambda: any(d.status[0].level == b"\x02" for d in h.diagnostics), 10)
        status = next(d.status[0] for d in h.diagnostics if d.status[0].level == b"\x02")
        assert status.message.startswith("no radar cloud on /radar/points since the start")
        _publish(h, 10.0, 0.5)  # clouds, then silence again
        time.sleep(1.3)
        diag = h.last_diagnostics(after=time.monotonic())
        assert diag["level"] == b"\x02" and diag["message"].startswith("no radar cloud on /radar/points for ")
    finally:
        h.close()


def test_live_normal_rate_is_ok(predictor):
    from test_node_support import NodeHarness

    h = NodeHarness(predictor, {**LIVE, "diagnostics.expected_rate_hz": 4.0})
    try:
        sent = _publish(h, 5.0, 2.5)
        diag = h.last_diagnostics(after=time.monotonic())
    finally:
        h.close()
    assert diag["level"] == b"\x00", diag["message"]
    assert diag["message"] == "ok" and int(diag["window.dropped"]) == 0
    assert sent >= 12 and float(diag["window.rate_hz"]) == pytest.approx(5.0, abs=1.0)
    assert np.isfinite(float(diag["window.latency_p99_ms"]))
