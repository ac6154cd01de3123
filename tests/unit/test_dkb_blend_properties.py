"""Property tests of the unobserved-part rule: Lipschitz in the push, continuous at blind edges,
the observed part passes, v_max_m_s equals a rebuild, and clearance with blind sectors.

The command is P_C+(B(P_C(k1 f))) (docs/boundary.md): P_C and P_C+ are projections onto convex
sets (1-Lipschitz), and the blend B scales the horizontal part by a factor of its azimuth whose
slope is at most 1 / m, m = min(unobserved_margin_rad, half the narrowest observed arc), and
clips the vertical part. So |cmd(f1) - cmd(f2)| <= (1 + 1 / m) k1 |f1 - f2|.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dkb_common import DKBParams, RangeField, command_velocity, servo_reference
from dkb_common.sim.world import World, random_clutter

FloatArray = npt.NDArray[np.float64]

PARAMS = DKBParams(k1=0.1, k2=0.1, v_max=0.5, d_sf=0.6, d_th=1.0)  # strict, blocked
LASER_N = 541  # the 270-degree laser at 0.5 deg (the Hokuyo's span, half its rays)
LASER_INC = math.radians(0.5)
LASER_MIN = math.radians(-135.0)
SONAR_HALF = math.radians(15.0)  # a 30-degree rear ultrasonic beam
LASER_DIRS = np.stack(
    [np.cos(LASER_MIN + LASER_INC * np.arange(LASER_N)),
     np.sin(LASER_MIN + LASER_INC * np.arange(LASER_N)), np.zeros(LASER_N)], axis=1)
_beam = math.pi + np.linspace(-SONAR_HALF, SONAR_HALF, 31)
SONAR_DIRS = np.stack([np.cos(_beam), np.sin(_beam), np.zeros(_beam.size)], axis=1)

EXAMPLES = settings(max_examples=60, deadline=None, derandomize=True)
FLIGHTS = settings(
    max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)


def lipschitz(field: RangeField, params: DKBParams) -> float:
    """The constant L of |cmd(f1) - cmd(f2)| <= L k1 |f1 - f2| for this field."""
    m = min(params.unobserved_margin_rad, field.coverage().narrowest_half_width_rad())
    return 1.0 + 1.0 / m


def sensors(world: World, pos: FloatArray) -> RangeField:
    """The 270-degree laser and the rear sonar (nearest echo inside its beam) at `pos`."""
    laser = world.raycast(pos, LASER_DIRS, 4.0)
    echo = float(world.raycast(pos, SONAR_DIRS, 4.0).min())
    return RangeField.fuse([
        RangeField.from_planar_scan(laser, angle_min=LASER_MIN, angle_increment=LASER_INC),
        RangeField.from_planar_scan([echo], angle_min=math.pi, angle_increment=0.0,
                                    coverage_rad=SONAR_HALF),
    ])


def random_field(seed: int, blind_runs: int) -> RangeField:
    """Laser and sonar in a random room, with `blind_runs` runs of invalid laser readings."""
    rng = np.random.default_rng(seed)
    world = random_clutter(rng, 5, ((-3.0, -3.0, 0.0), (3.0, 3.0, 2.0)),
                           keep_clear=[(0.0, 0.0, 1.0)], clear_radius_m=0.4,
                           size_min_m=0.3, full_height=True, walls="sides")
    f = sensors(world, np.array([0.0, 0.0, 1.0]))
    laser, sonar = f.segments
    r = laser.ranges.copy()
    for _ in range(blind_runs):
        start = int(rng.integers(0, LASER_N))
        r[start : start + int(rng.integers(1, 60))] = np.nan
    scan = RangeField.from_planar_scan(r, angle_min=LASER_MIN, angle_increment=LASER_INC)
    return RangeField.fuse([scan, RangeField(segments=[sonar])])


forces = st.tuples(st.floats(-8.0, 8.0), st.floats(-8.0, 8.0), st.floats(-3.0, 3.0))
policies = st.sampled_from(["blocked", "capped", "free"])


@EXAMPLES
@given(seed=st.integers(0, 2**31 - 1), blind=st.integers(0, 4), policy=policies,
       f1=forces, df=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
       step=st.sampled_from([1e-3, 0.05, 1.0, 10.0]), paper=st.booleans())
def test_command_is_lipschitz_in_the_push(
    seed: int, blind: int, policy: str, f1: tuple[float, float, float],
    df: tuple[float, float, float], step: float, paper: bool,
) -> None:
    """Strict: |cmd(f1) - cmd(f2)| <= (1 + 1/m) k1 |f1 - f2| on fields with blind sectors."""
    field = random_field(seed, blind)
    p = replace(PARAMS, unobserved=policy)  # type: ignore[arg-type]
    a = np.asarray(f1)
    b = a + step * np.asarray(df)
    da = np.linalg.norm(command_velocity(a, field, p) - command_velocity(b, field, p))
    assert da <= lipschitz(field, p) * p.k1 * float(np.linalg.norm(b - a)) + 1e-9
    dv = np.linalg.norm(servo_reference(a * p.k1, field, p) - servo_reference(b * p.k1, field, p))
    assert dv <= lipschitz(field, p) * p.k2 * p.k1 * float(np.linalg.norm(b - a)) + 1e-9


@EXAMPLES
@given(seed=st.integers(0, 2**31 - 1), policy=policies, push=st.floats(0.5, 8.0),
       edge=st.sampled_from([1, -1]), vertical=st.floats(-2.0, 2.0))
def test_continuous_across_a_blind_edge(
    seed: int, policy: str, push: float, edge: int, vertical: float
) -> None:
    """Sweeping the push's azimuth across the laser's edge, each 0.05-deg step moves the
    command by at most L k1 |df|; a v_h into a blind bearing is within the policy's limit."""
    field = random_field(seed, 0)
    p = replace(PARAMS, unobserved=policy)  # type: ignore[arg-type]
    bound = lipschitz(field, p) * p.k1
    edge_rad = edge * (math.radians(135.0) + math.radians(5.0))
    prev_f, prev_v = None, None
    for d in np.radians(np.arange(-25.0, 25.0, 0.05)):
        az = edge_rad + d
        f = np.array([push * math.cos(az), push * math.sin(az), vertical])
        v = command_velocity(f, field, p)
        rh = math.hypot(v[0], v[1])
        if rh > 0.0 and not field.observes((v[0] / rh, v[1] / rh, 0.0)):
            assert rh <= p.unobserved_limit_m_s + 1e-12
        if prev_v is not None and prev_f is not None:
            assert np.linalg.norm(v - prev_v) <= bound * np.linalg.norm(f - prev_f) + 1e-12
        prev_f, prev_v = f, v


@EXAMPLES
@given(seed=st.integers(0, 2**31 - 1), blind=st.integers(0, 3), policy=policies,
       f=st.tuples(st.floats(-2.8, 2.8), st.floats(-2.8, 2.8)), fz=st.floats(-2.8, 2.8))
def test_observed_part_passes(
    seed: int, blind: int, policy: str, f: tuple[float, float], fz: float
) -> None:
    """A vertical component does not change the horizontal command (|k1 f| <= v_max): the
    horizontal part is the command of the horizontal push alone, the vertical part the policy's."""
    field = random_field(seed, blind)
    p = replace(PARAMS, unobserved=policy)  # type: ignore[arg-type]
    flat = command_velocity([f[0], f[1], 0.0], field, p)
    tilted = command_velocity([f[0], f[1], fz], field, p)
    assert np.allclose(tilted[:2], flat[:2], atol=1e-12)
    assert abs(tilted[2]) == pytest.approx(min(abs(p.k1 * fz), p.unobserved_limit_m_s), abs=1e-12)


@EXAMPLES
@given(seed=st.integers(0, 2**31 - 1), blind=st.integers(0, 3), f=forces,
       v_max=st.floats(0.1, 0.5), policy=st.sampled_from(["blocked", "free"]),
       mode=st.sampled_from(["strict", "paper"]))
def test_v_max_override_equals_a_rebuild(
    seed: int, blind: int, f: tuple[float, float, float], v_max: float, policy: str, mode: str
) -> None:
    """v_max_m_s on a prepared field equals params with that v_max on a freshly built field."""
    field = random_field(seed, blind)
    p = replace(PARAMS, unobserved=policy, mode=mode)  # type: ignore[arg-type]
    command_velocity(f, field, p)  # prepared for p
    got = command_velocity(f, field, p, v_max_m_s=v_max)
    fresh = RangeField(segments=field.segments)
    want = command_velocity(f, fresh, replace(p, v_max=v_max))
    assert np.allclose(got, want, atol=1e-9)
    assert np.linalg.norm(got) <= v_max * (1 + 1e-9)


pushes = st.tuples(st.floats(-math.pi, math.pi), st.floats(1.0, 8.0), st.floats(-2.0, 2.0),
                   st.integers(50, 300))


@FLIGHTS
@given(seed=st.integers(0, 2**31 - 1), n_boxes=st.integers(2, 7),
       pushes=st.lists(pushes, min_size=3, max_size=5), yaw=st.floats(-math.pi, math.pi))
def test_clearance_with_blind_sectors(
    seed: int, n_boxes: int, pushes: list[tuple[float, float, float, int]], yaw: float
) -> None:
    """Laser + rear sonar (blind sectors at +-(140..165) deg), a kinematic vehicle flown by
    random pushes at 100 Hz under the blocked rule: clearance >= d_sf - TOL_BLIND_M."""
    world = random_clutter(np.random.default_rng(seed), n_boxes,
                           ((-3.0, -3.0, 0.0), (3.0, 3.0, 2.0)), keep_clear=[(0.0, 0.0, 1.0)],
                           clear_radius_m=PARAMS.d_sf + 0.3, size_min_m=0.3, full_height=True,
                           walls="sides")
    c, s = math.cos(yaw), math.sin(yaw)
    body_to_world = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    dirs = LASER_DIRS @ body_to_world.T, SONAR_DIRS @ body_to_world.T
    pos = np.array([0.0, 0.0, 1.0])
    min_clear = world.clearance(pos)
    for az, magnitude, fz, steps in pushes:
        to = world.nearest_point(pos) - pos  # aimed at the nearest obstacle, turned by az
        a = math.atan2(to[1], to[0]) - yaw + az
        f = np.array([magnitude * math.cos(a), magnitude * math.sin(a), fz])
        for _ in range(steps):
            laser = world.raycast(pos, dirs[0], 4.0)
            echo = float(world.raycast(pos, dirs[1], 4.0).min())
            field = RangeField.fuse([
                RangeField.from_planar_scan(laser, angle_min=LASER_MIN,
                                            angle_increment=LASER_INC),
                RangeField.from_planar_scan([echo], angle_min=math.pi, angle_increment=0.0,
                                            coverage_rad=SONAR_HALF),
            ])
            v = command_velocity(f, field, PARAMS)
            pos = pos + (body_to_world @ v) * DT_S
            min_clear = min(min_clear, world.clearance(pos))
    assert min_clear >= PARAMS.d_sf - TOL_BLIND_M, min_clear


DT_S = 0.01
# Returns are measured along the laser's rays up to its edge at 135 deg and along the sonar's
# axis at 180 deg (its nearest echo in the beam): a face whose normal lies in the 45-degree gap
# between them binds at a ray up to GAP/2 off its normal, so the vehicle may end at
# d_sf cos(GAP/2) (as eq. 7 on an oblique approach), on top of the discretisation terms of
# test_dkb_properties.py (one step at v_max, rays 0.5 deg apart). 6.1 cm; measured: 4.1 cm.
GAP_RAD = math.radians(180.0 - 135.0)
TOL_BLIND_M = (PARAMS.v_max * DT_S + 2.0 * PARAMS.d_sf * LASER_INC
               + PARAMS.d_sf * (1.0 - math.cos(GAP_RAD / 2.0)))
