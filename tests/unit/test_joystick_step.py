"""Table tests of the joystick's tick: fail-safe rules, set point and servo reference, episodes."""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from typing import Any

import numpy as np
import pytest

from dkb_common.core.dkb_math import command_velocity, servo_reference
from dkb_common.core.field import RangeField
from dkb_common.core.joystick_step import (
    NO_BOUNDARY_PARAMS,
    Change,
    FailReason,
    FailSafeHistory,
    HeldBoundary,
    StepInput,
    StepParams,
    applied_age_ms,
    delay_limited_v_max,
    fail_reason,
    fail_safe_line,
    fail_safe_text,
    in_contact,
    note_reason,
    prepare_boundary,
    setpoint_due,
    step,
)
from dkb_common.core.params import DKBParams
from dkb_common.core.timesync import OffsetEstimate
from dkb_common.wire.field_wire import field_to_wire, params_to_wire
from dkb_common.wire.messages import Boundary

MS = 1_000_000
K1, K2 = 0.1, 0.1
P = StepParams(k1=K1, k2=K2, boundary_stale_ms=100.0, scan_stale_ms=100.0,
               state_stale_ms=100.0, device_stale_ms=20.0, startup_syncs=4)
WALL_PARAMS = DKBParams(k1=K1, k2=K2, v_max=0.5, d_sf=0.6, d_th=1.0)
BOUND_M_S = 0.5 * (1.0 - 0.6) / 1.0  # eq. 5 one metre from the wall: 0.2 m/s
R = FailReason


def wall_field(distance_m: float = 1.0) -> RangeField:
    """A 270-degree laser facing a flat wall `distance_m` ahead."""
    a = np.radians(np.arange(-135.0, 135.25, 0.25))
    c = np.cos(a)
    r = np.where(c > 0.1, distance_m / np.where(c > 0.1, c, 1.0), np.inf)
    return RangeField.from_planar_scan(r, angle_min=float(a[0]),
                                       angle_increment=math.radians(0.25))


WALL = HeldBoundary(field=wall_field(), params=WALL_PARAMS, rx_ns=0, newest_scan_ns=0)
FLYING: dict[str, Any] = {
    "force_n": np.array([4.0, 0.0, 0.0]), "device_age_ms": 1.0, "boundary": WALL,
    "boundary_age_ms": 10.0, "scans_age_ms": 50.0, "velocity_body_m_s": np.array([0.3, 0, 0]),
    "state_age_ms": 10.0, "clock_syncs": 4, "clock_uncertainty_ms": 1.0,
}


def inp(**changes: Any) -> StepInput:
    return StepInput(**{**FLYING, **changes})


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({}, None),
        ({"clock_uncertainty_ms": None}, R.CLOCK_UNSYNCED),  # no estimate yet
        ({"clock_syncs": 3}, R.CLOCK_UNSYNCED),  # start-up exchanges not done
        ({"clock_syncs": 3, "boundary": None}, R.CLOCK_UNSYNCED),  # the clock comes first
        ({"boundary": None, "boundary_age_ms": None}, R.NO_BOUNDARY),
        ({"boundary_age_ms": 100.0}, None),  # at the boundary topic's limit
        ({"boundary_age_ms": 100.1}, R.BOUNDARY_STALE),
        ({"boundary_age_ms": 100.1, "velocity_body_m_s": None}, R.BOUNDARY_STALE),
        ({"scans_age_ms": 201.0}, None),  # scan + boundary limits + 1 ms uncertainty
        ({"scans_age_ms": 201.1}, R.BOUNDARY_SCANS_OLD),
        ({"scans_age_ms": 204.0, "clock_uncertainty_ms": 5.0}, None),  # the slack grows
        ({"velocity_body_m_s": None, "state_age_ms": None}, R.STATE_STALE),
        ({"state_age_ms": 101.0}, None),  # state limit + 1 ms uncertainty
        ({"state_age_ms": 101.5}, R.STATE_OLD),
        ({"force_n": None, "device_age_ms": None}, R.NO_DEVICE_SAMPLE),
        ({"device_age_ms": 20.0}, None),
        ({"device_age_ms": 20.5}, R.DEVICE_SILENT),
        ({"device_age_ms": 20.5, "state_age_ms": 200.0}, R.STATE_OLD),
    ],
)
def test_fail_reason(changes: dict[str, Any], reason: FailReason | None) -> None:
    """Each fail-safe rule fires just past its limit, and the first in order wins."""
    assert fail_reason(inp(**changes), P) is reason


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"state_age_ms": 351.0}, None),  # state limit + 250 ms link + 1 ms uncertainty
        ({"state_age_ms": 351.5}, R.STATE_OLD),
        ({"scans_age_ms": 451.0}, None),  # scan + boundary limits + 250 ms + 1 ms
        ({"scans_age_ms": 451.1}, R.BOUNDARY_SCANS_OLD),
        ({"boundary_age_ms": 100.1}, R.BOUNDARY_STALE),  # a receipt age: the link adds none
    ],
)
def test_fail_reason_over_a_slow_link(changes: dict[str, Any], reason: FailReason | None) -> None:
    """With link_delay_ms the ages judged on the vehicle clock may be that much older; the
    boundary's receipt age (local clock) keeps its limit."""
    slow = dataclasses.replace(P, link_delay_ms=250.0)
    assert fail_reason(inp(**changes), slow) is reason


@pytest.mark.parametrize(
    ("changes", "v_ref_x", "xi_ref_x", "active", "force_x"),
    [
        ({}, BOUND_M_S, K2 * BOUND_M_S, True, 4.0),  # a limited push: riding the boundary
        ({"force_n": np.array([1.0, 0, 0]), "velocity_body_m_s": np.array([0.1, 0, 0])},
         0.1, K2 * 0.1, False, 1.0),  # a free push: below the bound, the force passes through
        # failing safe while the pilot pushes: held at zero, but not by the boundary
        ({"boundary": None, "boundary_age_ms": None}, 0.0, 0.0, False, 4.0),
        ({"velocity_body_m_s": None}, 0.0, 0.0, False, 4.0),  # failing on the boundary's params
        ({"clock_syncs": 0}, 0.0, 0.0, False, 4.0),  # the start-up clock-sync hold
        ({"boundary_age_ms": 500.0}, 0.0, 0.0, False, 4.0),  # the boundary service is gone
        ({"device_age_ms": 25.0}, 0.0, 0.0, False, 0.0),  # a silent device's force is unknown
        ({"force_n": None, "device_age_ms": None}, 0.0, 0.0, False, 0.0),
        ({"boundary": dataclasses.replace(WALL, params=dataclasses.replace(
            WALL_PARAMS, mode="paper")), "clock_syncs": 0}, 0.0, 0.0, False, 4.0),
    ],
)
def test_step(changes: dict[str, Any], v_ref_x: float, xi_ref_x: float, active: bool,
              force_x: float) -> None:
    """v_ref and xi_ref follow the boundary while flying and are zero when failing safe;
    `active` only when a live boundary limits the set point, never in a fail-safe hold."""
    i = inp(**changes)
    out = step(i, P)
    assert out.fail is fail_reason(i, P)
    np.testing.assert_allclose(out.v_ref_m_s, [v_ref_x, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(out.xi_ref_m, [xi_ref_x, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(out.force_n, [force_x, 0.0, 0.0])
    v = i.velocity_body_m_s if i.velocity_body_m_s is not None else np.zeros(3)
    np.testing.assert_allclose(out.xi_free_m, K2 * v)
    assert out.active is active


def test_fail_safe_text_names_the_hold_of_a_set_point() -> None:
    """A set point says "starting" before the first tick, the reason in a hold, "" flying."""
    assert fail_safe_text(None) == "starting"
    assert fail_safe_text(step(inp(clock_syncs=0), P)) == "vehicle clock not synced"
    assert fail_safe_text(step(inp(), P)) == ""


MS = 1_000_000


@pytest.mark.parametrize(
    ("now_ms", "change_ms", "last_v", "v", "want"),
    [
        (20, None, [0.0, 0, 0], [0.0, 0, 0], (True, False)),  # the stream's grid (every 20 ms)
        (25, None, [0.0, 0, 0], [0.0, 0, 0], (False, False)),  # nothing moved
        (25, None, [0.0, 0, 0], [0.005, 0, 0], (False, False)),  # moved less than 0.01 m/s
        (25, None, [0.0, 0, 0], [0.02, 0, 0], (True, True)),  # moved: at once, between the grid
        (22, 20, [0.0, 0, 0], [0.30, 0, 0], (False, False)),  # at most one per 4 ms on change
        (24, 20, [0.3, 0, 0], [0.0, 0, 0], (True, True)),  # a cut to zero goes out too
        # a stream set point just sent (last_v) does not hold back a change: at once
        (21, 2, [0.0, 0, 0], [0.30, 0, 0], (True, True)),
        (25, None, None, [0.3, 0, 0], (False, False)),  # nothing sent yet: wait for the grid
    ],
)
def test_setpoint_due(now_ms: int, change_ms: int | None, last_v: list[float] | None,
                      v: list[float], want: tuple[bool, bool]) -> None:
    """A set point leaves on the 50 Hz grid, or when v_ref moved > 0.01 m/s, those on change
    at most one per 4 ms."""
    got = setpoint_due(now_ms * MS, next_periodic_ns=40 * MS if now_ms != 20 else 20 * MS,
                       last_change_ns=None if change_ms is None else change_ms * MS,
                       last_sent_v=last_v, v_ref=v, threshold_m_s=0.01,
                       min_interval_ns=4 * MS)
    assert got == want


def test_the_xi_reference_sits_on_the_boundary_when_the_vehicle_is_too_fast() -> None:
    """A vehicle faster than the bound puts the servo reference on the boundary (eq. 6)."""
    out = step(inp(velocity_body_m_s=np.array([0.4, 0, 0])), P)
    assert out.xi_ref_m[0] == pytest.approx(K2 * BOUND_M_S)
    assert in_contact(out.xi_ref_m, out.xi_free_m)


def test_no_boundary_params_are_valid_and_blocked() -> None:
    """Before the first boundary the joystick's own k1, k2 and blocked bearings are used."""
    assert NO_BOUNDARY_PARAMS.unobserved == "blocked"
    assert (P.no_boundary_params.k1, P.no_boundary_params.k2) == (K1, K2)
    assert WALL.fail_params.unobserved == "blocked" and WALL.fail_params.d_sf == 0.6


def test_step_input_ages_from_stamps() -> None:
    """Ages are taken on the local clock (boundary, device) or the vehicle's (scans, state)."""
    est = OffsetEstimate(offset_ns=5_000 * MS, rtt_ns=2 * MS, uncertainty_ns=1 * MS,
                         sample_t4_ns=0, samples=4, at_ns=0)
    held = dataclasses.replace(WALL, rx_ns=990 * MS, newest_scan_ns=5_950 * MS)
    i = StepInput.at(1_000 * MS, force_n=np.zeros(3), sample_rx_ns=999 * MS, boundary=held,
                     velocity_body_m_s=np.zeros(3), state_stamp_ns=5_980 * MS, estimate=est,
                     clock_syncs=4)
    assert (i.device_age_ms, i.boundary_age_ms, i.scans_age_ms, i.state_age_ms) == (
        1.0, 10.0, 50.0, 20.0)
    assert i.clock_uncertainty_ms == 1.0 and i.clock_syncs == 4
    none = StepInput.at(1_000 * MS, force_n=None, sample_rx_ns=None, boundary=held,
                        velocity_body_m_s=None, state_stamp_ns=None, estimate=None,
                        clock_syncs=0)
    assert (none.device_age_ms, none.scans_age_ms, none.state_age_ms) == (None, None, None)
    assert none.boundary_age_ms == 10.0 and none.clock_uncertainty_ms is None
    assert fail_reason(none, P) is R.CLOCK_UNSYNCED


def _boundary(**changes: Any) -> Boundary:
    fields: dict[str, Any] = {
        "source": "base/boundary", "seq": 3, "stamp_ns": 10, "segments": field_to_wire(
            wall_field()), "params": params_to_wire(WALL_PARAMS),
        "scan_stamps": (("laser", 7), ("sonar", 9)), "state_stamp_ns": 0, "compensation_s": 0.0,
    }
    return Boundary(**{**fields, **changes})


def test_prepare_boundary() -> None:
    """A Boundary becomes the field, its parameters with our k1, k2, and its newest scan."""
    held = prepare_boundary(_boundary(), 42, k1=0.2, k2=0.3)
    assert (held.rx_ns, held.newest_scan_ns) == (42, 9)
    assert (held.params.k1, held.params.k2, held.params.d_sf) == (0.2, 0.3, 0.6)
    assert len(held.field.segments) == 1
    with pytest.raises(ValueError, match="segments: empty"):
        prepare_boundary(_boundary(segments=()), 0, k1=K1, k2=K2)
    with pytest.raises(ValueError, match="params"):
        prepare_boundary(_boundary(params={}), 0, k1=K1, k2=K2)


@pytest.mark.parametrize(
    ("reasons", "changes", "episodes", "counts", "first"),
    [
        ([None], [Change.CLEARED], 0, (), None),  # flying from the first tick
        ([R.CLOCK_UNSYNCED, R.CLOCK_UNSYNCED], [Change.STARTED, Change.NONE], 1,
         (("vehicle clock not synced", 1),), R.CLOCK_UNSYNCED),
        ([R.CLOCK_UNSYNCED, R.NO_BOUNDARY, None], [Change.STARTED, Change.CHANGED,
                                                  Change.CLEARED], 1,
         (("vehicle clock not synced", 1),), R.CLOCK_UNSYNCED),  # one episode, two reasons
        ([R.CLOCK_UNSYNCED, None, R.BOUNDARY_STALE, None, R.BOUNDARY_STALE, None,
          R.CLOCK_UNSYNCED],
         [Change.STARTED, Change.CLEARED, Change.STARTED, Change.CLEARED, Change.STARTED,
          Change.CLEARED, Change.STARTED], 4,
         (("vehicle clock not synced", 2), ("boundary stale", 2)), R.CLOCK_UNSYNCED),
        ([None, R.DEVICE_SILENT], [Change.CLEARED, Change.STARTED], 1,
         (("device silent", 1),), R.DEVICE_SILENT),
    ],
)
def test_fail_safe_episodes(reasons: list[FailReason | None], changes: list[Change],
                            episodes: int, counts: tuple[tuple[str, int], ...],
                            first: FailReason | None) -> None:
    """Episodes are counted by the reason that began each, in order of first occurrence."""
    h = FailSafeHistory()
    assert h.current is R.STARTING
    seen = []
    for r in reasons:
        h, change = note_reason(h, r)
        seen.append(change)
        assert h.current is r
    assert seen == changes
    assert (h.episodes, h.counts, h.first) == (episodes, counts, first)


@pytest.mark.parametrize(
    ("reasons", "lines"),
    [
        # the start-up hold whose reason changes: every reason it had is named, in order
        ([R.CLOCK_UNSYNCED, R.CLOCK_UNSYNCED, R.STATE_STALE, None],
         ["fail safe: vehicle clock not synced (zero velocity, servo reference 0)",
          "fail safe: now state stale (was: vehicle clock not synced)",
          "fail safe cleared (was: state stale)"]),
        ([R.CLOCK_UNSYNCED, R.NO_BOUNDARY, R.BOUNDARY_SCANS_OLD, None, R.BOUNDARY_STALE],
         ["fail safe: vehicle clock not synced (zero velocity, servo reference 0)",
          "fail safe: now no boundary yet (was: vehicle clock not synced)",
          "fail safe: now boundary scans old (was: no boundary yet)",
          "fail safe cleared (was: boundary scans old)",
          "fail safe: boundary stale (zero velocity, servo reference 0)"]),
        ([None, None], []),  # flying from the first tick: no hold, nothing to say
    ],
)
def test_fail_safe_lines(reasons: list[FailReason | None], lines: list[str]) -> None:
    """Each start, change of reason and end of a hold gives one line; a cleared hold names
    the reason it last had, which the line before it named."""
    h = FailSafeHistory()
    got = []
    for r in reasons:
        was = h.current
        h, change = note_reason(h, r)
        line = fail_safe_line(change, was, r)
        if line is not None:
            got.append(line)
    assert got == lines


def test_a_hold_is_counted_once_under_the_reason_that_began_it() -> None:
    """A hold whose reason changes is one episode of its first reason; counts sum to episodes."""
    h = FailSafeHistory()
    for r in (R.CLOCK_UNSYNCED, R.NO_BOUNDARY, R.STATE_STALE, None, R.STATE_STALE,
              R.DEVICE_SILENT, None):
        h, _ = note_reason(h, r)
    assert h.episodes == 2 and h.first is R.CLOCK_UNSYNCED
    assert h.counts == (("vehicle clock not synced", 1), ("state stale", 1))
    assert sum(n for _, n in h.counts) == h.episodes


def test_in_contact_detects_a_moved_reference() -> None:
    """in_contact is true only when the servo reference differs from k2 v."""
    assert not in_contact([0.01, 0, 0], [0.01, 0, 0])
    assert in_contact([0.01, 0, 0], [0.03, 0, 0])
    with pytest.raises(ValueError, match="xi_free_m"):
        in_contact([0, 0, 0], [0, math.nan, 0])


def test_step_params_are_checked() -> None:
    """A non-positive limit or no start-up exchange is refused, naming the field."""
    with pytest.raises(ValueError, match="device_stale_ms"):
        dataclasses.replace(P, device_stale_ms=0.0)
    with pytest.raises(ValueError, match="startup_syncs"):
        dataclasses.replace(P, startup_syncs=0)
    with pytest.raises(ValueError, match="delay_margin_m"):
        dataclasses.replace(P, delay_margin_m=0.0)
    with pytest.raises(ValueError, match="tracking_lag_ms"):
        dataclasses.replace(P, tracking_lag_ms=-1.0)


# --------------------------------------------------------------- limits that follow the delay

DELAYED = dataclasses.replace(P, delay_margin_m=0.1, tracking_lag_ms=250.0, setpoint_hold_ms=20.0)


@pytest.mark.parametrize(
    ("parts", "want_ms"),
    [
        ((50.0, 1.0, 0.3, 20.0, 250.0), 321.3),  # every part adds
        ((-2.0, 1.0, 0.3, 20.0, 250.0), 271.3),  # a scan stamped just ahead counts as 0
        ((0.0, 0.0, 0.0, 0.0, 0.0), 0.0),
    ],
)
def test_applied_age(parts: tuple[float, ...], want_ms: float) -> None:
    """The age at the vehicle sums scan age, clock uncertainty, downlink, hold and lag."""
    scan, unc, down, hold, lag = parts
    got = applied_age_ms(scan_age_ms=scan, clock_uncertainty_ms=unc, downlink_ms=down,
                         setpoint_hold_ms=hold, tracking_lag_ms=lag)
    assert got == pytest.approx(want_ms)


def test_applied_age_refuses_a_non_finite_part() -> None:
    """A NaN or infinite part is refused, naming it."""
    with pytest.raises(ValueError, match="downlink_ms"):
        applied_age_ms(scan_age_ms=1.0, clock_uncertainty_ms=0.0, downlink_ms=math.nan,
                       setpoint_hold_ms=0.0, tracking_lag_ms=0.0)


@pytest.mark.parametrize(
    ("v_max", "age_ms", "margin_m", "want"),
    [
        (0.5, 0.0, 0.1, 0.5),  # no age: v_max
        (0.5, 200.0, 0.1, 0.5),  # 0.5 m/s * 0.2 s = 0.1 m: just fits
        (0.5, 400.0, 0.1, 0.25),  # 0.1 m in 0.4 s
        (0.5, 1000.0, 0.1, 0.1),
        (0.5, 1000.0, 0.05, 0.05),
        (2.0, 321.3, 0.1, 0.1 / 0.3213),
    ],
)
def test_delay_limited_v_max(v_max: float, age_ms: float, margin_m: float, want: float) -> None:
    """min(v_max, margin / age): the distance covered during the age fits in the margin."""
    got = delay_limited_v_max(v_max, age_ms=age_ms, margin_m=margin_m)
    assert got == pytest.approx(want)
    assert got * age_ms / 1e3 <= margin_m + 1e-12


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"v_max_m_s": 0.0, "age_ms": 1.0, "margin_m": 0.1}, "v_max_m_s"),
        ({"v_max_m_s": 0.5, "age_ms": -1.0, "margin_m": 0.1}, "age_ms"),
        ({"v_max_m_s": 0.5, "age_ms": math.inf, "margin_m": 0.1}, "age_ms"),
        ({"v_max_m_s": 0.5, "age_ms": 1.0, "margin_m": 0.0}, "margin_m"),
    ],
)
def test_delay_limited_v_max_refuses_bad_input(kwargs: dict[str, float], name: str) -> None:
    """Bad input is refused, naming the argument."""
    with pytest.raises(ValueError, match=name):
        delay_limited_v_max(**kwargs)


FREE_PARAMS = DKBParams(k1=K1, k2=K2, v_max=0.5, d_sf=0.6, d_th=1.0, unobserved="free")


@pytest.mark.parametrize(
    ("params", "distance_m", "force", "velocity"),
    [
        (WALL_PARAMS, 1.0, [4.0, 0.0, 0.0], [0.3, 0.0, 0.0]),  # riding the wall's bound
        (WALL_PARAMS, 3.0, [4.0, 1.0, 0.0], [0.45, 0.0, 0.0]),  # free space ahead: the norm cap
        (WALL_PARAMS, 1.3, [3.0, 3.0, 0.0], [0.2, -0.3, 0.0]),  # oblique: sliding along it
        (dataclasses.replace(WALL_PARAMS, mode="paper"), 1.2, [4.0, 2.0, 0.0], [0.4, 0, 0]),
        (FREE_PARAMS, 1.0, [-4.0, 2.0, 1.0], [-0.4, 0.1, 0.0]),
    ],
)
def test_step_follows_the_delay_with_v_max_shrunk(
    params: DKBParams, distance_m: float, force: list[float], velocity: list[float]
) -> None:
    """With the limit on, v_ref and xi_ref are what the boundary gives with v_max shrunk to
    margin / age (the same field, its prepared constraints kept), for set point and servo."""
    held = HeldBoundary(field=wall_field(distance_m), params=params, rx_ns=0, newest_scan_ns=0)
    i = inp(boundary=held, force_n=np.array(force), velocity_body_m_s=np.array(velocity),
            scans_age_ms=50.0, oldest_scan_age_ms=80.0, clock_uncertainty_ms=1.0,
            downlink_ms=0.3)
    out = step(i, DELAYED)
    age_ms = 80.0 + 1.0 + 0.3 + 20.0 + 250.0
    assert out.age_ms == pytest.approx(age_ms)
    assert out.v_max_m_s == pytest.approx(0.1 / (age_ms / 1e3))
    shrunk = dataclasses.replace(params, v_max=out.v_max_m_s)
    fresh = wall_field(distance_m)  # a field never prepared with the shrunk v_max before
    np.testing.assert_allclose(out.v_ref_m_s, command_velocity(force, fresh, shrunk), atol=1e-9)
    np.testing.assert_allclose(out.xi_ref_m, servo_reference(velocity, fresh, shrunk), atol=1e-9)
    assert float(np.linalg.norm(out.v_ref_m_s)) * age_ms / 1e3 <= 0.1 + 1e-9
    assert float(np.linalg.norm(out.xi_ref_m)) <= K2 * out.v_max_m_s + 1e-9


def test_step_without_the_delay_limit_keeps_v_max() -> None:
    """The limit off (the sweep's comparison), v_max is the boundary's whatever the age."""
    out = step(inp(scans_age_ms=150.0, downlink_ms=100.0), P)
    assert out.v_max_m_s == 0.5 and out.age_ms is None
    np.testing.assert_allclose(out.v_ref_m_s, [BOUND_M_S, 0.0, 0.0], atol=1e-9)


def test_step_short_age_keeps_v_max() -> None:
    """An age short enough for v_max to fit the margin leaves the set point as it was."""
    fast = dataclasses.replace(DELAYED, tracking_lag_ms=10.0, setpoint_hold_ms=0.0)
    out = step(inp(scans_age_ms=20.0), fast)
    assert out.v_max_m_s == 0.5 and out.age_ms == pytest.approx(31.0)
    np.testing.assert_allclose(out.v_ref_m_s, [BOUND_M_S, 0.0, 0.0], atol=1e-9)


def test_failing_safe_reports_no_v_max() -> None:
    """A fail-safe hold has no v_max in use and no age followed."""
    out = step(inp(clock_syncs=0), DELAYED)
    assert out.v_max_m_s is None and out.age_ms is None
    np.testing.assert_allclose(out.v_ref_m_s, [0.0, 0.0, 0.0])


def test_the_oldest_scan_age_comes_from_the_boundary_stamps() -> None:
    """prepare_boundary keeps the oldest scan; StepInput.at ages it on the vehicle clock and
    halves the round trip for the downlink."""
    msg = Boundary(source="v1/boundary", seq=1, stamp_ns=0, segments=field_to_wire(wall_field()),
                   params=params_to_wire(WALL_PARAMS),
                   scan_stamps=(("laser", 90 * MS), ("sonar", 60 * MS)), state_stamp_ns=0,
                   compensation_s=0.0)
    held = prepare_boundary(msg, 0, k1=K1, k2=K2)
    assert (held.newest_scan_ns, held.oldest_scan_ns) == (90 * MS, 60 * MS)
    est = OffsetEstimate(offset_ns=0, rtt_ns=1 * MS, uncertainty_ns=MS // 2, sample_t4_ns=0,
                         samples=4, at_ns=0)
    i = StepInput.at(100 * MS, force_n=None, sample_rx_ns=None, boundary=held,
                     velocity_body_m_s=None, state_stamp_ns=None, estimate=est, clock_syncs=4,
                     rtt_ms=0.8)
    assert i.scans_age_ms == pytest.approx(10.0)
    assert i.oldest_scan_age_ms == pytest.approx(40.0)
    assert i.downlink_ms == pytest.approx(0.4)


def _closed_loop_min_clearance(*, delay_s: float, tau_s: float, margin_m: float | None) -> float:
    """Head-on approach at full push to a wall seen through a pure delay, the vehicle's velocity
    a first-order lag of the set point; eq. 5 (strict and paper agree head-on) with d_th 0.3 m
    and v_max shrunk to margin / (delay + tau). Returns the smallest distance to the wall."""
    dt = 1e-3
    v_max = 0.5 if margin_m is None else delay_limited_v_max(
        0.5, age_ms=(delay_s + tau_s) * 1e3, margin_m=margin_m)
    params = dataclasses.replace(WALL_PARAMS, v_max=v_max, d_th=0.3)
    measured = deque([3.0] * (round(delay_s / dt) + 1))  # the range as measured, oldest first
    x, v, low = 3.0, 0.0, 3.0
    for _ in range(round(20.0 / dt)):
        v_ref = max(0.0, params.speed_limit(measured.popleft()))  # toward the wall
        v += (v_ref - v) * dt / tau_s
        x -= v * dt
        measured.append(x)
        low = min(low, x)
    return low


@pytest.mark.parametrize("delay_s", [0.05, 0.2, 0.5])
def test_clearance_stays_within_the_margin_of_d_sf(delay_s: float) -> None:
    """Closed loop with delay and tracking lag: v_max shrunk to margin / age keeps the range
    >= d_sf - margin; with the boundary's v_max alone it falls below at 0.5 s delay."""
    d_sf, margin = WALL_PARAMS.d_sf, 0.1
    assert _closed_loop_min_clearance(delay_s=delay_s, tau_s=0.25, margin_m=margin) >= d_sf - margin
    if delay_s >= 0.5:
        unlimited = _closed_loop_min_clearance(delay_s=delay_s, tau_s=0.25, margin_m=None)
        assert unlimited < d_sf - margin
