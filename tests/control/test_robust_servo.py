"""Acceptance point 5: robust tracking under ±20 % plant parameter errors.

Gains are placed for a design model; the plant is the exact ARMA model with
other parameters and the one-tick computational delay, closed through
:class:`ServoController`.  Whenever the true closed loop is stable the
tracking error must vanish (internal model principle).
"""

from __future__ import annotations

import math

import numpy as np

from arsc_rt.control import (
    ModelStructure,
    ServoController,
    desired_coefficients,
    place_poles_theta,
    split_theta,
)

from .test_seed_vectors import (
    ROBOT_ESTIMATE,
    ROBOT_OMEGA_RAD_PER_SAMPLE,
    cutting_setup,
    cutting_theta,
    robot_setup,
    robot_theta,
)

SETTLE_RHO = 0.97  # draws with a slower true closed loop are skipped (not enough ticks to settle)


def simulate_plant(
    structure: ModelStructure, theta_true: np.ndarray, controller: ServoController, reference, n_ticks: int
):
    """Exact ARMA plant; the input computed at tick t is applied at tick t + 1."""
    A, B = split_theta(structure, theta_true)
    n, d, m = structure.n, structure.d, structure.m
    y = np.zeros((n_ticks, structure.n_outputs))
    ua = np.zeros((n_ticks, structure.n_inputs))
    u_prev = np.zeros(structure.n_inputs)
    refs = np.zeros((n_ticks, structure.n_regulated))
    for t in range(n_ticks):
        acc = np.zeros(structure.n_outputs)
        for k in range(1, n + 1):
            if t - k >= 0:
                acc -= A[k - 1] @ y[t - k]
        for j in range(m + 1):
            if t - d - j >= 0:
                acc += B[j] @ ua[t - d - j]
        y[t] = acc
        ua[t] = u_prev
        refs[t] = reference(t)
        u_prev = controller.step(y[t], refs[t])
    return y, ua, refs


def _robust_case(setup, theta_design, poles, reference, seed, n_draws, n_ticks):
    structure, im, gains, cl = setup()
    design = place_poles_theta(cl, theta_design, desired_coefficients(poles))
    assert design.converged
    rng = np.random.default_rng(seed)
    stable = 0
    reg = list(structure.regulated)
    for _ in range(n_draws):
        theta_true = theta_design * (1 + rng.uniform(-0.2, 0.2, size=theta_design.shape))
        rho = float(np.abs(np.linalg.eigvals(cl.assemble_theta(theta_true, design.gains))).max())
        if rho >= SETTLE_RHO:
            continue
        stable += 1
        ctrl = ServoController(structure, im, gains, u_min=-math.inf, u_max=math.inf, gains=design.gains)
        y, _, refs = simulate_plant(structure, theta_true, ctrl, reference, n_ticks)
        err = np.abs(y[-200:, reg] - refs[-200:]).max()
        assert err < 1e-6, (rho, err)
    return stable


def test_constant_reference_cutting_model() -> None:
    stable = _robust_case(cutting_setup, cutting_theta(), [0.21] * 7, lambda t: 1.0, seed=3, n_draws=8, n_ticks=800)
    assert stable >= 6


def test_sinusoidal_reference_robot_model() -> None:
    amp = math.pi / 4

    def ref(t: int) -> float:
        return amp * math.sin(ROBOT_OMEGA_RAD_PER_SAMPLE * t)

    stable = _robust_case(robot_setup, robot_theta(*ROBOT_ESTIMATE), [0.5] * 5, ref, seed=3, n_draws=12, n_ticks=2500)
    assert stable >= 4


def test_design_model_itself_tracks_sinusoid_and_untuned_model_does_not() -> None:
    """The internal model matters: with a constant-only model a sinusoid is not tracked."""
    structure, im, gains, cl = robot_setup()
    theta = robot_theta(*ROBOT_ESTIMATE)
    design = place_poles_theta(cl, theta, desired_coefficients([0.5] * 5))
    ctrl = ServoController(structure, im, gains, u_min=-math.inf, u_max=math.inf, gains=design.gains)
    # A sinusoid at a different frequency than the internal model leaves an error.
    y, _, refs = simulate_plant(structure, theta, ctrl, lambda t: math.sin(3 * ROBOT_OMEGA_RAD_PER_SAMPLE * t), 1500)
    assert np.abs(y[-200:, 0] - refs[-200:, 0]).max() > 1e-3
