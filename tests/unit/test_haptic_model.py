"""Admittance joystick model: servo, hand, workspace, admittance loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import ArrayLike

from dkb_common.sim.haptic_model import (
    JoystickParams,
    JoystickState,
    initial_state,
    step,
)

P = JoystickParams()
DT = 0.001


def run(state: JoystickState, ref: ArrayLike, force: ArrayLike, n: int,
        params: JoystickParams = P) -> tuple[JoystickState, list[JoystickState]]:
    log = []
    for _ in range(n):
        state = step(state, ref, force, DT, params)
        log.append(state)
    return state, log


def test_rest_stays_at_rest() -> None:
    """No force and a zero reference keep the handle still."""
    s, _ = run(initial_state(P), [0, 0, 0], [0, 0, 0], 500)
    assert s.pos_m == (0.0, 0.0, 0.0) and s.force_meas_n == (0.0, 0.0, 0.0)
    assert s.t_s == pytest.approx(0.5)


def test_servo_tracks_a_step_with_its_bandwidth() -> None:
    """Hands off, a 2 cm reference step settles within 2 % by 2 x 4 / (zeta w_n)."""
    loose = JoystickParams(hand_stiffness_n_m=1e-6, hand_damping_n_s_m=0.0)
    s, log = run(initial_state(loose), [0.02, 0, 0], [0, 0, 0], 1000, loose)
    x = np.array([st.pos_m[0] for st in log])
    assert x.max() < 0.02 * 1.15
    settle = 4 / (P.servo_damping_ratio * 2 * math.pi * P.servo_natural_freq_hz)
    assert np.all(np.abs(x[int(2 * settle / DT):] - 0.02) < 0.02 * 0.02)
    assert s.pos_m[0] == pytest.approx(0.02, rel=1e-3)


def test_steady_push_is_measured_and_deflects_the_servo() -> None:
    """Pushing steadily, the sensor reads the pilot's force; the handle yields f / K."""
    s, _ = run(initial_state(P), [0, 0, 0], [5.0, -2.0, 1.0], 3000)
    np.testing.assert_allclose(s.force_meas_n, [5.0, -2.0, 1.0], atol=1e-3)
    np.testing.assert_allclose(s.pos_m, np.array([5.0, -2.0, 1.0]) / P.servo_stiffness_n_m,
                               atol=1e-6)


def test_servo_pushing_back_is_felt_as_a_force_rise() -> None:
    """When the reference retreats into the pushing hand, the force rises, then relaxes."""
    s, _ = run(initial_state(P), [0.02, 0, 0], [5.0, 0, 0], 2000)
    _, log = run(s, [0.0, 0, 0], [5.0, 0, 0], 1500)
    peak = max(st.force_meas_n[0] for st in log)
    assert peak > 7.0
    assert log[-1].force_meas_n[0] == pytest.approx(5.0, abs=0.2)


def test_workspace_stops_hold_against_a_strong_pilot() -> None:
    """A force beyond the servo's saturation drives the handle onto the stop, never past it."""
    s, log = run(initial_state(P), [0, 0, 0], [100.0, 0, -100.0], 2000)
    assert max(abs(st.pos_m[0]) for st in log) <= P.workspace_m[0]
    assert s.pos_m[0] == pytest.approx(P.workspace_m[0])
    assert s.pos_m[2] == pytest.approx(-P.workspace_m[2])
    assert abs(s.servo_force_n[0]) <= P.max_servo_force_n
    s2, _ = run(initial_state(P), [1.0, 0, 0], [0, 0, 0], 2000)  # reference outside the workspace
    assert s2.pos_m[0] <= P.workspace_m[0]


def test_large_steps_match_fine_steps() -> None:
    """One 10 ms step (sub-stepped) gives nearly the same state as ten 1 ms steps."""
    s0 = initial_state(P)
    coarse = step(s0, [0.01, 0, 0], [2.0, 0, 0], 0.01, P)
    fine, _ = run(s0, [0.01, 0, 0], [2.0, 0, 0], 10)
    np.testing.assert_allclose(coarse.pos_m, fine.pos_m, atol=1e-6)
    assert coarse.t_s == pytest.approx(fine.t_s)


def test_admittance_loop_reaches_k1_f() -> None:
    """Closing eq. 2 round a lagging vehicle: v -> k1 f and the handle sits at k2 v."""
    k1, k2, tau = 0.1, 0.1, 0.3
    s, v = initial_state(P), 0.0
    for _ in range(5000):
        v += (k1 * s.force_meas_n[0] - v) * DT / tau
        s = step(s, [k2 * v, 0, 0], [3.0, 0, 0], DT, P)
    assert v == pytest.approx(0.3, rel=0.02)
    assert s.pos_m[0] == pytest.approx(k2 * v + 3.0 / P.servo_stiffness_n_m, rel=0.02)


def test_bad_inputs_and_params_are_rejected() -> None:
    """Non-finite inputs, bad dt and bad parameters raise ValueError naming the field."""
    s = initial_state(P)
    with pytest.raises(ValueError, match="pilot_force_n"):
        step(s, [0, 0, 0], [math.nan, 0, 0], DT, P)
    with pytest.raises(ValueError, match="xi_ref_m"):
        step(s, [0, 0], [0, 0, 0], DT, P)
    with pytest.raises(ValueError, match="dt_s"):
        step(s, [0, 0, 0], [0, 0, 0], 0.0, P)
    with pytest.raises(ValueError, match="servo_natural_freq_hz"):
        JoystickParams(servo_natural_freq_hz=0.0)
    with pytest.raises(ValueError, match="workspace_m"):
        JoystickParams(workspace_m=(0.05, -0.05, 0.05))
    with pytest.raises(ValueError, match="pos_m"):
        JoystickState(pos_m=(0.0, math.inf, 0.0))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_float_tuples_take_the_fast_path_with_the_same_checks(bad: float) -> None:
    """Tuples of 3 floats (the 1 kHz path) step exactly as lists and float64 arrays do, the
    state is 3 floats per field, and non-finite inputs are refused naming the argument."""
    s = initial_state(P)
    ref, force = [0.01, -0.02, 0.0], [1.5, 0.0, -2.0]
    a = step(s, tuple(ref), tuple(force), DT, P)
    for b in (step(s, ref, force, DT, P), step(s, np.array(ref), np.array(force), DT, P)):
        for name in ("pos_m", "vel_m_s", "hand_pos_m", "force_meas_n", "servo_force_n"):
            assert getattr(a, name) == getattr(b, name)
            assert all(type(v) is float for v in getattr(a, name))
        assert a.t_s == b.t_s
    for wrong in ((0.0, bad, 0.0), np.array([0.0, bad, 0.0]), [0.0, bad, 0.0]):
        with pytest.raises(ValueError, match="pilot_force_n"):
            step(s, (0.0, 0.0, 0.0), wrong, DT, P)
        with pytest.raises(ValueError, match="xi_ref_m"):
            step(s, wrong, (0.0, 0.0, 0.0), DT, P)


def test_a_diverging_step_is_refused_naming_the_field() -> None:
    """A step whose result is not finite raises ValueError, as JoystickState itself does."""
    s = JoystickState(hand_pos_m=(1e308, 0.0, 0.0))  # the hand spring overflows
    with pytest.raises(ValueError, match="must be 3 finite numbers"):
        step(s, np.zeros(3), np.zeros(3), DT, P)
