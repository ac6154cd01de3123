"""Admittance haptic joystick model (paper II-A, Fig. 1, eq. 2), for the haptic simulator.

A 3-DoF end effector of mass m is position servoed to a reference xi_ref by a PD servo of
natural frequency w_n and damping ratio zeta (K = m w_n^2, B = 2 zeta w_n m), with actuator
saturation and hard workspace stops. The pilot holds the handle through a spring-damper hand
(stiffness k_h, damping b_h) whose anchor x_h the pilot moves to regulate the felt force to
the desired force f_d with time constant tau_h:

    f_s   = k_h (x_h - xi)                          hand spring
    dx_h  = (f_d - f_s) / (k_h tau_h)               the pilot's force control
    f_m   = f_s + b_h (dx_h - dxi)                  what the force sensor measures
    m ddxi = sat(K (xi_ref - xi) - B dxi) + f_m     end effector

In steady state f_m = f_d. When the servo drives the handle back into the hand (the boundary
closing in, eq. 6) the spring compresses faster than the pilot adapts, so f_m rises above f_d:
the pilot feels the boundary. The admittance loop closes outside: v_ref = k1 f_m (eq. 2 and 7),
xi_ref = k2 v (eq. 6). Axes are the joystick's, aligned with the body frame FLU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class JoystickParams:
    """Physical parameters of the joystick and of the pilot's hand."""

    mass_kg: float = 0.5
    servo_natural_freq_hz: float = 8.0
    servo_damping_ratio: float = 0.7
    max_servo_force_n: float = 40.0
    workspace_m: tuple[float, float, float] = (0.06, 0.06, 0.06)
    hand_stiffness_n_m: float = 300.0
    hand_damping_n_s_m: float = 5.0
    hand_force_tau_s: float = 0.15
    max_substep_s: float = 0.0005

    def __post_init__(self) -> None:
        for name in ("mass_kg", "servo_natural_freq_hz", "max_servo_force_n",
                     "hand_stiffness_n_m", "hand_force_tau_s", "max_substep_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("servo_damping_ratio", "hand_damping_n_s_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        ws = np.asarray(self.workspace_m, dtype=np.float64)
        if ws.shape != (3,) or not np.all(np.isfinite(ws) & (ws > 0)):
            raise ValueError(f"workspace_m must be 3 finite numbers > 0, got {self.workspace_m!r}")
        object.__setattr__(self, "workspace_m", (float(ws[0]), float(ws[1]), float(ws[2])))

    @cached_property
    def servo_stiffness_n_m(self) -> float:
        """K = m w_n^2."""
        return self.mass_kg * (2 * math.pi * self.servo_natural_freq_hz) ** 2

    @cached_property
    def servo_damping_n_s_m(self) -> float:
        """B = 2 zeta w_n m."""
        return 2 * self.servo_damping_ratio * 2 * math.pi * self.servo_natural_freq_hz * (
            self.mass_kg)


def _vec3_numpy(value: ArrayLike, what: str) -> Vec3:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"{what} must be 3 finite numbers, got {value!r}")
    x, y, z = arr.tolist()
    return x, y, z


def vec3(value: ArrayLike | Vec3, what: str) -> Vec3:
    """`value` as 3 finite floats, ValueError naming `what` if it is not. A tuple of 3
    floats (the 1 kHz path) and a float64 3-vector (a pilot's force) skip numpy's checks: a
    nan or inf anywhere makes the sum so."""
    if isinstance(value, tuple) and len(value) == 3:
        x, y, z = value
        if (type(x) is float and type(y) is float and type(z) is float
                and math.isfinite(x + y + z)):
            return x, y, z
    elif isinstance(value, np.ndarray) and value.shape == (3,) and value.dtype == np.float64:
        x, y, z = value.tolist()
        if math.isfinite(x + y + z):
            return x, y, z
    return _vec3_numpy(value, what)


@dataclass(frozen=True, kw_only=True)
class JoystickState:
    """Joystick state: end effector, hand anchor and the latest sensor and servo forces, each
    3 floats (x, y, z in the joystick's axes)."""

    t_s: float = 0.0
    pos_m: Vec3 = ZERO3
    vel_m_s: Vec3 = ZERO3
    hand_pos_m: Vec3 = ZERO3
    force_meas_n: Vec3 = ZERO3
    servo_force_n: Vec3 = ZERO3

    def __post_init__(self) -> None:
        if not math.isfinite(self.t_s):
            raise ValueError(f"t_s must be finite, got {self.t_s!r}")
        for name in _STATE_FIELDS:
            object.__setattr__(self, name, _vec3_numpy(getattr(self, name), name))


_STATE_FIELDS = ("pos_m", "vel_m_s", "hand_pos_m", "force_meas_n", "servo_force_n")


def initial_state(params: JoystickParams, pos_m: ArrayLike = (0.0, 0.0, 0.0),
                  t_s: float = 0.0) -> JoystickState:
    """The joystick at rest at pos_m, the pilot's hand relaxed on the handle."""
    ws = np.array(params.workspace_m)
    x, y, z = np.clip(_vec3_numpy(pos_m, "pos_m"), -ws, ws).tolist()
    return JoystickState(t_s=t_s, pos_m=(x, y, z), hand_pos_m=(x, y, z))


def step(
    state: JoystickState,
    xi_ref_m: ArrayLike | Vec3,
    pilot_force_n: ArrayLike | Vec3,
    dt_s: float,
    params: JoystickParams,
) -> JoystickState:
    """Advance the joystick by dt_s (typically 1 ms) toward xi_ref_m under the pilot's force.

    pilot_force_n is the force the pilot wants to apply (a pilot model's output). The state's
    force_meas_n is what the force sensor reads at the end of the step.
    """
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    ref = vec3(xi_ref_m, "xi_ref_m")
    f_d = vec3(pilot_force_n, "pilot_force_n")
    k_s, b_s = params.servo_stiffness_n_m, params.servo_damping_n_s_m
    k_h, b_h = params.hand_stiffness_n_m, params.hand_damping_n_s_m
    k_h_tau_h = k_h * params.hand_force_tau_s
    fmax, m = params.max_servo_force_n, params.mass_kg
    n_sub = max(1, math.ceil(dt_s / params.max_substep_s - 1e-9))
    h = dt_s / n_sub
    subs, fmin = range(n_sub), -fmax
    # Plain floats per axis, clamps as comparisons: at 1 kHz, numpy's per-call cost on
    # 3-vectors, and even min() and max(), would dominate. The forces of the last sub-step
    # are the state's (n_sub >= 1).
    axes = []
    total = 0.0  # of every result: not finite if any one is not
    for lim, r, f_dk, x, v, xh in zip(params.workspace_m, ref, f_d, state.pos_m, state.vel_m_s,
                                      state.hand_pos_m, strict=True):
        lo = -lim
        r = lo if r < lo else lim if r > lim else r
        for _ in subs:
            f_spring = k_h * (xh - x)
            vh = (f_dk - f_spring) / k_h_tau_h
            f_m = f_spring + b_h * (vh - v)
            f_sv = k_s * (r - x) - b_s * v
            f_sv = fmin if f_sv < fmin else fmax if f_sv > fmax else f_sv
            # Semi-implicit Euler: velocity first, then positions with the new velocity.
            v += h * (f_sv + f_m) / m
            x += h * v
            xh += h * vh
            # Hard workspace stops: no penetration, no velocity into the stop.
            if x > lim:
                x, v = lim, (0.0 if v > 0.0 else v)
            elif x < lo:
                x, v = lo, (0.0 if v < 0.0 else v)
        axes.append((x, v, xh, f_m, f_sv))
        total += x + v + xh + f_m + f_sv
    t_s = state.t_s + dt_s
    pos, vel, hand, f_meas, f_servo = zip(*axes, strict=True)
    if not math.isfinite(t_s + total):  # a nan or inf, or finite ones too large to sum
        _check_finite(t_s, (pos, vel, hand, f_meas, f_servo))
    # checked as the dataclass checks: made without its checks
    out = object.__new__(JoystickState)
    vars(out).update(t_s=t_s, pos_m=pos, vel_m_s=vel, hand_pos_m=hand, force_meas_n=f_meas,
                     servo_force_n=f_servo)
    return out


def _check_finite(t_s: float, vectors: tuple[tuple[float, ...], ...]) -> None:
    """The ValueError JoystickState raises for its first non-finite field, if any."""
    if not math.isfinite(t_s):
        raise ValueError(f"t_s must be finite, got {t_s!r}")
    for name, vec in zip(_STATE_FIELDS, vectors, strict=True):
        if not all(math.isfinite(v) for v in vec):
            raise ValueError(f"{name} must be 3 finite numbers, got {vec!r}")
