"""The joystick service's decisions: one 1 kHz tick of the admittance loop and its fail safe.

`step(inp, params)` takes the pilot force, the boundary in use, the vehicle velocity and the
ages of all three (plus the state of the vehicle clock estimate) and gives v_ref (eq. 7, or the
strict projection), xi_ref (eq. 6, the god-object) and why it failed safe, if it did. Failing
safe means the empty field with unobserved bearings blocked: nothing is observed, every bearing
is blocked, so v_ref = 0 and xi_ref = 0.

Limits that follow the delay (docs/boundary.md): while flying, v_max is shrunk to
`delay_limited_v_max` of the age the data will have when the vehicle acts on the set point
(`applied_age_ms`), for both v_ref and xi_ref, so the pilot feels the slower boundary.

Nothing here reads a clock or keeps hidden state: ages are arguments (`StepInput.at` makes them
from stamps), and the caller holds the `FailSafeHistory` and replaces it with what
`note_reason` returns.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, replace
from enum import Enum, StrEnum

import numpy as np
import numpy.typing as npt

from dkb_common.core.dkb_math import command_velocity, servo_reference
from dkb_common.core.field import RangeField
from dkb_common.core.params import DKBParams
from dkb_common.core.timesync import OffsetEstimate
from dkb_common.wire.field_wire import field_from_wire, params_from_wire
from dkb_common.wire.messages import Boundary

FloatArray = npt.NDArray[np.float64]

ZERO3: FloatArray = np.zeros(3)
ZERO3.setflags(write=False)
EMPTY_FIELD = RangeField.empty()
ACTIVE_TOL_M_S = 1e-6  # v_ref this much below k1 |f| while flying: the boundary limits it

# Before the first boundary there are no DKB parameters. On the empty field with unobserved
# bearings blocked, eq. 6 and 7 give zero whatever v_max, d_sf and d_th are, so these only need
# to be valid (they are the boundary service's defaults); k1 and k2 are the joystick's own.
NO_BOUNDARY_PARAMS = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.6, d_th=1.0,
                               unobserved="blocked")


class FailReason(StrEnum):
    """Why the tick failed safe (the values are what logs and status show)."""

    STARTING = "starting"  # no tick yet; never returned by fail_reason()
    CLOCK_UNSYNCED = "vehicle clock not synced"
    NO_BOUNDARY = "no boundary yet"
    BOUNDARY_STALE = "boundary stale"
    BOUNDARY_SCANS_OLD = "boundary scans old"
    STATE_STALE = "state stale"
    STATE_OLD = "state old on the vehicle clock"
    NO_DEVICE_SAMPLE = "no device sample"
    DEVICE_SILENT = "device silent"


@dataclass(frozen=True, kw_only=True)
class StepParams:
    """The joystick's scalings (eq. 2) and the age limits beyond which it fails safe."""

    k1: float  # (m/s)/N
    k2: float  # m/(m/s)
    boundary_stale_ms: float  # the boundary topic's limit
    scan_stale_ms: float  # the scan topic's limit
    state_stale_ms: float  # the state topic's limit
    device_stale_ms: float  # no device sample this long: the force counts as unknown
    startup_syncs: int  # clock exchanges before the estimate is trusted
    # limits that follow the delay: the distance covered during the data's age at the vehicle
    # stays within this (None: v_max as the boundary gives it)
    delay_margin_m: float | None = None
    tracking_lag_ms: float = 0.0  # the vehicle's velocity lag, counted in that age
    setpoint_hold_ms: float = 0.0  # a set point stays in effect this long at most (stream period)
    # the longest one-way link delay to fly through: added to the age limits judged on the
    # vehicle clock (data that old is not stale, only slower to fly on: the delay limit)
    link_delay_ms: float = 0.0
    no_boundary_params: DKBParams = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        for name in ("boundary_stale_ms", "scan_stale_ms", "state_stale_ms", "device_stale_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
        if self.startup_syncs < 1:
            raise ValueError(f"startup_syncs: must be >= 1, got {self.startup_syncs!r}")
        m = self.delay_margin_m
        if m is not None and not (math.isfinite(m) and m > 0.0):
            raise ValueError(f"delay_margin_m: must be finite and > 0, got {m!r}")
        for name in ("tracking_lag_ms", "setpoint_hold_ms", "link_delay_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be finite and >= 0, got {v!r}")
        object.__setattr__(
            self, "no_boundary_params", replace(NO_BOUNDARY_PARAMS, k1=self.k1, k2=self.k2)
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class HeldBoundary:
    """The boundary in use: its field (constraints prepared), parameters and stamps."""

    field: RangeField
    params: DKBParams
    rx_ns: int  # local clock: when it arrived
    newest_scan_ns: int  # vehicle clock: the newest scan it was made from
    oldest_scan_ns: int | None = None  # vehicle clock: the oldest one (None: the newest)
    fail_params: DKBParams = dataclasses.field(init=False)  # params, unobserved blocked

    def __post_init__(self) -> None:
        object.__setattr__(self, "fail_params", replace(
            self.params, unobserved="blocked", unobserved_up_m_s=None))


def prepare_boundary(msg: Boundary, rx_ns: int, *, k1: float, k2: float) -> HeldBoundary:
    """The field and parameters of a Boundary, constraints prepared; ValueError if unusable."""
    if not msg.segments:
        raise ValueError("segments: empty")
    params = params_from_wire(msg.params, k1=k1, k2=k2)
    f = field_from_wire(msg.segments)
    f.constraints(v_max=params.v_max, d_sf=params.d_sf, d_th=params.d_th,
                  window_rad=params.minima_window_rad)
    newest = max((s for _, s in msg.scan_stamps), default=0)
    oldest = min((s for _, s in msg.scan_stamps), default=0)
    return HeldBoundary(field=f, params=params, rx_ns=rx_ns, newest_scan_ns=newest,
                        oldest_scan_ns=oldest)


# StepInput and StepOutput are made every tick: slotted values, not frozen (a frozen
# dataclass's __init__ sets each field through object.__setattr__, about twice the cost)


@dataclass(kw_only=True, eq=False, slots=True)
class StepInput:
    """What one tick sees; an age of None means that input is not there."""

    force_n: FloatArray | None  # the newest device sample's force (None: no sample yet)
    device_age_ms: float | None  # since that sample arrived
    boundary: HeldBoundary | None  # None: no boundary yet
    boundary_age_ms: float | None  # since the boundary arrived (local clock)
    scans_age_ms: float | None  # its newest scan, on the vehicle clock (None: no estimate)
    velocity_body_m_s: FloatArray | None  # the fresh state's (None: no fresh state)
    state_age_ms: float | None  # the state's stamp, on the vehicle clock
    clock_syncs: int  # clock exchanges so far
    clock_uncertainty_ms: float | None  # the estimate's; None: no estimate yet
    # its oldest scan, on the vehicle clock (None: no boundary or no estimate)
    oldest_scan_age_ms: float | None = None
    downlink_ms: float = 0.0  # base -> vehicle: half the clock exchanges' round trip

    @classmethod
    def at(
        cls,
        now_ns: int,
        *,
        force_n: FloatArray | None,
        sample_rx_ns: int | None,
        boundary: HeldBoundary | None,
        velocity_body_m_s: FloatArray | None,
        state_stamp_ns: int | None,
        estimate: OffsetEstimate | None,
        clock_syncs: int,
        rtt_ms: float = 0.0,
    ) -> StepInput:
        """The ages at local time now_ns of inputs given with their stamps."""
        now_v = None if estimate is None else estimate.to_remote_ns(now_ns)
        return cls(
            force_n=force_n,
            device_age_ms=None if sample_rx_ns is None else (now_ns - sample_rx_ns) / 1e6,
            boundary=boundary,
            boundary_age_ms=None if boundary is None else (now_ns - boundary.rx_ns) / 1e6,
            scans_age_ms=None if boundary is None or now_v is None else (
                (now_v - boundary.newest_scan_ns) / 1e6),
            velocity_body_m_s=velocity_body_m_s,
            state_age_ms=None if state_stamp_ns is None or now_v is None else (
                (now_v - state_stamp_ns) / 1e6),
            clock_syncs=clock_syncs,
            clock_uncertainty_ms=None if estimate is None else estimate.uncertainty_ns / 1e6,
            oldest_scan_age_ms=None if boundary is None or now_v is None else (
                (now_v - _first_ns(boundary.oldest_scan_ns, boundary.newest_scan_ns)) / 1e6),
            downlink_ms=rtt_ms / 2.0,
        )


def fail_reason(inp: StepInput, params: StepParams) -> FailReason | None:
    """Why this tick must fail safe, checked in this order; None: fly."""
    slack_ms = inp.clock_uncertainty_ms
    if slack_ms is None or inp.clock_syncs < params.startup_syncs:
        return FailReason.CLOCK_UNSYNCED  # one exchange at start-up may be far off
    if inp.boundary is None or inp.boundary_age_ms is None:
        return FailReason.NO_BOUNDARY
    if inp.boundary_age_ms > params.boundary_stale_ms:
        return FailReason.BOUNDARY_STALE
    scans_limit_ms = (params.scan_stale_ms + params.boundary_stale_ms + params.link_delay_ms
                      + slack_ms)
    if inp.scans_age_ms is None or inp.scans_age_ms > scans_limit_ms:
        return FailReason.BOUNDARY_SCANS_OLD
    if inp.velocity_body_m_s is None:
        return FailReason.STATE_STALE
    state_limit_ms = params.state_stale_ms + params.link_delay_ms + slack_ms
    if inp.state_age_ms is None or inp.state_age_ms > state_limit_ms:
        return FailReason.STATE_OLD
    if inp.force_n is None or inp.device_age_ms is None:
        return FailReason.NO_DEVICE_SAMPLE
    if inp.device_age_ms > params.device_stale_ms:
        return FailReason.DEVICE_SILENT
    return None


@dataclass(kw_only=True, eq=False, slots=True)
class StepOutput:
    """What one tick computed."""

    v_ref_m_s: FloatArray  # the set point (eq. 7 / projection onto C), body FLU
    xi_ref_m: FloatArray  # the servo reference (eq. 6 / god-object)
    xi_free_m: FloatArray  # k2 v: the reference without the boundary
    force_n: FloatArray  # the force used: the device's while fresh, else zero
    active: bool  # a live boundary limits the set point (never while failing safe)
    fail: FailReason | None  # None: flying
    v_max_m_s: float | None = None  # the v_max in use while flying (None: failing safe)
    age_ms: float | None = None  # the data's age at the vehicle it followed (None: limit off)


def applied_age_ms(*, scan_age_ms: float, clock_uncertainty_ms: float, downlink_ms: float,
                   setpoint_hold_ms: float, tracking_lag_ms: float) -> float:
    """The age of the data when the vehicle has acted on a set point made now: the oldest
    fused scan's age (plus the clock estimate's uncertainty, which it may be off by), the
    downlink, the longest a set point stays in effect, and the vehicle's tracking lag."""
    parts = (scan_age_ms, clock_uncertainty_ms, downlink_ms, setpoint_hold_ms, tracking_lag_ms)
    if not math.isfinite(sum(parts)):  # a nan or inf among them (finite ones cannot add to inf)
        names = ("scan_age_ms", "clock_uncertainty_ms", "downlink_ms", "setpoint_hold_ms",
                 "tracking_lag_ms")
        for name, v in zip(names, parts, strict=True):
            if not math.isfinite(v):
                raise ValueError(f"{name}: must be finite, got {v!r}")
    # a scan stamped slightly ahead (within the clock's uncertainty) has age 0, not less
    total = 0.0
    for v in parts:
        if v > 0.0:
            total += v
    return total


def delay_limited_v_max(v_max_m_s: float, *, age_ms: float, margin_m: float) -> float:
    """v_max shrunk so that the distance covered during `age_ms` stays within `margin_m`:
    min(v_max, margin / age)."""
    if not (math.isfinite(v_max_m_s) and v_max_m_s > 0.0):
        raise ValueError(f"v_max_m_s: must be finite and > 0, got {v_max_m_s!r}")
    if not (math.isfinite(age_ms) and age_ms >= 0.0):
        raise ValueError(f"age_ms: must be finite and >= 0, got {age_ms!r}")
    if not (math.isfinite(margin_m) and margin_m > 0.0):
        raise ValueError(f"margin_m: must be finite and > 0, got {margin_m!r}")
    if age_ms * v_max_m_s <= margin_m * 1e3:
        return v_max_m_s
    return margin_m * 1e3 / age_ms


def setpoint_due(now_ns: int, *, next_periodic_ns: int, last_change_ns: int | None,
                 last_sent_v: npt.ArrayLike | None, v_ref: npt.ArrayLike, threshold_m_s: float,
                 min_interval_ns: int) -> tuple[bool, bool]:
    """Whether a set point leaves now: (due, on_change). Due on the steady stream's grid, or
    as soon as v_ref has moved more than `threshold_m_s` from the last one sent, at most one
    such per `min_interval_ns` after the last sent on change (`last_change_ns`; None: none
    yet). A stream set point does not hold one back, so a push reaches the vehicle within a
    tick, not a stream period; nothing goes on change before the first set point."""
    if now_ns >= next_periodic_ns:
        return True, False
    if last_sent_v is None or (last_change_ns is not None
                               and now_ns - last_change_ns < min_interval_ns):
        return False, False
    a, b = _floats3(v_ref, "v_ref"), _floats3(last_sent_v, "last_sent_v")
    dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    moved = math.sqrt(dx * dx + dy * dy + dz * dz)
    return (True, True) if moved > threshold_m_s else (False, False)


def _floats3(value: npt.ArrayLike, what: str) -> tuple[float, float, float]:
    """Three floats of a 3-vector (no numpy on the tick's path for an array of them)."""
    if isinstance(value, np.ndarray) and value.shape == (3,) and value.dtype == np.float64:
        x, y, z = value.tolist()
        return x, y, z
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{what} must be 3 numbers, got {value!r}")
    x, y, z = arr.tolist()
    return x, y, z


def fail_safe_text(out: StepOutput | None) -> str:
    """What a set point says of the hold: the reason, "" while flying, "starting" before the
    first tick."""
    if out is None:
        return FailReason.STARTING.value
    return "" if out.fail is None else out.fail.value


def step(inp: StepInput, params: StepParams) -> StepOutput:
    """One tick: force and vehicle velocity -> v_ref and xi_ref, or zero when failing safe."""
    reason = fail_reason(inp, params)
    b = inp.boundary
    if reason is None:
        assert b is not None
        fld, dkb = b.field, b.params
    else:  # fail safe: nothing observed, everything blocked -> v_ref = 0, xi_ref = 0
        fld, dkb = EMPTY_FIELD, params.no_boundary_params if b is None else b.fail_params
    fresh = (inp.force_n is not None and inp.device_age_ms is not None
             and inp.device_age_ms <= params.device_stale_ms)
    force = inp.force_n if fresh and inp.force_n is not None else ZERO3
    v_body = inp.velocity_body_m_s if inp.velocity_body_m_s is not None else ZERO3
    v_max: float | None = None
    age: float | None = None
    if reason is None:
        v_max = dkb.v_max
        if params.delay_margin_m is not None:
            age = applied_age_ms(
                scan_age_ms=_first(inp.oldest_scan_age_ms, inp.scans_age_ms),
                clock_uncertainty_ms=inp.clock_uncertainty_ms or 0.0,
                downlink_ms=inp.downlink_ms, setpoint_hold_ms=params.setpoint_hold_ms,
                tracking_lag_ms=params.tracking_lag_ms)
            v_max = delay_limited_v_max(dkb.v_max, age_ms=age, margin_m=params.delay_margin_m)
    # the whole boundary shrinks with v_max (the ball and every b_j), its prepared constraints
    # kept; the same limit for the servo reference, so the pilot feels it
    shrunk = v_max if v_max is not None and v_max < dkb.v_max else None
    v_ref = command_velocity(force, fld, dkb, v_max_m_s=shrunk)  # eq. 7 / projection onto C
    xi_ref = servo_reference(v_body, fld, dkb, v_max_m_s=shrunk)  # eq. 6 / god-object
    fx, fy, fz = force.tolist()
    vx, vy, vz = v_ref.tolist()
    u = math.sqrt(fx * fx + fy * fy + fz * fz) * params.k1
    # a fail-safe hold is not the boundary at work, whatever the pilot pushes
    active = reason is None and math.sqrt(vx * vx + vy * vy + vz * vz) < u - ACTIVE_TOL_M_S
    return StepOutput(v_ref_m_s=v_ref, xi_ref_m=xi_ref, xi_free_m=params.k2 * v_body,
                      force_n=force, active=active, fail=reason, v_max_m_s=v_max, age_ms=age)


def _first(a: float | None, b: float | None) -> float:
    """a, else b (flying, the scan ages exist)."""
    if a is not None:
        return a
    assert b is not None
    return b


def _vec3(value: npt.ArrayLike, what: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{what} must be 3 finite numbers, got {value!r}")
    x, y, z = arr.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{what} must be 3 finite numbers, got {value!r}")
    return x, y, z


def in_contact(xi_ref_m: npt.ArrayLike, xi_free_m: npt.ArrayLike, *, tol_m: float = 1e-6) -> bool:
    """True when the servo reference sits on the boundary (eq. 6 moved it off k2 v).

    xi_free_m is the unconstrained reference k2 v, xi_ref_m the one sent to the servo (the
    god-object); they differ only when the boundary is active.
    """
    a, b = _vec3(xi_ref_m, "xi_ref_m"), _vec3(xi_free_m, "xi_free_m")
    dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return math.sqrt(dx * dx + dy * dy + dz * dz) > tol_m


# --------------------------------------------------------------------------- episodes


class Change(Enum):
    """How a tick's reason changed the fail-safe state."""

    NONE = "none"
    STARTED = "started"  # a new episode (from flying, or at start)
    CHANGED = "changed"  # another reason within the same episode
    CLEARED = "cleared"  # flying again


@dataclass(frozen=True, kw_only=True)
class FailSafeHistory:
    """The current reason and the episodes (holds) so far.

    Each episode is counted once, under the reason that began it: a change of reason within
    a hold is logged (`fail_safe_line`) but not counted, so the counts sum to `episodes`.
    """

    current: FailReason | None = FailReason.STARTING  # None: flying
    episodes: int = 0
    counts: tuple[tuple[str, int], ...] = ()  # (reason value, episodes), first occurrence first
    first: FailReason | None = None


def note_reason(
    h: FailSafeHistory, reason: FailReason | None
) -> tuple[FailSafeHistory, Change]:
    """The history after a tick with `reason` (None: flying), and what changed."""
    if reason is h.current:
        return h, Change.NONE
    if reason is None:
        return replace(h, current=None), Change.CLEARED
    if h.current not in (None, FailReason.STARTING):
        return replace(h, current=reason), Change.CHANGED
    counts = dict(h.counts)
    counts[reason.value] = counts.get(reason.value, 0) + 1
    return FailSafeHistory(
        current=reason,
        episodes=h.episodes + 1,
        counts=tuple(counts.items()),
        first=h.first if h.first is not None else reason,
    ), Change.STARTED


def fail_safe_line(change: Change, was: FailReason | None, now: FailReason | None) -> str | None:
    """The log line for a tick that changed the fail-safe state from `was` to `now`.

    None when there is nothing to say: no change, or flying from the first tick (no hold).
    """
    if change is Change.STARTED:
        return f"fail safe: {now} (zero velocity, servo reference 0)"
    if change is Change.CHANGED:
        return f"fail safe: now {now} (was: {was})"
    if change is Change.CLEARED and was not in (None, FailReason.STARTING):
        return f"fail safe cleared (was: {was})"
    return None


def _first_ns(a: int | None, b: int) -> int:
    return b if a is None else a
