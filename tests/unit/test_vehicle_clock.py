"""The base station's vehicle clock: exchange schedule, round trips timed on the injected clock,
and the typed ClockStats it reports."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from dkb_common.core.timesync import OffsetEstimator
from services.common.clock import FakeClock
from services.common.vehicle_clock import STARTUP_SYNCS, SYNC_POLL_HZ, VehicleClock

MS = 1_000_000
OFFSET_NS = 250 * MS  # the vehicle clock is this far ahead
RTT_NS = 4 * MS


class FakeVehicle:
    """A service whose clock exchanges take RTT_NS on a fake clock, or fail when told."""

    def __init__(self) -> None:
        self.clock = FakeClock(start_ns=1_000 * MS)
        self.loops: dict[str, Callable[[int], None]] = {}
        self.answering = True
        self.exchanges = 0

    def every(self, hz: float, fn: Callable[[int], None], name: str | None = None) -> object:
        assert hz == SYNC_POLL_HZ and name is not None
        self.loops[name] = fn
        return fn

    def sync_clock(self, estimator: OffsetEstimator, *, timeout_s: float = 0.5) -> bool:
        self.exchanges += 1
        t1 = self.clock.now_ns()
        self.clock.advance(RTT_NS)
        if not self.answering:
            return False
        remote = t1 + RTT_NS // 2 + OFFSET_NS
        return estimator.add(t1, remote, remote, self.clock.now_ns())

    def tick(self, dt_ms: float) -> None:
        self.clock.advance(round(dt_ms * MS))
        self.loops["clock"](self.clock.now_ns())


def test_before_the_first_exchange_nothing_is_known() -> None:
    """No estimate, not ready, ClockStats all None."""
    svc = FakeVehicle()
    vc = VehicleClock(svc, 1.0)
    assert vc.estimate is None and not vc.ready and vc.rtt_ns() == 0.0
    st = vc.stats()
    assert not st.synced and (st.offset_ms, st.rtt_ms, st.uncertainty_ms) == (None, None, None)
    assert (st.samples, st.syncs) == (0, 0)


def test_start_up_exchanges_then_one_per_period() -> None:
    """STARTUP_SYNCS exchanges back to back, then one per period; ready after the start-up."""
    svc = FakeVehicle()
    vc = VehicleClock(svc, 1.0)
    for i in range(STARTUP_SYNCS):
        assert not vc.ready
        svc.tick(100.0)
        assert vc.syncs == i + 1
    assert vc.ready
    for _ in range(8):  # 0.8 s more at the loop's rate: not due yet
        svc.tick(100.0)
    assert svc.exchanges == STARTUP_SYNCS
    svc.tick(300.0)  # 1 s after the last exchange
    assert svc.exchanges == STARTUP_SYNCS + 1 and vc.syncs == STARTUP_SYNCS + 1


def test_round_trips_and_offset_on_the_injected_clock() -> None:
    """The round trip is measured on the service's clock; the stats carry the estimate."""
    svc = FakeVehicle()
    vc = VehicleClock(svc, 1.0)
    svc.tick(100.0)
    assert vc.rtt_ns() == RTT_NS
    st = vc.stats()
    assert st.synced and st.offset_ms == pytest.approx(OFFSET_NS / MS)
    assert st.rtt_ms == pytest.approx(RTT_NS / MS) and st.samples == 1 and st.syncs == 1
    assert st.uncertainty_ms is not None and st.uncertainty_ms >= RTT_NS / MS / 2


def test_a_failed_exchange_counts_nothing() -> None:
    """No reply: no sync counted, no round trip kept, and the start-up exchanges go on."""
    svc = FakeVehicle()
    svc.answering = False
    vc = VehicleClock(svc, 1.0)
    svc.tick(100.0)
    svc.tick(100.0)
    assert vc.syncs == 0 and vc.estimate is None and svc.exchanges == 2
    svc.answering = True
    svc.tick(100.0)
    assert vc.syncs == 1 and vc.rtt_ns() == RTT_NS


class AsymmetricVehicle(FakeVehicle):
    """Exchanges whose uplink takes UP_NS and downlink the rest of RTT_NS."""

    UP_NS = 3 * MS

    def sync_clock(self, estimator: OffsetEstimator, *, timeout_s: float = 0.5) -> bool:
        self.exchanges += 1
        t1 = self.clock.now_ns()
        self.clock.advance(RTT_NS)
        remote = t1 + self.UP_NS + OFFSET_NS
        return estimator.add(t1, remote, remote, self.clock.now_ns())


def test_offset_error_against_the_truth() -> None:
    """With the vehicle's true clock given, the stats show estimate minus truth (half the
    asymmetry here) and its largest size once ready; without it, None."""
    from services.common.clock import SkewedClock

    svc = AsymmetricVehicle()
    truth = SkewedClock(offset_ns=OFFSET_NS, drift_ppm=0.0, epoch_ns=0)  # mono = FakeClock
    vc = VehicleClock(svc, 1.0, truth=truth)
    plain = VehicleClock(FakeVehicle(), 1.0)
    for _ in range(STARTUP_SYNCS + 2):
        svc.tick(100.0)
    st = vc.stats()
    half_asym_ms = (AsymmetricVehicle.UP_NS - (RTT_NS - AsymmetricVehicle.UP_NS)) / 2 / MS
    assert st.offset_error_ms == pytest.approx(half_asym_ms, abs=1e-6)
    assert st.offset_error_max_ms == pytest.approx(half_asym_ms, abs=1e-6)
    assert plain.stats().offset_error_ms is None and plain.stats().offset_error_max_ms is None
