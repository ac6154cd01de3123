"""The one `Clock` type: monotonic nanoseconds and a stoppable wait. Tests pass `FakeClock`;
a simulated separate host reads a `SkewedClock`.

A wait without `spin_ns` (every loop but the fast ones) is one wait on the stop event: one
wake-up, a stop ends it at once, the deadline met to tens of microseconds. With `spin_ns`
(the 1 kHz loops) it sleeps in `time.sleep` (clock_nanosleep on Linux, a few tens of us
late), wakes that long before the deadline and spins the rest: a deadline met to about a
microsecond for a few per cent of a core. Such a wait longer than `EVENT_WAIT_NS` first
sleeps on the stop event, so a stop ends it at once; a shorter one ends at its deadline (at
most `EVENT_WAIT_NS` after a stop).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol

MAX_DRIFT_PPM = 10_000.0  # a simulated host clock's drift limit
EVENT_WAIT_NS = 5_000_000  # longer waits sleep on the stop event
EVENT_MARGIN_NS = 2_000_000  # and leave this much to the precise sleep after it


class Clock(Protocol):
    """Monotonic time in ns and a wait that a stop event cuts short."""

    def now_ns(self) -> int: ...

    def wait_until_ns(self, deadline_ns: int, stop: threading.Event, spin_ns: int = 0) -> None:
        ...


def wait_mono_until_ns(deadline_ns: int, stop: threading.Event, spin_ns: int = 0) -> None:
    """Wait until the monotonic clock reads `deadline_ns`: without `spin_ns` on the stop event
    alone; with it event, sleep, then spin `spin_ns`."""
    if spin_ns <= 0:
        while (left := deadline_ns - time.monotonic_ns()) > 0:  # never ends early
            if stop.wait(left / 1e9):
                return
        return
    remaining = deadline_ns - time.monotonic_ns()
    if remaining > EVENT_WAIT_NS:
        if stop.wait((remaining - EVENT_MARGIN_NS) / 1e9):
            return
        remaining = deadline_ns - time.monotonic_ns()
    if remaining > spin_ns:
        time.sleep((remaining - spin_ns) / 1e9)
    while time.monotonic_ns() < deadline_ns:
        pass


class MonotonicClock:
    """The host's monotonic clock (the time base of every `stamp_ns` this host writes)."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def wait_until_ns(self, deadline_ns: int, stop: threading.Event, spin_ns: int = 0) -> None:
        wait_mono_until_ns(deadline_ns, stop, spin_ns)


MONOTONIC = MonotonicClock()


class FakeClock:
    """A clock that moves only when told (`advance`) or when a loop waits on it."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now = start_ns
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        with self._lock:
            return self._now

    def advance(self, dt_ns: int) -> None:
        with self._lock:
            self._now += dt_ns

    def set_ns(self, t_ns: int) -> None:
        with self._lock:
            self._now = t_ns

    def wait_until_ns(self, deadline_ns: int, stop: threading.Event, spin_ns: int = 0) -> None:
        with self._lock:
            self._now = max(self._now, deadline_ns)


class SkewedClock:
    """The monotonic clock of a simulated separate host: offset and drift from this one's.

    host_ns = mono_ns + offset_ns + (mono_ns - epoch_ns) * drift_ppm * 1e-6, where mono_ns is
    this machine's monotonic clock and `epoch_ns` a monotonic instant every process of the
    simulated host shares, so that they all read the same host clock. Sim only: a real host
    has its own clock and uses `MONOTONIC`.
    """

    def __init__(self, *, offset_ns: int, drift_ppm: float, epoch_ns: int) -> None:
        if not (math.isfinite(drift_ppm) and abs(drift_ppm) <= MAX_DRIFT_PPM):
            raise ValueError(f"drift_ppm: {drift_ppm!r} not in [-{MAX_DRIFT_PPM}, "
                             f"{MAX_DRIFT_PPM}]")
        if epoch_ns < 0:
            raise ValueError(f"epoch_ns: must be >= 0, got {epoch_ns}")
        self.offset_ns = int(offset_ns)
        self.drift_ppm = float(drift_ppm)
        self.epoch_ns = int(epoch_ns)
        self._rate = self.drift_ppm * 1e-6
        now = self.now_ns()
        if now < 0:
            raise ValueError(
                f"offset_s: {self.offset_ns / 1e9:g} puts the host clock before 0 "
                f"(it would read {now} ns; this machine's monotonic clock is at "
                f"{time.monotonic_ns()} ns)"
            )

    def at_mono_ns(self, mono_ns: int) -> int:
        """This host clock when the machine's monotonic clock reads `mono_ns`."""
        return mono_ns + self.offset_ns + round((mono_ns - self.epoch_ns) * self._rate)

    def mono_at_ns(self, host_ns: int) -> int:
        """The machine's monotonic time when this host clock reads `host_ns` (the inverse)."""
        return self.epoch_ns + math.ceil((host_ns - self.offset_ns - self.epoch_ns)
                                         / (1.0 + self._rate))

    def now_ns(self) -> int:
        return self.at_mono_ns(time.monotonic_ns())

    def wait_until_ns(self, deadline_ns: int, stop: threading.Event, spin_ns: int = 0) -> None:
        wait_mono_until_ns(self.mono_at_ns(deadline_ns), stop, spin_ns)


def host_clock(*, offset_s: float, drift_ppm: float, epoch_ns: int) -> Clock:
    """The clock a host with this offset and drift reads (`MONOTONIC` when both are 0)."""
    if offset_s == 0.0 and drift_ppm == 0.0:
        return MONOTONIC
    return SkewedClock(offset_ns=round(offset_s * 1e9), drift_ppm=drift_ppm, epoch_ns=epoch_ns)


def true_offset_ns(local: Clock, remote: Clock, local_ns: int) -> int:
    """remote - local at the instant `local` reads `local_ns`, both clocks of this machine
    (MONOTONIC or SkewedClock): what an offset estimate should find (sim only)."""
    mono = local.mono_at_ns(local_ns) if isinstance(local, SkewedClock) else local_ns
    remote_ns = remote.at_mono_ns(mono) if isinstance(remote, SkewedClock) else mono
    return remote_ns - local_ns
