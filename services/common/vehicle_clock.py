"""The vehicle clock as a base-station service sees it: the offset estimate, kept fresh by
NTP-style exchanges with the vehicle's `clock` queryable on a `clock` loop of the service."""

from __future__ import annotations

import statistics
from collections import deque
from collections.abc import Callable
from typing import Protocol

from dkb_common.core.timesync import OffsetEstimate, OffsetEstimator
from dkb_common.wire.status import ClockStats
from services.common.clock import Clock, true_offset_ns

SYNC_POLL_HZ = 10.0  # the clock loop's rate; exchanges happen every period_s
STARTUP_SYNCS = 10  # exchanges made back to back at start (one per clock loop tick): the
# estimate a flight starts on has seen 10 round trips (1 s on a quiet link)
SYNC_TIMEOUT_S = 1.5  # an exchange without a reply this long is lost (WiFi RTTs reach 1 s)
RTT_WINDOW = 9  # round trips the median is taken over
WINDOW = 256  # exchanges the estimator keeps (about 50 s at the default 0.2 s period)
MAX_AGE_NS = 120_000_000_000


class SyncingService(Protocol):
    """What VehicleClock needs of its service (services.runtime.Service has it)."""

    @property
    def clock(self) -> Clock: ...

    def every(self, hz: float, fn: Callable[[int], None], name: str | None = None) -> object: ...

    def sync_clock(self, estimator: OffsetEstimator, *, timeout_s: float) -> bool:
        """One exchange with the vehicle's `clock` queryable; True if a sample was added."""
        ...


class VehicleClock:
    """The vehicle clock's offset, kept fresh by a `clock` loop on the service.

    Exchanges run back to back at start, then every `period_s`, all timed on the service's
    clock. `estimate` is replaced by the loop after each exchange (read it from any thread;
    the estimator itself is not thread-safe). `rtt_ns()` is the median round trip of the last
    exchanges.
    """

    def __init__(self, svc: SyncingService, period_s: float, *,
                 truth: Clock | None = None) -> None:
        """`truth` (sim only): the vehicle's host clock, for the estimate's error in stats."""
        self.svc = svc
        self.period_ns = int(period_s * 1e9)
        # a long window: the rate is fitted over it, so drift does not age the estimate
        self.estimator = OffsetEstimator(window=WINDOW, max_age_ns=MAX_AGE_NS)
        self.estimate: OffsetEstimate | None = None
        self.syncs = 0
        self.truth = truth
        self.error_max_ns: int | None = None  # largest |error| once ready
        self._rtts_ns: deque[int] = deque(maxlen=RTT_WINDOW)
        self._rtt_median_ns: float | None = None  # of _rtts_ns, kept by the clock loop
        self._last_ns: int | None = None
        svc.every(SYNC_POLL_HZ, self._tick, name="clock")

    @property
    def ready(self) -> bool:
        """An estimate exists and the start-up exchanges are done."""
        return self.estimate is not None and self.syncs >= STARTUP_SYNCS

    def rtt_ns(self) -> float:
        """The median round trip of the last exchanges (cheap: the joystick's tick reads it)."""
        med = self._rtt_median_ns
        if med is not None:
            return med
        est = self.estimate
        return float(est.rtt_ns) if est is not None else 0.0

    def stats(self) -> ClockStats:
        est = self.estimate
        if est is None:
            return ClockStats(synced=False, offset_ms=None, rtt_ms=None, uncertainty_ms=None,
                              samples=0, syncs=self.syncs)
        err, err_max = self.error_at_ns(self.svc.clock.now_ns()), self.error_max_ns
        return ClockStats(
            synced=True,
            offset_ms=est.offset_ns / 1e6,
            rtt_ms=self.rtt_ns() / 1e6,
            uncertainty_ms=est.uncertainty_ns / 1e6,
            samples=est.samples,
            syncs=self.syncs,
            drift_ppm=est.drift_ppm if est.drift_ppm != 0.0 else None,
            offset_error_ms=None if err is None else err / 1e6,
            offset_error_max_ms=None if err_max is None else err_max / 1e6,
        )

    def _tick(self, now_ns: int) -> None:
        self._note_error(self.svc.clock.now_ns())
        due = self._last_ns is None or self.syncs < STARTUP_SYNCS or (
            now_ns - self._last_ns >= self.period_ns
        )
        if not due:
            return
        self._last_ns = now_ns
        clock = self.svc.clock
        t0 = clock.now_ns()
        if self.svc.sync_clock(self.estimator, timeout_s=SYNC_TIMEOUT_S):
            self.syncs += 1
            self._rtts_ns.append(clock.now_ns() - t0)
            self._rtt_median_ns = float(statistics.median(self._rtts_ns))
        now = clock.now_ns()
        self.estimate = self.estimator.estimate(now)
        self._note_error(now)

    def _note_error(self, now_ns: int) -> None:
        err = self.error_at_ns(now_ns)
        if err is not None and self.ready:
            self.error_max_ns = max(abs(err), self.error_max_ns or 0)

    def error_at_ns(self, local_ns: int) -> int | None:
        """Sim only: the estimate's vehicle time at `local_ns` minus the true one (None: no
        truth or no estimate)."""
        est = self.estimate
        if self.truth is None or est is None:
            return None
        return est.offset_at_ns(local_ns) - true_offset_ns(self.svc.clock, self.truth, local_ns)
