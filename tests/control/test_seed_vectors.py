"""Acceptance point 1: the seeds' test vectors (docs/arsc.md §7) to 1e-6.

Also holds the shared builders of the two seed set-ups used by other test modules.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from arsc_rt.control import (
    ClosedLoop,
    GainStructure,
    InternalModel,
    ModelStructure,
    charpoly_jacobian,
    charpoly_minors,
    desired_coefficients,
    place_poles_theta,
    realize,
    unit_perturbation_jacobian,
)

ROBOT_T_S = 0.05
ROBOT_OMEGA_RAD_PER_SAMPLE = math.pi / 6 * ROBOT_T_S
ROBOT_ESTIMATE = (-1.89, 0.88, 0.35)  # (φ1, φ2, θ0), 001 eq. 64

CUT_PHI1 = np.array([[-0.12, -0.16], [0.07, -0.28]])  # 000 eq. 29
CUT_PHI2 = np.array([[-0.03, -0.17], [0.1, -0.06]])
CUT_THETA0 = np.array([[0.0], [0.5]])


def pair(magnitude: float, angle_deg: float) -> list[complex]:
    """A complex pole pair magnitude∠±angle."""
    z = magnitude * np.exp(1j * np.deg2rad(angle_deg))
    return [z, np.conj(z)]


def robot_theta(phi1: float, phi2: float, theta0: float) -> np.ndarray:
    """θ = [-A1, -A2, B0] for θ(t) + φ1 θ(t-1) + φ2 θ(t-2) = θ0 v(t-1)."""
    return np.array([[-phi1, -phi2, theta0]])


def robot_setup() -> tuple[ModelStructure, InternalModel, GainStructure, ClosedLoop]:
    """001 §5: n=2, m=0, d=1, sinusoid internal model, G2 = [0.5, 0.5], Kε = 1."""
    structure = ModelStructure(n_outputs=1, n_inputs=1, n=2, m=0, d=1)
    im = InternalModel.sinusoid(ROBOT_OMEGA_RAD_PER_SAMPLE)
    gains = GainStructure(G0="g0", G1="g1", G2=[[0.5, 0.5]], Ky="g3", Ke=1.0, Kn=[["k11", "k12"]])
    return structure, im, gains, ClosedLoop(structure, im, gains)


def cutting_theta(
    phi1: np.ndarray = CUT_PHI1, phi2: np.ndarray = CUT_PHI2, theta0: np.ndarray = CUT_THETA0
) -> np.ndarray:
    """θ rows [-Φ1[i], -Φ2[i], θ0i] of 000 eq. 5 (the estimates Φ enter with a minus sign)."""
    return np.hstack([-phi1, -phi2, theta0])


def cutting_gains() -> GainStructure:
    """000 eq. 10-11 with the fixed gains of eq. 32."""
    return GainStructure(
        G0=[["g01", 0.5], [0.0, 0.1]],
        G1=[["g11", 1.0], [0.0, "g13"]],
        G2=[[1.0], ["g22"]],
        Ky=[["g31", "g32"]],
        Ke=[[1.0, 1.0]],
        Kn=[["k"]],
    )


def cutting_setup(n: int = 2) -> tuple[ModelStructure, InternalModel, GainStructure, ClosedLoop]:
    """000 §2: α=2, β=1, m=0, d=1, constant internal model regulating output 0 (force)."""
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=n, m=0, d=1, regulated=(0,))
    im = InternalModel.constant()
    gains = cutting_gains()
    return structure, im, gains, ClosedLoop(structure, im, gains)


ROBOT_CASES = {
    1: ([0.5] * 5, {"g0": -1.389315, "g3": -6.413649, "k11": -53.567619, "k12": 52.793613, "g1": 12.468321}),
    2: ([0.75] * 5, {"g0": -0.139315, "g3": -1.451811, "k11": -4.433948, "k12": 3.510698, "g1": 2.102007}),
    3: (
        [0.45] + pair(0.5, 40.5) * 2,
        {"g0": -1.918503, "g3": -10.187253, "k11": -186.357527, "k12": 185.174495, "g1": 23.423334},
    ),
    4: (
        [0.35] + pair(0.4, 53.5) * 2,
        {"g0": -2.587598, "g3": -15.099488, "k11": -350.561136, "k12": 348.902286, "g1": 42.931876},
    ),
}

CUTTING_CASES = {
    1: (
        [0.21] * 7,
        {
            "g01": -0.03,
            "k": -2.857158,
            "g11": 1.167618,
            "g13": -2.468127,
            "g22": 0.382165,
            "g31": 6.993319,
            "g32": -0.9526,
        },
    ),
    3: (
        [0.19] + pair(0.2, 68.8) * 3,
        {
            "g01": -0.876051,
            "k": -2.665965,
            "g11": 1.043511,
            "g13": -0.211254,
            "g22": 0.03274,
            "g31": -2.602829,
            "g32": -2.168994,
        },
    ),
    4: (
        [0.25] + pair(0.3, 51.8) * 3,
        {
            "g01": -0.136865,
            "k": -3.225502,
            "g11": -0.088953,
            "g13": -2.802,
            "g22": 0.434403,
            "g31": 8.956116,
            "g32": -1.343609,
        },
    ),
}


def test_robot_realization_matches_001_eq48() -> None:
    structure, _, _, cl = robot_setup()
    phi1, phi2, th0 = ROBOT_ESTIMATE
    Phi, Gamma, Cm = realize(structure, robot_theta(*ROBOT_ESTIMATE))
    np.testing.assert_array_equal(Phi, [[0.0, -phi2], [1.0, -phi1]])
    np.testing.assert_array_equal(Gamma, [[th0], [0.0]])
    np.testing.assert_array_equal(Cm, [[0.0, 1.0]])
    assert cl.M == 5


def test_cutting_realization_matches_000_eq3() -> None:
    structure, _, _, cl = cutting_setup()
    Phi, Gamma, Cm = realize(structure, cutting_theta())
    expected = np.zeros((4, 4))
    expected[0:2, 2:4] = -CUT_PHI2
    expected[2:4, 0:2] = np.eye(2)
    expected[2:4, 2:4] = -CUT_PHI1
    np.testing.assert_array_equal(Phi, expected)
    np.testing.assert_array_equal(Gamma.ravel(), [0.0, 0.5, 0.0, 0.0])
    np.testing.assert_array_equal(Cm, [[0, 0, 1, 0], [0, 0, 0, 1]])
    assert cl.M == 7


def test_robot_closed_loop_matches_001_fig3() -> None:
    structure, _, _, cl = robot_setup()
    phi1, phi2, th0 = ROBOT_ESTIMATE
    Phi, Gamma, _ = realize(structure, robot_theta(*ROBOT_ESTIMATE))
    g0, g1, g3, k11, k12 = 0.3, -0.7, 1.1, 2.0, -3.0
    gains = {"g0": g0, "g1": g1, "g3": g3, "k11": k11, "k12": k12}
    A = cl.assemble(Phi, Gamma, [gains[n] for n in cl.free_names])
    h0 = 2 * math.cos(ROBOT_OMEGA_RAD_PER_SAMPLE)
    fig3 = [
        [0, -phi2 + g3 * th0, k11 * th0, k12 * th0, 1.0 * th0],
        [1, -phi1, 0, 0, 0],
        [0, 1, 0, 1, 0],
        [0, 1, -1, h0, 0],
        [0, g1, 0.5, 0.5, g0],
    ]
    np.testing.assert_allclose(A, fig3, rtol=0, atol=1e-15)


@pytest.mark.parametrize("case", sorted(ROBOT_CASES))
def test_robot_table(case: int) -> None:
    structure, _, _, cl = robot_setup()
    poles, expected = ROBOT_CASES[case]
    Phi, Gamma, _ = realize(structure, robot_theta(*ROBOT_ESTIMATE))
    result = place_poles_theta(cl, robot_theta(*ROBOT_ESTIMATE), desired_coefficients(poles))
    assert result.converged and result.residual <= 1e-10
    assert result.iterations <= 3
    for name, value in expected.items():
        assert result.gain(name) == pytest.approx(value, abs=1e-6), name
    achieved = charpoly_minors(cl.assemble(Phi, Gamma, result.gains))
    np.testing.assert_allclose(achieved, desired_coefficients(poles), rtol=0, atol=1e-9)


@pytest.mark.parametrize("case", sorted(CUTTING_CASES))
def test_cutting_table(case: int) -> None:
    structure, _, _, cl = cutting_setup()
    poles, expected = CUTTING_CASES[case]
    assert len(poles) == cl.M
    Phi, Gamma, _ = realize(structure, cutting_theta())
    result = place_poles_theta(cl, cutting_theta(), desired_coefficients(poles))
    assert result.converged and result.residual <= 1e-10
    assert result.iterations <= 3
    assert result.rank == result.expected_rank == 7 and result.fixed_modes == 0
    for name, value in expected.items():
        assert result.gain(name) == pytest.approx(value, abs=1e-6), name
    achieved = charpoly_minors(cl.assemble(Phi, Gamma, result.gains))
    np.testing.assert_allclose(achieved, desired_coefficients(poles), rtol=0, atol=1e-9)


def test_cutting_gamma01_is_fixed_by_top_coefficient_000_eq25() -> None:
    _structure, _, _, cl = cutting_setup()
    poles, _ = CUTTING_CASES[1]
    d1 = desired_coefficients(poles)[1]
    result = place_poles_theta(cl, cutting_theta(), desired_coefficients(poles))
    # 000 eq. 25: γ01 = φ111 + φ122 − 1 − γ03 − d1*
    assert result.gain("g01") == pytest.approx(CUT_PHI1[0, 0] + CUT_PHI1[1, 1] - 1 - 0.1 - d1, abs=1e-12)


@pytest.mark.parametrize("setup", [robot_setup, cutting_setup])
def test_adjugate_jacobian_equals_unit_perturbation_differences(setup) -> None:
    structure, _, _, cl = setup()
    theta = robot_theta(*ROBOT_ESTIMATE) if structure.n_outputs == 1 else cutting_theta()
    Phi, Gamma, _ = realize(structure, theta)
    rng = np.random.default_rng(11)
    for _ in range(5):
        k = rng.normal(scale=3.0, size=cl.n_free)
        A0, U = cl.base(Phi, Gamma)
        _coeffs, J = charpoly_jacobian(cl.compose(A0, U, k), cl.columns, U)
        J_ref = unit_perturbation_jacobian(cl, Phi, Gamma, k)
        scale = max(1.0, np.abs(J_ref).max())
        np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-12 * scale)
        # Exactness of the unit step: the char poly is affine in each gain separately.
        stack = cl.perturbed_stack(Phi, Gamma, k)
        for g in range(cl.n_free):
            two = k.copy()
            two[g] += 2.0
            c2 = charpoly_minors(cl.assemble(Phi, Gamma, two))
            c1 = charpoly_minors(stack[g + 1])
            c0 = charpoly_minors(stack[0])
            np.testing.assert_allclose(c2 - c1, c1 - c0, rtol=0, atol=1e-9 * scale)
