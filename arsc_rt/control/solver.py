"""On-line gain computation: pole assignment by Newton on the coefficients.

The characteristic polynomial of Φ̂(K) is affine in each gain separately, so a
unit change of gain ``g`` gives Jacobian column ``g`` exactly:
``J[:, g] = c(K + e_g) − c(K)`` (docs/arsc.md, "Gain solve").
:func:`place_poles_theta`, the one solver entry point, computes the whole
Jacobian from the adjugate identity of
:func:`~arsc_rt.control.charpoly.rank_one_jacobian` (the same numbers as
differencing the stack of :meth:`ClosedLoop.perturbed_stack`, see
:func:`unit_perturbation_jacobian`), i.e. from the powers of Φ̂(K) that the
coefficient evaluation has just built: no per-gain characteristic polynomial.
For the seeds' choices of free gains Newton terminates in two steps plus one
confirming evaluation.

The solve is call-bound (a 7×7 problem; every numpy call costs a few
microseconds), so the hot path is arranged around the number of calls, with
public numpy only:

* ``vec Φ̂(K) = L [K; 1]`` with ``L`` straight from Θ through a precompiled
  linear map (:meth:`ClosedLoop.operator_from_theta`), written into the closed
  loop's power workspace (:class:`~arsc_rt.control.charpoly.PowerWorkspace`:
  ⌈log2 M⌉ doubling dots, one trace dot, Newton's identities in floats);
* one Jacobian per solve in the usual case: singular values from the Gram
  matrix when it is well conditioned (``_singular_values``), an LU step when
  the Jacobian is square at full numerical rank, the minimum-norm step from an
  SVD truncated at its numerical rank otherwise;
* after a strongly contracting Newton step a *chord* step reuses the
  Jacobian (``_CHORD_MARGIN``); warm started from the last gains, a solve is
  typically one Jacobian, one or two steps and two or three evaluations;
* no ``eigvals`` when the residual certifies that the closed loop's spectral
  radius is that of the desired poles (``_certified_radius``); the radius of
  the desired poles travels with the coefficients
  (:class:`DesiredCoefficients`), so the result depends on the arguments only.

Trailing coefficients that are zero together with their Jacobian rows are
structurally fixed modes at the origin (e.g. the cutting model with
``rank B0 < α`` and ``d_total > 1``); they are excluded from the step and
counted in ``fixed_modes``.  Nothing here raises on an ill-conditioned or
singular problem: the result tells the truth through ``residual``,
``condition`` and ``rank`` and the acceptance policy decides.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .charpoly import (
    PowerStack,
    PowerWorkspace,
    charpoly_batch,
    charpoly_with_powers,
    poly_from_roots,
    rank_one_jacobian,
    stack_jacobian,
)
from .errors import DimensionError, InvalidParameterError
from .structure import ClosedLoop

__all__ = [
    "DesiredCoefficients",
    "PlacementResult",
    "desired_coefficients",
    "place_poles_theta",
    "unit_perturbation_jacobian",
]


# Singular values from the Gram matrix: the eigenvalues of JᵀJ carry an absolute
# error of about M·eps·σ_max², so σ_i = √λ_i has a relative error of about
# M·eps·κ²/2.  They are used only when κ² < 1/_GRAM_SAFE (κ < 1e3), where that is
# below 1e-9 and the rank is full; otherwise the SVD gives them.
_GRAM_SAFE = 1e-6


def _singular_values(J: np.ndarray) -> list[float]:
    """Singular values of a square ``J``, descending (a list), cheaply when well conditioned."""
    lam = np.linalg.eigvalsh(J.T.dot(J)).tolist()
    if lam and lam[0] > _GRAM_SAFE * lam[-1] and math.isfinite(lam[-1]):
        lam.reverse()
        return list(map(math.sqrt, lam))
    return np.linalg.svd(J, compute_uv=False).tolist()


class DesiredCoefficients(np.ndarray):
    """Read-only target coefficients ``[1, d1*, …, dM*]`` that know the radius of their poles.

    Made by :func:`desired_coefficients`; a plain ndarray in every other
    respect.  ``pole_radius`` is ``ρ_d = max |p_i|`` of the poles the
    coefficients came from and ``certificate_margin`` is ``(1 − ρ_d)^M / M``
    (see ``_certified_radius``); both are None when ``ρ_d >= 1`` or ``M = 0``.
    Any array derived from one (a slice, a copy, arithmetic) is a plain
    target again (no radius), so a radius never outlives its coefficients.
    Pickling keeps the radius (a request may cross a process boundary).
    """

    pole_radius: float | None
    certificate_margin: float | None

    def __array_finalize__(self, obj: Any) -> None:
        self.pole_radius = None
        self.certificate_margin = None

    def __reduce__(self) -> Any:
        reduced = super().__reduce__()  # ndarray's: (reconstruct, args, state)
        assert isinstance(reduced, tuple)
        rebuild, args, state = reduced[:3]
        return rebuild, args, (state, self.pole_radius, self.certificate_margin)

    def __setstate__(self, state: Any) -> None:
        base, self.pole_radius, self.certificate_margin = state
        super().__setstate__(base)
        self.setflags(write=False)  # as made: the radius must not outlive a change of values


def desired_coefficients(poles: Any) -> DesiredCoefficients:
    """Real coefficients ``[1, d1*, …, dM*]`` of ``Π(μ − p_i)`` (read-only, with the poles' radius).

    Raises
    ------
    PoleError
        If a complex pole has no conjugate partner or a pole is not finite.
    """
    coeffs = poly_from_roots(poles).view(DesiredCoefficients)
    M = coeffs.size - 1
    radius = float(np.abs(np.asarray(poles, dtype=complex)).max()) if M else 0.0
    if M and radius < 1.0:
        coeffs.pole_radius = radius
        coeffs.certificate_margin = (1.0 - radius) ** M / M
    coeffs.setflags(write=False)
    return coeffs


def _readonly(a: np.ndarray) -> np.ndarray:
    """The array itself if already read-only, else a read-only copy."""
    if not a.flags.writeable:
        return a
    a = a.copy()
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class PlacementResult:
    """Outcome of one pole-placement solve.

    Attributes
    ----------
    gains : ndarray
        Free gains, ordered as ``names``.
    names : tuple of str
        Free gain names (``ClosedLoop.free_names``).
    achieved, desired : ndarray
        ``[1, d1, …, dM]`` of Φ̂(gains) and the target.
    residual : float
        ``max |achieved − desired|`` (inf if the evaluation failed).
    condition : float
        ``σ_max / σ_rank`` of the Jacobian at its numerical rank; inf when the
        rank is below ``expected_rank``.  From the last Jacobian evaluated (at
        the warm start when a chord step followed).
    rank, expected_rank : int
        Numerical rank of the Jacobian and the rank a well-posed problem has,
        ``min(n_free, M − fixed_modes)``.
    spectral_radius : float
        Of Φ̂(gains) under the model that was solved for: the radius of the
        desired poles when the residual certifies it (converged, targets from
        :func:`desired_coefficients`, see ``_certified_radius``), otherwise
        ``max |eigvals(Φ̂(gains))|``.
    iterations : int
        Newton steps taken (chord steps included).
    converged : bool
        ``residual <= tol``.
    fixed_modes : int
        Structurally fixed modes at the origin detected.
    singular_values : ndarray
        Of the (fixed-row-reduced) Jacobian used for ``rank`` and ``condition``
        (from its Gram matrix when ``κ < 1e3``, relative accuracy better than
        1e-9; from an SVD otherwise).
    """

    gains: np.ndarray
    names: tuple[str, ...]
    achieved: np.ndarray
    desired: np.ndarray
    residual: float
    condition: float
    rank: int
    expected_rank: int
    spectral_radius: float
    iterations: int
    converged: bool
    fixed_modes: int
    singular_values: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def gain(self, name: str) -> float:
        """The value of one free gain by name."""
        try:
            return float(self.gains[self.names.index(name)])
        except ValueError as err:
            raise InvalidParameterError(f"unknown gain name {name!r}; expected one of {self.names}") from err

    def as_dict(self) -> dict[str, float]:
        """``{name: value}`` of the free gains."""
        return {n: float(v) for n, v in zip(self.names, self.gains, strict=True)}


def _finite(a: np.ndarray) -> bool:
    # One reduction instead of isfinite + all: NaN and ±inf propagate into the sum.
    return math.isfinite(float(a.sum()))


_ONE = np.ones(1)
_ONE.setflags(write=False)


def _count_fixed(coeffs: list[float], J: np.ndarray, fixed_tol: float) -> int:
    """Trailing coefficients that are ~0 with ~0 Jacobian rows (structural roots at z = 0).

    Both are compared with ``fixed_tol · max(1, ‖J‖_F)``; in the usual case the
    constant coefficient alone already fails the test.
    """
    M = J.shape[0]
    flat = J.reshape(-1)
    thr = fixed_tol * max(1.0, math.sqrt(float(flat @ flat)))
    fixed = 0
    for k in range(M, 0, -1):
        if abs(float(coeffs[k])) > thr:
            break
        row = J[k - 1]
        if math.sqrt(float(row @ row)) > thr:
            break
        fixed += 1
    return fixed


# A chord step (the previous Jacobian reused) is taken only when the last Newton
# step contracted so strongly that one chord step is predicted to finish:
# after a Newton step from a point with residual r_J to residual r, the
# Jacobian has moved by about r / r_J relative, so a chord step multiplies the
# residual by about that factor; require r · (r / r_J) <= _CHORD_MARGIN · tol
# (and r <= _CHORD_MARGIN · previous residual).
_CHORD_MARGIN = 0.1

# Allowance for the rounding of the coefficient evaluation itself, relative to
# the largest desired coefficient, in the stability certificate below.
_EVAL_ROUNDING = 1e-13


def _evaluate(
    L: np.ndarray, Kx: np.ndarray, ws: PowerWorkspace, target: list[float]
) -> tuple[list[float] | None, Any, float]:
    """Coefficients of Φ̂(K), on overflow only a PowerStack, and the residual against ``target``.

    ``vec Φ̂(K) = L [K; 1]`` is written straight into the workspace (``ws.A``
    is then the matrix, ``ws.S`` its powers) and
    :meth:`~arsc_rt.control.charpoly.PowerWorkspace.coefficients` does the
    rest.  If a power overflows, the scaled :func:`charpoly_with_powers` is
    used instead and its PowerStack returned for :func:`rank_one_jacobian`.
    """
    L.dot(Kx, ws.A_flat)
    ch = ws.coefficients()
    stack = None
    if ch is None:
        A = ws.A
        if not _finite(A):
            return None, None, math.inf
        coeffs, stack = charpoly_with_powers(A.copy())
        ch = coeffs.tolist()
    # max() may skip a NaN, the sum never does.
    r = max(map(abs, map(operator.sub, target, ch[1:]))) if target else 0.0
    return ch, stack, (r if math.isfinite(r + sum(ch)) else math.inf)


def _certified_radius(desired: np.ndarray, target: list[float], residual: float) -> float | None:
    """Radius of the desired poles if the residual proves it is the closed loop's, else None.

    When the residual is within ``tol`` the achieved polynomial ``a`` is the
    desired ``d`` up to ``δ = a − d`` with ``|δ_k| <= r``, so its roots are the
    desired poles up to their sensitivity to ``δ``; ``eigvals`` is no better
    (it has a backward error ``eps·‖Φ̂‖`` and seven poles at 0.21 come back
    spread by 1e-2, docs/arsc.md "Pitfalls"), so the known radius ``ρ_d`` of
    the desired poles is reported instead of an eigenvalue computation.  It is
    only used with a certificate that the loop is stable: for a root ``z`` of
    ``a`` with ``|z| >= 1``, ``(|z| − ρ_d)^M <= |d(z)| = |δ(z)| <= r M |z|^(M-1)``,
    and ``x (1 − ρ_d/x)^M`` grows with ``x``, so ``(1 − ρ_d)^M > M r`` excludes
    any root on or outside the unit circle (more generally every root is within
    ``(M r)^(1/M)`` of the desired radius).  ``r`` includes an allowance for the
    rounding of the evaluation (``_EVAL_ROUNDING`` relative to the largest
    desired coefficient).  Without the certificate (poles very close to the
    unit circle, a large residual) or for coefficients that are not a
    :class:`DesiredCoefficients` with a radius, the caller computes the
    eigenvalues.
    """
    if not isinstance(desired, DesiredCoefficients) or desired.pole_radius is None:
        return None
    margin = desired.certificate_margin  # (1 − ρ_d)^M / M
    assert margin is not None
    bound = residual + _EVAL_ROUNDING * max(1.0, max(map(abs, target)))
    return desired.pole_radius if margin > bound else None


def _check_target(M: int, desired: Any) -> tuple[np.ndarray, list[float]]:
    """The desired coefficients as a float array (the caller's array when it is one) and ``[d1*, …, dM*]``."""
    if isinstance(desired, np.ndarray) and desired.ndim == 1 and desired.dtype == np.float64:
        target_full = desired  # keep identity: AdaptiveServo checks results against its own array
    else:
        target_full = np.asarray(desired, dtype=float).ravel()
    if target_full.size != M + 1:
        raise DimensionError(f"desired has {target_full.size} coefficients; expected M+1={M + 1}")
    target_list = target_full.tolist()
    if target_list[0] != 1.0:
        raise InvalidParameterError(f"desired must be monic (leading 1); got leading {target_full[0]!r}")
    return target_full, target_list[1:]


def _start(closed_loop: ClosedLoop, warm_start: Any) -> np.ndarray:
    """``[K; 1]`` at the warm start, or at zero gains if there is none or it is not finite."""
    if warm_start is not None:
        Kx = np.concatenate((closed_loop.check_gains(warm_start), _ONE))
        if math.isfinite(sum(Kx.tolist())):
            return Kx
    G = closed_loop.n_free
    Kx = np.zeros(G + 1)
    Kx[G] = 1.0
    return Kx


class _Jacobian:
    """One Jacobian (fixed-mode rows removed) with its singular values and numerical rank."""

    __slots__ = ("J", "factors", "fixed", "rank", "sv")

    def __init__(self, J: np.ndarray, factors: Any, sv: list[float], rank: int, fixed: int) -> None:
        self.J, self.factors, self.sv, self.rank, self.fixed = J, factors, sv, rank, fixed


def _jacobian(
    closed_loop: ClosedLoop,
    ws: PowerWorkspace,
    ch: list[float],
    scaled: PowerStack | None,
    U: np.ndarray,
    rank_rtol: float,
    fixed_tol: float,
) -> _Jacobian | None:
    """``NJ = −J`` at the coefficients just evaluated; None if it is not finite.

    A result with no singular values (``sv == []``, rank 0) means the SVD failed
    or gave non-finite values: the iteration stops there.
    """
    M = closed_loop.M
    if scaled is None:
        J = stack_jacobian(ws, ch, closed_loop._jacobian_gather, U)
    else:
        J = -rank_one_jacobian(scaled, closed_loop.columns, U)
    Jf = J.ravel()
    fro2 = float(Jf.dot(Jf))  # also the finiteness test of J
    if not math.isfinite(fro2):
        return None
    # In the usual case the fixed-mode test fails on d_M alone.
    thr = fixed_tol * max(1.0, math.sqrt(fro2))
    fixed = _count_fixed(ch, J, fixed_tol) if abs(ch[M]) <= thr else 0
    rows = M - fixed
    Jr = J[:rows] if fixed else J
    factors = None
    try:
        if rows == closed_loop.n_free:
            svl = _singular_values(Jr)
        else:  # not square: the minimum-norm step needs the factors
            factors = np.linalg.svd(Jr, full_matrices=False)
            svl = factors[1].tolist()
    except np.linalg.LinAlgError:
        return _Jacobian(Jr, None, [], 0, fixed)
    if not svl or not math.isfinite(sum(svl)):
        return _Jacobian(Jr, None, [], 0, fixed)
    floor = rank_rtol * svl[0]
    if svl[0] <= 0:
        rank = 0
    elif svl[-1] > floor:
        rank = len(svl)
    else:
        rank = sum(1 for x in svl if x > floor)
    return _Jacobian(Jr, factors, svl, rank, fixed)


def _newton_step(jac: _Jacobian, ch: list[float], target: list[float]) -> tuple[np.ndarray, list[float]] | None:
    """The step solving ``NJ Δ = achieved − desired`` (LU at full square rank, else minimum norm); None on failure."""
    Jr, rank = jac.J, jac.rank
    rows, G = Jr.shape
    err = np.fromiter(map(operator.sub, ch[1:], target), float, rows)  # for NJ = −J
    try:
        if rank == rows == G:
            step = np.linalg.solve(Jr, err)
        else:
            if jac.factors is None:
                jac.factors = np.linalg.svd(Jr, full_matrices=False)
            u_svd, s_full, vt = jac.factors
            step = vt[:rank].T @ ((err @ u_svd[:, :rank]) / s_full[:rank])
    except np.linalg.LinAlgError:
        return None
    stl = step.tolist()
    if not math.isfinite(sum(stl)):
        return None
    return step, stl


def _spectral_radius(L: np.ndarray, Kx: np.ndarray, M: int) -> float:
    """``max |eigvals(Φ̂)|`` at the final gains (inf if Φ̂ is not finite or LAPACK fails)."""
    A = L.dot(Kx).reshape(M, M)  # Φ̂ at the final gains (the workspace may hold other data)
    if not _finite(A):
        return math.inf
    try:
        return float(np.abs(np.linalg.eigvals(A)).max())
    except np.linalg.LinAlgError:
        return math.inf


def _newton(
    closed_loop: ClosedLoop,
    L: np.ndarray,
    U: np.ndarray,
    Kx: np.ndarray,
    ws: PowerWorkspace,
    target: list[float],
    max_iter: int,
    tol: float,
    rank_rtol: float,
    fixed_tol: float,
) -> tuple[list[float] | None, float, _Jacobian | None, int]:
    """Newton (and chord) steps on ``Kx = [K; 1]`` in place: ``(coefficients, residual, last Jacobian, steps)``."""
    K = Kx[: closed_loop.n_free]
    # An upper bound of max|K| for the stagnation test (exact value only when it matters).
    k_bound = max(map(abs, Kx.tolist()))
    jac = None
    steps = 0
    if math.isfinite(sum(target)):
        ch, scaled, residual = _evaluate(L, Kx, ws, target)
    else:
        ch, scaled, residual = None, None, math.inf
    need_jacobian = True
    j_residual = math.inf
    while ch is not None and residual < math.inf:
        if need_jacobian:
            new_jac = _jacobian(closed_loop, ws, ch, scaled, U, rank_rtol, fixed_tol)
            if new_jac is None:
                break
            jac = new_jac
            if not jac.sv:
                break
            need_jacobian = False
            j_residual = residual
        assert jac is not None  # evaluated on the first pass
        if residual <= tol or steps >= max_iter or jac.rank == 0:
            break
        found = _newton_step(jac, ch, target)
        if found is None:
            break
        step, stl = found
        K += step
        steps += 1
        ch, scaled, new_residual = _evaluate(L, Kx, ws, target)
        step_max = max(map(abs, stl))
        k_bound += step_max
        if step_max <= 1e-15 * (1.0 + k_bound) and step_max <= 1e-15 * (1.0 + max(map(abs, K.tolist()))):
            residual = new_residual
            break
        if new_residual > tol and not (
            new_residual * new_residual <= _CHORD_MARGIN * tol * j_residual and new_residual <= _CHORD_MARGIN * residual
        ):
            need_jacobian = True
        residual = new_residual
    return ch, residual, jac, steps


def place_poles_theta(
    closed_loop: ClosedLoop,
    theta: Any,
    desired: Any,
    warm_start: Any = None,
    *,
    max_iter: int = 8,
    tol: float = 1e-10,
    rank_rtol: float = 1e-10,
    fixed_tol: float = 1e-11,
) -> PlacementResult:
    """Free gains that give Φ̂(K) of the model Θ the desired characteristic polynomial.

    Per solve, typically: one coefficient evaluation and one Jacobian at the
    warm start, singular values only (rank and condition), an LU step when the
    Jacobian is square with full numerical rank (the minimum-norm SVD step
    otherwise), one evaluation at the new gains and, if that is not yet within
    ``tol``, a chord step reusing the same Jacobian when the Newton step
    contracted strongly enough for one chord step to finish (see
    ``_CHORD_MARGIN``), else a fresh Newton step.

    Parameters
    ----------
    closed_loop : ClosedLoop
        Compiled structure.
    theta : array_like, shape (α, n_params)
        Model parameters Θ (the estimate); mapped to Φ̂ through the closed
        loop's precompiled linear map.
    desired : array_like, shape (M+1,)
        Target coefficients ``[1, d1*, …, dM*]``; from
        :func:`desired_coefficients` they also carry the poles' radius.
    warm_start : array_like, optional
        Starting gains (e.g. the last accepted ones); zeros if omitted or not finite.
    max_iter : int, default 8
        Maximum Newton steps.
    tol : float, default 1e-10
        Convergence threshold on the max-abs coefficient error.
    rank_rtol : float, default 1e-10
        Singular values below ``rank_rtol · σ_max`` are treated as zero.
    fixed_tol : float, default 1e-11
        Relative threshold for detecting structurally fixed modes at the origin.

    Returns
    -------
    PlacementResult
        Never raises for ill-conditioned or singular problems.  ``condition``
        and ``rank`` come from the last Jacobian evaluated: at the final gains
        when no step was needed, otherwise at the start of the last Newton
        step (a chord step after it reuses that Jacobian).  ``spectral_radius``
        is the desired poles' radius when the residual certifies it (see
        ``_certified_radius``), else ``max |eigvals(Φ̂)|``.

    Raises
    ------
    DimensionError
        If ``desired``, ``theta`` or ``warm_start`` have the wrong size.
    InvalidParameterError
        If ``desired`` is not monic or ``max_iter`` is not a non-negative integer.
    OverflowError
        If the characteristic polynomial of Φ̂ itself overflows float64 (a model
        far outside any plant, e.g. Θ = 1e300): there are no gains to judge, and
        a job's start-up reports this as a failed initial design.
    """
    M = closed_loop.M
    target_full, target = _check_target(M, desired)
    if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 0:
        raise InvalidParameterError(f"max_iter must be a non-negative integer; got {max_iter!r}")
    max_iter = int(max_iter)
    L, U = closed_loop.operator_from_theta(theta)
    Kx = _start(closed_loop, warm_start)  # [K; 1]: vec Φ̂(K) = L Kx
    ws = closed_loop.workspace
    owned = ws.try_acquire()
    if not owned:  # another solve (another thread, or a solve inside a solve) holds it
        ws = PowerWorkspace(M)
    try:
        ch, residual, jac, steps = _newton(closed_loop, L, U, Kx, ws, target, max_iter, tol, rank_rtol, fixed_tol)
    finally:
        if owned:
            ws.release()
    return _result(closed_loop, L, Kx, ch, target_full, target, residual, jac, steps, tol)


def _result(
    closed_loop: ClosedLoop,
    L: np.ndarray,
    Kx: np.ndarray,
    ch: list[float] | None,
    target_full: np.ndarray,
    target: list[float],
    residual: float,
    jac: _Jacobian | None,
    steps: int,
    tol: float,
) -> PlacementResult:
    """The :class:`PlacementResult` of a finished iteration (read-only arrays)."""
    M, G = closed_loop.M, closed_loop.n_free
    svl, rank, fixed = (jac.sv, jac.rank, jac.fixed) if jac is not None else ([], 0, 0)
    expected = min(G, M - fixed)
    condition = svl[0] / svl[rank - 1] if 0 < rank and rank >= expected else math.inf
    converged = residual <= tol
    rho = _certified_radius(target_full, target, residual) if converged else None
    spectral_radius = rho if rho is not None else _spectral_radius(L, Kx, M)
    gains = Kx[:G].copy()
    gains.setflags(write=False)
    achieved = np.array(ch) if ch is not None else np.full(M + 1, np.nan)
    achieved.setflags(write=False)
    singular_values = np.array(svl)
    singular_values.setflags(write=False)
    return PlacementResult(
        gains,
        closed_loop.free_names,
        achieved,
        _readonly(target_full),
        residual,
        condition,
        rank,
        expected,
        spectral_radius,
        steps,
        converged,
        fixed,
        singular_values,
    )


def unit_perturbation_jacobian(closed_loop: ClosedLoop, Phi: Any, Gamma: Any, gain_vector: Any) -> np.ndarray:
    """Reference Jacobian ``J[:, g] = c(K + e_g) − c(K)`` by differencing the perturbed stack.

    Returns
    -------
    ndarray, shape (M, G)
        Row ``k-1`` is the change of ``d_k``.
    """
    stack = closed_loop.perturbed_stack(Phi, Gamma, gain_vector)
    c = charpoly_batch(stack)
    return (c[1:, 1:] - c[0, 1:]).T
