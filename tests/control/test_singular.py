"""Acceptance points 4 and 8: structural singularities and structurally fixed modes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arsc_rt.control import (
    AcceptancePolicy,
    AdaptiveServo,
    ClosedLoop,
    InternalModel,
    ModelStructure,
    charpoly_minors,
    desired_coefficients,
    place_poles_theta,
)

from .test_seed_vectors import (
    CUTTING_CASES,
    cutting_gains,
    cutting_setup,
    cutting_theta,
)

CASE2_POLES = [0.3] * 7


def test_case2_is_reported_ill_conditioned() -> None:
    _structure, _, _, cl = cutting_setup()
    result = place_poles_theta(cl, cutting_theta(), desired_coefficients(CASE2_POLES))
    policy = AcceptancePolicy()
    # γ01 = γ02 + γ03 = 0.6 is forced by d1*, where the gain equations are singular.
    assert result.gain("g01") == pytest.approx(0.6, abs=1e-5)
    assert result.rank < result.expected_rank or result.condition > policy.max_condition
    assert not result.converged or result.residual > policy.max_residual or result.condition > policy.max_condition
    verdict = policy.judge(result)
    assert not verdict.accepted
    assert verdict.reason


@pytest.mark.parametrize("gamma01", [0.6, 1.0])
def test_structural_singularities_of_eq32(gamma01: float) -> None:
    """At γ01 = γ02 + γ03 or γ01 = 1 the Jacobian loses rank whatever the estimates."""
    _structure, _, _, cl = cutting_setup()
    rng = np.random.default_rng(int(gamma01 * 10))
    for _ in range(3):
        theta = cutting_theta() * (1 + rng.uniform(-0.3, 0.3, size=(2, 5)))
        k = rng.normal(size=cl.n_free)
        k[cl.free_names.index("g01")] = gamma01
        result = place_poles_theta(cl, theta, desired_coefficients([0.3] * 7), warm_start=k, max_iter=0)
        assert result.rank < result.expected_rank
        assert math.isinf(result.condition)


def test_adaptive_servo_keeps_previous_gains_on_case2() -> None:
    structure, im, gains, _ = cutting_setup()
    poles1, _ = CUTTING_CASES[1]
    servo = AdaptiveServo(structure, im, gains, cutting_theta(), poles1, u_min=-5.0, u_max=5.0, y_ref=1.0)
    good = np.array(servo.gains)
    assert servo.n_accepted == 1
    servo.set_poles(CASE2_POLES)
    request = servo.request_gains()
    result = AdaptiveServo.solve(request)
    verdict = servo.offer_gains(result)
    assert not verdict.accepted
    assert verdict.reason == servo.last_reason and verdict.reason != "ok"
    assert any(word in verdict.reason for word in ("rank", "condition", "residual", "gain"))
    np.testing.assert_array_equal(servo.gains, good)
    assert servo.n_rejected == 1 and servo.n_accepted == 1
    # The next solve still starts from the last good gains.
    np.testing.assert_array_equal(servo.request_gains().warm_start, good)


def _structured_theta(depth: float = 0.5) -> np.ndarray:
    """Seed plant 000 eq. 27-28 (docs/arsc.md §8), outputs [f, v], first order per channel."""
    T_s, Tv, Tf, Kvs, Cfs = 0.15, 0.25, 0.20, 1.0, 1.5
    a11 = -math.exp(-T_s / Tv)
    b11 = Kvs * (1 + a11)
    a21 = -math.exp(-T_s / Tf)
    b21 = Cfs * (1 + a21)
    # f(t) = -a21 f(t-1) + b21 δ v(t-1);  v(t) = -b11 f(t-1) - a11 v(t-1) + b11 ua(t-1)
    return np.array([[-a21, b21 * depth, 0.0], [-b11, -a11, b11]])


@pytest.mark.parametrize("depth", [0.2, 0.5, 1.0])
def test_structured_model_with_pole_at_origin_is_placed_and_accepted(depth: float) -> None:
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=1, m=0, d=1)
    cl = ClosedLoop(structure, InternalModel.constant(), cutting_gains())
    assert structure.N == 2 and cl.M == 7
    theta = _structured_theta(depth)
    desired = desired_coefficients([0.0] + [0.3] * 6)
    result = place_poles_theta(cl, theta, desired)
    assert result.fixed_modes == 1
    assert result.expected_rank == 6 and result.rank == 6
    assert result.residual <= 1e-9 and result.converged
    assert math.isfinite(result.condition) and result.condition < 1e8
    np.testing.assert_allclose(charpoly_minors(cl.assemble_theta(theta, result.gains)), desired, atol=1e-9)
    assert AcceptancePolicy().judge(result).accepted


def test_structured_model_without_pole_at_origin_is_rejected() -> None:
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=1, m=0, d=1)
    cl = ClosedLoop(structure, InternalModel.constant(), cutting_gains())
    desired = desired_coefficients([0.21] * 7)
    result = place_poles_theta(cl, _structured_theta(), desired)
    assert result.fixed_modes == 1
    # The constant coefficient is structurally 0; the target needs -0.21^7.
    assert result.residual >= 0.5 * 0.21**7
    assert not result.converged
    verdict = AcceptancePolicy().judge(result)
    assert not verdict.accepted and "residual" in verdict.reason


def test_non_finite_model_never_raises() -> None:
    _structure, _, _, cl = cutting_setup()
    theta = cutting_theta()
    theta[1, 0] = np.nan
    result = place_poles_theta(cl, theta, desired_coefficients([0.21] * 7), warm_start=[np.inf] * 7)
    assert not result.converged and math.isinf(result.residual)
    assert not AcceptancePolicy().judge(result).accepted


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("value", [1e300, -1e300, 3e299])
def test_an_overflowing_model_fails_the_design_instead_of_giving_zero_gains(value: float) -> None:
    # The runtime's start-up turns this into "initial design ... fails" (exit 2): it must not
    # become a rejected-but-harmless result that would start the job on zero gains.
    structure, im, gains, cl = cutting_setup()
    theta = np.full((2, 5), value)
    with pytest.raises(OverflowError):
        place_poles_theta(cl, theta, desired_coefficients(CUTTING_CASES[1][0]))
    with pytest.raises(OverflowError):
        AdaptiveServo(structure, im, gains, theta, CUTTING_CASES[1][0], u_min=-5.0, u_max=5.0)
