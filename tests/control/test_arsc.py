"""The on-line algorithm end to end: estimation, next input, gain updating."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arsc_rt.control import (
    AdaptiveServo,
    DimensionError,
    GainRejectedError,
    InvalidParameterError,
    split_theta,
)

from .test_seed_vectors import CUTTING_CASES, cutting_setup, cutting_theta


def _plant_step(A, B, y_hist, ua_hist):
    return -A[0] @ y_hist[-1] - A[1] @ y_hist[-2] + B[0] @ ua_hist[-1]


def test_adaptive_loop_tracks_and_learns() -> None:
    structure, im, gains, _ = cutting_setup()
    theta_true = cutting_theta() * (1 + np.array([[0.15, -0.1, 0.1, 0.05, 0.0], [-0.1, 0.1, 0.05, -0.15, 0.1]]))
    servo = AdaptiveServo(
        structure,
        im,
        gains,
        cutting_theta(),
        CUTTING_CASES[1][0],
        u_min=-10,
        u_max=10,
        y_ref=1.0,
        reset_period=50,
        k0=0.1,
    )
    A, B = split_theta(structure, theta_true)
    y_hist = [np.zeros(2), np.zeros(2)]
    ua_hist = [np.zeros(1)]
    u_next = np.zeros(1)
    rng = np.random.default_rng(0)
    errors = []
    for t in range(600):
        y = _plant_step(A, B, y_hist, ua_hist)
        ua = u_next + (0.05 * rng.normal(size=1) if t < 300 else 0.0)  # a dither that the runtime applied
        servo.input_applied(ua)
        step = servo.control_step(y)
        if t % 10 == 0:
            servo.update_gains()
        u_next = step.u
        y_hist.append(y)
        ua_hist.append(ua)
        errors.append(y[0] - 1.0)
    assert abs(errors[-1]) < 1e-6
    assert servo.n_accepted >= 10
    # With the applied (dithered) input the estimate approaches the truth.
    assert np.abs(servo.theta - theta_true).max() < 0.05


def test_non_finite_measurement_holds_input_and_rls_rejects() -> None:
    structure, im, gains, _ = cutting_setup()
    servo = AdaptiveServo(structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], u_min=-5, u_max=5, y_ref=1.0)
    for _ in range(5):
        last = servo.control_step([0.1, 0.2])
    held = servo.control_step([np.nan, 0.2])
    assert not held.measurement_valid
    np.testing.assert_array_equal(held.u, last.u)
    # The next n=2 regressors contain the bad sample: rejected, θ unchanged.
    theta = servo.theta
    for _ in range(2):
        step = servo.control_step([0.1, 0.2])
        assert step.rls is not None and step.rls.rejected
    np.testing.assert_array_equal(servo.theta, theta)
    assert servo.control_step([0.1, 0.2]).rls.rejected is False


def test_stale_results_are_rejected_and_constructor_validates() -> None:
    structure, im, gains, _ = cutting_setup()
    servo = AdaptiveServo(structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], u_min=-5, u_max=5)
    request = servo.request_gains()
    servo.set_poles(CUTTING_CASES[3][0])
    verdict = servo.offer_gains(AdaptiveServo.solve(request))
    assert not verdict.accepted and verdict.reason.startswith("stale")
    assert servo.update_gains().accepted
    with pytest.raises(DimensionError, match="poles has 5 entries; expected M=7"):
        servo.set_poles([0.2] * 5)
    with pytest.raises(GainRejectedError, match="initial gains"):
        AdaptiveServo(structure, im, gains, cutting_theta(), [0.3] * 7, u_min=-5, u_max=5)


def test_state_round_trip() -> None:
    structure, im, gains, _ = cutting_setup()
    servo = AdaptiveServo(structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], u_min=-5, u_max=5, y_ref=1.0)
    for t in range(10):
        servo.control_step([0.1 * t, 0.05 * t])
    snap = servo.state()
    u_a = servo.control_step([0.4, 0.3]).u
    servo.set_state(snap)
    u_b = servo.control_step([0.4, 0.3]).u
    np.testing.assert_array_equal(u_a, u_b)
    assert math.isfinite(float(u_a[0]))


def _twin_loops(order: str, T: int = 120) -> tuple[list[np.ndarray], list[np.ndarray], AdaptiveServo]:
    """The loop of test_adaptive_loop_tracks_and_learns with the gains updated every tick, either
    after the input (``"after"``: they act from the next tick) or between the estimate and the
    input (``"between"``: the papers' order)."""
    structure, im, gains, _ = cutting_setup()
    theta_true = cutting_theta() * (1 + np.array([[0.3, -0.1, 0.1, 0.05, 0.0], [-0.1, 0.1, 0.05, -0.15, 0.1]]))
    servo = AdaptiveServo(
        structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], u_min=-10, u_max=10, y_ref=1.0, k0=0.1
    )
    A, B = split_theta(structure, theta_true)
    y_hist = [np.zeros(2), np.zeros(2)]
    ua_hist = [np.zeros(1)]
    u_next = np.zeros(1)
    rng = np.random.default_rng(3)
    inputs, gains_used = [], []
    for _ in range(T):
        y = _plant_step(A, B, y_hist, ua_hist)
        ua = u_next + 0.05 * rng.normal(size=1)
        servo.input_applied(ua)
        if order == "between":
            servo.estimate(y)
            servo.update_gains()
            step = servo.control_step(y, estimated=True)
        else:
            step = servo.control_step(y)
        gains_used.append(servo.gains.copy())
        if order == "after":
            servo.update_gains()
        u_next = step.u
        inputs.append(step.u.copy())
        y_hist.append(y)
        ua_hist.append(ua)
    return inputs, gains_used, servo


def test_a_tick_split_around_the_gain_update_computes_the_input_with_the_gains_of_its_own_estimate() -> None:
    structure, im, gains, _ = cutting_setup()
    # Without a gain update in between, estimate + control_step(estimated=True) is control_step.
    a = AdaptiveServo(structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], u_min=-5, u_max=5, y_ref=1.0)
    b = AdaptiveServo(structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], u_min=-5, u_max=5, y_ref=1.0)
    for t in range(12):
        y = [0.1 * t, 0.05 * t - 0.02 * t * t / 12]
        ua = [0.01 * t]
        a.input_applied(ua)
        b.input_applied(ua)
        sa = a.control_step(y)
        b.estimate(y)
        sb = b.control_step(y, estimated=True)
        np.testing.assert_array_equal(sa.u, sb.u)
        np.testing.assert_array_equal(a.theta, b.theta)
        assert (sa.rls is None) == (sb.rls is None)
    # With the update in between, every input uses the gains placed for the estimate that has
    # seen this tick's measurement; after the input, those of the tick before.
    _, used_between, servo = _twin_loops("between")
    _, used_after, _ = _twin_loops("after")
    last = AdaptiveServo.solve(servo.request_gains())
    np.testing.assert_allclose(used_between[-1], last.gains, atol=1e-12)
    # The two orders differ while the estimate moves (early on) and agree once it has settled.
    assert max(np.abs(g1 - g2).max() for g1, g2 in zip(used_between[:20], used_after[:20], strict=True)) > 1e-3
    with pytest.raises(InvalidParameterError, match="estimate"):
        servo.control_step([0.1, 0.2], estimated=True)  # no estimate() in this tick


def test_an_estimate_without_adaptation_enters_the_history_only() -> None:
    """``estimate(adapt=False)``: a doubtful measurement shifts the regressor, the estimate keeps."""
    structure, im, gains, _ = cutting_setup()
    kw = {"u_min": -5, "u_max": 5, "y_ref": 1.0}
    a = AdaptiveServo(structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], **kw)
    b = AdaptiveServo(structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], **kw)
    for t in range(8):
        y = [0.1 * t + 0.3, 0.05 * t]
        for s in (a, b):
            s.input_applied([0.02 * t])
            s.estimate(y, adapt=t < 5 or s is a)
            s.control_step(y, estimated=True)
    assert not np.allclose(a.theta, b.theta)  # a kept learning, b did not after t = 4
    theta = b.theta
    b.input_applied([0.3])
    assert b.estimate([2.0, 1.0], adapt=False) is None
    np.testing.assert_array_equal(b.theta, theta)
    a.input_applied([0.3])
    assert a.estimate([2.0, 1.0]) is not None
    np.testing.assert_array_equal(a.regressor.phi(), b.regressor.phi())  # the same history
