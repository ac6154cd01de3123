"""Eq. 4-7 and the strict projection: table-driven corner cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dkb_common import (
    DKBParams,
    RangeField,
    bearing_angles,
    boundary,
    command_velocity,
    eta,
    project,
    servo_reference,
)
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
    v = command_velocity([0.0, 0.0, 0.0], ray(0.5), PAPER)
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


@pytest.mark.parametrize("params", MODES, ids=lambda p: p.mode)
@pytest.mark.parametrize("bad", [[math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf]])
def test_non_finite_inputs_raise_naming_the_argument(params: DKBParams, bad: list[float]) -> None:
    """A non-finite f_user or v raises ValueError naming the argument."""
    with pytest.raises(ValueError, match="f_user"):
        command_velocity(bad, ray(1.0), params)
    with pytest.raises(ValueError, match=r"^v:"):
        servo_reference(bad, ray(1.0), params)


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
