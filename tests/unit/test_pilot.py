"""Pilot models: forces in the body frame, scenario A attempts, scenario B course."""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest

from dkb_common.sim.pilot import (
    AvoidConfig,
    ConstantPush,
    HandTilt,
    ObliquePush,
    OtherVehicle,
    PilotObservation,
    Release,
    StartCondition,
    WallAttempts,
    WallAttemptsConfig,
    WaypointCourse,
    WaypointCourseConfig,
    avoid_weight,
    command_pilot,
    leader_ahead_m,
    make_pilot,
    pilot_command_error,
    start_ready,
    steer_aside,
    world_to_body,
)
from dkb_common.sim.world import load_world


def obs(p: object = (0.0, 0.0, 0.9), v: object = (0.0, 0.0, 0.0), yaw: float = 0.0) -> (
        PilotObservation):
    return PilotObservation(position_world_m=np.asarray(p, dtype=float),
                            vel_world_m_s=np.asarray(v, dtype=float), yaw_rad=yaw)


def test_world_to_body_rotation() -> None:
    """World north seen from a vehicle yawed 90 deg left is to its right (body -y)."""
    np.testing.assert_allclose(world_to_body([1, 0, 0], math.pi / 2), [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(world_to_body([0, 1, 2], math.pi / 2), [1, 0, 2], atol=1e-12)


def test_observation_validates() -> None:
    """Non-finite or wrongly shaped observations raise ValueError naming the field."""
    with pytest.raises(ValueError, match="position_world_m"):
        obs(p=(0.0, math.nan, 0.0))
    with pytest.raises(ValueError, match="vel_world_m_s"):
        obs(v=(0.0, 0.0))
    with pytest.raises(ValueError, match="yaw_rad"):
        obs(yaw=math.inf)


def test_constant_push_window_and_speed() -> None:
    """ConstantPush gives its force inside [start_s, stop_s) and k1 f equals the aimed speed."""
    p = ConstantPush.for_speed((0.4, 0.0, 0.0), 0.1, start_s=1.0, stop_s=5.0)
    np.testing.assert_allclose(p.force(2.0, obs()) * 0.1, [0.4, 0.0, 0.0])
    assert not p.force(0.5, obs()).any() and not p.force(5.0, obs()).any()
    with pytest.raises(ValueError, match="force_n"):
        ConstantPush(force_n=(1.0, math.nan, 0.0))
    with pytest.raises(ValueError, match="k1"):
        ConstantPush.for_speed((0.4, 0, 0), 0.0)


def test_oblique_push_direction() -> None:
    """ObliquePush at +30 deg points 30 deg left of forward with the given magnitude."""
    f = ObliquePush.for_speed(30.0, 0.4, 0.1).force(0.0, obs())
    assert np.linalg.norm(f) == pytest.approx(4.0)
    assert math.degrees(math.atan2(f[1], f[0])) == pytest.approx(30.0)
    assert f[2] == 0.0


def run_wall_attempts(cfg: WallAttemptsConfig, yaw: float = 0.0) -> list[tuple[float, str, int,
                                                                                  np.ndarray]]:
    """Fly a perfect-tracking point vehicle (v = k1 f) stopped by a wall at x = 1.3 m."""
    pilot = WallAttempts(cfg)
    p = np.array([0.0, 0.0, 0.9])
    dt = 0.01
    log = []
    for i in range(int(cfg.duration_s / dt) + 100):
        t = i * dt
        f_body = pilot.force(t, obs(p, yaw=yaw))
        c, s = math.cos(yaw), math.sin(yaw)
        f_world = np.array([c * f_body[0] - s * f_body[1], s * f_body[0] + c * f_body[1],
                            f_body[2]])
        v = cfg.k1_m_s_per_n * f_world
        p = p + v * dt
        p[0] = min(p[0], 1.3)
        name, k = pilot.phase(t)
        log.append((t, name, k, f_world))
    return log


@pytest.mark.parametrize("yaw", [0.0, 1.0])
def test_wall_attempts_push_at_the_wall_repeatedly(yaw: float) -> None:
    """Scenario A: >= 5 pushes at the wall in ~60 s, some oblique, backing off in between."""
    cfg = WallAttemptsConfig(tilt_deg=0.0)  # level pushes: exact magnitudes
    assert len(cfg.angles_deg) >= 5 and 55.0 <= cfg.duration_s <= 70.0
    assert any(abs(a) >= 15 for a in cfg.angles_deg)
    log = run_wall_attempts(cfg, yaw)
    for k, angle in enumerate(cfg.angles_deg):
        pushes = [f for _, n, i, f in log if n == "push" and i == k]
        peak = max(pushes, key=lambda f: float(np.linalg.norm(f)))
        assert np.linalg.norm(peak) * cfg.k1_m_s_per_n == pytest.approx(cfg.push_speed_m_s)
        assert math.degrees(math.atan2(peak[1], peak[0])) == pytest.approx(angle, abs=1e-6)
        backs = [f for _, n, i, f in log if n == "back" and i == k]
        assert max(-f[0] for f in backs) > 0  # backing away from the wall
        assert not any(np.any(f) for _, n, i, f in log if n in ("release", "settle") and i == k)
    assert not log[0][3].any()  # hovering first


def test_wall_attempts_forces_ramp_smoothly() -> None:
    """Force changes between 10 ms samples stay small (raised-cosine ramps, no steps)."""
    cfg = WallAttemptsConfig()
    log = run_wall_attempts(cfg)
    jumps = [np.linalg.norm(b[3] - a[3]) for a, b in itertools.pairwise(log)]
    assert max(jumps) < 0.3 * cfg.push_speed_m_s / cfg.k1_m_s_per_n


def test_wall_attempts_config_validation() -> None:
    """Bad config fields raise ValueError naming the field."""
    with pytest.raises(ValueError, match="push_s"):
        WallAttemptsConfig(push_s=-1.0)
    with pytest.raises(ValueError, match="angles_deg"):
        WallAttemptsConfig(angles_deg=())
    with pytest.raises(ValueError, match="k1"):
        WallAttemptsConfig(k1_m_s_per_n=math.nan)


def fly_course(pilot: WaypointCourse, world_name: str, t_max_s: float, lag_s: float = 0.2,
               ) -> tuple[list[np.ndarray], float]:
    """A point vehicle with a first-order velocity lag following v_ref = k1 f (no DKB)."""
    w = load_world(world_name)
    p = np.array(w.start_position_m)
    v = np.zeros(3)
    yaw = w.start_yaw_rad
    dt = 0.01
    path = [p.copy()]
    t = 0.0
    while t < t_max_s and not pilot.completed:
        f_body = pilot.force(t, obs(p, v, yaw))
        c, s = math.cos(yaw), math.sin(yaw)
        v_ref = pilot.cfg.k1_m_s_per_n * np.array(
            [c * f_body[0] - s * f_body[1], s * f_body[0] + c * f_body[1], f_body[2]])
        v = v + (v_ref - v) * (dt / lag_s)
        p = p + v * dt
        path.append(p.copy())
        t += dt
    return path, t


def test_waypoint_course_completes_scenario_b_in_free_space() -> None:
    """Scenario B: the pilot reaches every waypoint in order and keeps clear of obstacles."""
    w = load_world("B")
    pilot = WaypointCourse.from_world(WaypointCourseConfig(), w)
    path, _ = fly_course(pilot, "B", 120.0)
    assert pilot.completed
    assert pilot.completion_time_s is not None and 20.0 < pilot.completion_time_s < 60.0
    assert len(pilot.reached_t_s) == len(w.waypoints)
    assert w.clearances(np.array(path)).min() > 0.6
    assert np.linalg.norm(path[-1] - np.array(w.waypoints[-1].position_m)) <= 0.25
    speeds = np.linalg.norm(np.diff(np.array(path), axis=0), axis=1) / 0.01
    assert speeds.max() <= pilot.cfg.cruise_speed_m_s * 1.05


def test_waypoint_course_reacts_with_a_lag() -> None:
    """The force follows a new target through the reaction low-pass, not in one step."""
    cfg = WaypointCourseConfig(reaction_tau_s=0.3, tilt_deg=0.0)
    pilot = WaypointCourse(cfg, [(5.0, 0.0, 0.9)])
    assert not pilot.force(0.0, obs()).any()
    f1 = pilot.force(0.3, obs())
    full = cfg.cruise_speed_m_s / cfg.k1_m_s_per_n
    assert f1[0] == pytest.approx(full * (1 - math.exp(-1)), rel=1e-9)
    with pytest.raises(ValueError, match="backwards"):
        pilot.force(0.1, obs())


def test_waypoint_course_in_body_frame_and_done_when_finished() -> None:
    """With the vehicle yawed 90 deg, a waypoint to the north is pushed to the body's right."""
    pilot = WaypointCourse(WaypointCourseConfig(reaction_tau_s=0.0), [(3.0, 0.0, 0.9)])
    f = pilot.force(0.0, obs(yaw=math.pi / 2))
    assert f[1] < 0 and abs(f[0]) < 1e-9
    assert not pilot.completed
    assert not pilot.force(1.0, obs(p=(2.9, 0.0, 0.9))).any()
    assert pilot.completed and pilot.completion_time_s == 1.0


def test_make_pilot_registry() -> None:
    """make_pilot builds each pilot by name and rejects unknown names and fields."""
    w = load_world("B")
    assert isinstance(make_pilot("constant_push", {"force_n": [4.0, 0, 0]}), ConstantPush)
    assert isinstance(make_pilot("oblique_push", {"angle_deg": 30.0}), ObliquePush)
    assert isinstance(make_pilot("wall_attempts", {"push_s": 4.0}), WallAttempts)
    assert isinstance(make_pilot("waypoint_course", {}, w), WaypointCourse)
    with pytest.raises(ValueError, match="unknown pilot"):
        make_pilot("kamikaze")
    with pytest.raises(ValueError, match="bad parameters"):
        make_pilot("wall_attempts", {"speed": 1.0})
    with pytest.raises(ValueError, match="waypoint"):
        make_pilot("waypoint_course", {}, load_world("A"))


def test_hand_tilt_is_seeded_small_slow_and_keeps_the_push() -> None:
    """HandTilt: the same seed gives the same tilt, of one sign, between 0.2 and 1 times the
    amplitude, changing slowly; the tilted force keeps its magnitude and horizontal direction."""
    ts = np.arange(0.0, 60.0, 0.01)
    a = HandTilt(amplitude_deg=3.0, seed=7)
    e = np.array([a.elevation_rad(t) for t in ts])
    np.testing.assert_array_equal(e, [HandTilt(amplitude_deg=3.0, seed=7).elevation_rad(t)
                                      for t in ts])
    other = np.array([HandTilt(amplitude_deg=3.0, seed=8).elevation_rad(t) for t in ts])
    assert not np.allclose(e, other)
    mag = np.abs(e)
    assert np.all(np.sign(e) == np.sign(e[0]))
    assert mag.min() >= 0.2 * math.radians(3.0) - 1e-12 and mag.max() <= math.radians(3.0)
    assert np.abs(np.diff(e)).max() / 0.01 < math.radians(3.0)  # well under amplitude per s
    f = np.array([3.0, -1.0, 0.0])
    g = a.apply(f, 5.0)
    assert np.linalg.norm(g) == pytest.approx(np.linalg.norm(f))
    assert math.atan2(g[1], g[0]) == pytest.approx(math.atan2(f[1], f[0]))
    assert math.asin(g[2] / np.linalg.norm(g)) == pytest.approx(a.elevation_rad(5.0))
    np.testing.assert_array_equal(a.apply(np.array([0.0, 0.0, 2.0]), 5.0), [0.0, 0.0, 2.0])
    assert a.tilted(3.0, -1.0, 0.0, 5.0) == tuple(g.tolist())  # the same on plain floats
    with pytest.raises(ValueError, match="tilt_deg"):
        HandTilt(amplitude_deg=math.nan)


def test_waypoint_course_tilts_and_changes_altitude_past_the_crate() -> None:
    """Scenario B: every push while flying has a vertical part (the hand's tilt); the pilot
    descends to about 0.7 m beside the crate, climbs back and holds 0.9 m elsewhere."""
    w = load_world("B")
    pilot = WaypointCourse.from_world(WaypointCourseConfig(), w)
    forces = []
    original = pilot.force

    def logged(t: float, o: PilotObservation) -> np.ndarray:
        f = original(t, o)
        forces.append((pilot.index, f))
        return f

    pilot.force = logged  # type: ignore[method-assign]
    path, _ = fly_course(pilot, "B", 120.0)
    assert pilot.completed
    z = np.array(path)[:, 2]
    assert 0.68 <= z.min() <= 0.74
    low_wp = next(i for i, wp in enumerate(w.waypoints) if wp.position_m[2] < 0.85)
    level = [k for k, (i, _) in enumerate(forces) if i < low_wp - 1]
    assert np.abs(z[level] - 0.9).max() < 0.03  # held on the level legs before
    assert abs(z[-1] - 0.9) < 0.05  # and back at the end
    flying = [(i, f) for i, f in forces[50:] if np.linalg.norm(f[:2]) > 0.5]
    assert flying and all(abs(f[2]) > 0.0 for _, f in flying)
    tilts = [math.degrees(math.atan2(abs(f[2]), np.linalg.norm(f[:2])))
             for i, f in flying if i < low_wp]
    assert max(tilts) < 5.0  # a few degrees where the course is level


def test_wall_attempts_tilt_and_hold_altitude() -> None:
    """Scenario A: pushes are tilted by the hand, the pilot corrects and stays near home."""
    cfg = WallAttemptsConfig()
    pilot = WallAttempts(cfg)
    p = np.array([0.0, 0.0, 0.9])
    zs, fz = [], []
    for i in range(int(cfg.duration_s / 0.01)):
        f = pilot.force(i * 0.01, obs(p))
        p = p + cfg.k1_m_s_per_n * f * 0.01
        p[0] = min(p[0], 1.3)
        zs.append(p[2])
        if pilot.phase(i * 0.01)[0] == "push" and np.linalg.norm(f) > 1.0:
            fz.append(f[2])
    assert fz and all(v != 0.0 for v in fz)
    assert np.abs(np.array(zs) - 0.9).max() < 0.05


def test_altitude_hold_config_validation() -> None:
    """Bad tilt or altitude-hold fields raise ValueError naming the field."""
    with pytest.raises(ValueError, match="tilt_deg"):
        WaypointCourseConfig(tilt_deg=-1.0)
    with pytest.raises(ValueError, match="max_climb_m_s"):
        WallAttemptsConfig(max_climb_m_s=math.inf)
    with pytest.raises(ValueError, match="altitude_gain_1_s"):
        WaypointCourseConfig(altitude_gain_1_s=-0.5)
    with pytest.raises(ValueError, match="tilt_deg"):
        ConstantPush(force_n=(1.0, 0.0, 0.0), tilt_deg=90.0)


# ---------------------------------------------------------------------- fleets: steering aside

AVOID = AvoidConfig(enabled=True)


@pytest.mark.parametrize(
    ("other_p", "other_v", "expect"),
    [
        ((1.0, 0.0), (0.0, 0.0), "full"),  # dead ahead, within full_m, we close at 0.3 m/s
        ((1.0, 0.0), (-0.3, 0.0), "full"),  # head on
        ((2.2, 0.0), (0.0, 0.0), "part"),  # between full_m and look_ahead_m
        ((3.5, 0.0), (0.0, 0.0), "none"),  # beyond look_ahead_m
        ((1.0, 1.0), (0.0, 0.0), "part"),  # 45 deg off the way: inside the 60-deg cone
        ((0.3, 1.0), (0.0, 0.0), "none"),  # abeam, outside the cone
        ((-1.0, 0.0), (0.0, 0.0), "none"),  # behind
        ((1.0, 0.0), (0.5, 0.0), "none"),  # ahead but drawing away faster than we go
        ((1.0, 0.0), (0.3, 0.0), "none"),  # a leader at our speed: not closing
    ],
)
def test_avoid_weight(other_p: tuple[float, float], other_v: tuple[float, float],
                      expect: str) -> None:
    """Another vehicle counts when near, ahead within the cone and on a closing course."""
    w = avoid_weight(AVOID, (0.0, 0.0, 0.9), (0.3, 0.0, 0.0), (*other_p, 0.9), (*other_v, 0.0))
    assert {"full": w == pytest.approx(1.0), "part": 0.0 < w < 1.0,
            "none": w == 0.0}[expect], w


@pytest.mark.parametrize(
    ("heading", "right"),
    [((1.0, 0.0), (0.0, -1.0)),  # north: the right is east (-y in NWU)
     ((0.0, 1.0), (1.0, 0.0)),  # west: the right is north
     ((-1.0, 0.0), (0.0, 1.0))],  # south: the right is west
)
def test_steer_aside_keeps_right_and_slows(heading: tuple[float, float],
                                           right: tuple[float, float]) -> None:
    """At full weight the pilot adds side_speed to its right and slows by slow_fraction;
    off, or with nobody ahead, the wanted velocity is unchanged."""
    v = np.array([0.3 * heading[0], 0.3 * heading[1], 0.05])
    ahead = OtherVehicle(name="v2", position_world_m=np.array([heading[0], heading[1], 0.9]),
                         vel_world_m_s=np.zeros(3))
    got = steer_aside(AVOID, (0.0, 0.0, 0.9), v, [ahead])
    want = v[:2] * (1 - AVOID.slow_fraction) + AVOID.side_speed_m_s * np.array(right)
    np.testing.assert_allclose(got[:2], want, atol=1e-12)
    assert got[2] == 0.05
    np.testing.assert_array_equal(steer_aside(AvoidConfig(), (0, 0, 0.9), v, [ahead]), v)
    np.testing.assert_array_equal(steer_aside(AVOID, (0, 0, 0.9), v, []), v)


def test_avoid_weight_is_smooth_along_a_pass() -> None:
    """Along a head-on pass with a lateral offset the weight rises and falls without steps."""
    xs = np.arange(3.5, -1.0, -0.005)
    ws = [avoid_weight(AVOID, (0.0, 0.0, 0.9), (0.3, 0.0, 0.0), (x, 0.5, 0.9), (-0.3, 0.0, 0.0))
          for x in xs]
    assert max(ws) > 0.5 and ws[0] == 0.0 and ws[-1] == 0.0
    assert np.abs(np.diff(ws)).max() < 0.02


def _fly_pair(avoid: AvoidConfig, t_max_s: float = 40.0) -> tuple[np.ndarray, np.ndarray,
                                                                   list[WaypointCourse]]:
    """Two waypoint pilots swapping the ends of a 4.4 m lane head on (point vehicles, v = the
    pilot's k1 f after a 0.2 s lag): positions (T, 2, 3)."""
    cfg = WaypointCourseConfig(avoid=avoid, tilt_deg=0.0)
    starts = [np.array([0.8, 1.2, 0.9]), np.array([5.2, 1.2, 0.9])]
    pilots = [WaypointCourse(cfg, [starts[1].tolist()]), WaypointCourse(cfg, [starts[0].tolist()])]
    yaws = [0.0, math.pi]
    p, v = np.array(starts), np.zeros((2, 3))
    path = [p.copy()]
    t, dt = 0.0, 0.02
    while t < t_max_s and not all(pl.completed for pl in pilots):
        new_v = v.copy()
        for i, pl in enumerate(pilots):
            j = 1 - i
            o = obs(p[i], v[i], yaws[i])
            o = PilotObservation(position_world_m=o.position_world_m, vel_world_m_s=v[i],
                                 yaw_rad=yaws[i], others=(OtherVehicle(
                                     name=f"v{j + 1}", position_world_m=p[j],
                                     vel_world_m_s=v[j]),))
            f = pl.force(t, o)
            c, s = math.cos(yaws[i]), math.sin(yaws[i])
            v_ref = cfg.k1_m_s_per_n * np.array([c * f[0] - s * f[1], s * f[0] + c * f[1], f[2]])
            new_v[i] = v[i] + (v_ref - v[i]) * (dt / 0.2)
        v = new_v
        p = p + v * dt
        path.append(p.copy())
        t += dt
    arr = np.array(path)
    return arr, np.linalg.norm(arr[:, 0, :2] - arr[:, 1, :2], axis=1), pilots


@pytest.mark.parametrize(("enabled", "passes"), [(True, True), (False, False)])
def test_head_on_pilots_pass_by_keeping_right(enabled: bool, passes: bool) -> None:
    """With avoid on, two head-on pilots keep right, pass 1 m apart and return to the lane's
    middle; without it they fly through each other."""
    path, dist, pilots = _fly_pair(AvoidConfig(enabled=enabled))
    assert all(pl.completed for pl in pilots)
    if passes:
        assert dist.min() > 1.0
        i = int(np.argmin(dist))  # side by side: v1 (northbound) east of v2
        assert path[i, 0, 1] < 1.2 - 0.4 and path[i, 1, 1] > 1.2 + 0.4
        assert np.abs(path[-1, :, 1] - 1.2).max() < 0.25  # back on the lane's middle
    else:
        assert dist.min() < 0.1


def test_avoid_config_validation() -> None:
    """Bad avoid keys raise ValueError naming the key; make_pilot takes avoid as a table."""
    with pytest.raises(ValueError, match=r"avoid\.look_ahead_m"):
        AvoidConfig(look_ahead_m=0.0)
    with pytest.raises(ValueError, match=r"avoid\.full_m must be < look_ahead_m"):
        AvoidConfig(full_m=3.0, look_ahead_m=2.0)
    with pytest.raises(ValueError, match=r"avoid\.cone_deg"):
        AvoidConfig(cone_deg=120.0)
    with pytest.raises(ValueError, match=r"avoid\.slow_fraction"):
        AvoidConfig(slow_fraction=1.5)
    with pytest.raises(ValueError, match=r"avoid\.enabled"):
        AvoidConfig(enabled="yes")  # type: ignore[arg-type]
    w = load_world("B")
    pilot = make_pilot("waypoint_course", {"avoid": {"enabled": True, "cone_deg": 30.0}}, w)
    assert isinstance(pilot, WaypointCourse) and pilot.cfg.avoid.cone_deg == 30.0
    assert not WaypointCourseConfig().avoid.enabled  # a lone vehicle's pilot is unchanged
    with pytest.raises(ValueError, match="avoid: bad keys"):
        make_pilot("waypoint_course", {"avoid": {"radius": 1.0}}, w)


# ---------------------------------------------------------------------- fleets: start conditions


def _leader(x: float) -> OtherVehicle:
    return OtherVehicle(name="v1", position_world_m=np.array([x, 0.95, 0.9]),
                        vel_world_m_s=np.zeros(3))


@pytest.mark.parametrize(
    ("cond", "t_s", "leader_x", "ready"),
    [
        (StartCondition(), 0.0, None, True),
        (StartCondition(start_s=5.0), 4.9, None, False),
        (StartCondition(start_s=5.0), 5.0, None, True),
        (StartCondition(leader="v1", gap_m=1.8), 0.0, None, False),  # leader not seen
        (StartCondition(leader="v1", gap_m=1.8), 0.0, 1.25, False),  # 1.25 m ahead
        (StartCondition(leader="v1", gap_m=1.8), 0.0, 1.8, True),
        (StartCondition(leader="v1", gap_m=1.8), 0.0, -2.0, False),  # behind
        (StartCondition(start_s=3.0, leader="v1", gap_m=1.0), 2.0, 2.0, False),
        (StartCondition(start_s=3.0, leader="v1", gap_m=1.0), 3.0, 2.0, True),
    ],
)
def test_start_ready(cond: StartCondition, t_s: float, leader_x: float | None,
                     ready: bool) -> None:
    """A pilot sets off after start_s and once its leader is gap_m ahead along the course."""
    lead = None if leader_x is None else _leader(leader_x)
    assert start_ready(cond, t_s, (0.0, 0.95, 0.9), (1.0, 0.0, 0.0), lead) is ready


def test_leader_ahead_along_the_course() -> None:
    """The gap counts along the first leg: a leader off to the side is not ahead."""
    assert leader_ahead_m((0, 0, 0), (2.0, 0.0, 0.0), (1.5, 3.0, 0.0)) == pytest.approx(1.5)
    assert leader_ahead_m((0, 0, 0), (0.0, 1.0, 0.0), (1.5, -1.0, 0.0)) == pytest.approx(-1.0)


def test_follower_waits_for_its_leader_then_flies() -> None:
    """A convoy follower hovers (no force) until its leader is gap_m ahead, then flies its
    course; start_s alone delays the start."""
    cfg = WaypointCourseConfig(leader="v1", gap_m=1.8, reaction_tau_s=0.0, tilt_deg=0.0)
    pilot = WaypointCourse(cfg, [(3.0, 0.95, 0.9)])
    me = (0.0, 0.95, 0.9)

    def seen(x: float | None) -> PilotObservation:
        others = () if x is None else (_leader(x),)
        return PilotObservation(position_world_m=np.array(me), vel_world_m_s=np.zeros(3),
                                yaw_rad=0.0, others=others)

    assert not pilot.force(0.0, seen(None)).any() and not pilot.started
    assert not pilot.force(1.0, seen(1.25)).any() and not pilot.started
    f = pilot.force(2.0, seen(1.9))
    assert pilot.started and pilot.started_t_s == 2.0
    assert f[0] * cfg.k1_m_s_per_n == pytest.approx(cfg.cruise_speed_m_s)
    late = WaypointCourse(WaypointCourseConfig(start_s=4.0, reaction_tau_s=0.0),
                          [(3.0, 0.95, 0.9)])
    assert not late.force(3.9, seen(None)).any()
    assert late.force(4.0, seen(None))[0] > 0


def test_start_condition_validation() -> None:
    """Bad start keys raise ValueError naming the key."""
    with pytest.raises(ValueError, match="start_s"):
        WaypointCourseConfig(start_s=-1.0)
    with pytest.raises(ValueError, match="gap_m"):
        WaypointCourseConfig(leader="v1", gap_m=math.nan)
    with pytest.raises(ValueError, match="leader"):
        WaypointCourseConfig(leader="")


def test_course_of_its_own() -> None:
    """waypoint_course flies waypoints_m (and tolerances_m) when given, else the world's."""
    pilot = make_pilot("waypoint_course", {"waypoints_m": [[1.0, 1.0, 0.9]],
                                           "tolerances_m": [0.1]}, load_world("A"))
    assert isinstance(pilot, WaypointCourse)
    np.testing.assert_array_equal(pilot.waypoints_m, [[1.0, 1.0, 0.9]])
    assert pilot.tolerances_m.tolist() == [0.1]
    with pytest.raises(ValueError, match="waypoints_m must be a non-empty list"):
        make_pilot("waypoint_course", {"waypoints_m": []})
    with pytest.raises(ValueError, match="tolerances_m needs waypoints_m"):
        make_pilot("waypoint_course", {"tolerances_m": [0.1]}, load_world("B"))


# ---------------------------------------------------------------------- pilot commands


@pytest.mark.parametrize(
    ("kind", "force", "waypoints", "speed", "reason"),
    [
        ("push", (1.0, 0.0, 0.0), [], 0.3, None),
        ("push", (math.nan, 0.0, 0.0), [], 0.3, "push: force_n must be 3 finite"),
        ("push", (1.0, 0.0), [], 0.3, "push: force_n must be 3 finite"),
        ("goto", (0.0, 0.0, 0.0), [[2.0, 0.95, 0.9]], 0.3, None),
        ("goto", (0.0, 0.0, 0.0), [], 0.3, "goto: no waypoints"),
        ("goto", (0.0, 0.0, 0.0), [[2.0, math.inf, 0.9]], 0.3, "goto: waypoints_m must be"),
        ("goto", (0.0, 0.0, 0.0), [[2.0, 0.95, 0.9]], 0.0, "goto: speed_m_s must be"),
        # aiming into a wall or out of the room is allowed: the boundary stops the vehicle
        ("goto", (0.0, 0.0, 0.0), [[2.0, 0.95, 0.9], [9.0, 0.95, 0.9]], 0.3, None),
        ("goto", (0.0, 0.0, 0.0), [[1.0, 1.95, 0.9]], 0.3, None),
        ("release", (math.nan, 0.0, 0.0), [], 0.3, None),  # release ignores the force
        ("resume", (0.0, 0.0, 0.0), [], 0.3, None),
        ("fly", (0.0, 0.0, 0.0), [], 0.3, "kind: 'fly' not one of"),
    ],
)
def test_pilot_command_error(kind: str, force: tuple[float, ...], waypoints: list[list[float]],
                             speed: float, reason: str | None) -> None:
    """A command is checked before it changes anything; the reason names what is wrong."""
    wps = np.array(waypoints, dtype=float).reshape(-1, 3)
    got = pilot_command_error(kind, force, wps, speed)
    if reason is None:
        assert got is None
    else:
        assert got is not None and re.search(reason, got), got


def test_command_pilots() -> None:
    """push holds its force, release lets go, goto flies as the waypoint pilot at its speed and
    hovers when there, resume hands back (None)."""
    o = obs((0.0, 0.0, 0.9))
    push = command_pilot("push", force_n=(0.0, 3.0, 0.0))
    assert isinstance(push, ConstantPush)
    np.testing.assert_array_equal(push.force(12.0, o), [0.0, 3.0, 0.0])
    release = command_pilot("release")
    assert isinstance(release, Release) and not release.force(1.0, o).any()
    base = WaypointCourseConfig(reaction_tau_s=0.0, tilt_deg=0.0, leader="v1", gap_m=2.0)
    goto = command_pilot("goto", waypoints_m=[[2.0, 0.0, 0.9]], speed_m_s=0.2, course=base)
    assert isinstance(goto, WaypointCourse) and goto.cfg.leader is None
    assert goto.force(5.0, o)[0] * base.k1_m_s_per_n == pytest.approx(0.2)
    assert not goto.force(6.0, obs((1.9, 0.0, 0.9))).any() and goto.completed
    assert command_pilot("resume") is None
    with pytest.raises(ValueError, match="goto: no waypoints"):
        command_pilot("goto")
