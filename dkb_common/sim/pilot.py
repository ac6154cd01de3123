"""Pilot models: the force a pilot applies to the joystick, as a function of time and view.

Every pilot returns a desired force (N) in the vehicle's body frame FLU (x forward, y left,
z up), the joystick's axes. The pilot sees the true vehicle pose and velocity (world frame NWU,
yaw psi ccw about +z) and the joystick. Pilots that aim for a speed take the admittance gain
k1 of eq. 2 (v_ref = k1 f_user) and push with f = v_wanted / k1. A person's push is never
quite level: the watching pilots tilt theirs by a few degrees, slowly and reproducibly
(`HandTilt`, seeded), and hold their altitude by a gentle vertical correction.

In a fleet the pilot also sees the other vehicles (`PilotObservation.others`): the waypoint
pilot may steer aside for them as a person keeps right (`AvoidConfig`, off by default) and
set off only once a named leader is far enough ahead (`StartCondition`, a convoy). Pilot
commands (`command_pilot`) put a push, a release or a goto in charge of a simulated device.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dkb_common.sim.world import World

FloatArray = NDArray[np.float64]
Vec = Sequence[float] | FloatArray  # a 3-vector as numbers or a float64 array
Vec3 = tuple[float, float, float]


def _vec3(value: ArrayLike, what: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be 3 finite numbers, got {value!r}")
    return arr


def world_to_body(vec_world: ArrayLike, yaw_rad: float) -> FloatArray:
    """Rotate a world-frame (NWU) vector into the body frame (FLU) of a vehicle at yaw_rad."""
    v = np.asarray(vec_world, dtype=np.float64)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


@dataclass(frozen=True, kw_only=True)
class OtherVehicle:
    """Another vehicle of the fleet as the pilot sees it (world NWU)."""

    name: str
    position_world_m: FloatArray
    vel_world_m_s: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "position_world_m", _vec3(self.position_world_m, "position_world_m")
        )
        object.__setattr__(self, "vel_world_m_s", _vec3(self.vel_world_m_s, "vel_world_m_s"))


@dataclass(frozen=True, kw_only=True)
class PilotObservation:
    """What the pilot sees: the true vehicle state (world NWU), the joystick (body FLU) and
    the other vehicles of a fleet."""

    position_world_m: FloatArray
    vel_world_m_s: FloatArray
    yaw_rad: float
    joystick_pos_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    joystick_in_contact: bool = False
    others: tuple[OtherVehicle, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "position_world_m", _vec3(self.position_world_m, "position_world_m")
        )
        object.__setattr__(self, "vel_world_m_s", _vec3(self.vel_world_m_s, "vel_world_m_s"))
        object.__setattr__(self, "joystick_pos_m", _vec3(self.joystick_pos_m, "joystick_pos_m"))
        if not math.isfinite(self.yaw_rad):
            raise ValueError(f"yaw_rad must be finite, got {self.yaw_rad!r}")
        object.__setattr__(self, "others", tuple(self.others))

    @classmethod
    def trusted(cls, *, position_world_m: FloatArray, vel_world_m_s: FloatArray,
                yaw_rad: float, joystick_pos_m: FloatArray,
                others: tuple[OtherVehicle, ...] = ()) -> PilotObservation:
        """An observation of float64 3-vectors already checked finite (a decoded SimTruth,
        the joystick model's state): no checks again, as the 1 kHz loop makes one a tick."""
        out = object.__new__(cls)
        vars(out).update(position_world_m=position_world_m, vel_world_m_s=vel_world_m_s,
                         yaw_rad=yaw_rad, joystick_pos_m=joystick_pos_m,
                         joystick_in_contact=False, others=others)
        return out

    def other(self, name: str) -> OtherVehicle | None:
        """The other vehicle called `name`, if seen."""
        return next((o for o in self.others if o.name == name), None)


class Pilot(Protocol):
    """A pilot model: desired joystick force (N, body FLU) at time t_s."""

    def force(self, t_s: float, obs: PilotObservation) -> FloatArray: ...


def _check_tilt(tilt_deg: float) -> None:
    if not (math.isfinite(tilt_deg) and 0.0 <= tilt_deg <= 30.0):
        raise ValueError(f"tilt_deg must be in [0, 30], got {tilt_deg!r}")


@dataclass(frozen=True, kw_only=True)
class HandTilt:
    """A slowly varying tilt of the push out of the horizontal plane, as a person's hand.

    The elevation is amplitude_deg x (0.6 + 0.25 sin(2 pi t / T1 + p1) + 0.15 sin(2 pi t / T2
    + p2)), so between 0.2 and 1 times the amplitude and of one sign; the sign, the periods
    T1, T2 (4-12 s) and the phases come from `seed`. The force turns in the vertical plane of
    its horizontal part: its horizontal direction and its magnitude are kept.
    """

    amplitude_deg: float = 3.0
    seed: int = 0
    _sign: float = field(init=False, repr=False, compare=False)
    _periods_s: tuple[float, float] = field(init=False, repr=False, compare=False)
    _phases_rad: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_tilt(self.amplitude_deg)
        rng = np.random.default_rng(self.seed)
        object.__setattr__(self, "_sign", 1.0 if rng.random() < 0.5 else -1.0)
        t1, t2 = (float(v) for v in rng.uniform(4.0, 12.0, 2))
        p1, p2 = (float(v) for v in rng.uniform(0.0, 2.0 * math.pi, 2))
        object.__setattr__(self, "_periods_s", (t1, t2))
        object.__setattr__(self, "_phases_rad", (p1, p2))

    def elevation_rad(self, t_s: float) -> float:
        """The tilt at pilot time t_s (positive: the push points up)."""
        (t1, t2), (p1, p2) = self._periods_s, self._phases_rad
        w = (0.6 + 0.25 * math.sin(2.0 * math.pi * t_s / t1 + p1)
             + 0.15 * math.sin(2.0 * math.pi * t_s / t2 + p2))
        return self._sign * math.radians(self.amplitude_deg) * w

    def apply(self, force_n: FloatArray, t_s: float) -> FloatArray:
        """The force tilted by elevation_rad(t_s); a force without horizontal part is kept."""
        fx, fy, fz = np.asarray(force_n, dtype=np.float64).tolist()
        return np.array(self.tilted(fx, fy, fz, t_s))

    def tilted(self, fx: float, fy: float, fz: float, t_s: float) -> Vec3:
        """apply() on plain floats."""
        h = math.hypot(fx, fy)
        if h == 0.0 or self.amplitude_deg == 0.0:
            return fx, fy, fz
        e = self.elevation_rad(t_s)
        c, s = math.cos(e), math.sin(e)
        h_new = h * c - fz * s
        return fx * h_new / h, fy * h_new / h, h * s + fz * c


def _climb(gain_1_s: float, max_m_s: float, z_target_m: float, z_m: float) -> float:
    """A person's altitude correction (m/s): proportional, at most max_m_s either way."""
    return min(max(gain_1_s * (z_target_m - z_m), -max_m_s), max_m_s)


def _check_altitude_hold(gain_1_s: float, max_climb_m_s: float) -> None:
    for name, v in (("altitude_gain_1_s", gain_1_s), ("max_climb_m_s", max_climb_m_s)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


def _check_k1(k1: float) -> None:
    if not (math.isfinite(k1) and k1 > 0):
        raise ValueError(f"k1_m_s_per_n must be finite and > 0, got {k1!r}")


def _check_window(start_s: float, stop_s: float) -> None:
    if not math.isfinite(start_s) or math.isnan(stop_s) or stop_s < start_s:
        raise ValueError(f"need finite start_s <= stop_s, got {start_s!r}, {stop_s!r}")


@dataclass(frozen=True, kw_only=True)
class ConstantPush:
    """A constant body-frame force between start_s and stop_s (the paper's simulation, II-E)."""

    force_n: tuple[float, float, float]
    start_s: float = 0.0
    stop_s: float = math.inf
    tilt_deg: float = 0.0  # hand tilt amplitude (HandTilt); 0: the paper's exact push
    tilt_seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "force_n", tuple(float(v) for v in _vec3(self.force_n, "force_n")))
        _check_window(self.start_s, self.stop_s)
        _check_tilt(self.tilt_deg)

    @classmethod
    def for_speed(
        cls, velocity_body_m_s: Sequence[float], k1_m_s_per_n: float, **kw: Any
    ) -> ConstantPush:
        """The push whose set point k1 f equals velocity_body_m_s (eq. 2)."""
        _check_k1(k1_m_s_per_n)
        v = _vec3(velocity_body_m_s, "velocity_body_m_s") / k1_m_s_per_n
        return cls(force_n=(float(v[0]), float(v[1]), float(v[2])), **kw)

    def force(self, t_s: float, obs: PilotObservation) -> FloatArray:
        if self.start_s <= t_s < self.stop_s:
            return _tilted(np.array(self.force_n), t_s, self.tilt_deg, self.tilt_seed)
        return np.zeros(3)


@dataclass(frozen=True, kw_only=True)
class ObliquePush:
    """A constant horizontal push at angle_deg from body forward (ccw, + to the left)."""

    angle_deg: float
    force_magnitude_n: float = 4.0
    start_s: float = 0.0
    stop_s: float = math.inf
    tilt_deg: float = 0.0  # hand tilt amplitude (HandTilt); 0: a level push
    tilt_seed: int = 0

    def __post_init__(self) -> None:
        _check_tilt(self.tilt_deg)
        if not math.isfinite(self.angle_deg):
            raise ValueError(f"angle_deg must be finite, got {self.angle_deg!r}")
        if not (math.isfinite(self.force_magnitude_n) and self.force_magnitude_n >= 0):
            raise ValueError(f"force_magnitude_n must be finite and >= 0, got "
                             f"{self.force_magnitude_n!r}")
        _check_window(self.start_s, self.stop_s)

    @classmethod
    def for_speed(
        cls, angle_deg: float, speed_m_s: float, k1_m_s_per_n: float, **kw: Any
    ) -> ObliquePush:
        """The oblique push whose set point k1 f has magnitude speed_m_s (eq. 2)."""
        _check_k1(k1_m_s_per_n)
        return cls(angle_deg=angle_deg, force_magnitude_n=speed_m_s / k1_m_s_per_n, **kw)

    def force(self, t_s: float, obs: PilotObservation) -> FloatArray:
        if not self.start_s <= t_s < self.stop_s:
            return np.zeros(3)
        a = math.radians(self.angle_deg)
        f = self.force_magnitude_n * np.array([math.cos(a), math.sin(a), 0.0])
        return _tilted(f, t_s, self.tilt_deg, self.tilt_seed)


def _tilted(force_n: FloatArray, t_s: float, tilt_deg: float, seed: int) -> FloatArray:
    return force_n if tilt_deg == 0.0 else HandTilt(amplitude_deg=tilt_deg, seed=seed).apply(
        force_n, t_s)


def _envelope(t_s: float, start_s: float, end_s: float, ramp_s: float) -> float:
    """Smooth 0..1..0 window over [start_s, end_s] with raised-cosine ramps of ramp_s."""
    if t_s <= start_s or t_s >= end_s:
        return 0.0
    if ramp_s <= 0:
        return 1.0
    x = min(t_s - start_s, end_s - t_s, ramp_s) / ramp_s
    return 0.5 - 0.5 * math.cos(math.pi * x)


@dataclass(frozen=True, kw_only=True)
class WallAttemptsConfig:
    """Scenario A: hover, then per attempt push at the wall, release, back off home, settle.

    Attempt i pushes along wall_dir_world rotated by angles_deg[i] about +z (0 = head on).
    While pushing the pilot holds the home altitude (gain, at most max_climb_m_s); every push
    is tilted by the hand (tilt_deg, seeded by tilt_seed).
    """

    k1_m_s_per_n: float = 0.1
    push_speed_m_s: float = 0.4
    back_speed_m_s: float = 0.3
    home_gain_1_s: float = 1.0
    hover_s: float = 3.0
    push_s: float = 5.0
    release_s: float = 1.0
    back_s: float = 3.0
    settle_s: float = 1.0
    ramp_s: float = 0.3
    angles_deg: tuple[float, ...] = (0.0, 0.0, 20.0, -25.0, 0.0, 35.0)
    wall_dir_world: tuple[float, float, float] = (1.0, 0.0, 0.0)
    home_m: tuple[float, float, float] | None = None
    tilt_deg: float = 3.0
    tilt_seed: int = 0
    altitude_gain_1_s: float = 1.0
    max_climb_m_s: float = 0.15

    def __post_init__(self) -> None:
        _check_k1(self.k1_m_s_per_n)
        _check_tilt(self.tilt_deg)
        _check_altitude_hold(self.altitude_gain_1_s, self.max_climb_m_s)
        for name in ("push_speed_m_s", "back_speed_m_s", "home_gain_1_s", "hover_s", "push_s",
                     "release_s", "back_s", "settle_s", "ramp_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not self.angles_deg or not all(math.isfinite(a) for a in self.angles_deg):
            raise ValueError("angles_deg must be a non-empty tuple of finite angles")
        object.__setattr__(self, "angles_deg", tuple(float(a) for a in self.angles_deg))
        d = _vec3(self.wall_dir_world, "wall_dir_world")
        if np.linalg.norm(d) == 0:
            raise ValueError("wall_dir_world must be non-zero")
        if self.home_m is not None:
            _vec3(self.home_m, "home_m")

    @property
    def period_s(self) -> float:
        return self.push_s + self.release_s + self.back_s + self.settle_s

    @property
    def duration_s(self) -> float:
        return self.hover_s + len(self.angles_deg) * self.period_s


class WallAttempts:
    """Scenario A pilot (paper III-B 1): repeated attempts to fly into a wall, some oblique."""

    def __init__(self, cfg: WallAttemptsConfig) -> None:
        self.cfg = cfg
        self._home: FloatArray | None = None if cfg.home_m is None else np.array(cfg.home_m)
        self.tilt = HandTilt(amplitude_deg=cfg.tilt_deg, seed=cfg.tilt_seed)

    def phase(self, t_s: float) -> tuple[str, int]:
        """('hover'|'push'|'release'|'back'|'settle'|'done', attempt index) at t_s."""
        c = self.cfg
        if t_s < c.hover_s:
            return "hover", -1
        i, r = divmod(t_s - c.hover_s, c.period_s)
        if i >= len(c.angles_deg):
            return "done", len(c.angles_deg) - 1
        for name, length in (("push", c.push_s), ("release", c.release_s), ("back", c.back_s)):
            if r < length:
                return name, int(i)
            r -= length
        return "settle", int(i)

    def force(self, t_s: float, obs: PilotObservation) -> FloatArray:
        c = self.cfg
        if self._home is None:
            self._home = obs.position_world_m.copy()
        name, i = self.phase(t_s)
        t0 = c.hover_s + max(i, 0) * c.period_s
        if name == "push":
            a = math.radians(c.angles_deg[i])
            d = np.array(c.wall_dir_world) / np.linalg.norm(c.wall_dir_world)
            d = np.array([math.cos(a) * d[0] - math.sin(a) * d[1],
                          math.sin(a) * d[0] + math.cos(a) * d[1], d[2]])
            v_world = c.push_speed_m_s * d
            v_world[2] += _climb(c.altitude_gain_1_s, c.max_climb_m_s, float(self._home[2]),
                                 float(obs.position_world_m[2]))
            v_world = v_world * _envelope(t_s, t0, t0 + c.push_s, c.ramp_s)
        elif name == "back":
            tb = t0 + c.push_s + c.release_s
            err = self._home - obs.position_world_m
            v_world = c.home_gain_1_s * err
            speed = float(np.linalg.norm(v_world))
            if speed > c.back_speed_m_s:
                v_world *= c.back_speed_m_s / speed
            v_world = v_world * _envelope(t_s, tb, tb + c.back_s, c.ramp_s)
        else:
            return np.zeros(3)
        return self.tilt.apply(world_to_body(v_world, obs.yaw_rad) / c.k1_m_s_per_n, t_s)


def _smooth01(x: float) -> float:
    """0 at x <= 0, 1 at x >= 1, a raised cosine between (no kinks at the ends)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return 0.5 - 0.5 * math.cos(math.pi * x)


@dataclass(frozen=True, kw_only=True)
class AvoidConfig:
    """Steering aside for other vehicles, as a person keeps right.

    Another vehicle counts when it is within look_ahead_m (centre to centre), inside a cone of
    cone_deg either side of the wanted direction of travel, and the range closes (the wanted
    velocity against the other's observed one). Each factor rises smoothly from 0 to 1 (full
    within full_m, on the axis of the cone, closing at closing_full_m_s or more); the
    strongest vehicle's weight w adds side_speed_m_s x w to the right of the direction of
    travel and slows the forward speed by slow_fraction x w. Off unless `enabled`.
    """

    enabled: bool = False
    look_ahead_m: float = 3.0
    full_m: float = 1.5
    cone_deg: float = 60.0
    side_speed_m_s: float = 0.25
    closing_full_m_s: float = 0.1
    slow_fraction: float = 0.7

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"avoid.enabled must be true or false, got {self.enabled!r}")
        for name in ("look_ahead_m", "cone_deg", "closing_full_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"avoid.{name} must be finite and > 0, got {v!r}")
        for name in ("full_m", "side_speed_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"avoid.{name} must be finite and >= 0, got {v!r}")
        if not self.full_m < self.look_ahead_m:
            raise ValueError(f"avoid.full_m must be < look_ahead_m, got {self.full_m!r} and "
                             f"{self.look_ahead_m!r}")
        if not self.cone_deg <= 90.0:
            raise ValueError(f"avoid.cone_deg must be in (0, 90], got {self.cone_deg!r}")
        if not (math.isfinite(self.slow_fraction) and 0.0 <= self.slow_fraction <= 1.0):
            raise ValueError(f"avoid.slow_fraction must be in [0, 1], got "
                             f"{self.slow_fraction!r}")


def avoid_weight(
    cfg: AvoidConfig,
    position_m: Vec,
    wanted_vel_m_s: Vec,
    other_position_m: Vec,
    other_vel_m_s: Vec,
) -> float:
    """How strongly (0..1) the other vehicle makes the pilot steer aside (horizontal plane)."""
    px, py = float(position_m[0]), float(position_m[1])
    vx, vy = float(wanted_vel_m_s[0]), float(wanted_vel_m_s[1])
    qx, qy = float(other_position_m[0]), float(other_position_m[1])
    ux, uy = float(other_vel_m_s[0]), float(other_vel_m_s[1])
    speed = math.hypot(vx, vy)
    rx, ry = qx - px, qy - py
    dist = math.hypot(rx, ry)
    if speed == 0.0 or dist == 0.0 or dist >= cfg.look_ahead_m:
        return 0.0
    cos_b = (rx * vx + ry * vy) / (dist * speed)
    bearing_deg = math.degrees(math.acos(min(max(cos_b, -1.0), 1.0)))
    if bearing_deg >= cfg.cone_deg:
        return 0.0
    closing = (rx * (vx - ux) + ry * (vy - uy)) / dist
    w_dist = _smooth01((cfg.look_ahead_m - dist) / (cfg.look_ahead_m - cfg.full_m))
    w_bearing = 0.5 + 0.5 * math.cos(math.pi * bearing_deg / cfg.cone_deg)
    w_closing = min(max(closing / cfg.closing_full_m_s, 0.0), 1.0)
    return w_dist * w_bearing * w_closing


def steer_aside(
    cfg: AvoidConfig,
    position_m: Vec,
    wanted_vel_m_s: Vec,
    others: Sequence[OtherVehicle],
) -> FloatArray:
    """The wanted velocity (world NWU) with the sideways push to the right and the slowing
    for the most pressing other vehicle; unchanged when off or nobody is in the way."""
    v = np.array(wanted_vel_m_s, dtype=np.float64)
    if not cfg.enabled or not others:
        return v
    w = max(avoid_weight(cfg, position_m, v, o.position_world_m, o.vel_world_m_s)
            for o in others)
    speed = math.hypot(float(v[0]), float(v[1]))
    if w == 0.0 or speed == 0.0:
        return v
    dx, dy = float(v[0]) / speed, float(v[1]) / speed
    forward = 1.0 - cfg.slow_fraction * w
    side = cfg.side_speed_m_s * w
    # right of (dx, dy) in NWU (z up) is (dy, -dx)
    return np.array([v[0] * forward + side * dy, v[1] * forward - side * dx, v[2]])


@dataclass(frozen=True, kw_only=True)
class StartCondition:
    """When a pilot sets off: not before start_s, and, with a `leader`, once that vehicle is
    at least gap_m ahead along the first leg of the course (a convoy)."""

    start_s: float = 0.0
    leader: str | None = None
    gap_m: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise ValueError(f"start_s must be finite and >= 0, got {self.start_s!r}")
        if not (math.isfinite(self.gap_m) and self.gap_m >= 0):
            raise ValueError(f"gap_m must be finite and >= 0, got {self.gap_m!r}")
        if self.leader is not None and (not isinstance(self.leader, str) or not self.leader):
            raise ValueError(f"leader must be a vehicle name, got {self.leader!r}")


def leader_ahead_m(position_m: ArrayLike, course_dir: ArrayLike,
                   leader_position_m: ArrayLike) -> float:
    """How far the leader is ahead of `position_m` along the horizontal `course_dir`."""
    p, d = np.asarray(position_m, dtype=np.float64), np.asarray(course_dir, dtype=np.float64)
    q = np.asarray(leader_position_m, dtype=np.float64)
    n = math.hypot(float(d[0]), float(d[1]))
    if n == 0.0:
        return math.hypot(float(q[0] - p[0]), float(q[1] - p[1]))
    return (float(q[0] - p[0]) * float(d[0]) + float(q[1] - p[1]) * float(d[1])) / n


def start_ready(cond: StartCondition, t_s: float, position_m: ArrayLike,
                course_dir: ArrayLike, leader: OtherVehicle | None) -> bool:
    """True once the pilot may set off (a leader not seen yet holds it)."""
    if t_s < cond.start_s:
        return False
    if cond.leader is None:
        return True
    if leader is None:
        return False
    return leader_ahead_m(position_m, course_dir, leader.position_world_m) >= cond.gap_m


@dataclass(frozen=True, kw_only=True)
class WaypointCourseConfig:
    """Scenario B pilot: pursue each waypoint at cruise speed, slowing for the last one.

    Horizontally the pilot heads for the waypoint; vertically it holds a target altitude that
    runs from the previous waypoint's height to this one's along the leg (gain
    altitude_gain_1_s, at most max_climb_m_s). The commanded force passes a first-order
    low-pass (reaction_tau_s), the pilot's lag, and is tilted by the hand (tilt_deg, seeded).
    In a fleet the pilot sets off once `start_s` has passed and its `leader` (if any) is
    `gap_m` ahead, and steers aside for other vehicles as `avoid` says (off by default).
    """

    k1_m_s_per_n: float = 0.1
    cruise_speed_m_s: float = 0.3
    approach_gain_1_s: float = 1.0
    reaction_tau_s: float = 0.3
    max_force_n: float = 10.0
    default_tolerance_m: float = 0.25
    tilt_deg: float = 3.0
    tilt_seed: int = 0
    altitude_gain_1_s: float = 1.0
    max_climb_m_s: float = 0.15
    start_s: float = 0.0
    leader: str | None = None
    gap_m: float = 0.0
    avoid: AvoidConfig = field(default_factory=AvoidConfig)

    def __post_init__(self) -> None:
        _check_k1(self.k1_m_s_per_n)
        _check_tilt(self.tilt_deg)
        _check_altitude_hold(self.altitude_gain_1_s, self.max_climb_m_s)
        if not isinstance(self.avoid, AvoidConfig):
            raise ValueError(f"avoid must be a table of AvoidConfig keys, got {self.avoid!r}")
        StartCondition(start_s=self.start_s, leader=self.leader, gap_m=self.gap_m)
        for name in ("cruise_speed_m_s", "approach_gain_1_s", "max_force_n",
                     "default_tolerance_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.reaction_tau_s) and self.reaction_tau_s >= 0):
            raise ValueError(f"reaction_tau_s must be finite and >= 0, got "
                             f"{self.reaction_tau_s!r}")


class WaypointCourse:
    """Scenario B pilot (paper III-B 2): flies a course of waypoints, reports `completed`."""

    def __init__(
        self,
        cfg: WaypointCourseConfig,
        waypoints_m: Sequence[Sequence[float]],
        tolerances_m: Sequence[float] | None = None,
    ) -> None:
        if len(waypoints_m) == 0:
            raise ValueError("waypoints_m must not be empty")
        self.cfg = cfg
        self.waypoints_m = np.array([_vec3(w, f"waypoints_m[{i}]")
                                     for i, w in enumerate(waypoints_m)])
        tol = [cfg.default_tolerance_m] * len(waypoints_m) if tolerances_m is None else list(
            tolerances_m)
        if len(tol) != len(waypoints_m) or not all(math.isfinite(t) and t > 0 for t in tol):
            raise ValueError("tolerances_m must hold one finite, positive value per waypoint")
        self.tolerances_m = np.array(tol, dtype=np.float64)
        # the same as plain floats: the 1 kHz path does its arithmetic on these
        self._wps: list[tuple[float, float, float]] = [
            (float(w[0]), float(w[1]), float(w[2])) for w in self.waypoints_m]
        self._tols: list[float] = [float(t) for t in tol]
        self.index = 0
        self.reached_t_s: list[float] = []
        self._filtered: Vec3 = (0.0, 0.0, 0.0)
        self._last_t_s: float | None = None
        self._origin_m: FloatArray | None = None  # where the course began: the first leg's start
        self.tilt = HandTilt(amplitude_deg=cfg.tilt_deg, seed=cfg.tilt_seed)
        self.start = StartCondition(start_s=cfg.start_s, leader=cfg.leader, gap_m=cfg.gap_m)
        self.started_t_s: float | None = None  # when it set off (None: still waiting)

    @classmethod
    def from_world(cls, cfg: WaypointCourseConfig, world: World) -> WaypointCourse:
        """The course of a world file's [[waypoint]] entries."""
        return cls(cfg, [w.position_m for w in world.waypoints],
                   [w.tolerance_m for w in world.waypoints])

    @property
    def completed(self) -> bool:
        return self.index >= len(self.waypoints_m)

    @property
    def completion_time_s(self) -> float | None:
        return self.reached_t_s[-1] if self.completed else None

    def target_altitude_m(self, p: Vec) -> float:
        """The altitude the pilot holds at p: along the leg from the previous waypoint."""
        wx, wy, wz = self._wps[self.index]
        if self.index > 0:
            ax, ay, az = self._wps[self.index - 1]
        elif self._origin_m is not None:
            ax, ay, az = self._origin_m.tolist()
        else:
            return wz
        leg_m = math.hypot(wx - ax, wy - ay)
        if leg_m == 0.0:
            return wz
        to_go = math.hypot(wx - float(p[0]), wy - float(p[1]))
        progress = min(max(1.0 - to_go / leg_m, 0.0), 1.0)
        return az + (wz - az) * progress

    @property
    def started(self) -> bool:
        return self.started_t_s is not None

    def _wanted_vel_world(self, t_s: float, p: Vec3,
                          others: Sequence[OtherVehicle] = ()) -> Vec3:
        c = self.cfg
        px, py, pz = p
        while not self.completed:
            (wx, wy, wz), tol = self._wps[self.index], self._tols[self.index]
            ex, ey, ez = wx - px, wy - py, wz - pz
            if math.sqrt(ex * ex + ey * ey + ez * ez) > tol:
                h_dist = math.hypot(ex, ey)
                last = self.index == len(self._wps) - 1
                speed = c.cruise_speed_m_s
                if last or h_dist <= tol:  # slow in; also when only the altitude is off
                    speed = min(speed, c.approach_gain_1_s * h_dist)
                k = speed / h_dist if h_dist > 0.0 else 0.0
                v_z = _climb(c.altitude_gain_1_s, c.max_climb_m_s, self.target_altitude_m(p), pz)
                v = (ex * k, ey * k, v_z)
                if others:
                    vx, vy, vz = steer_aside(c.avoid, p, v, others).tolist()
                    return vx, vy, vz
                return v
            self.reached_t_s.append(t_s)
            self.index += 1
        return 0.0, 0.0, 0.0

    def force(self, t_s: float, obs: PilotObservation) -> FloatArray:
        c = self.cfg
        if self._last_t_s is not None and t_s < self._last_t_s:
            raise ValueError(f"time went backwards: {t_s} < {self._last_t_s}")
        dt = 0.0 if self._last_t_s is None else t_s - self._last_t_s
        self._last_t_s = t_s
        p = obs.position_world_m
        if self._origin_m is None:
            self._origin_m = p.copy()
        if self.started_t_s is None:
            first_leg = self.waypoints_m[0] - self._origin_m
            leader = None if self.start.leader is None else obs.other(self.start.leader)
            if not start_ready(self.start, t_s, p, first_leg, leader):
                return np.zeros(3)  # hovering: the hand off the push
            self.started_t_s = t_s
        px, py, pz = p.tolist()  # plain floats from here: numpy's per-call cost would dominate
        vx, vy, vz = self._wanted_vel_world(t_s, (px, py, pz), obs.others)
        cy, sy = math.cos(obs.yaw_rad), math.sin(obs.yaw_rad)
        k = 1.0 / c.k1_m_s_per_n  # world -> body (world_to_body), then f = v / k1
        tx, ty, tz = (cy * vx + sy * vy) * k, (-sy * vx + cy * vy) * k, vz * k
        mag = math.sqrt(tx * tx + ty * ty + tz * tz)
        if mag > c.max_force_n:
            s = c.max_force_n / mag
            tx, ty, tz = tx * s, ty * s, tz * s
        alpha = 1.0 if c.reaction_tau_s == 0 else 1.0 - math.exp(-dt / c.reaction_tau_s)
        fx, fy, fz = self._filtered
        self._filtered = (fx + alpha * (tx - fx), fy + alpha * (ty - fy), fz + alpha * (tz - fz))
        return np.array(self.tilt.tilted(*self._filtered, t_s))


def _make_constant(params: Mapping[str, Any], world: World | None) -> Pilot:
    return ConstantPush(**params)


def _make_oblique(params: Mapping[str, Any], world: World | None) -> Pilot:
    return ObliquePush(**params)


def _make_wall(params: Mapping[str, Any], world: World | None) -> Pilot:
    return WallAttempts(WallAttemptsConfig(**params))


def _avoid_config(value: object) -> AvoidConfig:
    if isinstance(value, AvoidConfig):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"avoid must be a table, got {value!r}")
    try:
        return AvoidConfig(**value)
    except TypeError as exc:
        raise ValueError(f"avoid: bad keys: {exc}") from None


def _make_course(params: Mapping[str, Any], world: World | None) -> Pilot:
    p = dict(params)
    waypoints = p.pop("waypoints_m", None)
    tolerances = p.pop("tolerances_m", None)
    if "avoid" in p:
        p["avoid"] = _avoid_config(p["avoid"])
    cfg = WaypointCourseConfig(**p)
    if waypoints is not None:  # a course of its own (a fleet's vehicle), not the world's
        if not isinstance(waypoints, Sequence) or isinstance(waypoints, str) or not waypoints:
            raise ValueError(f"waypoints_m must be a non-empty list of [x, y, z], got "
                             f"{waypoints!r}")
        return WaypointCourse(cfg, waypoints, tolerances)
    if tolerances is not None:
        raise ValueError("tolerances_m needs waypoints_m")
    if world is None or not world.waypoints:
        raise ValueError("waypoint_course needs waypoints_m or a world with [[waypoint]] entries")
    return WaypointCourse.from_world(cfg, world)


PILOTS: dict[str, Callable[[Mapping[str, Any], World | None], Pilot]] = {
    "constant_push": _make_constant,
    "oblique_push": _make_oblique,
    "wall_attempts": _make_wall,
    "waypoint_course": _make_course,
}
#: the pilot kinds of configs (haptic_sim's `pilot`, a fleet's vehicles) -> PILOTS names
CONFIG_PILOTS: dict[str, str] = {
    "constant": "constant_push",
    "oblique": "oblique_push",
    "wall_attempts": "wall_attempts",
    "waypoint_course": "waypoint_course",
}


def make_pilot(kind: str, params: Mapping[str, Any] | None = None,
               world: World | None = None) -> Pilot:
    """Build a pilot by name (a key of PILOTS) from its config fields."""
    if kind not in PILOTS:
        raise ValueError(f"unknown pilot {kind!r}; known: {sorted(PILOTS)}")
    try:
        return PILOTS[kind](dict(params or {}), world)
    except TypeError as exc:
        raise ValueError(f"pilot {kind!r}: bad parameters: {exc}") from exc


# --------------------------------------------------------------------------- pilot commands


class Release:
    """A pilot that lets go of the handle: no force."""

    def force(self, t_s: float, obs: PilotObservation) -> FloatArray:
        return np.zeros(3)


def pilot_command_error(
    kind: str,
    force_n: ArrayLike,
    waypoints_m: ArrayLike,
    speed_m_s: float,
) -> str | None:
    """Why a pilot command cannot be taken (None: it can). A goto may aim into an obstacle
    or out of the world: the boundary is what stops the vehicle (a test of it does so)."""
    if kind not in ("push", "goto", "release", "resume"):
        return f"kind: {kind!r} not one of push, goto, release, resume"
    if kind == "push":
        f = np.asarray(force_n, dtype=np.float64)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            return f"push: force_n must be 3 finite numbers, got {force_n!r}"
    if kind == "goto":
        w = np.asarray(waypoints_m, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) == 0:
            return "goto: no waypoints (waypoints_m must hold [x, y, z] rows)"
        if not np.all(np.isfinite(w)):
            return "goto: waypoints_m must be finite"
        if not (math.isfinite(speed_m_s) and speed_m_s > 0):
            return f"goto: speed_m_s must be finite and > 0, got {speed_m_s!r}"
    return None


def command_pilot(
    kind: str,
    *,
    force_n: ArrayLike = (0.0, 0.0, 0.0),
    waypoints_m: ArrayLike = (),
    speed_m_s: float = 0.3,
    course: WaypointCourseConfig | None = None,
) -> Pilot | None:
    """The pilot a (valid) command puts in charge; None for `resume` (the configured pilot).

    `push` holds force_n, `release` lets go, `goto` flies waypoints_m at speed_m_s as the
    waypoint pilot `course` flies (its lag, tilt, altitude hold and avoidance), then hovers.
    """
    reason = pilot_command_error(kind, force_n, waypoints_m, speed_m_s)
    if reason is not None:
        raise ValueError(reason)
    if kind == "push":
        f = np.asarray(force_n, dtype=np.float64)
        return ConstantPush(force_n=(float(f[0]), float(f[1]), float(f[2])))
    if kind == "release":
        return Release()
    if kind == "goto":
        base = course or WaypointCourseConfig()
        cfg = dataclasses.replace(base, cruise_speed_m_s=speed_m_s, start_s=0.0, leader=None,
                                  gap_m=0.0)
        return WaypointCourse(cfg, np.asarray(waypoints_m, dtype=np.float64).tolist())
    return None
