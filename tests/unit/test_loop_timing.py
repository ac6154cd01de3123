"""The fast loop: precise waits, absolute deadlines, per-tick timing, real-time priority asked
for the tick thread only (and refused without failing), the [realtime] config table."""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dkb_common.config import ConfigError, RealtimeConfig, ServiceConfig, config_from_dict
from services import runtime
from services.common.clock import MONOTONIC, FakeClock, wait_mono_until_ns
from services.runtime import Loop, RateLimitedLog, nice_threads, set_thread_priority

LOG = logging.getLogger("test.loop")
OFF = RealtimeConfig(policy="off")


def _warn() -> RateLimitedLog:
    return RateLimitedLog(LOG)


def _loop(hz: float, work_ns: list[int], clock: FakeClock, *,
          realtime: RealtimeConfig = OFF, timing_path: Path | None = None,
          seen: list[int] | None = None) -> Loop:
    stop = threading.Event()
    seen = [] if seen is None else seen

    def fn(now: int) -> None:
        seen.append(now)
        clock.advance(work_ns[len(seen) - 1])
        if len(seen) == len(work_ns):
            stop.set()

    return Loop(hz, fn, clock=clock, stop=stop, name="tick", warn=_warn(),
                realtime=realtime, timing_path=timing_path)


def test_wait_with_spin_never_ends_before_its_deadline() -> None:
    """A spun wait returns at or after its deadline (the sleep wakes early, the spin ends it)."""
    stop = threading.Event()
    for spin_ns in (0, 50_000, 200_000):
        deadline = time.monotonic_ns() + 300_000
        wait_mono_until_ns(deadline, stop, spin_ns)
        assert time.monotonic_ns() >= deadline


def test_long_wait_with_spin_is_cut_short_by_stop() -> None:
    """A stop set before a long spun wait ends it at once."""
    stop = threading.Event()
    stop.set()
    waiter = threading.Thread(target=MONOTONIC.wait_until_ns,
                              args=(MONOTONIC.now_ns() + 60_000_000_000, stop, 50_000))
    waiter.start()
    waiter.join(timeout=10.0)
    assert not waiter.is_alive()


def test_loop_deadlines_are_absolute_whatever_the_work() -> None:
    """Ticks start on k * period from the first, however long each call ran (below a period)."""
    clock = FakeClock(5)
    starts: list[int] = []
    loop = _loop(1000.0, [100_000, 900_000, 0, 450_000, 999_999], clock, seen=starts)
    loop.run()
    assert starts == [5 + k * 1_000_000 for k in range(5)]
    assert loop.overruns == 0


def test_loop_timing_reports_lateness_and_run_time() -> None:
    """timing() gives the calls' run time and their start against the grid (0 on a fake clock)."""
    clock = FakeClock()
    loop = _loop(100.0, [1_000_000] * 9 + [3_000_000], clock)
    assert loop.timing() is None
    loop.run()
    t = loop.timing()
    assert t is not None
    assert (t.late_us_p50, t.late_us_max) == (0.0, 0.0)
    assert t.tick_us_p50 == pytest.approx(1000.0)
    assert t.tick_us_max == pytest.approx(3000.0)
    assert t.priority == "normal"


def test_loop_writes_its_whole_record_when_asked(tmp_path: Path) -> None:
    """With a timing path the loop writes every tick's start, lateness and run time at its end."""
    clock = FakeClock()
    path = tmp_path / "svc.tick.npz"
    loop = _loop(100.0, [2_000_000, 25_000_000, 0, 0], clock, timing_path=path)
    loop.run()
    with np.load(path) as z:
        assert list(z["start_ns"]) == [0, 10_000_000, 40_000_000, 50_000_000]
        assert list(z["tick_ns"]) == [2_000_000, 25_000_000, 0, 0]
        assert list(z["late_ns"]) == [0, 0, 0, 0]
        assert int(z["period_ns"]) == 10_000_000 and int(z["overruns"]) == 1 == loop.overruns


@pytest.mark.parametrize(("hz", "asked"), [(1000.0, True), (200.0, True), (50.0, False)])
def test_only_fast_loops_ask_for_priority(monkeypatch: pytest.MonkeyPatch, hz: float,
                                          asked: bool) -> None:
    """A loop at >= realtime.min_hz asks for its thread's priority; a slow one leaves it."""
    calls: list[str] = []

    def fake(rt: RealtimeConfig, name: str, logger: logging.Logger) -> str:
        calls.append(name)
        return "fifo 10"

    monkeypatch.setattr(runtime, "set_thread_priority", fake)
    loop = _loop(hz, [0, 0], FakeClock(), realtime=RealtimeConfig())
    loop.run()
    assert (calls == ["tick"]) is asked
    assert loop.priority == ("fifo 10" if asked else "normal")
    assert loop._spin_ns == (30_000 if asked else 0)


def _refuse(*_args: object) -> None:
    raise PermissionError(1, "Operation not permitted")


def test_fifo_granted_for_the_calling_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """auto asks SCHED_FIFO at the configured priority for pid 0 (this thread) first."""
    asked: list[tuple[int, int, int]] = []
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda pid, pol, p: asked.append((pid, pol, p.sched_priority)))
    got = set_thread_priority(RealtimeConfig(fifo_priority=7), "tick", LOG)
    assert got == "fifo 7" and asked == [(0, os.SCHED_FIFO, 7)]


def test_refused_fifo_falls_back_to_nice(monkeypatch: pytest.MonkeyPatch,
                                         caplog: pytest.LogCaptureFixture) -> None:
    """FIFO refused: the thread's nice value is asked for instead and the log says both."""
    niced: list[tuple[int, int]] = []
    monkeypatch.setattr(os, "sched_setscheduler", _refuse)
    monkeypatch.setattr(os, "setpriority", lambda which, who, prio: niced.append((who, prio)))
    monkeypatch.setattr(os, "getpriority", lambda which, who: -5)
    with caplog.at_level(logging.INFO, logger=LOG.name):
        got = set_thread_priority(RealtimeConfig(nice=-5), "tick", LOG)
    assert got == "nice -5"
    assert niced == [(threading.get_native_id(), -5)]
    assert "SCHED_FIFO 10 refused (Operation not permitted)" in caplog.text


def test_everything_refused_is_a_log_line_not_an_error(monkeypatch: pytest.MonkeyPatch,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    """Without the right to either, the loop runs at normal priority and says so once."""
    monkeypatch.setattr(os, "sched_setscheduler", _refuse)
    monkeypatch.setattr(os, "setpriority", _refuse)
    with caplog.at_level(logging.INFO, logger=LOG.name):
        assert set_thread_priority(RealtimeConfig(), "tick", LOG) == "normal"
        assert nice_threads(-10, LOG) == 0
    assert "running at normal priority (realtime.policy auto)" in caplog.text
    assert "nice -10 refused (Operation not permitted); threads at normal" in caplog.text
    assert "nice -10 refused (Operation not permitted)" in caplog.text


@pytest.mark.parametrize(("policy", "fifo", "nice"), [("fifo", True, False),
                                                      ("nice", False, True),
                                                      ("off", False, False)])
def test_policy_limits_what_is_asked(monkeypatch: pytest.MonkeyPatch, policy: str,
                                     fifo: bool, nice: bool) -> None:
    """fifo asks only SCHED_FIFO, nice only a nice value, off neither."""
    asked: list[str] = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: asked.append("fifo") or _refuse())
    monkeypatch.setattr(os, "setpriority", lambda *a: asked.append("nice") or _refuse())
    set_thread_priority(RealtimeConfig(policy=policy), "tick", LOG)  # type: ignore[arg-type]
    assert ("fifo" in asked, "nice" in asked) == (fifo, nice)


@pytest.mark.parametrize(("table", "message"), [
    ({"policy": "rr"}, "realtime.policy: 'rr' not one of auto, fifo, nice, off"),
    ({"fifo_priority": 0}, "realtime.fifo_priority: 0 not in [1, 99]"),
    ({"nice": -21}, "realtime.nice: -21 not in [-20, 19]"),
    ({"spin_us": 5000.0}, "realtime.spin_us: 5000.0 not in [0, 1000]"),
    ({"min_hz": 0.0}, "realtime.min_hz: 0.0 must be finite and > 0"),
    ({"gil_switch_us": 5.0}, "realtime.gil_switch_us: 5.0 not in [10, 5000]"),
    ({"gil_switch_us": float("nan")}, "realtime.gil_switch_us: nan not in [10, 5000]"),
])
def test_realtime_table_errors_name_the_key(table: dict[str, object], message: str) -> None:
    """A bad [realtime] value is refused with its key path."""
    data = {"identity": {"fleet": "f", "vehicle": "v", "name": "joystick"}, "realtime": table}
    with pytest.raises(ConfigError) as e:
        config_from_dict(ServiceConfig, data, "x.toml")
    assert message in str(e.value)


def test_realtime_defaults() -> None:
    """By default every service asks SCHED_FIFO 10 for its >= 200 Hz loops (its other threads
    keep their nice value), spinning 30 us, with the GIL's switch interval at 50 us."""
    cfg = config_from_dict(ServiceConfig, {"identity": {"fleet": "f", "vehicle": "v",
                                                        "name": "joystick"}})
    assert cfg.realtime == RealtimeConfig(policy="auto", fifo_priority=10, nice=-10,
                                          nice_other_threads=False, spin_us=30.0, min_hz=200.0,
                                          gil_switch_us=50.0)



def test_nice_threads_reaches_every_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every thread of the process is asked for the nice value, by its thread id."""
    asked: list[int] = []
    monkeypatch.setattr(os, "setpriority", lambda which, who, prio: asked.append(who))
    assert nice_threads(-10, LOG) == len(asked) > 0
    assert threading.get_native_id() in asked
    assert sorted(asked) == sorted(int(t) for t in os.listdir("/proc/self/task"))
