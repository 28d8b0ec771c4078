"""Acceptance point 7: the estimator."""

from __future__ import annotations

import numpy as np
import pytest

from arsc_rt.control import (
    DimensionError,
    ModelStructure,
    Regressor,
    RLSEstimator,
    excitation_signal,
)

from .test_seed_vectors import cutting_theta


def _record(structure: ModelStructure, theta: np.ndarray, n_ticks: int, seed: int = 0, noise: float = 0.0):
    """Open-loop record of the exact ARMA plant under a multilevel excitation (regressors and outputs)."""
    rng = np.random.default_rng(seed)
    u = excitation_signal(n_ticks, seed, levels=[-1.0, -0.3, 0.4, 1.0], hold=3, n_inputs=structure.n_inputs)
    reg = Regressor(structure)
    phis, ys = [], []
    for t in range(n_ticks):
        phi = reg.phi()
        y = theta @ phi + noise * rng.normal(size=structure.n_outputs)
        if reg.ready:
            phis.append(phi)
            ys.append(y)
        reg.push(y, u[t])
    return np.array(phis), np.array(ys)


def _cut():
    return ModelStructure(n_outputs=2, n_inputs=1, n=2), cutting_theta()


def test_converges_to_true_parameters() -> None:
    structure, theta = _cut()
    phis, ys = _record(structure, theta, 600)
    est = RLSEstimator(structure, np.zeros_like(theta), k0=1e-8)
    for phi, y in zip(phis, ys, strict=True):
        est.update(phi, y)
    np.testing.assert_allclose(est.theta, theta, atol=1e-6)
    assert est.n_updates == len(phis)


def test_nan_sample_leaves_state_bit_identical() -> None:
    structure, theta = _cut()
    phis, ys = _record(structure, theta, 50)
    est = RLSEstimator(structure, np.zeros_like(theta))
    for phi, y in zip(phis[:20], ys[:20], strict=True):
        est.update(phi, y)
    before = est.state()
    bad_phi = phis[20].copy()
    bad_phi[1] = np.nan
    for phi, y in ((bad_phi, ys[20]), (phis[20], np.array([np.inf, 0.0]))):
        out = est.update(phi, y)
        assert out.rejected and not out.updated.any()
    after = est.state()
    assert after["theta"].tobytes() == before["theta"].tobytes()
    assert after["P"].tobytes() == before["P"].tobytes()
    assert est.n_rejected == 2 and est.n_updates == before["n_updates"]


def test_covariance_stays_symmetric_positive_definite() -> None:
    structure, theta = _cut()
    phis, ys = _record(structure, theta, 3000, noise=0.01)
    est = RLSEstimator(structure, np.zeros_like(theta), k0=1e-3, forgetting=[0.98, 0.995])
    for k, (phi, y) in enumerate(zip(phis, ys, strict=True)):
        est.update(phi, y)
        if k % 50 == 0:
            for P in est.P:
                assert np.array_equal(P, P.T)
                assert np.linalg.eigvalsh(P).min() > 0
    full = est.P_full
    assert np.all(np.trace(full, axis1=1, axis2=2) <= 1e6 * (1 + 1e-12))


def test_trace_is_bounded() -> None:
    structure, theta = _cut()
    est = RLSEstimator(structure, theta, k0=1e-3, forgetting=0.5, trace_max=1e4)
    phi = np.zeros(structure.n_params)
    phi[0] = 1.0  # excites one direction only, so forgetting inflates the others
    for _ in range(100):
        est.update(phi, theta @ phi)
        assert np.trace(est.P_full, axis1=1, axis2=2).max() <= 1e4 * (1 + 1e-12)


def test_mask_keeps_fixed_parameters_fixed() -> None:
    structure, theta = _cut()
    phis, ys = _record(structure, theta, 400, noise=0.01)
    mask = np.ones_like(theta, dtype=bool)
    mask[0, 4] = False  # θ01 = 0 is known
    mask[1, 0] = False
    theta0 = np.zeros_like(theta)
    theta0[1, 0] = theta[1, 0]
    est = RLSEstimator(structure, theta0, adapt_mask=mask, k0=1e-6)
    for phi, y in zip(phis, ys, strict=True):
        est.update(phi, y)
    assert est.theta[0, 4] == 0.0
    assert est.theta[1, 0] == theta[1, 0]
    assert est.P[0].shape == (4, 4) and est.P[1].shape == (4, 4)
    np.testing.assert_allclose(est.theta, theta, atol=0.05)


def test_dead_zone_suppresses_small_errors() -> None:
    structure, theta = _cut()
    phis, ys = _record(structure, theta, 100)
    start = theta + 1e-4
    est = RLSEstimator(structure, start, dead_zone=0.01)
    for phi, y in zip(phis, ys, strict=True):
        out = est.update(phi, y)
        assert not out.updated.any()
    assert np.array_equal(est.theta, start)
    # A large error passes the dead zone.
    out = est.update(phis[0], ys[0] + 1.0)
    assert out.updated.all()


def test_reset_every_n_updates() -> None:
    structure, theta = _cut()
    phis, ys = _record(structure, theta, 80)
    est = RLSEstimator(structure, np.zeros_like(theta), k0=2.0, reset_period=10)
    resets = []
    for phi, y in zip(phis[:35], ys[:35], strict=True):
        resets.append(est.update(phi, y).reset)
    assert est.n_resets == 3
    assert [i for i, r in enumerate(resets) if r] == [9, 19, 29]
    est2 = RLSEstimator(structure, np.zeros_like(theta), k0=2.0, reset_period=10)
    for phi, y in zip(phis[:30], ys[:30], strict=True):
        est2.update(phi, y)
    for P in est2.P:
        np.testing.assert_array_equal(P, np.eye(5) / 2.0)


def test_state_round_trip_and_validation() -> None:
    structure, theta = _cut()
    est = RLSEstimator(structure, theta)
    snap = est.state()
    est.update(np.ones(5), np.array([3.0, -2.0]))
    est.set_state(snap)
    assert est.state()["theta"].tobytes() == snap["theta"].tobytes()
    with pytest.raises(DimensionError, match="phi has 4 entries; expected n_params=5"):
        est.update(np.ones(4), np.zeros(2))
    with pytest.raises(DimensionError, match="adapt_mask"):
        RLSEstimator(structure, theta, adapt_mask=np.ones((2, 4), dtype=bool))
    with pytest.raises(DimensionError, match="forgetting has 3 entries"):
        RLSEstimator(structure, theta, forgetting=[1.0, 1.0, 1.0])


def _line_plant():
    """n = 1, m = 1 cutting-like plant whose rows lie on θ0 + w·d (w = 0.7 and −0.4)."""
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=1, m=1)
    theta0 = np.array([[0.44, 0.12, 0.013, 0.025], [-0.28, 0.51, 0.25, 0.19]])
    d = np.array([[-0.11, 0.42, 0.05, 0.095], [0.025, -0.15, -0.009, -0.023]])
    w = np.array([0.7, -0.4])
    return structure, theta0, d, theta0 + w[:, None] * d, w


def test_directions_keep_the_estimate_on_the_line_and_find_its_position() -> None:
    structure, theta0, d, theta, w = _line_plant()
    phis, ys = _record(structure, theta, 300, noise=0.002)
    est = RLSEstimator(structure, theta0, adapt_directions=[d[:1], d[1:]], k0=0.1)
    for phi, y in zip(phis, ys, strict=True):
        est.update(phi, y)
    moved = est.theta - theta0
    for i in range(2):
        w_hat = moved[i] @ d[i] / (d[i] @ d[i])
        # Nothing off the line: the step is exactly along d (up to rounding).
        np.testing.assert_allclose(moved[i], w_hat * d[i], atol=1e-12)
        assert abs(w_hat - w[i]) < 0.02, (i, w_hat, w[i])
    # The covariance is rank one along the direction (the mask reports its support).
    assert np.linalg.matrix_rank(est.P_full[0], tol=1e-12) == 1
    assert est.adapt_mask.all()


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("forgetting", [0.8, 0.9])
def test_directions_hold_under_forgetting_over_a_long_run(seed: int, forgetting: float) -> None:
    """Forgetting multiplies whatever round-off leaves outside the directions' span by 1/λ every
    sample. With regressors nearly collinear (a closed loop: the feed follows the command) and
    thousands of samples the estimate must still stay on its line, at the line's true position."""
    structure, theta0, d, theta, w = _line_plant()
    rng = np.random.default_rng(seed)
    est = RLSEstimator(structure, theta0, adapt_directions=[d[:1], d[1:]], k0=1.0, forgetting=forgetting)
    for t in range(6000):
        u = 0.5 + 0.01 * rng.normal()
        phi = np.array([1.0 + 0.01 * rng.normal(), u * 0.97, u, u])
        y = theta @ phi + 1e-3 * rng.normal(size=2)
        est.update(phi, y)
        if t % 1000 == 999:
            moved = est.theta - theta0
            for i in range(2):
                w_hat = moved[i] @ d[i] / (d[i] @ d[i])
                np.testing.assert_allclose(moved[i], w_hat * d[i], rtol=0, atol=1e-12)
            P = est.P_full
            for i in range(2):
                off = P[i] - np.outer(d[i], d[i]) * (d[i] @ P[i] @ d[i]) / (d[i] @ d[i]) ** 2
                assert np.abs(off).max() <= 1e-12 * max(1.0, np.abs(P[i]).max())
    for i in range(2):
        w_hat = (est.theta - theta0)[i] @ d[i] / (d[i] @ d[i])
        assert abs(w_hat - w[i]) < 0.05, (i, w_hat, w[i])
    assert est.n_repairs == 0


def test_unit_directions_are_the_mask() -> None:
    structure, theta = _cut()
    phis, ys = _record(structure, theta, 200, noise=0.01)
    mask = np.ones_like(theta, dtype=bool)
    mask[0, 4] = False
    mask[1, 0] = False
    eye = np.eye(theta.shape[1])
    dirs = [eye[mask[i]] for i in range(2)]
    a = RLSEstimator(structure, np.zeros_like(theta), adapt_mask=mask, k0=0.01, forgetting=[0.95, 1.0])
    b = RLSEstimator(structure, np.zeros_like(theta), adapt_directions=dirs, k0=0.01, forgetting=[0.95, 1.0])
    for phi, y in zip(phis, ys, strict=True):
        a.update(phi, y)
        b.update(phi, y)
    np.testing.assert_allclose(b.theta, a.theta, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b.adapt_mask, a.adapt_mask)


def test_directions_are_validated() -> None:
    from arsc_rt.control import InvalidParameterError

    structure, theta0, d, _, _ = _line_plant()
    with pytest.raises(DimensionError, match="adapt_directions has 1 entries"):
        RLSEstimator(structure, theta0, adapt_directions=[d[:1]])
    with pytest.raises(DimensionError, match=r"adapt_directions\[1\] has shape \(1, 3\)"):
        RLSEstimator(structure, theta0, adapt_directions=[d[:1], [[1.0, 2.0, 3.0]]])
    with pytest.raises(InvalidParameterError, match="non-zero"):
        RLSEstimator(structure, theta0, adapt_directions=[None, [[0.0, 0.0, 0.0, 0.0]]])
