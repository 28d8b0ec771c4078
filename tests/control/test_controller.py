"""Acceptance point 9: saturation, anti-windup, bumpless start, on-line pole/reference changes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arsc_rt.control import (
    AdaptiveServo,
    DimensionError,
    NonFiniteError,
    ServoController,
    desired_coefficients,
    place_poles_theta,
    split_theta,
)

from .test_robust_servo import simulate_plant
from .test_seed_vectors import CUTTING_CASES, cutting_setup, cutting_theta


def _design():
    structure, im, gains, cl = cutting_setup()
    theta = cutting_theta()
    result = place_poles_theta(cl, theta, desired_coefficients(CUTTING_CASES[1][0]))
    A, B = split_theta(structure, theta)
    dc = np.linalg.solve(np.eye(2) + A[0] + A[1], B[0])  # steady-state y per unit u
    u_needed = 1.0 / dc[0, 0]  # input that holds force = 1
    return structure, im, gains, theta, result.gains, u_needed


def test_saturation_is_respected() -> None:
    structure, im, gains, theta, k, u_needed = _design()
    ctrl = ServoController(structure, im, gains, u_min=-0.2, u_max=0.5 * u_needed, gains=k)
    _y, ua, _ = simulate_plant(structure, theta, ctrl, lambda t: 1.0, 300)
    assert ua.max() <= 0.5 * u_needed and ua.min() >= -0.2
    assert ctrl.saturated


def _windup_run(anti_windup: bool):
    structure, im, gains, theta, k, u_needed = _design()
    ctrl = ServoController(
        structure, im, gains, u_min=-0.5 * u_needed, u_max=0.8 * u_needed, gains=k, anti_windup=anti_windup
    )
    # Force 1.0 is unreachable for 200 ticks (saturated), then 0.5 is reachable.
    y, _, _ = simulate_plant(structure, theta, ctrl, lambda t: 1.0 if t < 200 else 0.5, 500)
    err = y[200:, 0] - 0.5
    recovery = int(np.argmax(np.abs(err) < 0.02))
    return float(np.abs(err).sum()), recovery, float(np.abs(err[-50:]).max())


def test_anti_windup_recovers_quickly_after_long_saturation() -> None:
    iae_aw, rec_aw, final_aw = _windup_run(True)
    iae_plain, rec_plain, final_plain = _windup_run(False)
    assert final_aw < 1e-9 and final_plain < 1e-6  # both settle eventually
    assert rec_aw <= 15 and rec_plain >= 100
    assert iae_aw < 0.1 * iae_plain


def test_bumpless_start_returns_manual_input() -> None:
    structure, im, gains, _, k, _ = _design()
    ctrl = ServoController(structure, im, gains, u_min=-5, u_max=5, gains=k)
    y_now = np.array([0.4, 0.9])
    u_manual = np.array([1.234])
    predicted = ctrl.bumpless_start(y_now, u_manual)
    np.testing.assert_allclose(predicted, u_manual, atol=1e-12)
    u_first = ctrl.step(y_now, 1.0)
    np.testing.assert_allclose(u_first, u_manual, atol=1e-12)


def test_bumpless_start_from_a_stale_compensator_state_moves_on_without_a_jump() -> None:
    """A re-entry after a pause: the compensator state left from the cut before (another force,
    another feed) must not make the second input jump. With the error at zero and the measurement
    held, the input stays where the hand-over put it."""
    structure, im, gains, _, k, _ = _design()
    ctrl = ServoController(structure, im, gains, u_min=-50, u_max=50, gains=k)
    for t in range(30):  # the cut before the pause
        ctrl.step([1.0 + 0.01 * t, 0.8], 1.0)
    y_now = np.array([0.2, 0.15])  # the force and feed after the pause, far from those
    u_manual = np.array([0.4])
    np.testing.assert_allclose(ctrl.bumpless_start(y_now, u_manual), u_manual, atol=1e-12)
    inputs = [ctrl.step(y_now, float(y_now[0]))[0] for _ in range(6)]
    np.testing.assert_allclose(inputs, 0.4, atol=1e-9)
    # Kept as it was, the old ε would step to its rest for the new measurement at once: the first
    # input matches, the second one does not.
    stale = ServoController(structure, im, gains, u_min=-50, u_max=50, gains=k)
    for t in range(30):
        stale.step([1.0 + 0.01 * t, 0.8], 1.0)
    eps = stale.state()["eps"]
    st = stale.state()
    st["eta"] = np.linalg.pinv(stale._gains.k_eta) @ (
        u_manual - stale._gains.law[:, :2] @ y_now - stale._gains.law[:, 2 : 2 + eps.size] @ eps
    )
    stale.set_state(st)
    kept = [stale.step(y_now, float(y_now[0]))[0] for _ in range(2)]
    assert abs(kept[0] - 0.4) < 1e-9 and abs(kept[1] - 0.4) > 1e-3


def test_set_gains_is_atomic_and_rejects_non_finite() -> None:
    structure, im, gains, _, k, _ = _design()
    ctrl = ServoController(structure, im, gains, u_min=-5, u_max=5, gains=k)
    bad = np.array(k)
    bad[2] = np.nan
    assert not ctrl.set_gains(bad)
    np.testing.assert_array_equal(ctrl.gains, k)
    assert ctrl.set_gains(np.zeros_like(k))
    assert np.all(ctrl.gains == 0)
    with pytest.raises(DimensionError, match="gain vector has 3 entries; expected 7"):
        ctrl.set_gains([1.0, 2.0, 3.0])


def test_state_round_trip_reset_and_errors() -> None:
    structure, im, gains, _, k, _ = _design()
    ctrl = ServoController(structure, im, gains, u_min=-5, u_max=5, gains=k)
    for t in range(5):
        ctrl.step([0.1 * t, 0.2], 1.0)
    snap = ctrl.state()
    u_next = ctrl.step([0.3, 0.3], 1.0)
    ctrl.set_state(snap)
    np.testing.assert_array_equal(ctrl.step([0.3, 0.3], 1.0), u_next)
    ctrl.reset()
    assert np.all(ctrl.state()["eta"] == 0) and np.all(ctrl.state()["eps"] == 0)
    with pytest.raises(NonFiniteError):
        ctrl.step([np.nan, 0.0], 1.0)
    with pytest.raises(DimensionError, match="y_m has 3 entries; expected α=2"):
        ctrl.step([0.0, 0.0, 0.0], 1.0)
    with pytest.raises(DimensionError, match="u_max has 2 entries; expected β=1"):
        ServoController(structure, im, gains, u_min=-1, u_max=[1, 2])


def test_set_poles_and_reference_take_effect_without_reset() -> None:
    structure, im, gains, theta, _, _ = _design()
    servo = AdaptiveServo(structure, im, gains, theta, CUTTING_CASES[1][0], u_min=-math.inf, u_max=math.inf, y_ref=0.5)
    # Run a little closed loop with the exact plant so the states are non-trivial.
    A, B = split_theta(structure, theta)
    y_hist = [np.zeros(2), np.zeros(2)]
    ua_prev = np.zeros(1)
    u = np.zeros(1)
    for _ in range(30):
        y = -A[0] @ y_hist[-1] - A[1] @ y_hist[-2] + B[0] @ ua_prev
        ua_prev = u
        u = servo.control_step(y).u
        y_hist.append(y)
    eta_before = servo.controller.state()["eta"].copy()
    n_updates = servo.estimator.n_updates
    gains_before = np.array(servo.gains)
    new_poles = CUTTING_CASES[4][0]
    servo.set_poles(new_poles)
    servo.set_reference(0.8)
    np.testing.assert_array_equal(servo.controller.state()["eta"], eta_before)  # no reset
    request = servo.request_gains()
    np.testing.assert_array_equal(request.desired, desired_coefficients(new_poles))
    verdict = servo.offer_gains(AdaptiveServo.solve(request))
    assert verdict.accepted
    assert not np.allclose(servo.gains, gains_before)
    result = servo.last_result
    np.testing.assert_allclose(result.achieved, desired_coefficients(new_poles), atol=1e-9)
    assert servo.estimator.n_updates == n_updates
    np.testing.assert_array_equal(servo.y_ref, [0.8])
    # The new reference is tracked from the next tick on, with the state carried over.
    for _ in range(120):
        y = -A[0] @ y_hist[-1] - A[1] @ y_hist[-2] + B[0] @ ua_prev
        ua_prev = u
        u = servo.control_step(y).u
        y_hist.append(y)
    assert abs(y_hist[-1][0] - 0.8) < 1e-6
