"""Assumption checks of 001 §2.3 / 000 §2.3."""

from __future__ import annotations

import numpy as np
import pytest

from arsc_rt.control import (
    ClosedLoop,
    GainStructure,
    InternalModel,
    ModelStructure,
    assumption_report,
    transmission_zeros,
)
from arsc_rt.control.checks import FIXED_MODE_OK

from .test_seed_vectors import (
    ROBOT_ESTIMATE,
    cutting_gains,
    cutting_setup,
    cutting_theta,
    robot_setup,
    robot_theta,
)
from .test_singular import _structured_theta


def test_seed_estimates_satisfy_the_assumptions() -> None:
    structure, im, _, cl = cutting_setup()
    report = assumption_report(structure, cutting_theta(), im, cl)
    assert report.ok, report.problems
    assert report.jury_stable and report.jury_agrees and report.spectral_radius < 1
    assert report.controllability_rank == report.observability_rank == report.expected_rank == 4
    assert report.theta0_nonzero and report.measured_ge_regulated
    assert report.transmission_zeros is None  # not square (single input, two outputs)
    assert report.generic_gain_rank == 7


def test_robot_seed_estimate_is_not_open_loop_stable() -> None:
    """001 claims eq. 64 satisfies eq. 65; it does not: φ1 + φ2 = −1.01 < −1 (a root at 1.059)."""
    structure, im, _, cl = robot_setup()
    report = assumption_report(structure, robot_theta(*ROBOT_ESTIMATE), im, cl)
    assert report.problems == [report.problems[0]] and "not stable" in report.problems[0]
    assert report.spectral_radius == pytest.approx((1.89 + np.sqrt(1.89**2 - 4 * 0.88)) / 2, abs=1e-12)
    assert report.jury_agrees
    assert report.controllability_rank == report.observability_rank == 2
    assert report.transmission_zeros is not None and report.transmission_zeros.size == 0
    assert report.generic_gain_rank == 5


def test_problems_are_reported() -> None:
    structure, im, _, _ = robot_setup()
    # Unstable plant (φ2 = 1.2) and θ0 = 0 (uncontrollable).
    report = assumption_report(structure, robot_theta(-1.0, 1.2, 0.0), im)
    assert not report.ok
    assert not report.jury_stable and report.jury_agrees
    text = " ".join(report.problems)
    assert "not stable" in text and "not controllable" in text and "B0" in text
    # With θ0 = 0 both plant modes (|z| = √1.2 > 1 for one of them) are out of reach.
    assert "NOT stabilizable" in text


def test_fixed_modes_at_the_origin_read_ok() -> None:
    # The structured cutting model (n = 1, θ01 = 0, d_total = 2): B0 of rank 1 < α leaves one
    # mode at z = 0 that no gain moves (docs/arsc.md, "Fixed modes at the origin"), which is
    # intended and harmless: a note ending "ok (fixed mode z = 0, stabilizable)", not a problem.
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=1)
    rng = np.random.default_rng(5)
    for scale in (1.0, *rng.uniform(0.5, 1.5, size=3)):
        theta = cutting_theta()[:, [0, 1, 4]] * scale
        report = assumption_report(structure, theta, InternalModel.constant())
        assert report.ok, report.problems
        assert report.fixed_modes_at_origin == 1 and report.controllability_rank == report.expected_rank - 1
        assert [n.endswith(FIXED_MODE_OK) for n in report.notes] == [True], report.notes
    assert FIXED_MODE_OK == "ok (fixed mode z = 0, stabilizable)"


@pytest.mark.parametrize("depth", [0.2, 0.5, 1.0])
def test_the_gain_check_allows_for_the_fixed_modes(depth: float) -> None:
    # The reference job's shape (n = 1, d_total = 2, seven coefficients): the gain equations
    # lose exactly the rank of the one fixed mode, so that is a note too.
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=1, m=0, d=1)
    cl = ClosedLoop(structure, InternalModel.constant(), cutting_gains())
    report = assumption_report(structure, _structured_theta(depth), InternalModel.constant(), cl)
    assert report.ok, report.problems
    assert report.fixed_modes_at_origin == 1 and report.generic_gain_rank == cl.M - 1
    assert len(report.notes) == 2 and all(n.endswith(FIXED_MODE_OK) for n in report.notes), report.notes
    # A rank loss beyond the fixed mode stays a problem: with g01 fixed at 0 the six gains
    # still count enough for the six movable coefficients, but their equations lose a rank.
    fewer = GainStructure(
        G0=[[0.0, 0.5], [0.0, 0.1]],
        G1=[["g11", 1.0], [0.0, "g13"]],
        G2=[[1.0], ["g22"]],
        Ky=[["g31", "g32"]],
        Ke=[[1.0, 1.0]],
        Kn=[["k"]],
    )
    cl5 = ClosedLoop(structure, InternalModel.constant(), fewer)
    short = assumption_report(structure, _structured_theta(depth), InternalModel.constant(), cl5)
    assert not short.ok and short.generic_gain_rank == cl5.M - 2, short.problems
    assert short.problems == ["gain equations have generic rank 5 < 6 (fixed modes)"]


def test_uncontrollable_modes_off_the_origin_stay_problems() -> None:
    # Output 1 does not see the input: its own mode (−0.3 or −0.6) can be moved by no gain.
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=1)
    for a1 in (0.3, 0.6):
        theta = np.array([[-0.5, 0.0, 1.0], [0.0, -a1, 0.0]])
        report = assumption_report(structure, theta, InternalModel.constant())
        assert not report.ok and report.fixed_modes_at_origin == 0 and not report.notes
        text = " ".join(report.problems)
        assert f"uncontrollable mode(s) at z = 0, {-a1:.4g} (stabilizable" in text, text
        assert FIXED_MODE_OK not in text


def test_transmission_zero_at_a_reference_mode_is_flagged() -> None:
    # y(t) = 0.5 y(t-1) + ua(t-1) - ua(t-2): numerator z - 1 (a zero at the constant mode).
    structure = ModelStructure(n_outputs=1, n_inputs=1, n=1, m=1, d=1)
    theta = np.array([[0.5, 1.0, -1.0]])
    report = assumption_report(structure, theta, InternalModel.constant())
    assert any("transmission zeros" in p for p in report.problems)
    assert len(report.zeros_at_modes) == 1 and abs(report.zeros_at_modes[0] - 1.0) < 1e-9


def test_transmission_zeros_of_a_known_square_system() -> None:
    # G(z) = (z - 0.3)(z + 0.2) / (z^3 - 0.5 z^2): observable canonical form.
    a = [-0.5, 0.0, 0.0]
    b = [1.0, -0.1, -0.06]  # numerator z^2 - 0.1 z - 0.06
    Phi = np.array([[0, 0, -a[2]], [1, 0, -a[1]], [0, 1, -a[0]]], dtype=float)
    Gamma = np.array([[b[2]], [b[1]], [b[0]]])
    Cm = np.array([[0.0, 0.0, 1.0]])
    zeros = np.sort(transmission_zeros(Phi, Gamma, Cm).real)
    np.testing.assert_allclose(zeros, [-0.2, 0.3], atol=1e-10)
