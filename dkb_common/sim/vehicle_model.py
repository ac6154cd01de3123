"""Vehicle dynamics for simulation: eq. 1 behind an imperfect velocity controller.

Frames: world NWU (x north, y west, z up), body FLU (x forward, y left, z up), yaw psi
counter-clockwise about +z with 0 facing +x. The model has no roll or pitch of its own;
body <-> world rotations use yaw only. MAVLink NED/FRD differ from ours by negating y and z
(and yaw, yaw rate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from dkb_common.core.frames import (
    ZERO3,
    Vec3,
    world_to_body,
    wrap_angle,
)
from dkb_common.core.frames import check_vec3 as _check_vec3

_isfinite = math.isfinite


@dataclass(frozen=True, kw_only=True)
class VehicleModelParams:
    """Velocity-controller imperfection; tau_s=0 and a_max=inf track exactly."""

    tau_s: float = 0.3  # first-order lag of the velocity loop
    a_max_m_s2: float = 3.0  # bound on |dv/dt| (norm over x, y, z)
    yaw_tau_s: float = 0.1  # first-order lag of the yaw-rate loop
    yaw_acc_max_rad_s2: float = math.inf

    def __post_init__(self) -> None:
        for name in ("tau_s", "yaw_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name}: must be finite and >= 0, got {value!r}")
        for name in ("a_max_m_s2", "yaw_acc_max_rad_s2"):
            value = getattr(self, name)
            if math.isnan(value) or value <= 0.0:
                raise ValueError(f"{name}: must be > 0 (inf allowed), got {value!r}")


@dataclass(frozen=True, kw_only=True)
class TrueState:
    """True vehicle state in world NWU; accel_m_s2 is the last step's mean acceleration."""

    position_m: Vec3 = ZERO3
    velocity_m_s: Vec3 = ZERO3
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    accel_m_s2: Vec3 = field(default=ZERO3)

    def __post_init__(self) -> None:
        for name in ("position_m", "velocity_m_s", "accel_m_s2"):
            v = getattr(self, name)
            if not _finite3(v):
                _check_vec3(name, v)
        if not math.isfinite(self.yaw_rad):
            raise ValueError(f"yaw_rad: non-finite {self.yaw_rad!r}")
        if not math.isfinite(self.yaw_rate_rad_s):
            raise ValueError(f"yaw_rate_rad_s: non-finite {self.yaw_rate_rad_s!r}")


def _finite3(v: Vec3) -> bool:
    """Whether v is 3 finite numbers (the quick check; check_vec3 says what is wrong)."""
    return len(v) == 3 and _isfinite(v[0]) and _isfinite(v[1]) and _isfinite(v[2])


def _decay(dt_s: float, tau_s: float) -> float:
    """e^(-dt/tau): what is left of a lag's error after dt_s (0 without a lag)."""
    return math.exp(-dt_s / tau_s) if tau_s > 0.0 else 0.0


def step(
    state: TrueState,
    v_cmd_world_m_s: Vec3,
    yaw_rate_cmd: float,
    dt_s: float,
    params: VehicleModelParams,
) -> TrueState:
    """Advance the vehicle by dt_s under a world-frame velocity and yaw-rate command.

    eq. 1: x' = v, m v' = f, where f / m is the velocity controller's acceleration
    (v_cmd - v) / tau, bounded in norm by a_max. Yaw: psi' = r, r lags r_cmd by yaw_tau.

    Each lag is a first-order lag with a bound on the rate (the norm, for the velocity):
    unlimited, the exact solution cmd + (x - cmd) e^(-dt/tau) and its exact integral;
    limited, a constant rate over the step (trapezoidal integral, exact for that case).
    Written out per component: this runs at the physics rate for every vehicle.
    """
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s: must be finite and > 0, got {dt_s!r}")
    if not _finite3(v_cmd_world_m_s):
        _check_vec3("v_cmd_world_m_s", v_cmd_world_m_s)
    if not math.isfinite(yaw_rate_cmd):
        raise ValueError(f"yaw_rate_cmd: non-finite {yaw_rate_cmd!r}")
    vx, vy, vz = state.velocity_m_s
    cx, cy, cz = v_cmd_world_m_s
    ex, ey, ez = cx - vx, cy - vy, cz - vz
    tau = params.tau_s
    gain = 1.0 - _decay(dt_s, tau)
    dvx, dvy, dvz = ex * gain, ey * gain, ez * gain
    norm = math.sqrt(dvx * dvx + dvy * dvy + dvz * dvz)
    limit = params.a_max_m_s2 * dt_s
    if norm > limit:
        dvx, dvy, dvz = dvx * limit / norm, dvy * limit / norm, dvz * limit / norm
        nx, ny, nz = vx + dvx, vy + dvy, vz + dvz
        ix, iy, iz = 0.5 * (vx + nx) * dt_s, 0.5 * (vy + ny) * dt_s, 0.5 * (vz + nz) * dt_s
    else:
        nx, ny, nz = vx + dvx, vy + dvy, vz + dvz
        # integral of cmd - err e^(-t/tau) over [0, dt]
        ix = cx * dt_s - ex * tau * gain
        iy = cy * dt_s - ey * tau * gain
        iz = cz * dt_s - ez * tau * gain
    r = state.yaw_rate_rad_s
    er = yaw_rate_cmd - r
    yaw_tau = params.yaw_tau_s
    yaw_gain = 1.0 - _decay(dt_s, yaw_tau)
    dr = er * yaw_gain
    yaw_limit = params.yaw_acc_max_rad_s2 * dt_s
    yaw_norm = math.sqrt(dr * dr)
    if yaw_norm > yaw_limit:
        dr = dr * yaw_limit / yaw_norm
        r_new = r + dr
        dpsi = 0.5 * (r + r_new) * dt_s
    else:
        r_new = r + dr
        dpsi = yaw_rate_cmd * dt_s - er * yaw_tau * yaw_gain
    px, py, pz = state.position_m
    return TrueState(
        position_m=(px + ix, py + iy, pz + iz),
        velocity_m_s=(nx, ny, nz),
        yaw_rad=wrap_angle(state.yaw_rad + dpsi),
        yaw_rate_rad_s=r_new,
        accel_m_s2=((nx - vx) / dt_s, (ny - vy) / dt_s, (nz - vz) / dt_s),
    )


def tilt_from_accel(accel_world_m_s2: Vec3, yaw_rad: float, g_m_s2: float = 9.80665) -> Vec3:
    """Attitude (roll, pitch, yaw) in FLU that a multirotor needs for a horizontal acceleration.

    Pitch is positive nose-down in FLU (rotation about +y left), so accelerating forward
    gives a positive pitch; accelerating left gives a negative roll.
    """
    a_f, a_l, _ = world_to_body(accel_world_m_s2, yaw_rad)
    pitch = math.atan2(a_f, g_m_s2)
    roll = -math.atan2(a_l, g_m_s2)
    return (roll, pitch, yaw_rad)
