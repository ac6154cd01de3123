"""Pilot models: forces in the body frame, scenario A attempts, scenario B course."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from dkb_common.sim.pilot import (
    ConstantPush,
    HandTilt,
    ObliquePush,
    PilotObservation,
    WallAttempts,
    WallAttemptsConfig,
    WaypointCourse,
    WaypointCourseConfig,
    make_pilot,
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
