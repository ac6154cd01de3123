"""The flight record with a vehicle clock that drifts against the recorder's: the series stay
on the recorder's clock (a constant offset would spread them by the drift)."""

from __future__ import annotations

import random

import numpy as np
import pytest

from dkb_common.flight_record import clock_maps, clock_offsets, series
from dkb_common.wire.messages import Record
from tests.unit.test_flight_record import setpoint, truth

S = 1_000_000_000
BASE_T0 = 50 * S  # the flight start on the recorder's clock
DRIFT = 100e-6


def _drifting_record(seconds: int = 120) -> list[tuple[int, str, Record]]:
    """Truth at 100 Hz stamped on a vehicle clock 1000 s ahead and 100 ppm fast, arriving
    after 2..30 ms; set points at 50 Hz on the recorder's clock, 1..5 ms."""
    rng = random.Random(4)
    out: list[tuple[int, str, Record]] = []
    for i in range(seconds * 100):
        t_rec = BASE_T0 + i * 10_000_000  # when it was measured, recorder's clock
        m = truth(0.0, 1.0)
        stamp = 1000 * S + t_rec + round((t_rec - BASE_T0) * DRIFT)
        out.append((t_rec + rng.randrange(2_000_000, 30_000_000), "dkb/f/v/sim/truth",
                    type(m)(**{**m.__dict__, "stamp_ns": stamp})))
    for i in range(seconds * 50):
        sp = setpoint(0.0, False)
        stamp = BASE_T0 + i * 20_000_000
        out.append((stamp + rng.randrange(1_000_000, 5_000_000), "dkb/f/v/cmd/velocity",
                    type(sp)(**{**sp.__dict__, "stamp_ns": stamp})))
    return sorted(out, key=lambda e: e[0])


def test_drifting_vehicle_clock_is_mapped_with_its_rate() -> None:
    """Each truth time within 1 ms of when it was measured (a constant offset: 10 ms off);
    the rate found within 5 ppm."""
    msgs = _drifting_record()
    maps = clock_maps(msgs)
    assert maps["v1/vehicle_sim"].rate == pytest.approx(-DRIFT, abs=5e-6)
    s = series(msgs, t0_ns=BASE_T0, k1=0.1)
    true_t = np.arange(len(s.truth_t)) * 0.01
    assert np.abs(s.truth_t - true_t - 0.002).max() < 0.001  # + the least delay, 2 ms
    # what a constant offset (the smallest receive - stamp) would have given
    off = clock_offsets(msgs)["v1/vehicle_sim"]
    stamps = np.array(sorted(m.stamp_ns for _, _, m in msgs  # type: ignore[attr-defined]
                             if type(m).__name__ == "SimTruth"))
    const_t = (stamps + off - BASE_T0) / 1e9
    assert np.abs(const_t - true_t).max() > 0.008
