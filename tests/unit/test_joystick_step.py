"""Table tests of the joystick's tick: fail-safe rules, set point and servo reference, episodes."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from dkb_common.core.field import RangeField
from dkb_common.core.joystick_step import (
    NO_BOUNDARY_PARAMS,
    Change,
    FailReason,
    FailSafeHistory,
    HeldBoundary,
    StepInput,
    StepParams,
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
    ("now_ms", "last_ms", "last_v", "v", "want"),
    [
        (20, 0, [0.0, 0, 0], [0.0, 0, 0], (True, False)),  # the stream's grid (every 20 ms)
        (25, 20, [0.0, 0, 0], [0.0, 0, 0], (False, False)),  # nothing moved
        (25, 20, [0.0, 0, 0], [0.005, 0, 0], (False, False)),  # moved less than 0.01 m/s
        (25, 20, [0.0, 0, 0], [0.02, 0, 0], (True, True)),  # moved: at once, between the grid
        (22, 20, [0.0, 0, 0], [0.30, 0, 0], (False, False)),  # at most one per 4 ms
        (24, 20, [0.3, 0, 0], [0.0, 0, 0], (True, True)),  # a cut to zero goes out too
        (25, None, None, [0.3, 0, 0], (False, False)),  # nothing sent yet: wait for the grid
    ],
)
def test_setpoint_due(now_ms: int, last_ms: int | None, last_v: list[float] | None,
                      v: list[float], want: tuple[bool, bool]) -> None:
    """A set point leaves on the 50 Hz grid, or when v_ref moved > 0.01 m/s, rate-limited."""
    got = setpoint_due(now_ms * MS, next_periodic_ns=40 * MS if now_ms != 20 else 20 * MS,
                       last_sent_ns=None if last_ms is None else last_ms * MS,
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
