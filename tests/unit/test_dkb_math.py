"""Eq. 4-7 and the strict projection: table-driven corner cases."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from dkb_common import (
    DKBParams,
    RangeField,
    admissible_velocity,
    bearing_angles,
    boundary,
    command_velocity,
    eta,
    project,
    servo_reference,
)
from dkb_common.core.field import Coverage
from tests.unit.halfspaces import cast, planar_scan, wall

PAPER = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.8, d_th=1.5, mode="paper")
STRICT = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.8, d_th=1.5, mode="strict")
MODES = [PAPER, STRICT]


def with_(p: DKBParams, **kw: object) -> DKBParams:
    fields = {f: getattr(p, f) for f in p.__dataclass_fields__}
    fields.update(kw)
    return DKBParams(**fields)  # type: ignore[arg-type]


def ray(lam: float, direction: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> RangeField:
    """A single ray along `direction` with range `lam` (coverage 5 deg)."""
    d = np.array([direction], dtype=np.float64)
    return RangeField(d / np.linalg.norm(d), np.array([lam]))


# -- eq. 4 ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("theta", "phi", "expected"),
    [
        (0.0, 0.0, (1.0, 0.0, 0.0)),
        (math.pi / 2, 0.0, (0.0, 1.0, 0.0)),
        (math.pi, 0.0, (-1.0, 0.0, 0.0)),
        (0.0, math.pi / 2, (0.0, 0.0, 1.0)),
        (0.3, -0.4, (math.cos(0.3) * math.cos(0.4), math.sin(0.3) * math.cos(0.4), -math.sin(0.4))),
    ],
)
def test_eq4_bearing(theta: float, phi: float, expected: tuple[float, float, float]) -> None:
    """eta(theta, phi) is eq. 4 and bearing_angles inverts it."""
    e = eta(theta, phi)
    assert np.allclose(e, expected, atol=1e-12)
    t2, p2 = bearing_angles(e)
    assert np.allclose(eta(t2, p2), e, atol=1e-12)


def test_eq4_zero_vector_is_theta_phi_zero() -> None:
    """The paper's convention: a zero vector has bearing (0, 0)."""
    assert bearing_angles([0.0, 0.0, 0.0]) == (0.0, 0.0)


# -- eq. 5 ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("lam", "expected"),
    [
        (math.inf, 0.5),  # no return: k2 v_max
        (0.8 + 1.5, 0.5),  # at d_sf + d_th: the full workspace
        (0.8 + 0.75, 0.25),  # half way
        (0.8, 0.0),  # at d_sf: zero
        (0.5, -0.1),  # inside d_sf: negative
        (10.0, 0.5),  # far: capped by k2 v_max
    ],
)
def test_eq5_beta(lam: float, expected: float) -> None:
    """beta = min(k2 (lambda - d_sf) / d_th v_max, k2 v_max)."""
    for p in (PAPER, with_(PAPER, k2=2.0)):
        assert boundary(ray(lam), [1.0, 0.0, 0.0], p) == pytest.approx(p.k2 * expected)


@pytest.mark.parametrize(
    ("reading", "policy", "expected"),
    [
        (math.nan, "blocked", 0.0),
        (0.0, "blocked", 0.0),
        (-1.0, "blocked", 0.0),
        (-math.inf, "blocked", 0.0),
        (math.nan, "capped", 0.1),
        (math.nan, "free", 0.5),
    ],
)
def test_eq5_invalid_reading_follows_policy(reading: float, policy: str, expected: float) -> None:
    """A non-finite (other than +inf), zero or negative reading is unobserved."""
    p = with_(PAPER, unobserved=policy)
    assert boundary(ray(reading), [1.0, 0.0, 0.0], p) == pytest.approx(expected)


def test_eq5_outside_every_field_of_view_is_unobserved() -> None:
    """A bearing no ray covers follows the policy; one inside the coverage does not."""
    f = ray(math.inf)
    assert boundary(f, [0.0, 1.0, 0.0], PAPER) == 0.0
    assert boundary(f, eta(math.radians(4.0), 0.0), PAPER) == pytest.approx(0.5)
    assert boundary(f, eta(math.radians(6.0), 0.0), PAPER) == 0.0
    assert boundary(RangeField.empty(), [1.0, 0.0, 0.0], with_(PAPER, unobserved="free")) == 0.5


def test_eq5_rejects_bad_bearing() -> None:
    """A zero or non-finite bearing is a ValueError naming it."""
    with pytest.raises(ValueError, match="bearing"):
        boundary(ray(1.0), [0.0, 0.0, 0.0], PAPER)
    with pytest.raises(ValueError, match="bearing"):
        boundary(ray(1.0), [math.nan, 0.0, 0.0], PAPER)


# -- eq. 6 and 7 ----------------------------------------------------------------------------


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
@pytest.mark.parametrize(
    ("lam", "push", "expected"),
    [
        (math.inf, 0.3, 0.3),  # free: k1 f
        (math.inf, 0.9, 0.5),  # free but above v_max
        (0.8 + 1.5, 0.4, 0.4),  # the boundary is at v_max: not limiting 0.4
        (0.8 + 0.75, 0.4, 0.25),  # limited to beta / k2
        (0.8 + 0.75, 0.2, 0.2),  # inside the boundary: unchanged
        (0.8, 0.4, 0.0),  # at d_sf: stop
        (0.5, 0.4, -0.1),  # inside d_sf: back away
    ],
)
def test_eq7_head_on(params: DKBParams, lam: float, push: float, expected: float) -> None:
    """Head-on, strict and paper give eq. 7 (rear bearings free here, so it can back away)."""
    v = command_velocity([push, 0.0, 0.0], ray(lam), with_(params, unobserved="free"))
    assert np.allclose(v, [expected, 0.0, 0.0], atol=1e-9)


def test_strict_blocked_does_not_back_into_unobserved_bearings() -> None:
    """Strict + blocked: inside d_sf it would back away, but not into a bearing nobody sees."""
    assert np.allclose(command_velocity([0.4, 0.0, 0.0], ray(0.5), STRICT), [0.0, 0.0, 0.0])
    both = RangeField.fuse([ray(0.5), ray(3.0, (-1.0, 0.0, 0.0))])
    assert np.allclose(command_velocity([0.4, 0.0, 0.0], both, STRICT), [-0.1, 0.0, 0.0])


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
def test_eq6_servo_reference(params: DKBParams) -> None:
    """Eq. 6: k2 v inside the boundary, beta eta_v on it; strict equals paper head-on."""
    p = with_(params, k2=0.1)
    f = ray(0.8 + 0.75)
    assert np.allclose(servo_reference([0.2, 0.0, 0.0], f, p), [0.02, 0.0, 0.0])
    assert np.allclose(servo_reference([0.4, 0.0, 0.0], f, p), [0.025, 0.0, 0.0])


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
def test_zero_input_in_free_space_is_zero(params: DKBParams) -> None:
    """A zero force or velocity gives a zero set point and reference away from obstacles."""
    f = ray(3.0)
    assert np.array_equal(command_velocity([0.0, 0.0, 0.0], f, params), [0.0, 0.0, 0.0])
    assert np.array_equal(servo_reference([0.0, 0.0, 0.0], f, params), [0.0, 0.0, 0.0])


def test_zero_input_inside_dsf_paper_uses_bearing_zero() -> None:
    """Paper mode: with f = 0 the bearing is (0, 0), so inside d_sf ahead it backs away."""
    v = command_velocity([0.0, 0.0, 0.0], ray(0.5), with_(PAPER, unobserved="free"))
    assert np.allclose(v, [-0.1, 0.0, 0.0])


def test_zero_input_inside_dsf_strict_backs_away() -> None:
    """Strict mode: inside d_sf the projection of 0 onto C backs away along the normal."""
    v = command_velocity([0.0, 0.0, 0.0], ray(0.5), with_(STRICT, unobserved="free"))
    assert np.allclose(v, [-0.1, 0.0, 0.0])


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
@pytest.mark.parametrize(
    ("policy", "expected"), [("blocked", 0.0), ("capped", 0.1), ("free", 0.3)]
)
def test_unobserved_policy_every_mode(params: DKBParams, policy: str, expected: float) -> None:
    """A push into a bearing no sensor observes is limited by the policy, in both modes."""
    p = with_(params, unobserved=policy)
    f = ray(3.0)  # observes only +x
    v = command_velocity([0.0, 0.3, 0.0], f, p)
    assert np.linalg.norm(v) == pytest.approx(expected)
    if expected:
        assert v[1] > 0


def _strided(values: list[float]) -> np.ndarray:
    """A float64 3-vector that is a view with a stride (not contiguous)."""
    return np.repeat(np.asarray(values, dtype=np.float64), 2)[::2]


# a list, a float64 array (the tick's fast path), a strided view, another dtype
AS_INPUT = [list, lambda b: np.asarray(b, dtype=np.float64), _strided,
            lambda b: np.asarray(b, dtype=np.float32)]


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
@pytest.mark.parametrize("bad", [[math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf]])
@pytest.mark.parametrize("as_input", AS_INPUT, ids=["list", "f64", "strided", "f32"])
def test_non_finite_inputs_raise_naming_the_argument(params: DKBParams, bad: list[float],
                                                     as_input: Any) -> None:
    """A non-finite f_user or v raises ValueError naming the argument, whatever its form."""
    with pytest.raises(ValueError, match="f_user: must be finite"):
        command_velocity(as_input(bad), ray(1.0), params)
    with pytest.raises(ValueError, match=r"^v: must be finite"):
        servo_reference(as_input(bad), ray(1.0), params)


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
@pytest.mark.parametrize("as_input", AS_INPUT, ids=["list", "f64", "strided", "f32"])
def test_every_input_form_gives_the_same_result(params: DKBParams, as_input: Any) -> None:
    """The fast path for a float64 array gives what a list gives."""
    f, v = [0.5, 2.0, 0.25], [0.2, -0.1, 0.0]
    field = ray(1.0)
    assert command_velocity(as_input(f), field, params).tolist() == pytest.approx(
        command_velocity(f, field, params).tolist(), abs=1e-6)
    assert servo_reference(as_input(v), field, params).tolist() == pytest.approx(
        servo_reference(v, field, params).tolist(), abs=1e-6)


def test_wrong_shape_raises() -> None:
    """A vector that is not a 3-vector is rejected."""
    with pytest.raises(ValueError, match="f_user"):
        command_velocity([1.0, 0.0], ray(1.0), STRICT)
    with pytest.raises(ValueError, match="f_user"):
        command_velocity(["a", 0.0, 0.0], ray(1.0), STRICT)


# -- strict mode geometry -------------------------------------------------------------------


@pytest.mark.parametrize("d_th", [1.0, 1.5])
@pytest.mark.parametrize("push", [0.1, 0.3, 0.5])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_wall_slide_at_dsf_plus_20cm(d_th: float, push: float, side: float) -> None:
    """A push parallel to a flat wall at d_sf + 0.2 m gives a set point within 10 % of the push."""
    p = with_(STRICT, d_th=d_th)
    f = planar_scan([wall(0.0, p.d_sf + 0.2)])
    v = command_velocity([0.0, side * push, 0.0], f, p)
    assert abs(v[1] - side * push) <= 0.1 * push
    assert abs(v[0]) <= 0.1 * push  # neither pushed away nor pulled in


def test_per_ray_constraints_would_fail_the_slide() -> None:
    """Constraining every ray separately slows the slide by more than 10 % (why minima are used)."""
    p = STRICT
    f = planar_scan([wall(0.0, p.d_sf + 0.2)])
    lam = f.lambdas
    ok = np.isfinite(lam) & (lam < p.binding_range_m)
    rows = [
        (*(float(x) for x in n), p.v_max * (float(lam_i) - p.d_sf) / p.d_th)
        for n, lam_i in zip(f.directions[ok], lam[ok], strict=True)
    ]
    v = project((0.0, 0.5, 0.0), rows, p.v_max)  # type: ignore[arg-type]
    assert v[1] < 0.45
    strict = command_velocity([0.0, 0.5, 0.0], f, p)
    assert strict[1] >= 0.45


@pytest.mark.parametrize("angle_deg", [15.0, 30.0, 45.0, 60.0, 75.0])
@pytest.mark.parametrize("clearance", [0.8, 1.0, 1.5])
def test_oblique_push_keeps_inequality_11(angle_deg: float, clearance: float) -> None:
    """Strict: the speed towards the nearest point never exceeds v_max (lambda - d_sf) / d_th."""
    f = planar_scan([wall(0.0, clearance)])
    a = math.radians(angle_deg)
    v = command_velocity([0.5 * math.cos(a), 0.5 * math.sin(a), 0.0], f, STRICT)
    assert v[0] <= STRICT.v_max * (clearance - STRICT.d_sf) / STRICT.d_th + 1e-9
    assert np.linalg.norm(v) <= STRICT.v_max + 1e-9
    # the tangential part of the push is kept (the vehicle slides)
    assert v[1] == pytest.approx(0.5 * math.sin(a), rel=1e-6)


def test_inside_corner_two_constraints_active() -> None:
    """In an inside corner both walls bind: no approach to either, at d_sf from both."""
    f = planar_scan([wall(0.0, STRICT.d_sf), wall(90.0, STRICT.d_sf)])
    cons = f.constraints(v_max=0.5, d_sf=0.8, d_th=1.5, window_rad=STRICT.minima_window_rad)
    assert len(cons.rows) == 2
    v = command_velocity([0.4, 0.4, 0.0], f, STRICT)
    assert np.allclose(v, [0.0, 0.0, 0.0], atol=1e-9)
    v = command_velocity([0.4, -0.3, 0.0], f, STRICT)  # slide out along the first wall
    assert v[0] == pytest.approx(0.0, abs=1e-9)
    assert v[1] == pytest.approx(-0.3)


def test_outside_corner_one_constraint_towards_the_edge() -> None:
    """A box edge pointing at the vehicle gives one constraint along the bearing of the edge."""
    # wedge with its edge at (1.2, 0): half-spaces x - y >= 1.2 / sqrt2 ... rotated square corner
    s = 1.0 / math.sqrt(2.0)
    corner = [((s, s, 0.0), 1.2 * s), ((s, -s, 0.0), 1.2 * s)]
    f = planar_scan([corner])
    cons = f.constraints(v_max=0.5, d_sf=0.8, d_th=1.5, window_rad=STRICT.minima_window_rad)
    assert len(cons.rows) == 1
    assert np.allclose(cons.normals[0], [1.0, 0.0, 0.0], atol=1e-3)
    assert cons.lambdas[0] == pytest.approx(1.2, abs=1e-3)


def test_empty_admissible_set_is_defined() -> None:
    """Inside d_sf on opposite sides C is empty: the result is finite, within v_max, balanced."""
    n = 1440  # a 360-degree scan, so both walls are seen at their nearest points
    angles = 2.0 * math.pi * np.arange(n) / n
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros(n)], axis=1)
    ranges = cast([wall(0.0, 0.6), wall(180.0, 0.7)], np.zeros(3), dirs)
    ranges[ranges > 4.0] = np.inf
    field = RangeField.from_planar_scan(ranges, angle_min=0.0, angle_increment=2 * math.pi / n)
    # C: v_x <= 0.5 (0.6 - 0.8) / 1.5 and -v_x <= 0.5 (0.7 - 0.8) / 1.5: empty
    b_ahead, b_behind = 0.5 * (0.6 - 0.8) / 1.5, 0.5 * (0.7 - 0.8) / 1.5
    balanced = (b_ahead - b_behind) / 2.0  # equal violation of both
    for push in ([0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [-0.5, 0.0, 0.0], [0.0, 0.4, 0.0]):
        v = command_velocity(push, field, STRICT)
        assert np.all(np.isfinite(v))
        assert np.linalg.norm(v) <= STRICT.v_max + 1e-9
        assert v[0] == pytest.approx(balanced, abs=1e-6)  # backs away from the nearer wall
    # motion along the corridor stays free
    assert command_velocity([0.0, 0.4, 0.0], field, STRICT)[1] == pytest.approx(0.4, abs=1e-6)


def test_fov_edge_returns_bind_conservatively() -> None:
    """A wall seen only up to the edge of the field of view binds at the edge ray (safe side)."""
    f = planar_scan([wall(180.0, 0.7)])
    cons = f.constraints(v_max=0.5, d_sf=0.8, d_th=1.5, window_rad=STRICT.minima_window_rad)
    assert len(cons.rows) == 2
    assert np.allclose(np.abs(cons.normals[:, 1]), math.sqrt(0.5), atol=1e-3)


@pytest.mark.parametrize("d", [0.9, 1.2, 1.6, 2.0, 2.5])
@pytest.mark.parametrize("push", [0.1, 0.4, 0.8])
def test_head_on_strict_equals_paper_on_scans(d: float, push: float) -> None:
    """Head-on at a flat wall seen by the laser, strict equals paper."""
    f = planar_scan([wall(0.0, d)])
    a = command_velocity([push, 0.0, 0.0], f, PAPER)
    b = command_velocity([push, 0.0, 0.0], f, STRICT)
    assert np.allclose(a, b, atol=1e-9)


def test_set_point_never_exceeds_v_max_in_strict() -> None:
    """Strict projection is within v_max for any push (and for corners)."""
    f = planar_scan([wall(0.0, 1.0), wall(90.0, 1.3), wall(-90.0, 2.0)])
    rng = np.random.default_rng(1)
    for _ in range(200):
        push = rng.normal(size=3) * 0.6
        push[2] = 0.0
        v = command_velocity(push, f, STRICT)
        assert np.linalg.norm(v) <= STRICT.v_max * (1 + 1e-9)


# -- the paper mode's weakness --------------------------------------------------------------


def _oblique_approach(params: DKBParams, angle_deg: float, steps: int = 6000) -> float:
    """Push at angle_deg to the normal of a wall 2 m ahead, exact tracking: min clearance."""
    a = math.radians(angle_deg)
    f_user = np.array([0.4 * math.cos(a), 0.4 * math.sin(a), 0.0])
    clearance, dt, min_c = 2.0, 0.01, 2.0
    for _ in range(steps):
        v = command_velocity(f_user, planar_scan([wall(0.0, clearance)]), params)
        clearance -= v[0] * dt
        min_c = min(min_c, clearance)
    return min_c


@pytest.mark.parametrize("angle_deg", [30.0, 60.0])
def test_paper_mode_oblique_clearance_tends_to_dsf_cos_angle(angle_deg: float) -> None:
    """Paper mode: pushing obliquely the clearance tends to d_sf cos(angle); strict keeps d_sf."""
    paper = _oblique_approach(PAPER, angle_deg)
    assert paper == pytest.approx(PAPER.d_sf * math.cos(math.radians(angle_deg)), abs=0.02)
    assert paper < PAPER.d_sf - 0.09
    strict = _oblique_approach(STRICT, angle_deg)
    assert strict >= STRICT.d_sf - 1e-6


# -- parameters -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("k1", 0.0),
        ("k2", -1.0),
        ("v_max", math.inf),
        ("d_sf", math.nan),
        ("d_th", 0.0),
        ("mode", "fast"),
        ("unobserved", "maybe"),
        ("unobserved_speed_m_s", -0.1),
        ("unobserved_speed_m_s", 0.9),
        ("minima_window_rad", 4.0),
        ("unobserved_margin_rad", 0.0),
        ("unobserved_margin_rad", 2.0),
        ("unobserved_up_m_s", -0.1),
        ("unobserved_up_m_s", 0.9),
        ("unobserved_up_m_s", math.nan),
        ("unobserved_up_m_s", "slow"),
        ("k1", "1"),
        ("d_sf", True),
    ],
)
def test_params_validation_names_the_field(field: str, value: object) -> None:
    """A bad DKBParams value raises ValueError naming the field."""
    with pytest.raises(ValueError, match=rf"DKBParams\.{field}"):
        with_(STRICT, **{field: value})


def test_params_are_frozen_and_default_strict_blocked() -> None:
    """DKBParams is immutable; the defaults are strict mode and blocked unobserved bearings."""
    p = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.8, d_th=1.5)
    assert p.mode == "strict"
    assert p.unobserved == "blocked"
    with pytest.raises(AttributeError):
        p.k1 = 2.0  # type: ignore[misc]


# -- unobserved parts: the blend, the vertical part, v_max override ----------------------------

LASER_INC = math.radians(0.25)
LASER_MIN = math.radians(-135.0)
MARGIN = math.radians(10.0)
C5 = math.radians(5.0)  # default coverage of a laser ray


def laser(ranges: float | np.ndarray = math.inf) -> RangeField:
    """The 270-degree Hokuyo (1081 rays) with every ray at `ranges`."""
    r = np.broadcast_to(np.asarray(ranges, dtype=np.float64), (1081,)).copy()
    return RangeField.from_planar_scan(r, angle_min=LASER_MIN, angle_increment=LASER_INC)


def down_ranger(range_m: float) -> RangeField:
    """A one-ray rangefinder pointing down (PITCH_270: sensor x along body -z)."""
    rot = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    return RangeField.from_planar_scan([range_m], angle_min=0.0, angle_increment=0.0,
                                       rotation=rot, coverage_rad=math.radians(15.0))


K01 = DKBParams(k1=0.1, k2=0.1, v_max=0.5, d_sf=0.6, d_th=1.0)


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
def test_vertical_push_does_not_kill_the_forward_part(params: DKBParams) -> None:
    """Planar scan in free space, nothing sees up: [3, 0, 3] N gives the forward 0.3 m/s only."""
    v = command_velocity([3.0, 0.0, 3.0], laser(), with_(params, k1=0.1))
    assert np.allclose(v, [0.3, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    ("up", "push", "fld", "expected_z"),
    [
        (None, 3.0, laser(), 0.0),  # blocked: no climb where nothing sees up
        (0.25, 3.0, laser(), 0.25),  # a capped climb without an upward sensor
        (0.25, 1.0, laser(), 0.1),  # below the cap: unchanged
        (0.25, -3.0, laser(), 0.0),  # the cap is for climbing only; descent stays blocked
        (None, -3.0, RangeField.fuse([laser(), down_ranger(2.0)]), -0.3),  # floor 2 m below
        (None, -3.0, RangeField.fuse([laser(), down_ranger(1.1)]), -0.25),  # b = 0.5 (1.1-0.6)
        (None, -3.0, RangeField.fuse([laser(), down_ranger(0.6)]), 0.0),  # at d_sf: stop
    ],
)
def test_vertical_part(up: float | None, push: float, fld: RangeField, expected_z: float) -> None:
    """Up / down follow their own sensors, unobserved_up_m_s, and the floor's constraint."""
    p = with_(K01, unobserved_up_m_s=up)
    v = command_velocity([2.0, 0.0, push], fld, p)
    assert v[2] == pytest.approx(expected_z, abs=1e-9)
    assert v[0] == pytest.approx(0.2, abs=1e-9)  # the forward part passes whatever the vertical


@pytest.mark.parametrize("fld", [RangeField.empty(), laser(math.nan)], ids=["empty", "all-invalid"])
def test_no_valid_ray_allows_no_climb(fld: RangeField) -> None:
    """A field without a single valid ray (the fail-safe one) gives zero, climb cap or not."""
    p = with_(K01, unobserved_up_m_s=0.25)
    assert np.array_equal(command_velocity([3.0, 1.0, 3.0], fld, p), [0.0, 0.0, 0.0])
    assert np.array_equal(servo_reference([0.3, 0.0, 0.3], fld, p), [0.0, 0.0, 0.0])


def edge_weight(inside_rad: float, margin_rad: float = MARGIN) -> float:
    """The expected weight at `inside_rad` inside the observed edge of the laser's arc."""
    return max(0.0, min(1.0, inside_rad / margin_rad))


@pytest.mark.parametrize("policy", ["blocked", "capped", "free"])
@pytest.mark.parametrize("inside_deg", [-5.0, 0.0, 2.5, 5.0, 7.5, 10.0, 30.0])
def test_horizontal_blend_at_the_blind_edge(policy: str, inside_deg: float) -> None:
    """At the laser's edge (135 + 5 deg coverage) the speed blends from the limit to the push."""
    p = with_(K01, unobserved=policy)
    edge = math.radians(135.0) + C5
    az = edge - math.radians(inside_deg)
    f = 4.0 * np.array([math.cos(az), math.sin(az), 0.0])  # 0.4 m/s
    v = command_velocity(f, laser(), p)
    w = edge_weight(math.radians(inside_deg))
    limit = p.unobserved_limit_m_s
    expected = 0.4 * (w + (1 - w) * min(1.0, limit / 0.4))
    assert np.linalg.norm(v) == pytest.approx(expected, abs=1e-9)
    assert np.allclose(np.cross(v, f), 0.0, atol=1e-12)  # only slowed, never turned


@pytest.mark.parametrize(
    ("beam_deg", "off_deg", "speed"),
    [(15.0, 0.0, 0.3), (15.0, 7.5, 0.225), (4.0, 0.0, 0.3), (4.0, 2.0, 0.15), (4.0, 4.5, 0.0)],
)
def test_narrow_beam_passes_at_its_centre(beam_deg: float, off_deg: float, speed: float) -> None:
    """A rear beam passes in full at its centre; its margin is min(margin, half its width)."""
    sonar = RangeField.from_planar_scan([3.0], angle_min=math.pi, angle_increment=0.0,
                                        coverage_rad=math.radians(beam_deg))
    f = RangeField.fuse([laser(), sonar])
    az = math.pi - math.radians(off_deg)
    v = command_velocity([3 * math.cos(az), 3 * math.sin(az), 0.0], f, K01)
    assert np.linalg.norm(v) == pytest.approx(speed, abs=1e-9)


def _yaw_roll(yaw_deg: float, roll_deg: float) -> np.ndarray:
    y, r = math.radians(yaw_deg), math.radians(roll_deg)
    rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0, 0, 1]])
    c, s = math.cos(r), math.sin(r)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return rz @ rx


def _blind_laser(rotation: np.ndarray | None = None) -> RangeField:
    r = np.full(1081, 3.0)
    r[300:420] = np.nan  # a blind run inside the laser's sector
    return RangeField.from_planar_scan(r, angle_min=LASER_MIN, angle_increment=LASER_INC,
                                       rotation=rotation)


def _grid() -> RangeField:
    r = np.full((16, 180), 2.0)
    r[:, 40:70] = np.nan  # a blind run of columns
    r[7:9, 100:110] = np.nan  # blind only near the horizon
    return RangeField.from_grid(r, azimuth_min=-math.pi, azimuth_increment=math.radians(2.0),
                                elevation_min=math.radians(-15.0),
                                elevation_increment=math.radians(2.0), rotation=_yaw_roll(30, 0))


SONAR = RangeField.from_planar_scan([3.0], angle_min=math.pi, angle_increment=0.0,
                                    coverage_rad=math.radians(15.0))


@pytest.mark.parametrize(
    "fld",
    [
        RangeField.fuse([_blind_laser(), SONAR]),
        _blind_laser(_yaw_roll(70.0, 0.0)),  # turned
        _blind_laser(_yaw_roll(-20.0, 180.0)),  # upside down
        _blind_laser(_yaw_roll(0.0, 60.0)),  # tilted: sampled
        _grid(),
        RangeField(np.array([[0.0, 1.0, 0.0], [math.cos(0.05), 0.0, math.sin(0.05)]]),
                   np.array([1.0, 2.0])),  # loose rays, one slightly above the horizon
    ],
    ids=["laser+sonar", "yawed", "upside-down", "tilted", "grid", "rays"],
)
def test_coverage_weight_agrees_with_observes(fld: RangeField) -> None:
    """The prepared arcs give w > 0 exactly where observes() holds, but within 0.15 deg of an
    edge (the sampled tilted sensor) or rounding."""
    cov = fld.coverage()
    tol = math.radians(0.15)
    for az in np.radians(np.arange(-180.0, 180.0, 0.1)):
        seen = fld.observes((math.cos(az), math.sin(az), 0.0))
        w = cov.weight(float(az), MARGIN)
        if seen != (w > 0.0):
            near = [fld.observes((math.cos(az + d), math.sin(az + d), 0.0)) for d in (-tol, tol)]
            assert near[0] != near[1], math.degrees(az)


@pytest.mark.parametrize(("arc_deg", "az_deg", "margin_deg", "expected"), [
    ((-10.0, 10.0), 0.0, 5.0, 1.0),  # deeper than the margin
    ((-10.0, 10.0), -10.0, 5.0, 0.0),  # on the edge
    ((-10.0, 10.0), -7.5, 5.0, 0.5),  # half way through the margin
    ((-10.0, 10.0), 8.0, 5.0, 0.4),  # near the upper edge
    ((-10.0, 10.0), 11.0, 5.0, 0.0),  # outside
    ((-2.0, 2.0), 0.0, 5.0, 1.0),  # narrower than two margins: full at its centre
    ((-2.0, 2.0), 1.0, 5.0, 0.5),  # ... the margin is its half width
    ((-10.0, 10.0), 3.0, 0.0, 0.0),  # no margin: nothing passes
    ((170.0, 190.0), -175.0, 5.0, 1.0),  # an arc across +-180 deg (azimuths mod 360)
    ((170.0, 190.0), -172.0, 5.0, 0.4),
])
def test_coverage_weight_table(arc_deg: tuple[float, float], az_deg: float, margin_deg: float,
                               expected: float) -> None:
    """w = min(1, (x - a) / m, (b - x) / m) inside an arc [a, b], m = min(margin, half width);
    0 outside and with no margin."""
    lo, hi = (math.radians(a) for a in arc_deg)  # in [0, 2 pi), the one across 0 from < 0
    cov = Coverage(arc_lo=(lo,), arc_hi=(hi,), up=False, down=False, blind=False)
    w = cov.weight(math.radians(az_deg), math.radians(margin_deg))
    assert w == pytest.approx(expected, abs=1e-9)


def test_coverage_all_round_and_vertical() -> None:
    """A full circle of rays is all round (w = 1 everywhere); a down ranger observes -z only."""
    f = RangeField.from_planar_scan(np.full(360, 3.0), angle_min=0.0,
                                    angle_increment=math.radians(1.0))
    assert f.coverage().all_round and f.coverage().weight(2.0, MARGIN) == 1.0
    d = down_ranger(1.0).coverage()
    assert d.down and not d.up and d.arc_lo == ()


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
def test_v_max_override_shrinks_the_boundary(params: DKBParams) -> None:
    """v_max_m_s scales the ball and every bound: head-on 1.55 m from a wall, half v_max."""
    f = ray(0.8 + 0.75)  # b = 0.25 at v_max 0.5
    p = with_(params, unobserved="free")
    v = command_velocity([0.4, 0.0, 0.0], f, p, v_max_m_s=0.25)
    assert np.allclose(v, [0.125, 0.0, 0.0])
    assert np.allclose(servo_reference([0.4, 0.0, 0.0], f, p, v_max_m_s=0.25), [0.125, 0, 0])
    assert np.allclose(command_velocity([0.4, 0.0, 0.0], f, p, v_max_m_s=0.0), 0.0)
    assert np.allclose(command_velocity([0.0, 0.4, 0.0], f, p, v_max_m_s=0.1), [0.0, 0.1, 0.0])


@pytest.mark.parametrize("bad", [-0.1, 0.6, math.nan, math.inf, "0.2", True])
def test_v_max_override_rejects_bad_values(bad: object) -> None:
    """A v_max_m_s outside [0, v_max] or not a number raises naming it."""
    with pytest.raises(ValueError, match="v_max_m_s"):
        command_velocity([0.4, 0.0, 0.0], ray(2.0), STRICT, v_max_m_s=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="v_max_m_s"):
        admissible_velocity([0.4, 0.0, 0.0], ray(2.0), STRICT, v_max_m_s=bad)  # type: ignore[arg-type]


def test_admissible_velocity_is_the_strict_rule_at_k1_1() -> None:
    """admissible_velocity projects a velocity (k1 = 1) in strict mode whatever params.mode."""
    f = planar_scan([wall(30.0, 1.2)])
    p = with_(STRICT, k1=0.1, unobserved="free")
    v = np.array([0.4, 0.0, 0.0])
    strict = admissible_velocity(v, f, p)
    assert np.allclose(strict, command_velocity(v / 0.1, f, p))
    assert np.allclose(admissible_velocity(v, f, with_(p, mode="paper")), strict)
    n = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0)), 0.0])
    assert float(strict @ n) <= 0.5 * (1.2 - 0.8) / 1.5 + 1e-9  # inequality (11)
    assert np.linalg.norm(strict) <= np.linalg.norm(v) + 1e-12
    with pytest.raises(ValueError, match=r"^v:"):
        admissible_velocity([math.nan, 0.0, 0.0], f, p)
