"""The velocity executor's deadman: which set points to take, and what to send each tick.

All times are ns on the vehicle's clock; a set point's stamp_ns must already be translated
into that clock (`setpoint_from_msg` takes the sender's `vehicle_stamp_ns`). Nothing here keeps
hidden state: the caller holds a DeadmanState and replaces it with what accept() or admit()
returns.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from types import MappingProxyType

from dkb_common.core.frames import Vec3
from dkb_common.wire.messages import VelocitySetpoint

_MS = 1_000_000


@dataclass(frozen=True, kw_only=True)
class DeadmanParams:
    """Limits of the executor's deadman."""

    watchdog_ms: int = 200  # no fresh set point this long -> zero velocity
    max_age_ms: int = 300  # a set point older than this (stamp to now) is stale
    max_future_ms: int = 50  # a stamp further ahead than this is a clock error
    source_forget_ms: int = 2000  # a source silent this long may restart its seq

    def __post_init__(self) -> None:
        for name in ("watchdog_ms", "max_age_ms", "source_forget_ms"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value > 0):
                raise ValueError(f"{name}: must be an int > 0, got {value!r}")
        if not (isinstance(self.max_future_ms, int) and self.max_future_ms >= 0):
            raise ValueError(f"max_future_ms: must be an int >= 0, got {self.max_future_ms!r}")


@dataclass(frozen=True, kw_only=True)
class Setpoint:
    """A velocity set point as the executor receives it."""

    source_id: str
    seq: int
    stamp_ns: int  # vehicle clock
    velocity_body_m_s: Vec3  # body FLU
    yaw_rate_rad_s: float


@dataclass(frozen=True, kw_only=True)
class Accepted:
    """A set point the deadman took, with its receive time (vehicle clock)."""

    setpoint: Setpoint
    recv_ns: int


@dataclass(frozen=True, kw_only=True)
class SetpointLimits:
    """The fastest set point the executor passes on (faster ones are dropped, not clipped)."""

    max_speed_m_s: float = 3.0  # |v|
    max_yaw_rate_rad_s: float = 2.0  # |yaw rate|

    def __post_init__(self) -> None:
        for name in ("max_speed_m_s", "max_yaw_rate_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value <= 100.0):
                raise ValueError(f"{name}: must be in (0, 100], got {value!r}")


class Verdict(Enum):
    """Accept or the reason for dropping."""

    ACCEPT = "accept"
    NON_FINITE = "non_finite"
    STALE = "stale"
    FUTURE = "future"
    OUT_OF_ORDER = "out_of_order"
    OVER_LIMIT = "over_limit"  # only from admit()


def setpoint_from_msg(msg: VelocitySetpoint) -> Setpoint:
    """The deadman's view of a set point: its stamp is the sender's vehicle-clock estimate."""
    v = msg.velocity_body_m_s
    return Setpoint(
        source_id=msg.source,
        seq=msg.seq,
        stamp_ns=msg.vehicle_stamp_ns,
        velocity_body_m_s=(float(v[0]), float(v[1]), float(v[2])),
        yaw_rate_rad_s=float(msg.yaw_rate_rad_s),
    )


def over_limit(sp: Setpoint, limits: SetpointLimits) -> bool:
    """True if the set point asks for more than the executor's limits (finite input)."""
    speed = math.sqrt(sum(c * c for c in sp.velocity_body_m_s))
    return speed > limits.max_speed_m_s or abs(sp.yaw_rate_rad_s) > limits.max_yaw_rate_rad_s


def judge(last: Accepted | None, new: Setpoint, now_ns: int, params: DeadmanParams) -> Verdict:
    """Verdict on `new` received at now_ns, given the last accepted set point of its source."""
    values = (*new.velocity_body_m_s, new.yaw_rate_rad_s)
    if len(new.velocity_body_m_s) != 3 or not all(math.isfinite(v) for v in values):
        return Verdict.NON_FINITE
    age_ns = now_ns - new.stamp_ns
    if age_ns > params.max_age_ms * _MS:
        return Verdict.STALE
    if -age_ns > params.max_future_ms * _MS:
        return Verdict.FUTURE
    if last is not None and last.setpoint.source_id == new.source_id:
        forgotten = now_ns - last.recv_ns > params.source_forget_ms * _MS
        if new.seq <= last.setpoint.seq and not forgotten:
            return Verdict.OUT_OF_ORDER
    return Verdict.ACCEPT


@dataclass(frozen=True, kw_only=True)
class DeadmanState:
    """Last accepted set point overall and per source."""

    last: Accepted | None = None
    by_source: Mapping[str, Accepted] = field(default_factory=lambda: MappingProxyType({}))


def accept(
    state: DeadmanState, new: Setpoint, now_ns: int, params: DeadmanParams
) -> tuple[DeadmanState, Verdict]:
    """Judge `new` against its source's history -> (next state, verdict)."""
    verdict = judge(state.by_source.get(new.source_id), new, now_ns, params)
    if verdict is not Verdict.ACCEPT:
        return state, verdict
    taken = Accepted(setpoint=new, recv_ns=now_ns)
    by_source = dict(state.by_source)
    by_source[new.source_id] = taken
    return replace(state, last=taken, by_source=MappingProxyType(by_source)), verdict


def admit(
    state: DeadmanState,
    new: Setpoint,
    now_ns: int,
    params: DeadmanParams,
    limits: SetpointLimits,
) -> tuple[DeadmanState, Verdict]:
    """The executor's intake: over the limits -> OVER_LIMIT (state kept), else accept()."""
    if over_limit(new, limits):
        return state, Verdict.OVER_LIMIT
    return accept(state, new, now_ns, params)


@dataclass(frozen=True, kw_only=True)
class TickOutput:
    """What the executor sends on one tick."""

    velocity_body_m_s: Vec3
    yaw_rate_rad_s: float
    fresh: bool  # False: the watchdog has tripped (or nothing was ever accepted)


ZERO_OUTPUT = TickOutput(velocity_body_m_s=(0.0, 0.0, 0.0), yaw_rate_rad_s=0.0, fresh=False)


def tick(last: Accepted | None, now_ns: int, params: DeadmanParams) -> TickOutput:
    """Velocity for this tick: the last set point while fresh, else zero (hover)."""
    if last is None:
        return ZERO_OUTPUT
    if now_ns - last.recv_ns > params.watchdog_ms * _MS:
        return ZERO_OUTPUT
    if now_ns - last.setpoint.stamp_ns > params.max_age_ms * _MS:
        return ZERO_OUTPUT
    sp = last.setpoint
    return TickOutput(
        velocity_body_m_s=sp.velocity_body_m_s, yaw_rate_rad_s=sp.yaw_rate_rad_s, fresh=True
    )


def safe_output(out: TickOutput) -> tuple[Vec3, float, bool]:
    """(velocity, yaw rate, held) to send: zero for anything non-finite."""
    values = (*out.velocity_body_m_s, out.yaw_rate_rad_s)
    if len(out.velocity_body_m_s) != 3 or not all(math.isfinite(v) for v in values):
        return (0.0, 0.0, 0.0), 0.0, True
    return out.velocity_body_m_s, out.yaw_rate_rad_s, not out.fresh


def limit_rise(last_m_s: Vec3, new_m_s: Vec3, dt_s: float, a_max_m_s2: float) -> Vec3:
    """`new_m_s`, its speed rising from |last_m_s| by at most a_max * dt (the direction kept:
    a scaled-down velocity stays in any admissible set that holds zero and the new one); a
    lower speed passes at once. a_max 0: no limit."""
    if a_max_m_s2 <= 0.0:
        return new_m_s
    cap = math.sqrt(sum(v * v for v in last_m_s)) + a_max_m_s2 * max(0.0, dt_s)
    return limit_speed(new_m_s, cap)


def limit_speed(v_m_s: Vec3, cap_m_s: float) -> Vec3:
    """`v_m_s` scaled down to speed `cap_m_s` if faster (the direction kept)."""
    x, y, z = v_m_s
    speed = math.sqrt(x * x + y * y + z * z)
    if speed <= cap_m_s:
        return v_m_s
    s = max(0.0, cap_m_s) / speed
    return (x * s, y * s, z * s)


def rise_cap_m_s(sent: Sequence[tuple[int, float]], now_ns: int, a_max_m_s2: float,
                 window_ns: int, late_ns: int = 0) -> float:
    """The fastest speed that may go out at now_ns, given the (t_ns, speed) sent before,
    oldest first (none: at rest): at most a_max * dt above the last one (dt at most one
    window) and at most a_max * window above the lowest speed that was out during the last
    window + late_ns, so that no window of that length sees the speed rise by more than
    a_max * window however the sends are spaced, even where each send reaches the autopilot
    up to late_ns later than the one before it (a window at the receiver then holds sends
    from window + late_ns; a sustained rise runs at a_max * window / (window + late_ns)).
    inf when a_max is 0 (no limit)."""
    if a_max_m_s2 <= 0.0:
        return math.inf
    if not sent:
        return 0.0
    t_last, s_last = sent[-1]
    cap = s_last + a_max_m_s2 * min(max(0.0, (now_ns - t_last) / 1e9), window_ns / 1e9)
    start_ns = now_ns - window_ns - max(0, late_ns)
    lowest = s_last
    for t, speed in reversed(sent):
        lowest = min(lowest, speed)
        if t <= start_ns:  # the speed that was out when the window began
            break
    else:
        lowest = 0.0  # no send that old: the vehicle was told nothing then, at rest
    return min(cap, lowest + a_max_m_s2 * window_ns / 1e9)
