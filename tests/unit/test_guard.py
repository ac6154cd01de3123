"""The onboard guard: table cases, the never-faster / never-towards property, the scan view."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dkb_common.core.boundary_fusion import NO_SCANS, HeldScans, held_scan, keep_scan
from dkb_common.core.dkb_math import servo_reference
from dkb_common.core.field import DEFAULT_COVERAGE_RAD, RangeField
from dkb_common.core.frames import Vec3
from dkb_common.core.guard import (
    NO_VIEW,
    GuardReason,
    fresh_scans,
    guard,
    guard_view,
    strict_params,
)
from dkb_common.core.params import DKBParams
from dkb_common.wire.messages import RangeScan

PARAMS = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.6, d_th=1.0)
ANGLES = np.radians(np.arange(-135.0, 135.25, 0.25))
INC = math.radians(0.25)
TOL = 1e-6


def wall_ranges(distance_m: float, bearing_deg: float = 0.0) -> np.ndarray:
    """A flat wall `distance_m` away at `bearing_deg`, seen by a 270-degree laser."""
    c = np.cos(ANGLES - math.radians(bearing_deg))
    return np.where(c > 1e-3, distance_m / np.maximum(c, 1e-3), np.inf)


def laser(ranges: np.ndarray) -> RangeField:
    return RangeField.from_planar_scan(ranges, angle_min=float(ANGLES[0]), angle_increment=INC)


def norm(v: Vec3) -> float:
    return math.sqrt(sum(c * c for c in v))


WALL_07 = laser(wall_ranges(0.7))


@pytest.mark.parametrize(
    ("name", "v_in", "field", "want", "reason"),
    [
        ("free space passes", (0.4, 0.1, 0.0), laser(np.full(ANGLES.size, np.inf)),
         (0.4, 0.1, 0.0), None),
        ("wall 0.7 m ahead: 0.5 forward cut to b = 0.05", (0.5, 0.0, 0.0), WALL_07,
         (0.05, 0.0, 0.0), GuardReason.CUT),
        ("away from the wall at 120 deg (seen) passes", (-0.15, 0.25, 0.0), WALL_07,
         (-0.15, 0.25, 0.0), None),
        ("straight back: the laser's blind sector, blocked by the policy", (-0.3, 0.0, 0.0),
         WALL_07, (0.0, 0.0, 0.0), GuardReason.CUT),
        ("along the wall passes", (0.0, 0.4, 0.0), WALL_07, (0.0, 0.4, 0.0), None),
        ("oblique: slides, forward part cut", (0.3, 0.3, 0.0), WALL_07, (0.05, 0.3, 0.0),
         GuardReason.CUT),
        ("no fresh scan: blocked", (0.2, 0.0, 0.0), None, (0.0, 0.0, 0.0),
         GuardReason.NO_FRESH_SCAN),
        ("zero passes", (0.0, 0.0, 0.0), WALL_07, (0.0, 0.0, 0.0), None),
        ("inside d_sf, at rest: not pushed away (never faster)", (0.0, 0.0, 0.0),
         laser(wall_ranges(0.5)), (0.0, 0.0, 0.0), None),
    ],
)
def test_guard_table(name: str, v_in: Vec3, field: RangeField | None, want: Vec3,
                     reason: GuardReason | None) -> None:
    """Each case's output and reason."""
    res = guard(v_in, field, PARAMS)
    assert res.velocity_m_s == pytest.approx(want, abs=1e-6), name
    assert res.reason is reason, name
    assert res.cut_m_s == pytest.approx(max(0.0, norm(v_in) - norm(want)), abs=1e-6), name
    assert res.blocked is (reason is GuardReason.NO_FRESH_SCAN)


def test_guard_is_the_base_rule_in_strict_mode() -> None:
    """Where zero is admissible the guard gives the base's own admissible velocity, also for
    a paper-mode table (the guard always applies the strict rule)."""
    v = (0.45, -0.2, 0.0)
    want = servo_reference(v, WALL_07, PARAMS)
    paper = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.6, d_th=1.0, mode="paper")
    assert guard(v, WALL_07, paper).velocity_m_s == pytest.approx(tuple(want), abs=1e-9)


def test_strict_params() -> None:
    """A strict table is the guard's as it is (the same object); a paper one turns strict."""
    assert strict_params(PARAMS) is PARAMS
    paper = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.6, d_th=1.0, mode="paper")
    assert strict_params(paper) == DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.6, d_th=1.0)


def test_inside_d_sf_moving_in_is_only_slowed() -> None:
    """Inside d_sf moving towards the wall: the output is no faster and its approach speed is
    no larger than the input's (the projection alone would push away, faster than the input)."""
    f = laser(wall_ranges(0.5))  # b = 0.5 (0.5 - 0.6) / 1.0 = -0.05
    res = guard((0.01, 0.0, 0.0), f, PARAMS)
    assert norm(res.velocity_m_s) <= 0.01 + 1e-12
    assert res.velocity_m_s[0] <= 0.01 + 1e-12
    assert res.reason is GuardReason.CUT


# ------------------------------------------------------------------ property


def _rows(field: RangeField) -> tuple[tuple[float, float, float, float], ...]:
    return field.constraints(v_max=PARAMS.v_max, d_sf=PARAMS.d_sf, d_th=PARAMS.d_th,
                             window_rad=PARAMS.minima_window_rad).rows


def _world(walls: list[tuple[float, float]]) -> RangeField:
    r = np.full(ANGLES.size, np.inf)
    for bearing, dist in walls:
        r = np.minimum(r, wall_ranges(dist, bearing))
    return laser(r)


walls_st = st.lists(st.tuples(st.floats(-180.0, 180.0), st.floats(0.3, 3.0)), min_size=0,
                    max_size=4)
vel_st = st.tuples(*(st.floats(-1.0, 1.0) for _ in range(2)), st.floats(-0.3, 0.3))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(walls=walls_st, v=vel_st)
def test_guard_never_faster_never_towards(walls: list[tuple[float, float]], v: Vec3) -> None:
    """|out| <= |in|; for every constraint row (n, b): <out, n> <= max(<in, n>, b) + tol; an
    admissible input passes unchanged (random walls, some inside d_sf, random set points)."""
    f = _world(walls)
    res = guard(v, f, PARAMS)
    out = res.velocity_m_s
    assert norm(out) <= norm(v) + TOL
    for n0, n1, n2, b in _rows(f):
        a = v[0] * n0 + v[1] * n1 + v[2] * n2
        o = out[0] * n0 + out[1] * n1 + out[2] * n2
        assert o <= max(a, b) + TOL
    admissible = norm(v) <= PARAMS.v_max and all(
        v[0] * n0 + v[1] * n1 + v[2] * n2 <= b for n0, n1, n2, b in _rows(f))
    inside_fov = abs(math.degrees(math.atan2(v[1], v[0]))) < 130.0  # off the blind edges
    if admissible and inside_fov and v[2] == 0.0:
        assert out == pytest.approx(v, abs=1e-9)


# ------------------------------------------------------------------ the scan view


def scan(sensor: str, stamp_ns: int, distance_m: float = 0.7) -> RangeScan:
    return RangeScan(
        source="v1/sensor_publisher", seq=stamp_ns, stamp_ns=stamp_ns, sensor_id=sensor,
        angle_min_rad=float(ANGLES[0]), angle_increment_rad=INC, range_max_m=30.0,
        ranges_m=wall_ranges(distance_m).astype(np.float32), mount_offset_m=np.zeros(3),
        mount_rotation=np.eye(3), coverage_rad=DEFAULT_COVERAGE_RAD,
    )


def hold(*scans: RangeScan) -> HeldScans:
    held: HeldScans = NO_SCANS
    for s in scans:
        held, _ = keep_scan(held, held_scan(s))
    return held


MS = 1_000_000


@pytest.mark.parametrize(
    ("name", "stamps", "now_ms", "want"),
    [
        ("fresh", {"laser": 1000}, 1100, ("laser",)),
        ("stale after the limit", {"laser": 1000}, 1137, ()),
        ("one of two stale", {"laser": 1000, "sonar": 1100}, 1137, ("sonar",)),
        ("stamped far in the future", {"laser": 2000}, 1000, ()),
        ("a little ahead (clock skew) is fresh", {"laser": 1040}, 1000, ("laser",)),
    ],
)
def test_fresh_scans(name: str, stamps: dict[str, int], now_ms: int,
                     want: tuple[str, ...]) -> None:
    """Scans are fresh within the scan topic's limit on the vehicle clock."""
    held = hold(*(scan(s, t * MS) for s, t in stamps.items()))
    got = fresh_scans(held, now_ms * MS, 136.0)
    assert tuple(s for s, _ in got) == want, name


def test_view_is_built_once_per_set_of_scans() -> None:
    """The same fresh scans give the same view object (no rebuild per tick); a new scan or a
    stale one makes a new view; none fresh: no field."""
    held = hold(scan("laser", 1000 * MS))
    v1 = guard_view(held, 1010 * MS, 136.0, PARAMS)
    assert v1.field is not None and v1.scans == (("laser", 1000 * MS),)
    assert guard_view(held, 1020 * MS, 136.0, PARAMS, v1) is v1
    held2 = hold(scan("laser", 1000 * MS), scan("laser", 1028 * MS))
    v2 = guard_view(held2, 1030 * MS, 136.0, PARAMS, v1)
    assert v2 is not v1 and v2.oldest_stamp_ns == 1028 * MS
    assert guard_view(held2, 2000 * MS, 136.0, PARAMS, v2) is NO_VIEW
    assert guard((0.5, 0.0, 0.0), v2.field, PARAMS).velocity_m_s == pytest.approx(
        (0.05, 0.0, 0.0), abs=1e-6)


def test_view_fuses_every_fresh_sensor() -> None:
    """A fresh sonar behind and a laser ahead both constrain the set point."""
    sonar = RangeScan(
        source="v1/velocity_executor", seq=1, stamp_ns=1000 * MS, sensor_id="sonar",
        angle_min_rad=math.pi, angle_increment_rad=0.52, range_max_m=5.0,
        ranges_m=np.array([0.7], dtype=np.float32), mount_offset_m=np.zeros(3),
        mount_rotation=np.eye(3), coverage_rad=0.26,
    )
    held = hold(scan("laser", 1000 * MS), sonar)
    view = guard_view(held, 1010 * MS, 136.0, PARAMS)
    assert [s for s, _ in view.scans] == ["laser", "sonar"]
    back = guard((-0.5, 0.0, 0.0), view.field, PARAMS).velocity_m_s
    assert back[0] == pytest.approx(-0.05, abs=1e-3)


def test_a_newer_scan_with_the_same_readings_keeps_the_fused_field() -> None:
    """A sensor repeating its readings (a rangefinder's whole centimetres) keeps its field and
    the fused one, stamped anew; a changed reading builds both again."""
    first = scan("laser", 1000 * MS, 0.7)
    held: HeldScans = NO_SCANS
    held, _ = keep_scan(held, held_scan(first, held.get("laser")))
    v1 = guard_view(held, 1010 * MS, 136.0, PARAMS)
    same = held_scan(scan("laser", 1028 * MS, 0.7), held.get("laser"))
    assert same.field is held["laser"].field
    held, _ = keep_scan(held, same)
    v2 = guard_view(held, 1030 * MS, 136.0, PARAMS, v1)
    assert v2.field is v1.field and v2.oldest_stamp_ns == 1028 * MS
    moved = held_scan(scan("laser", 1056 * MS, 0.65), held.get("laser"))
    assert moved.field is not same.field
    held, _ = keep_scan(held, moved)
    v3 = guard_view(held, 1060 * MS, 136.0, PARAMS, v2)
    assert v3.field is not v1.field and v3.field is not None
    assert guard((0.5, 0.0, 0.0), v3.field, PARAMS).velocity_m_s[0] < guard(
        (0.5, 0.0, 0.0), v1.field, PARAMS).velocity_m_s[0]
