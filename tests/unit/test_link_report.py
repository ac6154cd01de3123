"""The pure figures of a flight over a link: hold timelines, outages on the flight's time,
percentiles and loss."""

from __future__ import annotations

import pytest

from dkb_common.sim.link_report import (
    HoldTimeline,
    Percentiles,
    holds_report,
    loss_pct,
    outages_in_flight,
    union_s,
)

S = 1_000_000_000


def _timeline(*obs: tuple[float, str]) -> HoldTimeline:
    tl = HoldTimeline(source="joystick")
    for t_s, reason in obs:
        tl = tl.observe(int(t_s * S), reason)
    return tl


@pytest.mark.parametrize(
    ("obs", "want"),
    [
        ([], []),
        ([(1.0, ""), (2.0, "")], []),  # never held
        ([(1.0, "state stale"), (1.5, "state stale"), (2.0, "")],
         [(1.0, 2.0, "state stale", ["state stale"])]),
        # a change of reason within a hold keeps it one hold, the first reason its reason
        ([(1.0, "state stale"), (1.2, "boundary stale"), (1.4, "state stale"), (3.0, "")],
         [(1.0, 3.0, "state stale", ["state stale", "boundary stale"])]),
        ([(1.0, "a"), (2.0, ""), (3.0, "b")],  # the last hold is still open: ends at t1
         [(1.0, 2.0, "a", ["a"]), (3.0, 10.0, "b", ["b"])]),
    ],
)
def test_hold_timeline(obs: list[tuple[float, str]],
                       want: list[tuple[float, float, str, list[str]]]) -> None:
    """Observations in time order become holds with their reasons; an open one ends at t1."""
    got = holds_report([_timeline(*obs)], t0_ns=0, t1_ns=10 * S)
    assert [(h["start_s"], h["end_s"], h["reason"], h["reasons"]) for h in got] == [
        (a, b, f"joystick: {r}", [f"joystick: {x}" for x in rs]) for a, b, r, rs in want
    ]


def test_holds_report_clips_to_the_flight_and_merges_sources_by_start() -> None:
    """Holds that ended before t0 go; one running at t0 starts at 0; sources interleave."""
    js = _timeline((0.5, "vehicle clock not synced"), (1.0, ""), (1.5, "starting"), (3.0, ""),
                   (6.0, "state stale"), (6.5, ""))
    ex = HoldTimeline(source="velocity_executor").observe(4 * S, "no fresh set point") \
        .observe(5 * S, "")
    got = holds_report([js, ex], t0_ns=2 * S, t1_ns=10 * S)
    assert [(h["start_s"], h["end_s"], h["reason"]) for h in got] == [
        (0.0, 1.0, "joystick: starting"),
        (2.0, 3.0, "velocity_executor: no fresh set point"),
        (4.0, 4.5, "joystick: state stale"),
    ]


@pytest.mark.parametrize(
    ("spans", "epoch_s", "want"),
    [
        ([(20.0, 22.0)], 0.0, [(20.0, 22.0)]),
        ([(20.0, 22.0)], -5.0, [(15.0, 17.0)]),  # the link started 5 s before the flight
        ([(2.0, 8.0)], -5.0, [(0.0, 3.0)]),  # clipped at the flight's start
        ([(28.0, 40.0)], 0.0, [(28.0, 30.0)]),  # and at its end
        ([(1.0, 3.0), (40.0, 41.0)], -5.0, []),  # before and after the flight
    ],
)
def test_outages_in_flight(spans: list[tuple[float, float]], epoch_s: float,
                           want: list[tuple[float, float]]) -> None:
    """The link's outage spans move to the flight's time axis and are clipped to it."""
    t0 = 100 * S
    got = outages_in_flight(spans, epoch_ns=t0 + int(epoch_s * S), t0_ns=t0, t1_ns=t0 + 30 * S)
    assert got == want


def test_percentiles_in_ms() -> None:
    """p50, p99 and max of nanosecond samples in ms; none without samples."""
    p = Percentiles.of_ns([i * 1e6 for i in range(1, 101)])
    assert (p.n, p.p50_ms, p.max_ms) == (100, 50.5, 100.0)
    assert p.p99_ms == pytest.approx(99.01)
    assert Percentiles.of_ns([]).as_report() == {"n": 0, "p50_ms": None, "p99_ms": None,
                                                 "max_ms": None}


@pytest.mark.parametrize(
    ("spans", "want"),
    [([], 0.0), ([(1.0, 2.0)], 1.0), ([(1.0, 3.0), (2.0, 4.0)], 3.0),
     ([(5.0, 6.0), (1.0, 2.0), (1.5, 1.8)], 2.0), ([(0.0, 10.0), (2.0, 3.0)], 10.0)],
)
def test_union_s(spans: list[tuple[float, float]], want: float) -> None:
    """Overlapping spans count once."""
    assert union_s(spans) == pytest.approx(want)


def test_loss_pct() -> None:
    """Lost units per offered unit in percent, None when nothing was offered."""
    assert loss_pct(units_in=200, lost=10) == 5.0
    assert loss_pct(units_in=0, lost=0) is None
