"""The flight record: written and read back, split into series, summarised."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dkb_common.flight_record import (
    RecordWriter,
    clock_offsets,
    decode_entries,
    hold_after_s,
    max_changes,
    read_record,
    series,
    summarize,
)
from dkb_common.wire.messages import Record, SimTruth, VelocitySetpoint, encode

T0 = 1_000_000_000


def truth(t_s: float, clearance: float, collision: bool = False) -> SimTruth:
    return SimTruth(source="v1/vehicle_sim", seq=int((t_s + 1.0) * 100),
                    stamp_ns=T0 + int(t_s * 1e9),
                    position_world_m=np.array([t_s, 0.0, 0.9]), velocity_world_m_s=np.zeros(3),
                    yaw_rad=0.0, clearance_m=clearance, collision=collision)


def setpoint(t_s: float, active: bool) -> VelocitySetpoint:
    stamp = T0 + int(t_s * 1e9)
    return VelocitySetpoint(source="base/joystick", seq=int(t_s * 50), stamp_ns=stamp,
                            vehicle_stamp_ns=stamp, velocity_body_m_s=np.array([0.2, 0.0, 0.0]),
                            yaw_rate_rad_s=0.0, boundary_active=active, boundary_stamp_ns=stamp,
                            input_stamps=())


def test_record_round_trip_and_summary(tmp_path: Path) -> None:
    """Entries survive the file; collisions count as episodes; time with the boundary active."""
    msgs = [truth(-0.5, 0.2, True)]  # start-up, before t0: left out
    msgs += [truth(i * 0.01, 1.0 - i * 0.001, 0.3 < i * 0.01 < 0.35 or 0.6 < i * 0.01 < 0.62)
             for i in range(100)]
    msgs += [setpoint(i * 0.02, 0.5 <= i * 0.02 < 0.9) for i in range(50)]
    path = tmp_path / "record.msgpack"
    with path.open("wb") as fh:
        w = RecordWriter(fh)
        for m in msgs:
            w.write(m.stamp_ns, "dkb/f/v/x", encode(m))
        w.write(T0, "dkb/f/v/garbage", b"\x00garbage")
    assert w.count == len(msgs) + 1
    decoded, bad = decode_entries(read_record(path))
    assert bad == 1 and len(decoded) == len(msgs)
    s = series(decoded, t0_ns=T0, k1=0.1)
    assert s.truth_t.min() >= 0.0 and len(s.truth_t) == 100
    rep = summarize(s, d_sf_m=0.6, vehicle_radius_m=0.3)
    assert rep["collisions"] == 2
    assert math.isclose(rep["min_clearance_m"], 0.901, abs_tol=1e-6)
    assert math.isclose(rep["boundary_active_s"], 0.4, abs_tol=0.021)
    assert math.isclose(rep["boundary_first_active_s"], 0.5, abs_tol=1e-6)
    assert math.isclose(rep["distance_flown_m"], 0.99, abs_tol=1e-6)


VEHICLE_BEHIND_NS = 5_000_000_000  # the vehicle's clock reads 5 s less than the base's
DELAY_NS = 2_000_000  # any source -> recorder
BASE_T0 = T0 + VEHICLE_BEHIND_NS  # the flight start on the base's (the recorder's) clock


def _skewed_record() -> list[tuple[int, str, Record]]:
    """10 s of truth stamped on a vehicle clock 5 s behind, set points on the base clock.

    The closest pass (0.35 m) is at 2 s, inside the first 5 s, and the autopilot is commanded
    zero velocity from 7.5 s on.
    """
    out: list[tuple[int, str, Record]] = []
    for i in range(1000):
        t_s = i * 0.01
        cmd = np.zeros(3) if t_s >= 7.5 else np.array([0.2, 0.0, 0.0])
        m = replace(truth(t_s, 0.35 + abs(t_s - 2.0) * 0.1), cmd_velocity_world_m_s=cmd)
        out.append((BASE_T0 + int(t_s * 1e9) + DELAY_NS, "dkb/f/v/sim/truth", m))
    for i in range(500):
        sp = setpoint(i * 0.02, False)
        sp = replace(sp, stamp_ns=sp.stamp_ns + VEHICLE_BEHIND_NS)
        out.append((sp.stamp_ns + DELAY_NS, "dkb/f/v/cmd/velocity", sp))
    return sorted(out, key=lambda e: e[0])


def test_series_put_a_skewed_vehicle_clock_on_the_recorder_time_base() -> None:
    """A vehicle clock 5 s behind: all truth kept, on the set points' time base, true minimum."""
    msgs = _skewed_record()
    offsets = clock_offsets(msgs)
    assert offsets["v1/vehicle_sim"] == VEHICLE_BEHIND_NS + DELAY_NS
    assert offsets["base/joystick"] == DELAY_NS
    s = series(msgs, t0_ns=BASE_T0, k1=0.1)
    assert len(s.truth_t) == 1000 and len(s.cmd_t) == 500
    # both series start at the flight start, shifted alike by the least delay
    assert s.truth_t[0] == s.cmd_t[0] == DELAY_NS / 1e9
    rep = summarize(s, d_sf_m=0.6, vehicle_radius_m=0.3)
    assert math.isclose(rep["min_clearance_m"], 0.35, abs_tol=1e-9)


def test_hold_after_a_loss_on_one_time_base() -> None:
    """The time from a loss to the autopilot's lasting zero command, from the skewed record."""
    s = series(_skewed_record(), t0_ns=BASE_T0, k1=0.1)
    hold = hold_after_s(s, 7.2, end_s=9.0)
    assert hold is not None and math.isclose(hold, 0.3 + DELAY_NS / 1e9, abs_tol=1e-6)
    assert hold_after_s(s, 3.0, end_s=6.0) is None  # still moving at the end
    assert hold_after_s(s, 20.0) is None  # no truth after the loss
    assert hold_after_s(s, 8.0) == pytest.approx(0.0, abs=0.011)  # already holding


@pytest.mark.parametrize(
    ("t", "v", "rise", "jump"),
    [
        ([], [], 0.0, 0.0),
        ([0.0], [[1.0, 0.0, 0.0]], 0.0, 0.0),
        # 0 -> 0.38 m/s in one 10 ms step: rise and jump 0.38
        ([0.0, 0.01, 0.02], [[0, 0, 0], [0.38, 0, 0], [0.38, 0, 0]], 0.38, 0.38),
        # the same change spread over 40 ms: at most half of it in 20 ms
        ([0.0, 0.02, 0.04], [[0, 0, 0], [0.2, 0, 0], [0.4, 0, 0]], 0.2, 0.2),
        # a turn at constant speed: no rise, a jump of sqrt(2) * 0.3
        ([0.0, 0.01], [[0.3, 0, 0], [0, 0.3, 0]], 0.0, 0.4243),
        # a drop is no rise (safety may cut at once) but is a jump
        ([0.0, 0.01], [[0.4, 0, 0], [0, 0, 0]], 0.0, 0.4),
        # samples farther apart than 20 ms do not count
        ([0.0, 0.05], [[0, 0, 0], [0.5, 0, 0]], 0.0, 0.0),
    ],
)
def test_max_changes_within_20_ms(t: list[float], v: list[list[float]], rise: float,
                                  jump: float) -> None:
    """Largest speed rise and vector change between samples at most 20 ms apart."""
    got = max_changes(np.array(t, dtype=np.float64), np.array(v, dtype=np.float64).reshape(-1, 3))
    assert got == pytest.approx((rise, jump), abs=1e-4)
