"""Acceptance point 2: the closed form of 001 eq. 60-61 and Fig. 4 as an independent oracle.

The oracle below is written from the paper only: γ0 and γ3 from eq. 60-61, then
the 3×3 system P·[k11, k12, γ1] = δ of Fig. 4.  It must agree with the general
Newton solver to 1e-9 (relative) on random stable robot estimates.
"""

from __future__ import annotations

import math

import numpy as np

from arsc_rt.control import desired_coefficients, place_poles_theta

from .test_seed_vectors import (
    ROBOT_CASES,
    ROBOT_ESTIMATE,
    ROBOT_OMEGA_RAD_PER_SAMPLE,
    robot_setup,
    robot_theta,
)

GAMMA21 = GAMMA22 = 0.5
GAMMA4 = 1.0


def closed_form_gains(phi1: float, phi2: float, theta0: float, d: np.ndarray) -> dict[str, float]:
    """001 eq. 60-62 with Fig. 4; ``d = [d1*, …, d5*]``."""
    h0 = 2 * math.cos(ROBOT_OMEGA_RAD_PER_SAMPLE)
    h1 = GAMMA4 * (GAMMA21 + GAMMA22)
    h2 = GAMMA4 * (GAMMA22 + GAMMA21 * h0 - GAMMA21)
    h3 = phi2 * h0 - phi1
    h4 = phi2 - h0 * phi1 + 1
    g0 = phi1 - h0 - d[0]  # eq. 60
    g3 = (h4 + g0 * (h0 - phi1) - d[1]) / theta0  # eq. 61
    P = np.array(
        [
            [-1.0, -1.0, -GAMMA4],
            [g0 + h0 - 1, g0 + 1, GAMMA4 * h0],
            [-g0 * (h0 - 1), -g0, -GAMMA4],
        ]
    )
    delta = np.array(
        [
            (d[2] + g0 * h4 + h0 * phi2 - phi1) / theta0 - g3 * (g0 + h0),
            (d[3] - g0 * h3 - phi2) / theta0 + h1 + g3 * (g0 * h0 + 1),
            (d[4] + g0 * phi2) / theta0 - h2 - g3 * g0,
        ]
    )
    k11, k12, g1 = np.linalg.solve(P, delta)
    return {"g0": g0, "g3": g3, "k11": k11, "k12": k12, "g1": g1}


def test_oracle_reproduces_the_table() -> None:
    for poles, expected in ROBOT_CASES.values():
        got = closed_form_gains(*ROBOT_ESTIMATE, desired_coefficients(poles)[1:])
        for name, value in expected.items():
            assert abs(got[name] - value) < 1e-6


def _random_poles(rng: np.random.Generator) -> list[complex]:
    if rng.random() < 0.5:
        return [rng.uniform(0.2, 0.8)] * 5
    z = rng.uniform(0.2, 0.7) * np.exp(1j * rng.uniform(0.2, 1.4))
    return [rng.uniform(0.1, 0.8)] + [z, np.conj(z)] * 2


def test_general_solver_matches_closed_form_on_random_estimates() -> None:
    _structure, _, _, cl = robot_setup()
    rng = np.random.default_rng(2024)
    checked = 0
    worst = 0.0
    while checked < 120:
        phi1 = rng.uniform(-1.95, 1.95)
        phi2 = rng.uniform(-0.95, 0.95)
        # 001 eq. 65: stability triangle of z² + φ1 z + φ2.
        if not (phi1 + phi2 > -1 and phi1 - phi2 < 1 and abs(phi2) < 1):
            continue
        theta0 = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 1.0)
        poles = _random_poles(rng)
        d = desired_coefficients(poles)
        oracle = closed_form_gains(phi1, phi2, theta0, d[1:])
        result = place_poles_theta(cl, robot_theta(phi1, phi2, theta0), d)
        assert result.converged, (phi1, phi2, theta0, poles)
        for name, value in oracle.items():
            rel = abs(result.gain(name) - value) / max(1.0, abs(value))
            worst = max(worst, rel)
            assert rel < 1e-9, (name, result.gain(name), value)
        checked += 1
    assert worst < 1e-9
