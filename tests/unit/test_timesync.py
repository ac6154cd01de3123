"""NTP-style offset estimation with a fake network and skewed clocks."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from dkb_common.core.timesync import ClockSample, OffsetEstimator, make_reply
from dkb_common.wire.messages import ClockSyncRequest

MS = 1_000_000


@dataclass
class FakeClock:
    """A remote clock: remote = offset + (1 + skew) * true time."""

    offset_ns: int
    skew: float = 0.0

    def at(self, true_ns: int) -> int:
        return self.offset_ns + round((1.0 + self.skew) * true_ns)


def exchange(
    est: OffsetEstimator, remote: FakeClock, t_true: int, up_ns: int, down_ns: int, proc_ns: int
) -> None:
    """One exchange at true time t_true; the local clock reads true time."""
    t1 = t_true
    t2 = remote.at(t_true + up_ns)
    t3 = remote.at(t_true + up_ns + proc_ns)
    t4 = t_true + up_ns + proc_ns + down_ns
    assert est.add(t1, t2, t3, t4)


@pytest.mark.parametrize(
    ("t1", "t2", "t3", "t4", "rtt", "offset"),
    [
        (0, 100, 100, 0, 0, 100),  # no delay
        (0, 1_005, 1_006, 11, 10, 1_000),  # symmetric 5 ns each way, 1 ns processing
        (0, 1_009, 1_009, 10, 10, 1_004),  # asymmetric: 9 up, 1 down -> error 4 = rtt/2 - 1
        (1_000, 500, 600, 1_300, 200, -600),  # remote behind
    ],
)
def test_sample_formulas(t1: int, t2: int, t3: int, t4: int, rtt: int, offset: int) -> None:
    """rtt = (t4 - t1) - (t3 - t2) and offset = ((t2 - t1) + (t3 - t4)) / 2."""
    s = ClockSample(t1_ns=t1, t2_ns=t2, t3_ns=t3, t4_ns=t4)
    assert s.rtt_ns == rtt
    assert s.offset_ns == offset


@pytest.mark.parametrize(
    ("t1", "t2", "t3", "t4"),
    [(10, 0, 0, 5), (0, 10, 5, 20), (0, 0, 100, 10)],
)
def test_inconsistent_samples_rejected(t1: int, t2: int, t3: int, t4: int) -> None:
    """t4 < t1, t3 < t2 or a negative round trip are refused and counted."""
    est = OffsetEstimator()
    assert not est.add(t1, t2, t3, t4)
    assert est.rejected == 1
    assert est.estimate(t4) is None


@pytest.mark.parametrize(
    ("offset_ns", "delays"),
    [
        (0, [(1 * MS, 1 * MS)]),
        (5_000 * MS, [(3 * MS, 1 * MS), (1 * MS, 1 * MS), (20 * MS, 2 * MS)]),
        (-123_456_789, [(10 * MS, 30 * MS), (2 * MS, 2 * MS), (50 * MS, 50 * MS)]),
        (10**18, [(7 * MS, 0), (0, 7 * MS)]),
    ],
)
def test_min_rtt_sample_wins(offset_ns: int, delays: list[tuple[int, int]]) -> None:
    """The estimate comes from the minimum-RTT exchange and is within its rtt/2 bound."""
    est = OffsetEstimator(max_drift_ppm=0.0)
    remote = FakeClock(offset_ns)
    for i, (up, down) in enumerate(delays):
        exchange(est, remote, 1_000 * MS + i * 100 * MS, up, down, proc_ns=50_000)
    now = 2_000 * MS
    e = est.estimate(now)
    assert e is not None
    best_up, best_down = min(reversed(delays), key=lambda d: d[0] + d[1])  # ties: newest
    assert e.rtt_ns == best_up + best_down
    assert e.offset_ns == offset_ns + (best_up - best_down) // 2
    assert abs(e.offset_ns - offset_ns) <= e.uncertainty_ns
    assert e.uncertainty_ns <= e.rtt_ns // 2 + 1
    assert e.samples == len(delays)
    assert e.to_local_ns(remote.at(now)) == pytest.approx(now, abs=e.uncertainty_ns)
    assert e.to_remote_ns(now) == pytest.approx(remote.at(now), abs=e.uncertainty_ns)


def test_outliers_do_not_move_estimate() -> None:
    """Exchanges delayed by congestion (large RTT) leave the estimate alone."""
    est = OffsetEstimator(max_drift_ppm=0.0)
    remote = FakeClock(42 * MS)
    exchange(est, remote, 0, 1 * MS, 1 * MS, 0)
    for i in range(1, 20):
        exchange(est, remote, i * 100 * MS, 200 * MS, 1 * MS, 0)  # queued uplink
    e = est.estimate(2_100 * MS)
    assert e is not None and e.offset_ns == 42 * MS and e.rtt_ns == 2 * MS


def test_window_slides() -> None:
    """Only the last `window` samples count: an old good sample drops out."""
    est = OffsetEstimator(window=4, max_drift_ppm=0.0)
    remote = FakeClock(0)
    exchange(est, remote, 0, 1 * MS, 1 * MS, 0)
    for i in range(1, 5):
        exchange(est, remote, i * MS * 100, 10 * MS, 10 * MS, 0)
    e = est.estimate(600 * MS)
    assert e is not None and e.rtt_ns == 20 * MS and e.samples == 4


def test_old_samples_expire() -> None:
    """Samples older than max_age_ns are ignored; with none left there is no estimate."""
    est = OffsetEstimator(max_age_ns=1_000 * MS)
    exchange(est, FakeClock(0), 0, 1 * MS, 1 * MS, 0)
    assert est.estimate(500 * MS) is not None
    assert est.estimate(1_500 * MS) is None


def test_out_of_order_sample_rejected() -> None:
    """An exchange that started before the newest one is refused."""
    est = OffsetEstimator()
    exchange(est, FakeClock(0), 1_000, 10, 10, 0)
    assert not est.add(500, 510, 510, 520)
    assert est.rejected == 1


@pytest.mark.parametrize("skew", [50e-6, -50e-6, 100e-6])
def test_skewed_clock_tracked_within_bound(skew: float) -> None:
    """With a drifting remote clock the estimate stays within its reported uncertainty."""
    est = OffsetEstimator(window=8, max_drift_ppm=abs(skew) * 1e6 * 1.01)
    remote = FakeClock(3_000 * MS, skew=skew)
    for i in range(200):  # one exchange per second for 200 s, delays 1..4 ms
        up = (1 + i % 4) * MS
        exchange(est, remote, i * 1_000 * MS, up, 2 * MS, 100_000)
        now = i * 1_000 * MS + 10 * MS
        e = est.estimate(now)
        assert e is not None
        true_offset = remote.at(now) - now
        assert abs(e.offset_ns - true_offset) <= e.uncertainty_ns


def test_drift_prefers_fresh_sample() -> None:
    """With drift allowed, a slightly worse but much newer sample beats an old best one."""
    est = OffsetEstimator(max_drift_ppm=100.0, max_age_ns=None)
    remote = FakeClock(0)
    exchange(est, remote, 0, 1 * MS, 1 * MS, 0)  # rtt 2 ms
    exchange(est, remote, 100_000 * MS, 2 * MS, 2 * MS, 0)  # rtt 4 ms, 100 s later
    e = est.estimate(100_010 * MS)
    assert e is not None and e.rtt_ns == 4 * MS


def test_reply_round_trip() -> None:
    """make_reply echoes seq and t1; add_reply accepts it and refuses a mismatched one."""
    req = ClockSyncRequest(source="base/boundary", seq=5, t1_ns=1_000)
    rep = make_reply(req, source="uav1/clock", t2_ns=9_000, t3_ns=9_010)
    est = OffsetEstimator()
    assert est.add_reply(req, rep, t4_ns=1_030)
    other = ClockSyncRequest(source="base/boundary", seq=6, t1_ns=1_000)
    assert not est.add_reply(other, rep, t4_ns=1_040)
    e = est.estimate(1_040)
    assert e is not None and e.rtt_ns == 20 and e.offset_ns == 7_990


@pytest.mark.parametrize("kwargs", [{"window": 0}, {"max_age_ns": 0}, {"max_drift_ppm": -1.0},
                                    {"max_rate_ppm": 0.0}])
def test_estimator_rejects_bad_settings(kwargs: dict[str, float]) -> None:
    """Bad window, age or drift settings are refused with the parameter's name."""
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        OffsetEstimator(**kwargs)  # type: ignore[arg-type]


def _jittery_run(skew: float, *, seconds: int, up_ns: int, down_ns: int, seed: int = 3,
                 jitter_ns: int = 2 * MS, **kwargs: float) -> list[tuple[int, int, int]]:
    """One exchange a second against a drifting remote, with jitter and 5 % spikes of 150 ms
    in each direction; (now, estimate error, uncertainty) after each."""
    import random

    rng = random.Random(seed)
    est = OffsetEstimator(window=64, max_age_ns=120_000 * MS,  # type: ignore[arg-type]
                          **{"max_rate_ppm": max(500.0, 2e6 * abs(skew)), **kwargs})
    remote = FakeClock(1_000_000 * MS, skew=skew)
    out = []
    for i in range(seconds):
        up = up_ns + rng.randrange(0, jitter_ns) + (150 * MS if rng.random() < 0.05 else 0)
        down = down_ns + rng.randrange(0, jitter_ns) + (150 * MS if rng.random() < 0.05 else 0)
        exchange(est, remote, i * 1_000 * MS, up, down, 50_000)
        now = i * 1_000 * MS + 500 * MS
        e = est.estimate(now)
        assert e is not None
        out.append((now, e.to_remote_ns(now) - remote.at(now), e.uncertainty_ns))
    return out


@pytest.mark.parametrize("jitter_ms", [2, 10])
@pytest.mark.parametrize("skew", [100e-6, -100e-6, 1000e-6])
@pytest.mark.parametrize(("up_ms", "down_ms"), [(40, 40), (50, 30), (30, 50)])
def test_drift_is_fitted_and_followed(skew: float, up_ms: int, down_ms: int,
                                      jitter_ms: int) -> None:
    """Once the window holds 30 exchanges (the least jitter of each direction among them is
    what is left), the error stays within 1 ms + half the asymmetry and within the reported
    uncertainty + half the asymmetry."""
    run = _jittery_run(skew, seconds=180, up_ns=up_ms * MS, down_ns=down_ms * MS,
                       jitter_ns=jitter_ms * MS)
    half_asym = abs(up_ms - down_ms) * MS / 2
    late = run[30:]
    assert max(abs(err) for _, err, _ in late) <= 1 * MS + half_asym
    assert all(abs(err) <= unc + half_asym for _, err, unc in late)


def test_drift_estimate_and_extrapolation() -> None:
    """The estimate carries the rate: to_remote_ns a second later is still right."""
    est = OffsetEstimator(window=64, max_age_ns=None)
    remote = FakeClock(7 * MS, skew=200e-6)
    for i in range(30):
        exchange(est, remote, i * 1_000 * MS, 1 * MS, 1 * MS, 0)
    e = est.estimate(30_000 * MS)
    assert e is not None and e.drift_ppm == pytest.approx(200.0, abs=1.0)
    later = 31_000 * MS
    assert e.to_remote_ns(later) == pytest.approx(remote.at(later), abs=20_000)
    assert e.to_local_ns(remote.at(later)) == pytest.approx(later, abs=20_000)


def test_without_the_fit_an_old_best_sample_goes_stale() -> None:
    """What the fit is for: the minimum-RTT choice alone (fit disabled) strays past 1 ms +
    half the asymmetry under 100 ppm over a link with 10 ms of jitter each way."""
    run = _jittery_run(100e-6, seconds=180, up_ns=50 * MS, down_ns=30 * MS,
                       jitter_ns=10 * MS, rate_span_ns=10**15)
    assert max(abs(err) for _, err, _ in run[30:]) > 1 * MS + 10 * MS
