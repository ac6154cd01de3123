"""The simulated host clock (SkewedClock, [host_clock]) and the clock a Service picks."""

from __future__ import annotations

import threading
import time

import pytest

from dkb_common.config import ConfigError, HostClockConfig, ServiceConfig, config_from_dict
from services.common.clock import MONOTONIC, SkewedClock, host_clock, true_offset_ns
from services.runtime import service_clock

S = 1_000_000_000
IDENT = {"fleet": "f", "vehicle": "v", "name": "x"}


@pytest.mark.parametrize(
    ("offset_ns", "drift_ppm", "epoch_ns", "mono_ns", "host_ns"),
    [
        (0, 0.0, 0, 5 * S, 5 * S),
        (1000 * S, 0.0, 0, 5 * S, 1005 * S),
        (-1000 * S, 100.0, 2000 * S, 2010 * S, 1010 * S + 1_000_000),  # 10 s at 100 ppm
        (0, -250.0, 0, 100 * S, 100 * S - 25_000_000),
    ],
)
def test_host_clock_formula(offset_ns: int, drift_ppm: float, epoch_ns: int, mono_ns: int,
                            host_ns: int) -> None:
    """host = mono + offset + (mono - epoch) * drift, and mono_at_ns inverts it."""
    c = SkewedClock(offset_ns=offset_ns, drift_ppm=drift_ppm, epoch_ns=epoch_ns)
    assert c.at_mono_ns(mono_ns) == host_ns
    assert c.mono_at_ns(host_ns) == mono_ns
    assert c.at_mono_ns(c.mono_at_ns(host_ns + 7)) >= host_ns + 7  # a wait never ends early


def test_processes_with_one_epoch_read_one_clock() -> None:
    """Two clocks made from the same table (as two processes do) agree; now_ns is monotonic."""
    epoch = time.monotonic_ns()
    a = SkewedClock(offset_ns=1000 * S, drift_ppm=100.0, epoch_ns=epoch)
    b = SkewedClock(offset_ns=1000 * S, drift_ppm=100.0, epoch_ns=epoch)
    m = time.monotonic_ns() + 50 * S
    assert a.at_mono_ns(m) == b.at_mono_ns(m)
    readings = [a.now_ns() for _ in range(1000)]
    assert readings == sorted(readings)


def test_wait_until_ends_at_the_host_deadline() -> None:
    """wait_until_ns on a fast clock returns once the host clock reached the deadline; a set
    stop event ends it at once."""
    c = SkewedClock(offset_ns=0, drift_ppm=10_000.0, epoch_ns=time.monotonic_ns())
    deadline = c.now_ns() + 20_000_000
    c.wait_until_ns(deadline, threading.Event())
    assert c.now_ns() >= deadline
    stop = threading.Event()
    stop.set()
    waiter = threading.Thread(target=c.wait_until_ns, args=(c.now_ns() + 60 * S, stop))
    waiter.start()
    waiter.join(timeout=10.0)
    assert not waiter.is_alive()


def test_a_clock_before_zero_is_refused() -> None:
    """An offset that would make the clock read below 0 is refused, naming offset_s."""
    with pytest.raises(ValueError, match=r"offset_s: .* before 0"):
        SkewedClock(offset_ns=-time.monotonic_ns() - S, drift_ppm=0.0, epoch_ns=0)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"drift_ppm": 10_001.0}, "drift_ppm"), ({"drift_ppm": float("nan")}, "drift_ppm"),
    ({"epoch_ns": -1}, "epoch_ns"),
])
def test_skewed_clock_rejects_bad_values(kwargs: dict[str, float], field: str) -> None:
    """Drift beyond 10000 ppm or not finite, a negative epoch: refused with the name."""
    args: dict[str, float] = {"offset_ns": 0, "drift_ppm": 0.0, "epoch_ns": 0, **kwargs}
    with pytest.raises(ValueError, match=field):
        SkewedClock(**args)  # type: ignore[arg-type]


def test_true_offset_between_two_host_clocks() -> None:
    """remote - local at a local reading, for skewed and plain clocks alike."""
    epoch = time.monotonic_ns()
    vehicle = SkewedClock(offset_ns=1000 * S, drift_ppm=100.0, epoch_ns=epoch)
    base = SkewedClock(offset_ns=5 * S, drift_ppm=0.0, epoch_ns=epoch)
    m = epoch + 10 * S
    assert true_offset_ns(base, vehicle, base.at_mono_ns(m)) == 995 * S + 1_000_000
    assert true_offset_ns(MONOTONIC, vehicle, m) == 1000 * S + 1_000_000
    assert true_offset_ns(MONOTONIC, MONOTONIC, m) == 0


def test_config_table_and_the_clock_a_service_reads() -> None:
    """[host_clock] loads into HostClockConfig; the service clock is MONOTONIC without it or
    with zeros, a SkewedClock otherwise."""
    cfg = config_from_dict(ServiceConfig, {"identity": IDENT, "host_clock": {
        "offset_s": 1000.0, "drift_ppm": 100, "epoch_ns": 42}})
    assert cfg.host_clock == HostClockConfig(offset_s=1000.0, drift_ppm=100.0, epoch_ns=42)
    clk = service_clock(cfg.host_clock)
    assert isinstance(clk, SkewedClock) and clk.offset_ns == 1000 * S and clk.epoch_ns == 42
    assert service_clock(None) is MONOTONIC
    assert host_clock(offset_s=0.0, drift_ppm=0.0, epoch_ns=5) is MONOTONIC
    plain = config_from_dict(ServiceConfig, {"identity": IDENT})
    assert plain.host_clock is None and plain.vehicle_host_clock is None


@pytest.mark.parametrize(("table", "msg"), [
    ({"offset_s": float("inf")}, "host_clock.offset_s"),
    ({"offset_s": 2e6}, "host_clock.offset_s"),
    ({"drift_ppm": -20_000.0}, "host_clock.drift_ppm"),
    ({"epoch_ns": -5}, "host_clock.epoch_ns"),
    ({"skew": 1.0}, "host_clock.skew: unknown key"),
])
def test_bad_host_clock_tables_are_refused(table: dict[str, float], msg: str) -> None:
    """Out-of-range or unknown [host_clock] values: ConfigError naming table and key."""
    with pytest.raises(ConfigError, match=msg):
        config_from_dict(ServiceConfig, {"identity": IDENT, "host_clock": table})


def test_service_clock_names_the_table_when_the_clock_would_be_negative() -> None:
    """A valid table whose offset puts the clock before 0 on this machine: ConfigError."""
    cfg = HostClockConfig(offset_s=-(time.monotonic_ns() / 1e9) - 10.0)
    with pytest.raises(ConfigError, match=r"host_clock\.offset_s"):
        service_clock(cfg)
