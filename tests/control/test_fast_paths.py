"""The hot-path kernels of the control cycle against independent references.

The cycle (RLS + next input + warm-started gain solve + acceptance) runs on
specialised code paths: an unscaled power stack in the closed loop's workspace, a
Jacobian of the opposite sign, singular values from the Gram matrix, LU and
chord steps, a certified spectral radius, the stacked RLS update, a
single matvec servo law.  Each is checked here against the straightforward
computation it replaces.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import pickle
import threading

import numpy as np
import pytest

from arsc_rt.control import (
    AdaptiveServo,
    ClosedLoop,
    ControlStep,
    DesiredCoefficients,
    ModelStructure,
    PlacementResult,
    RLSEstimator,
    ServoController,
    charpoly_minors,
    desired_coefficients,
    place_poles_theta,
    realize,
)

from .test_seed_vectors import (
    CUTTING_CASES,
    ROBOT_ESTIMATE,
    cutting_setup,
    cutting_theta,
    robot_setup,
    robot_theta,
)

solver = importlib.import_module("arsc_rt.control.solver")
charpoly_mod = importlib.import_module("arsc_rt.control.charpoly")


# --------------------------------------------------------------------------- charpoly kernels


@pytest.mark.parametrize("M", [1, 2, 3, 5, 7, 8, 12])
def test_workspace_coefficients_match_minors(M: int) -> None:
    rng = np.random.default_rng(100 + M)
    ws = charpoly_mod.PowerWorkspace(M)
    for _ in range(10):
        A = rng.normal(size=(M, M)) * rng.choice([0.3, 1.0, 3.0])
        ws.A[...] = A
        fast = np.array(ws.coefficients())
        ref = charpoly_minors(A)
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-10 * max(1.0, np.abs(ref).max()))
        # The powers left in the workspace are the powers of A.
        np.testing.assert_allclose(ws.head[(M - 1) * M :], np.linalg.matrix_power(A, M - 1), rtol=1e-12, atol=1e-12)


def test_newton_identities_sum_left_to_right_from_p_k() -> None:
    # d_k = −(p_k + d_1 p_(k−1) + … + d_(k−1) p_1) / k, summed in exactly that order (the
    # straight-line formula, bit for bit, signed zeros included).
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = rng.normal(size=4).tolist()
        p1, p2, p3, p4 = p
        d1 = -(p1) / 1
        d2 = -(p2 + d1 * p1) / 2
        d3 = -(p3 + d1 * p2 + d2 * p1) / 3
        d4 = -(p4 + d1 * p3 + d2 * p2 + d3 * p1) / 4
        assert charpoly_mod.newton_identities(p) == [1.0, d1, d2, d3, d4]
    assert math.copysign(1.0, charpoly_mod.newton_identities([-0.0])[1]) == 1.0
    for M in (1, 7, 11):
        A = rng.normal(size=(M, M))
        p = [float(np.trace(np.linalg.matrix_power(A, k))) for k in range(1, M + 1)]
        np.testing.assert_allclose(charpoly_mod.newton_identities(p), charpoly_minors(A), atol=1e-9)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_overflowing_powers_fall_back_to_the_scaled_evaluation() -> None:
    # tr(A^7) = 7e308 overflows, d_7 = −1e308 does not: only the scaled evaluation gets it.
    M = 7
    A = np.diag(np.full(M, 1e44)) + np.triu(np.full((M, M), 1e43), 1)
    ws = charpoly_mod.PowerWorkspace(M)
    ws.A[...] = A
    assert ws.coefficients() is None
    expected = np.poly(np.full(M, 1e44))
    L = A.reshape(-1, 1).copy()  # vec Φ̂ = L·[1] (no free gains)
    ch, stack, residual = solver._evaluate(L, np.ones(1), ws, expected[1:].tolist())
    assert stack is not None and math.isfinite(sum(ch)) and math.isfinite(residual)
    np.testing.assert_allclose(ch, expected, rtol=1e-12)
    # A non-finite matrix gives no coefficients and an infinite residual.
    L[0, 0] = np.nan
    assert solver._evaluate(L, np.ones(1), ws, [0.0] * M)[::2] == (None, math.inf)


def test_stack_jacobian_is_minus_the_rank_one_jacobian() -> None:
    for setup, theta in ((robot_setup, robot_theta(*ROBOT_ESTIMATE)), (cutting_setup, cutting_theta())):
        structure, _, _, cl = setup()
        Phi, Gamma, _ = realize(structure, theta)
        A0, U = cl.base(Phi, Gamma)
        rng = np.random.default_rng(12)
        ws = cl.workspace
        for _ in range(5):
            A = cl.compose(A0, U, rng.normal(scale=2.0, size=cl.n_free))
            ws.A[...] = A
            ch = ws.coefficients()
            coeffs, powers = charpoly_mod.charpoly_with_powers(A)
            ref = charpoly_mod.rank_one_jacobian(powers, cl.columns, U)
            fast = charpoly_mod.stack_jacobian(ws, ch, cl._jacobian_gather, U)
            np.testing.assert_allclose(-fast, ref, rtol=0, atol=1e-12 * max(1.0, np.abs(ref).max()))
            np.testing.assert_allclose(ch, coeffs, rtol=0, atol=1e-12 * max(1.0, np.abs(coeffs).max()))


def test_operator_from_theta_is_the_base() -> None:
    structure, _, _, cl = cutting_setup()
    rng = np.random.default_rng(4)
    theta = cutting_theta() * (1 + rng.uniform(-0.3, 0.3, size=(2, 5)))
    k = rng.normal(size=cl.n_free)
    L, U = cl.operator_from_theta(theta)
    A0, U_ref = cl.base(*realize(structure, theta)[:2])
    np.testing.assert_allclose(U, U_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(L.dot(np.r_[k, 1.0]).reshape(cl.M, cl.M), cl.compose(A0, U_ref, k), atol=1e-14)
    np.testing.assert_allclose(cl.operator(A0, U_ref), L, atol=1e-15)


# --------------------------------------------------------------------------- linear algebra of the solve


def test_gram_singular_values_agree_with_the_svd_or_defer_to_it() -> None:
    rng = np.random.default_rng(8)
    for kappa in (1.0, 10.0, 300.0, 900.0):
        for _ in range(20):
            q1, _ = np.linalg.qr(rng.normal(size=(7, 7)))
            q2, _ = np.linalg.qr(rng.normal(size=(7, 7)))
            s = np.geomspace(kappa, 1.0, 7) * rng.uniform(0.1, 10.0)
            J = (q1 * s) @ q2
            got = np.array(solver._singular_values(J))
            np.testing.assert_allclose(got, np.linalg.svd(J, compute_uv=False), rtol=1e-9, atol=0)
    # Ill conditioned: the SVD itself answers.
    J = np.diag(np.geomspace(1.0, 1e-6, 7))
    assert solver._singular_values(J) == np.linalg.svd(J, compute_uv=False).tolist()
    J[3, 3] = 0.0
    assert solver._singular_values(J) == np.linalg.svd(J, compute_uv=False).tolist()


def test_results_depend_on_the_arguments_only_not_on_call_history() -> None:
    # The same solve, first in a fresh interpreter state for these coefficients, then after
    # many other solves: every field of the result is the same (no cache changes an answer).
    _structure, _, _, cl = cutting_setup()
    rng = np.random.default_rng(31)
    thetas = [cutting_theta() * (1 + rng.uniform(-0.05, 0.05, size=(2, 5))) for _ in range(4)]
    poles = [[0.2 + 0.01 * i] * 7 for i in range(4)]
    first = {}
    for i, th in enumerate(thetas):
        first[i] = place_poles_theta(ClosedLoop(*cutting_setup()[:3]), th, desired_coefficients(poles[i]))
    for _ in range(3):
        for th in thetas:
            for i in range(len(poles)):
                place_poles_theta(cl, th, desired_coefficients(poles[i]), np.ones(cl.n_free))
    for i, th in enumerate(thetas):
        again = place_poles_theta(cl, th, desired_coefficients(poles[i]))
        np.testing.assert_array_equal(again.gains, first[i].gains)
        assert again.spectral_radius == first[i].spectral_radius
        assert (again.condition, again.rank, again.iterations) == (
            first[i].condition,
            first[i].rank,
            first[i].iterations,
        )


def test_the_radius_travels_with_the_coefficients() -> None:
    _structure, _, _, cl = cutting_setup()
    d = desired_coefficients(CUTTING_CASES[1][0])
    assert isinstance(d, DesiredCoefficients) and d.pole_radius == 0.21 and not d.flags.writeable
    # Coefficients with the same values but no radius (a plain list, a copy, pickled and back):
    # the radius comes from eigvals without the radius, from the poles with it.
    plain = place_poles_theta(cl, cutting_theta(), d.tolist())
    copied = place_poles_theta(cl, cutting_theta(), d.copy())
    carried = place_poles_theta(cl, cutting_theta(), pickle.loads(pickle.dumps(d)))
    known = place_poles_theta(cl, cutting_theta(), d)
    assert known.spectral_radius == carried.spectral_radius == 0.21
    eig = float(np.abs(np.linalg.eigvals(cl.assemble_theta(cutting_theta(), known.gains))).max())
    assert plain.spectral_radius == copied.spectral_radius == pytest.approx(eig, abs=1e-12)
    assert plain.spectral_radius != 0.21  # seven poles at 0.21 come back spread by eigvals
    np.testing.assert_array_equal(plain.gains, known.gains)
    assert d[1:].pole_radius is None and (d * 1.0).pole_radius is None
    assert not pickle.loads(pickle.dumps(d)).flags.writeable


def test_condition_is_the_two_norm_condition_of_the_jacobian() -> None:
    structure, _, _, cl = cutting_setup()
    Phi, Gamma, _ = realize(structure, cutting_theta())
    for poles, _ in CUTTING_CASES.values():
        result = place_poles_theta(cl, cutting_theta(), desired_coefficients(poles), max_iter=0)
        J = solver.unit_perturbation_jacobian(cl, Phi, Gamma, np.zeros(cl.n_free))
        assert result.condition == pytest.approx(np.linalg.cond(J), rel=1e-9)
        np.testing.assert_allclose(result.singular_values, np.linalg.svd(J, compute_uv=False), rtol=1e-9)


# --------------------------------------------------------------------------- Newton with chord steps


def test_warm_started_solves_match_cold_solves_and_use_chord_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    _structure, _, _, cl = cutting_setup()
    desired = desired_coefficients(CUTTING_CASES[1][0])
    rng = np.random.default_rng(21)
    jacobians: list[int] = []
    real = solver.stack_jacobian

    def counting(*args):
        jacobians.append(1)
        return real(*args)

    theta = cutting_theta()
    warm = place_poles_theta(cl, theta, desired).gains
    monkeypatch.setattr(solver, "stack_jacobian", counting)
    chord_steps = 0
    for _ in range(80):
        theta = theta * (1 + 10 ** rng.uniform(-6, -3.5) * rng.normal(size=theta.shape))
        before = len(jacobians)
        result = place_poles_theta(cl, theta, desired, warm)
        # Two steps on one Jacobian: the second was a chord step.
        chord_steps += result.iterations == 2 and len(jacobians) - before == 1
        cold = place_poles_theta(cl, theta, desired)
        assert result.converged and result.iterations <= 2
        np.testing.assert_allclose(result.gains, cold.gains, rtol=1e-9, atol=1e-9)
        achieved = charpoly_minors(cl.assemble_theta(theta, result.gains))
        np.testing.assert_allclose(achieved, desired, rtol=0, atol=1e-9)
        # The Jacobians are taken at different points (warm start, start of the cold last step).
        assert result.condition == pytest.approx(cold.condition, rel=0.05)
        assert result.rank == result.expected_rank == 7
        warm = result.gains
    assert chord_steps > 5


def test_max_iter_is_respected_and_the_jacobian_always_evaluated() -> None:
    _structure, _, _, cl = cutting_setup()
    desired = desired_coefficients(CUTTING_CASES[3][0])
    for max_iter in (0, 1, 2):
        r = place_poles_theta(cl, cutting_theta(), desired, max_iter=max_iter)
        assert r.iterations <= max_iter
        assert r.rank == r.expected_rank == 7 and math.isfinite(r.condition)
    with pytest.raises(Exception, match="max_iter"):
        place_poles_theta(cl, cutting_theta(), desired, max_iter=-1)


# --------------------------------------------------------------------------- certified spectral radius


def test_spectral_radius_is_the_desired_radius_when_certified() -> None:
    structure, _, _, cl = cutting_setup()
    Phi, Gamma, _ = realize(structure, cutting_theta())
    for poles, _ in CUTTING_CASES.values():
        r = place_poles_theta(cl, cutting_theta(), desired_coefficients(poles))
        assert r.converged
        rho_d = max(abs(complex(p)) for p in poles)
        assert r.spectral_radius == rho_d
        eig = np.abs(np.linalg.eigvals(cl.assemble(Phi, Gamma, r.gains))).max()
        # Every eigenvalue is within (M r)^(1/M) of the desired radius (plus eigvals' own error).
        bound = (cl.M * (r.residual + 1e-13 * np.abs(r.desired).max())) ** (1 / cl.M)
        assert abs(eig - rho_d) <= bound + 1e-2


def test_spectral_radius_uses_eigenvalues_without_a_certificate() -> None:
    structure, _, _, cl = robot_setup()
    Phi, Gamma, _ = realize(structure, robot_theta(*ROBOT_ESTIMATE))
    # Five poles at 0.995: (1 − ρ)^M / M is below the evaluation allowance, no certificate.
    for desired in (desired_coefficients([0.995] * 5), np.poly([0.5, 0.4, 0.3, 0.2, 0.1])):
        r = place_poles_theta(cl, robot_theta(*ROBOT_ESTIMATE), desired)
        assert r.converged
        eig = float(np.abs(np.linalg.eigvals(cl.assemble(Phi, Gamma, r.gains))).max())
        assert r.spectral_radius == pytest.approx(eig, abs=1e-12)
    # Not converged: eigenvalues too.
    r = place_poles_theta(cl, robot_theta(*ROBOT_ESTIMATE), desired_coefficients([0.5] * 5), max_iter=0)
    assert not r.converged
    assert r.spectral_radius == pytest.approx(np.abs(np.linalg.eigvals(cl.assemble(Phi, Gamma, r.gains))).max())


# --------------------------------------------------------------------------- RLS against the plain implementation


class _ReferenceRLS:
    """The batched RLS written plainly (per output, covariance and estimate apart)."""

    def __init__(
        self, a, p, theta0, *, dead_zone=0.0, k0=1.0, reset_period=0, forgetting=1.0, mask=None, trace_max=1e6
    ):
        self.mask = np.ones((a, p), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.lam = np.broadcast_to(np.asarray(forgetting, dtype=float), (a,)).copy()
        self.dz2, self.reset_period, self.trace_max = dead_zone**2, reset_period, trace_max
        self.P0 = np.zeros((a, p, p))
        for i in range(a):
            self.P0[i][np.diag(self.mask[i])] = 1.0 / k0
        self.theta = np.array(theta0, dtype=float)
        self.P = self.P0.copy()
        self.n_updates = self.n_resets = self.n_repairs = 0

    def update(self, f, y):
        Pf = self.P @ f
        s = Pf @ f + self.lam
        e = y - self.theta @ f
        upd = e * e > self.dz2 * s if self.dz2 > 0 else np.ones(len(y), dtype=bool)
        if upd.any():
            w = Pf / np.sqrt(s)[:, None]
            th_new = self.theta + (Pf / s[:, None]) * e[:, None]
            P_new = (self.P - w[:, :, None] * w[:, None, :]) / self.lam[:, None, None]
            tr = np.trace(P_new, axis1=1, axis2=2)
            P_new *= np.minimum(1.0, self.trace_max / tr)[:, None, None]
            diag = np.diagonal(P_new, axis1=1, axis2=2)
            bad = ((diag <= 0.0) & self.mask).any(axis=1)
            P_new[bad] = self.P0[bad]
            self.n_repairs += int(bad.sum())
            self.theta = np.where(upd[:, None], th_new, self.theta)
            self.P = np.where(upd[:, None, None], P_new, self.P)
        self.n_updates += 1
        if self.reset_period and self.n_updates % self.reset_period == 0:
            self.P = self.P0.copy()
            self.n_resets += 1
        return upd, e


RLS_CASES = {
    "plain": {},
    "forgetting per output": {"forgetting": [0.98, 0.995], "k0": 1e-3},
    "one forgetting": {"forgetting": 0.97},
    "masks": {"mask": [[True, True, True, True, False], [False, True, True, True, True]], "k0": 1e-2},
    "dead zone": {"dead_zone": 0.02},
    "reset period": {"reset_period": 37, "k0": 0.1},
    "trace bound": {"forgetting": 0.5, "trace_max": 1e3},
}


@pytest.mark.parametrize("case", sorted(RLS_CASES))
def test_rls_matches_the_plain_implementation(case: str) -> None:
    options = RLS_CASES[case]
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=2)
    theta = cutting_theta()
    theta0 = np.zeros_like(theta)
    mask = options.get("mask")
    if mask is not None:
        theta0[~np.asarray(mask)] = theta[~np.asarray(mask)]
    kwargs = {k: v for k, v in options.items() if k != "mask"}
    est = RLSEstimator(structure, theta0, adapt_mask=mask, **kwargs)
    ref = _ReferenceRLS(2, 5, theta0, mask=mask, **kwargs)
    rng = np.random.default_rng(sum(map(ord, case)))
    for t in range(800):
        f = rng.normal(size=5) * (0.05 if (case == "trace bound" and t % 3) else 1.0)
        y = theta @ f + 0.01 * rng.normal(size=2)
        out = est.update(f, y) if t % 2 else est._update_lists(f.tolist(), y.tolist())
        upd, e = ref.update(f, y)
        np.testing.assert_array_equal(out.updated, upd)
        np.testing.assert_allclose(out.errors, e, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.theta, ref.theta, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.P_full, ref.P, rtol=1e-8, atol=1e-12 * np.abs(ref.P).max())
    assert (est.n_updates, est.n_resets, est.n_repairs) == (ref.n_updates, ref.n_resets, ref.n_repairs)
    for P in est.P:
        assert np.array_equal(P, P.T)


def test_rls_state_round_trip() -> None:
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=2)
    rng = np.random.default_rng(5)
    for kwargs in ({}, {"forgetting": [0.9, 0.95]}):
        est = RLSEstimator(structure, cutting_theta(), **kwargs)
        for _ in range(20):
            est.update(rng.normal(size=5), rng.normal(size=2))
        snap = est.state()
        f, y = rng.normal(size=5), rng.normal(size=2)
        first = est.update(f, y)
        after = est.state()
        est.set_state(snap)
        second = est.update(f, y)
        np.testing.assert_array_equal(first.errors, second.errors)
        assert est.state()["theta"].tobytes() == after["theta"].tobytes()
        assert est.state()["P"].tobytes() == after["P"].tobytes()
        est.reset_covariance()
        np.testing.assert_array_equal(est.P_full, np.broadcast_to(np.eye(5), (2, 5, 5)))


# --------------------------------------------------------------------------- servo law against the formula


def test_servo_step_matches_the_matrix_formula() -> None:
    structure, im, gains, _ = cutting_setup()
    rng = np.random.default_rng(9)
    k = rng.normal(size=gains.n_free)
    ctrl = ServoController(structure, im, gains, u_min=-0.3, u_max=0.4, gains=k)
    m = gains.matrices(k)
    c_star, b_star = im.compensator(structure.n_regulated)
    b_reg = b_star @ structure.regulation_matrix()
    eps, eta = np.zeros(gains.s), np.zeros(c_star.shape[0])
    saturated_seen = held_seen = False
    for t in range(300):
        y = rng.normal(size=2)
        ref = float(np.sin(0.05 * t))
        u_raw = m["Ky"] @ y + m["Ke"] @ eps + m["Kn"] @ eta
        u = np.clip(u_raw, -0.3, 0.4)
        eps_next = m["G0"] @ eps + m["G1"] @ y + m["G2"] @ eta
        eta_next = c_star @ eta + b_reg @ y - b_star @ np.array([ref])
        if (u != u_raw).any():
            saturated_seen = True
            if ((u_raw - u) * (m["Kn"] @ (eta_next - eta)) > 0).any():
                eta_next = eta
                held_seen = True
        got = ctrl.step(y, ref)
        np.testing.assert_allclose(got, u, rtol=1e-12, atol=1e-12)
        eps, eta = eps_next, eta_next
        state = ctrl.state()
        np.testing.assert_allclose(state["eps"], eps, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(state["eta"], eta, rtol=1e-12, atol=1e-12)
        assert ctrl.saturated == bool((u != u_raw).any())
    assert saturated_seen and held_seen


def test_limits_can_be_changed_and_are_read_only() -> None:
    structure, im, gains, _ = cutting_setup()
    ctrl = ServoController(structure, im, gains, u_min=-1.0, u_max=1.0, gains=np.ones(gains.n_free))
    with pytest.raises(ValueError):
        ctrl.u_max[0] = 3.0
    ctrl.u_max = 0.01
    assert ctrl.step([5.0, 5.0], 0.0).tolist() == [0.01]
    with pytest.raises(Exception, match="exceeds"):
        ctrl.u_min = 0.5


# --------------------------------------------------------------------------- plumbing


def test_results_are_read_only_frozen_objects() -> None:
    _structure, _, _, cl = cutting_setup()
    r = place_poles_theta(cl, cutting_theta(), desired_coefficients(CUTTING_CASES[1][0]))
    assert isinstance(r, PlacementResult)
    assert not r.gains.flags.writeable and not r.achieved.flags.writeable
    assert r.as_dict() == {n: float(v) for n, v in zip(r.names, r.gains, strict=True)}
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.residual = 0.0  # type: ignore[misc]  # frozen


def test_solves_in_threads_use_their_own_workspaces() -> None:
    _structure, _, _, cl = cutting_setup()
    rng = np.random.default_rng(2)
    thetas = [cutting_theta() * (1 + rng.uniform(-0.05, 0.05, size=(2, 5))) for _ in range(30)]
    targets = [desired_coefficients(CUTTING_CASES[c][0]) for c in (1, 3, 4)]
    expected = {
        (i, j): place_poles_theta(cl, th, d).gains for i, th in enumerate(thetas) for j, d in enumerate(targets)
    }
    errors: list[str] = []

    def work(j: int) -> None:
        for _ in range(5):
            for i, th in enumerate(thetas):
                got = place_poles_theta(cl, th, targets[j]).gains
                if not np.array_equal(got, expected[(i, j)]):
                    errors.append(f"{i},{j}")

    threads = [threading.Thread(target=work, args=(j,)) for j in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors


def test_adaptive_servo_cycle_keeps_its_contract() -> None:
    structure, im, gains, _ = cutting_setup()
    servo = AdaptiveServo(structure, im, gains, cutting_theta(), CUTTING_CASES[1][0], u_min=-5, u_max=5, y_ref=1.0)
    for t in range(40):
        servo.input_applied([0.01 * t])
        step = servo.control_step(np.array([0.1, 0.2]) * t)
        assert isinstance(step, ControlStep) and step.u.shape == (1,) and step.u.flags.writeable
        request = servo.request_gains()
        assert not request.theta.flags.writeable
        result = AdaptiveServo.solve(request)
        assert result.desired is servo.desired  # the stale check is an identity test in the usual case
        servo.offer_gains(result)
    assert servo.n_accepted > 1
    # The returned input is the caller's: mutating it does not touch the servo.
    step = servo.control_step([0.3, 0.3])
    step.u[0] = 1e9
    assert servo.state()["u_pending"][0] != 1e9


def test_a_solve_inside_a_solve_does_not_share_the_workspace(monkeypatch: pytest.MonkeyPatch) -> None:
    _structure, _, _, cl = cutting_setup()
    d1, d3 = (desired_coefficients(CUTTING_CASES[c][0]) for c in (1, 3))
    expected_outer = place_poles_theta(cl, cutting_theta(), d1)
    expected_inner = place_poles_theta(cl, cutting_theta() * 1.01, d3)
    real = solver.stack_jacobian
    inner: list[PlacementResult] = []
    entered: list[bool] = []

    def nested(*args):
        # Between an evaluation and its Jacobian, the powers in the workspace are live.
        if not entered:  # e.g. a solve run from a signal handler in the middle of another
            entered.append(True)
            inner.append(place_poles_theta(cl, cutting_theta() * 1.01, d3))
        return real(*args)

    monkeypatch.setattr(solver, "stack_jacobian", nested)
    outer = place_poles_theta(cl, cutting_theta(), d1)
    np.testing.assert_array_equal(outer.gains, expected_outer.gains)
    np.testing.assert_array_equal(inner[0].gains, expected_inner.gains)
    assert not cl.workspace.busy


def test_a_closed_loop_pickles_and_solves_the_same() -> None:
    # A request may cross a process boundary: the closed loop (with its workspace) and the
    # desired coefficients (with their radius) survive pickling, and the copy solves alike.
    *_, cl = cutting_setup()
    d = desired_coefficients(CUTTING_CASES[3][0])
    cl2, d2 = pickle.loads(pickle.dumps((cl, d)))
    a = place_poles_theta(cl, cutting_theta(), d)
    b = place_poles_theta(cl2, cutting_theta(), d2)
    np.testing.assert_array_equal(a.gains, b.gains)
    assert (a.spectral_radius, a.condition, a.iterations) == (b.spectral_radius, b.condition, b.iterations)
    assert cl2.workspace is not cl.workspace and not cl2.workspace.busy
