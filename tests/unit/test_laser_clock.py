"""LaserClock: scan stamps follow a drifting sensor timer, against a simulated skewed sensor."""

from __future__ import annotations

import random

import pytest

from dkb_common.core.laser_reader import LaserClock, laser_clock_stamp, laser_clock_synced
from dkb_common.core.timesync import fit_line
from dkb_common.protocols.scip import ClockMap, ClockSample, estimate_clock

MS = 1_000_000
PERIOD_NS = 60_000_000_000 // 2100  # DKB_SIM_LASER: 35 Hz
SWEEP_NS = PERIOD_NS * 1081 // 1440  # step 0 to the frame leaving: 1081 of 1440 steps


class SkewedSensor:
    """A sensor timer that runs (1 + skew) times as fast as the host, from `offset_ms`."""

    def __init__(self, skew_ppm: float, offset_ms: int = 123_456) -> None:
        self.rate = 1.0 + skew_ppm * 1e-6
        self.offset_ms = offset_ms

    def timer_ms(self, host_ns: int) -> int:
        return self.offset_ms + int(host_ns * self.rate) // MS

    def tm_sync(self, host_ns: int, rtt_ns: int = 200_000) -> ClockMap:
        """What a TM1 exchange at host_ns gives (the timer read half way)."""
        s = ClockSample(send_ns=host_ns, sensor_ms=self.timer_ms(host_ns + rtt_ns // 2),
                        receive_ns=host_ns + rtt_ns)
        return estimate_clock([s])


def fly(sensor: SkewedSensor, *, seconds: float, tm: bool, resync_s: float = 60.0,
        seed: int = 1) -> list[tuple[int, int, int, int]]:
    """(true start, stamp, receive, old TM-map stamp) of every scan."""
    rng = random.Random(seed)
    lc = LaserClock()
    cmap = sensor.tm_sync(0)
    if tm:
        lc = laser_clock_synced(lc, cmap)
    out = []
    next_sync = resync_s
    for k in range(1, int(seconds * 1e9 / PERIOD_NS)):
        t = k * PERIOD_NS
        if tm and t / 1e9 >= next_sync:  # a re-sync moves the TM map, not the stamps
            cmap = sensor.tm_sync(t - 5 * MS)
            lc = laser_clock_synced(lc, cmap)
            next_sync += resync_s
        jitter = rng.randrange(0, 300_000) + (5 * MS if rng.random() < 0.05 else 0)
        receive = t + SWEEP_NS + jitter
        x = sensor.timer_ms(t)
        old = cmap.host_ns(x + 0.5) if tm else receive
        stamp, lc = laser_clock_stamp(lc, x, receive, mapped_ns=old)
        out.append((t, stamp, receive, old))
    return out


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("skew_ppm", [3000.0, -3000.0, 100.0, 0.0, 10_000.0, -10_000.0])
def test_tm_stamps_follow_the_skew(skew_ppm: float, seed: int) -> None:
    """Over 120 s with a re-sync each minute, no stamp after its frame was read, and every
    one within 2 ms of the truth from 2 s on (the timer's 1 ms tick, at the TM exchange and
    at the scan, is 1 ms of it)."""
    scans = fly(SkewedSensor(skew_ppm), seconds=120.0, tm=True, seed=seed)
    assert all(stamp < receive for _, stamp, receive, _ in scans)
    errors = [abs(stamp - t) for t, stamp, _, _ in scans if t > 2e9]
    assert max(errors) <= 2 * MS, max(errors) / MS


def test_old_tm_map_alone_stamps_scans_in_the_future() -> None:
    """The case the tracker is for: at 3000 ppm the TM map alone puts scans after their
    arrival within about 7 s (a 21 ms sweep / 3 ms per s)."""
    scans = fly(SkewedSensor(3000.0), seconds=20.0, tm=True)
    future = [t for t, _, receive, old in scans if old > receive]
    assert future and min(future) < 8e9


@pytest.mark.parametrize("skew_ppm", [3000.0, -3000.0])
def test_passive_stamps_follow_the_skew(skew_ppm: float) -> None:
    """Without TM the stamps are the arrival envelope: late by the sweep, never after arrival,
    and not drifting away."""
    scans = fly(SkewedSensor(skew_ppm), seconds=60.0, tm=False)
    assert all(stamp <= receive for _, stamp, receive, _ in scans)
    lags = [stamp - t - SWEEP_NS for t, stamp, _, _ in scans if t > 2e9]
    assert max(lags) - min(lags) <= 1.5 * MS


@pytest.mark.parametrize("skew_ppm", [3000.0, -250.0])
def test_skew_estimate(skew_ppm: float) -> None:
    """The tracked rate of the sensor timer within 20 ppm after 30 s."""
    sensor = SkewedSensor(skew_ppm)
    lc = laser_clock_synced(LaserClock(), sensor.tm_sync(0))
    assert lc.skew_ppm is None
    for k in range(1, 30 * 35):
        t = k * PERIOD_NS
        _, lc = laser_clock_stamp(lc, sensor.timer_ms(t), t + SWEEP_NS, mapped_ns=t)
    assert lc.skew_ppm == pytest.approx(skew_ppm, abs=20.0)


def test_timer_going_back_restarts_the_envelope() -> None:
    """A timer that jumps back (a rebooted sensor) drops the old envelope."""
    lc = LaserClock()
    for x in (1000, 2000, 3000):
        _, lc = laser_clock_stamp(lc, x, x * MS + 20 * MS, mapped_ns=0)
    assert len(lc.envelope) == 3
    _, lc = laser_clock_stamp(lc, 10, 4000 * MS, mapped_ns=0)
    assert lc.envelope == ((10, 4000 * MS - 10 * MS),)


@pytest.mark.parametrize("kwargs", [{"bucket_ms": 0}, {"buckets": 1}])
def test_laser_clock_rejects_bad_settings(kwargs: dict[str, int]) -> None:
    """Bad bucket settings are refused with the field's name."""
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        LaserClock(**kwargs)  # type: ignore[arg-type]


def test_line_is_fitted_through_the_complete_buckets_after_every_scan() -> None:
    """The line is fitted again only when a bucket completes; after every scan it is still the
    fit through the complete buckets (jitter, a late scan, a timer that restarts)."""
    rng = random.Random(3)
    lc = LaserClock()
    x = 5_000
    for k in range(400):
        x = 100 if k == 250 else x + rng.randrange(20, 40)  # k = 250: the timer restarts
        _, lc = laser_clock_stamp(lc, x, x * MS + rng.randrange(0, 3 * MS), mapped_ns=0)
        done = lc.envelope[:-1]
        want = fit_line([(float(a), float(r)) for a, r in done]) if len(done) >= 3 else None
        assert lc.line == want
