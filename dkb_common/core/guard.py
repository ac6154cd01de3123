"""The velocity executor's onboard guard: every set point, before it goes to the autopilot, is
limited by the boundary's own rule (strict mode) on the vehicle's newest scans.

The base station computes the boundary from scans that are a link delay old; onboard the scans
are fresh (zero link latency), so the guard catches what the delay let through. It can only
slow a set point, never speed it up or turn it towards an obstacle (`guard`); with no fresh
scan at all it blocks (zero: hold).

Scans are held with the boundary's `held_scan` / `keep_scan`; `guard_view` fuses the fresh ones
into one field only when the set of scans changes (a new scan, or one going stale), so a tick
costs a projection and no build; a newer scan with the same readings keeps its field
(`held_scan`), and the fused field is kept with it. Ages are judged on the vehicle's own
clock: the scans and the executor are on the same host. Nothing here reads a clock or keeps
hidden state.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import StrEnum

from dkb_common.core import dkb_math
from dkb_common.core.boundary_fusion import FUTURE_MARGIN_MS, HeldScans
from dkb_common.core.field import RangeField
from dkb_common.core.frames import Vec3
from dkb_common.core.params import DKBParams

ZERO: Vec3 = (0.0, 0.0, 0.0)
TOL_M_S = 1e-9  # a set point changed by less than this is passed as it is


class GuardReason(StrEnum):
    """Why the guard changed a set point."""

    CUT = "cut"  # slowed (or slid along a constraint) to the admissible set
    NO_FRESH_SCAN = "no fresh scan"  # blocked: nothing to judge the set point by


@dataclass(frozen=True, kw_only=True, eq=False)
class GuardView:
    """The fused field of the fresh scans and which scans made it."""

    scans: tuple[tuple[str, int], ...]  # (sensor, stamp_ns) of each scan in the field
    field: RangeField | None  # None: no fresh scan
    parts: tuple[RangeField, ...] = ()  # the scans' own fields it was fused from

    @property
    def oldest_stamp_ns(self) -> int | None:
        return min((s for _, s in self.scans), default=None)


NO_VIEW = GuardView(scans=(), field=None)


def fresh_scans(held: HeldScans, now_ns: int, stale_ms: float) -> tuple[tuple[str, int], ...]:
    """(sensor, stamp) of the held scans that are fresh at now_ns (vehicle clock)."""
    stale_ns = stale_ms * 1e6
    future_ns = FUTURE_MARGIN_MS * 1e6
    out = []
    for sensor, h in sorted(held.items()):
        age_ns = now_ns - h.scan.stamp_ns
        if -future_ns <= age_ns <= stale_ns:
            out.append((sensor, h.scan.stamp_ns))
    return tuple(out)


def guard_view(
    held: HeldScans, now_ns: int, stale_ms: float, params: DKBParams, prev: GuardView = NO_VIEW
) -> GuardView:
    """The view of the fresh scans at now_ns: `prev` itself while the same scans are fresh,
    else their fused field with its strict-mode constraints prepared."""
    scans = fresh_scans(held, now_ns, stale_ms)
    if scans == prev.scans:
        return prev
    if not scans:
        return NO_VIEW
    parts = tuple(held[s].field for s, _ in scans)
    if prev.field is not None and len(parts) == len(prev.parts) and all(
            a is b for a, b in zip(parts, prev.parts, strict=True)):
        # newer scans that kept their fields (the same readings): the same fused field
        return GuardView(scans=scans, field=prev.field, parts=parts)
    f = RangeField.fuse(parts)
    f.constraints(v_max=params.v_max, d_sf=params.d_sf, d_th=params.d_th,
                  window_rad=params.minima_window_rad)
    return GuardView(scans=scans, field=f, parts=parts)


@dataclass(frozen=True, kw_only=True)
class GuardResult:
    """The set point to send and what the guard did to it."""

    velocity_m_s: Vec3
    cut_m_s: float = 0.0  # |in| - |out|
    reason: GuardReason | None = None  # None: passed unchanged

    @property
    def blocked(self) -> bool:
        return self.reason is GuardReason.NO_FRESH_SCAN


def _admissible(v: Vec3, field: RangeField, params: DKBParams, v_max_m_s: float | None) -> Vec3:
    """The core's admissible velocity (strict mode): the rule the base's boundary applies."""
    x, y, z = dkb_math.admissible_velocity(v, field, params, v_max_m_s=v_max_m_s).tolist()
    return x, y, z


def _dot(a: Vec3, b: tuple[float, ...]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _step_limit(v: Vec3, p: Vec3, rows: tuple[tuple[float, float, float, float], ...]) -> float:
    """The largest t in [0, 1] for which v + t (p - v) is no faster than v and, for each row
    (n, b), has <., n> <= max(<v, n>, b): it slows and never turns towards an obstacle."""
    d = (p[0] - v[0], p[1] - v[1], p[2] - v[2])
    dd = _dot(d, d)
    if dd == 0.0:
        return 1.0
    t = min(1.0, max(0.0, -2.0 * _dot(v, d) / dd))  # |v + t d| <= |v|
    for row in rows:
        a, c = _dot(v, row), _dot(p, row)
        cap = max(a, row[3])
        if c > cap:
            t = min(t, (cap - a) / (c - a))  # c > cap >= a
    return max(0.0, t)


def strict_params(params: DKBParams) -> DKBParams:
    """`params` in strict mode: the guard's rule, whatever mode the boundary's table names."""
    return params if params.mode == "strict" else dataclasses.replace(params, mode="strict")


def guard(
    v_sp: Vec3, field: RangeField | None, params: DKBParams, *, v_max_m_s: float | None = None
) -> GuardResult:
    """`v_sp` limited to the admissible set of `field` (strict mode); zero if field is None.

    The result is the admissible velocity where that is no faster than `v_sp` (the case
    whenever zero is admissible, i.e. no return is inside d_sf); otherwise the point nearest to
    it on the way from `v_sp` that is no faster and moves towards no constraint more than
    `v_sp` or the constraint allow. `v_sp` itself passes when it is admissible.
    """
    if field is None:
        speed = math.sqrt(_dot(v_sp, v_sp))
        return GuardResult(velocity_m_s=ZERO, cut_m_s=speed, reason=GuardReason.NO_FRESH_SCAN)
    strict = strict_params(params)
    p = _admissible(v_sp, field, strict, v_max_m_s)
    if max(abs(p[i] - v_sp[i]) for i in range(3)) <= TOL_M_S:
        return GuardResult(velocity_m_s=v_sp)
    v_max = strict.v_max if v_max_m_s is None else v_max_m_s
    rows = field.constraints(v_max=v_max, d_sf=strict.d_sf, d_th=strict.d_th,
                             window_rad=strict.minima_window_rad).rows
    t = _step_limit(v_sp, p, rows)
    out = (v_sp[0] + t * (p[0] - v_sp[0]), v_sp[1] + t * (p[1] - v_sp[1]),
           v_sp[2] + t * (p[2] - v_sp[2]))
    if max(abs(out[i] - v_sp[i]) for i in range(3)) <= TOL_M_S:
        return GuardResult(velocity_m_s=v_sp)  # nothing to do that would not speed it up
    cut = math.sqrt(_dot(v_sp, v_sp)) - math.sqrt(_dot(out, out))
    return GuardResult(velocity_m_s=out, cut_m_s=max(0.0, cut), reason=GuardReason.CUT)
