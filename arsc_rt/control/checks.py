"""Checks of the five ARSC assumptions (001 §2.3, 000 §2.3) for an estimated model.

1. the plant Φ is asymptotically stable (spectral radius, and the Jury test on
   its characteristic polynomial as the papers do);
2. (Φ, Γ) controllable and (C_m, Φ) observable;
3. the number of measured outputs α ≥ the number of regulated outputs r;
4. no transmission zero of (C_m, Φ, Γ, 0) coincides with a reference mode;
5. the regulated outputs are measured (true by construction: C_reg selects
   measured outputs) and B0 ≠ 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .charpoly import charpoly
from .errors import DimensionError
from .internal_model import InternalModel
from .model import ModelStructure
from .realization import realize, split_theta
from .solver import unit_perturbation_jacobian
from .structure import ClosedLoop

__all__ = [
    "AssumptionReport",
    "assumption_report",
    "compensator_radius",
    "jury_stable",
    "process_gain_mask",
    "robust_radius",
    "transmission_zeros",
]


def jury_stable(coeffs: Any) -> bool:
    """Jury (Schur–Cohn) test: are all roots of the polynomial strictly inside the unit circle?

    Parameters
    ----------
    coeffs : array_like
        ``[a0, a1, …, an]`` of ``a0 z^n + … + an`` (highest power first), ``a0 ≠ 0``.

    Notes
    -----
    Each row of the Jury table is reduced to the next by
    ``b_k = a0 a_k − an a_(n−k)`` (then the last entry, now zero, is dropped);
    all roots are inside the unit circle iff ``|an| < |a0|`` holds on every
    row.  This is the recursion behind 000 eq. (31).
    """
    a = np.asarray(coeffs, dtype=float).ravel()
    if a.size == 0 or a[0] == 0.0:
        raise DimensionError("Jury test needs a non-empty polynomial with a non-zero leading coefficient")
    if not np.all(np.isfinite(a)):
        return False
    while a.size > 1:
        if not abs(a[-1]) < abs(a[0]):
            return False
        a = (a[0] * a - a[-1] * a[::-1])[:-1]
        scale = np.abs(a).max()
        if scale == 0.0:
            return False
        a = a / scale
    return True


def _rank(mat: np.ndarray, rtol: float = 1e-9) -> int:
    if mat.size == 0:
        return 0
    sv = np.linalg.svd(mat, compute_uv=False)
    return int(np.count_nonzero(sv > rtol * max(1.0, sv[0])))


def transmission_zeros(Phi: Any, Gamma: Any, Cm: Any, *, radius: float = 1.0) -> np.ndarray:
    """Finite transmission zeros of a square system ``(C_m, Φ, Γ, 0)``.

    The zeros are the roots of the Rosenbrock determinant
    ``z(λ) = det [[λI − Φ, −Γ], [C_m, 0]]``, a polynomial of degree ≤ ``n − β``.
    It is sampled on ``n + 1`` points of a circle of the given radius and its
    coefficients are recovered by a DFT (exact interpolation up to
    rounding), then leading coefficients below ``1e-9`` of the largest are
    dropped and the roots taken.  For a minimal system the roots are the
    transmission zeros; for α = β = 1 this is the numerator of the transfer
    function.  Well suited to the small systems here (n ≲ 20).

    Returns
    -------
    ndarray of complex
        The zeros (empty if the determinant is a non-zero constant).

    Raises
    ------
    DimensionError
        If the system is not square (α ≠ β) or the shapes disagree.
    """
    A = np.asarray(Phi, dtype=float)
    B = np.asarray(Gamma, dtype=float)
    C = np.asarray(Cm, dtype=float)
    n = A.shape[0]
    if B.ndim != 2 or C.ndim != 2 or B.shape[0] != n or C.shape[1] != n:
        raise DimensionError(f"system shapes Φ{A.shape}, Γ{B.shape}, C_m{C.shape} do not agree")
    if B.shape[1] != C.shape[0]:
        raise DimensionError(f"transmission zeros need a square system; got β={B.shape[1]}, α={C.shape[0]}")
    b = B.shape[1]
    pts = n + 1
    lam = radius * np.exp(2j * np.pi * np.arange(pts) / pts)
    pencil = np.zeros((pts, n + b, n + b), dtype=complex)
    pencil[:, :n, :n] = lam[:, None, None] * np.eye(n) - A
    pencil[:, :n, n:] = -B
    pencil[:, n:, :n] = C
    values = np.linalg.det(pencil)
    # values[k] = Σ_j c_j R^j ω^(jk) with ω = e^(2πi/pts)  ⇒  c_j R^j = (1/pts) Σ_k values[k] ω^(-jk)
    ascending = np.fft.fft(values) / pts / radius ** np.arange(pts)
    coeffs = ascending.real[::-1]
    big = np.abs(coeffs).max()
    if big == 0.0:
        # Identically zero: the system is degenerate (normal rank < β); every λ is a zero.
        return np.array([np.nan + 0j])
    keep = np.nonzero(np.abs(coeffs) > 1e-9 * big)[0]
    coeffs = coeffs[keep[0] :]
    return np.roots(coeffs) if coeffs.size > 1 else np.zeros(0, dtype=complex)


# The wording of an assumption that fails only through the model's intended fixed modes.
FIXED_MODE_OK = "ok (fixed mode z = 0, stabilizable)"


@dataclass(frozen=True)
class AssumptionReport:
    """Result of :func:`assumption_report`; ``ok`` is True iff ``problems`` is empty.

    ``notes`` lists what departs from the textbook assumptions only through
    intended fixed modes: modes at z = 0 that no gain moves (e.g. the cutting
    model with ``rank B0 < α`` and a total delay above one, docs/arsc.md
    "Fixed modes at the origin").  Each stays a closed-loop pole at the origin,
    which is stable, so each note ends with :data:`FIXED_MODE_OK`.
    ``fixed_modes_at_origin`` counts them.
    """

    spectral_radius: float
    jury_stable: bool
    jury_agrees: bool
    controllability_rank: int
    observability_rank: int
    expected_rank: int
    theta0_nonzero: bool
    n_measured: int
    n_regulated: int
    measured_ge_regulated: bool
    transmission_zeros: np.ndarray | None
    zeros_at_modes: tuple[complex, ...]
    n_free_gains: int | None = None
    M: int | None = None
    generic_gain_rank: int | None = None
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    fixed_modes_at_origin: int = 0

    @property
    def ok(self) -> bool:
        """True if every assumption holds (intended fixed modes at z = 0 included)."""
        return not self.problems


def _controllability(Phi: np.ndarray, Gamma: np.ndarray, eig: np.ndarray) -> tuple[int, int, str | None, bool]:
    """``(rank, fixed modes at z = 0, line, is_problem)`` of the controllability check.

    When all uncontrollable modes are at z = 0 the rank deficit is the number
    of intended fixed modes at the origin: a note, not a problem.  Otherwise
    the PBH test locates them (the eigenvalues λ with ``rank [λI − Φ, Γ] < nx``).
    """
    nx = Phi.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(Phi, k) @ Gamma for k in range(nx)])
    rc = _rank(ctrb)
    if rc == nx:
        return rc, 0, None, False
    # Every uncontrollable mode is at z = 0 iff Φ is nilpotent on the quotient by the
    # controllable subspace, i.e. Φ^nx maps into it (exact, unlike locating a multiple
    # eigenvalue at 0, which eigvals spreads by eps^(1/k)).
    if _rank(np.hstack([ctrb, np.linalg.matrix_power(Phi, nx)])) == rc:
        n_fixed = nx - rc
        modes = "mode" if n_fixed == 1 else f"{n_fixed} modes"
        return rc, n_fixed, f"controllability: rank {rc} < {nx}, {modes} at z = 0: {FIXED_MODE_OK}", False
    stuck = sorted(
        {
            complex(round(z.real, 9), round(z.imag, 9))
            for z in eig
            if _rank(np.hstack([z * np.eye(nx) - Phi, Gamma.astype(complex)])) < nx
        },
        key=abs,
    )
    where = ", ".join(f"{z.real:.4g}" if z.imag == 0 else f"{z:.4g}" for z in stuck)
    verdict = "stabilizable" if all(abs(z) < 1 for z in stuck) else "NOT stabilizable"
    line = (
        f"(Φ, Γ) is not controllable: rank {rc} < {nx}; uncontrollable mode(s) at z = {where} "
        f"({verdict}: each stays a closed-loop pole)"
    )
    return rc, 0, line, True


def _gain_equations(
    closed_loop: ClosedLoop, Phi: np.ndarray, Gamma: np.ndarray, fixed: int
) -> tuple[int, list[str], list[str]]:
    """Generic rank of the gain equations, with ``(problems, notes)``.

    ``fixed`` modes at z = 0 need no gain: ``M − fixed`` free gains and a
    generic rank of ``min(G, M − fixed)`` are what a well-posed problem has.
    """
    n_free, m_total = closed_loop.n_free, closed_loop.M
    problems: list[str] = []
    notes: list[str] = []
    movable = m_total - fixed
    if n_free < movable:
        problems.append(f"only {n_free} free gains for M={m_total} closed-loop coefficients")
    elif n_free < m_total:
        notes.append(f"free gains: {n_free} for M={m_total} coefficients, {fixed} fixed at z = 0: {FIXED_MODE_OK}")
    k = np.random.default_rng(0).normal(size=n_free)
    generic = _rank(unit_perturbation_jacobian(closed_loop, Phi, Gamma, k), 1e-10)
    if generic < min(n_free, movable):
        problems.append(f"gain equations have generic rank {generic} < {min(n_free, movable)} (fixed modes)")
    elif generic < min(n_free, m_total):
        notes.append(f"gain equations: generic rank {generic} < {min(n_free, m_total)}: {FIXED_MODE_OK}")
    return generic, problems, notes


def _zeros_at_modes(
    structure: ModelStructure,
    Phi: np.ndarray,
    Gamma: np.ndarray,
    Cm: np.ndarray,
    internal_model: InternalModel,
    mode_tol: float,
) -> tuple[np.ndarray | None, tuple[complex, ...]]:
    """Transmission zeros (square systems only, else None) and those at a reference mode."""
    if structure.n_outputs != structure.n_inputs:
        return None, ()
    zeros = transmission_zeros(Phi, Gamma, Cm)
    modes = internal_model.modes()
    at_modes = tuple(complex(z) for z in zeros if np.any(np.abs(modes - z) <= mode_tol) or not np.isfinite(z))
    return zeros, at_modes


def assumption_report(
    structure: ModelStructure,
    theta: Any,
    internal_model: InternalModel,
    closed_loop: ClosedLoop | None = None,
    *,
    mode_tol: float = 1e-6,
) -> AssumptionReport:
    """Check the ARSC assumptions for the estimate Θ.

    Parameters
    ----------
    structure : ModelStructure
        Model orders and delays.
    theta : array_like, shape (α, n_params)
        Estimate to check.
    internal_model : InternalModel
        Reference/disturbance modes (for the transmission-zero check).
    closed_loop : ClosedLoop, optional
        If given, also check that there are at least ``M`` free gains (less
        the fixed modes at z = 0) and that the gain equations have full rank
        at a generic (seeded random) gain vector.
    mode_tol : float, default 1e-6
        Distance below which a transmission zero counts as a reference mode.

    Returns
    -------
    AssumptionReport
    """
    Phi, Gamma, Cm = realize(structure, theta)
    nx = Phi.shape[0]
    problems: list[str] = []
    notes: list[str] = []
    eig = np.linalg.eigvals(Phi)
    rho = float(np.abs(eig).max())
    jury = jury_stable(charpoly(Phi))
    if not jury:
        problems.append(f"plant estimate is not stable (spectral radius {rho:.4g}, Jury test fails)")
    rc, fixed, line, is_problem = _controllability(Phi, Gamma, eig)
    if line is not None:
        (problems if is_problem else notes).append(line)
    ro = _rank(np.vstack([Cm @ np.linalg.matrix_power(Phi, k) for k in range(nx)]))
    if ro < nx:
        problems.append(f"(C_m, Φ) is not observable: rank {ro} < {nx}")
    _, B = split_theta(structure, theta)
    b0_nonzero = bool(np.any(B[0] != 0.0))
    if not b0_nonzero:
        problems.append("B0 (θ0) is zero: the input has no effect at the model delay")
    ge = structure.n_outputs >= structure.n_regulated
    if not ge:
        problems.append(f"fewer measured outputs ({structure.n_outputs}) than regulated ({structure.n_regulated})")
    zeros, at_modes = _zeros_at_modes(structure, Phi, Gamma, Cm, internal_model, mode_tol)
    if at_modes:
        problems.append(
            f"transmission zeros {at_modes} coincide with reference modes {internal_model.modes().tolist()}"
        )
    n_free = m_total = generic = None
    if closed_loop is not None:
        n_free, m_total = closed_loop.n_free, closed_loop.M
        generic, gain_problems, gain_notes = _gain_equations(closed_loop, Phi, Gamma, fixed)
        problems += gain_problems
        notes += gain_notes
    return AssumptionReport(
        spectral_radius=rho,
        jury_stable=jury,
        jury_agrees=bool(jury == (rho < 1.0)),
        controllability_rank=rc,
        observability_rank=ro,
        expected_rank=nx,
        theta0_nonzero=b0_nonzero,
        n_measured=structure.n_outputs,
        n_regulated=structure.n_regulated,
        measured_ge_regulated=ge,
        transmission_zeros=zeros,
        zeros_at_modes=at_modes,
        n_free_gains=n_free,
        M=m_total,
        generic_gain_rank=generic,
        problems=problems,
        notes=notes,
        fixed_modes_at_origin=fixed,
    )


def process_gain_mask(structure: ModelStructure, output: int) -> np.ndarray:
    """Parameters of ``output``'s row that multiply another output or an input (shape (n_params,)).

    For a cutting force these are the ones the depth of cut and the material scale together:
    everything but the force's own autoregressive coefficients.
    """
    mask = np.ones(structure.n_params, dtype=bool)
    for lag in range(structure.n):
        mask[lag * structure.n_outputs + output] = False
    return mask


def compensator_radius(closed_loop: ClosedLoop, gain_vector: Any) -> float:
    """Spectral radius of the stabilizing compensator's own matrix G0 (0 if it has no states).

    Above 1 the compensator is unstable by itself: once the drive saturates, the loop is
    open and the compensator's state runs away, which a saturating drive turns into a
    limit cycle.
    """
    if closed_loop.gains.s == 0:
        return 0.0
    G0 = closed_loop.gains.matrices(gain_vector)["G0"]
    return float(np.abs(np.linalg.eigvals(G0)).max())


def robust_radius(
    closed_loop: ClosedLoop, theta: Any, gain_vector: Any, *, gain_range: float, output: int | None = None
) -> float:
    """Largest closed-loop spectral radius when the true process gain is off by ±``gain_range``.

    The gains designed for Θ are kept; the plant's regulated row has its process-gain
    parameters (:func:`process_gain_mask`) scaled by ``1 − gain_range`` and ``1 + gain_range``.
    Below 1: the loop survives that much model error until the estimator catches up.
    """
    st = closed_loop.structure
    th = np.array(theta, dtype=float)
    row = st.regulated[0] if output is None else output
    mask = process_gain_mask(st, row)
    worst = 0.0
    for scale in (1.0 - gain_range, 1.0 + gain_range):
        t = th.copy()
        t[row, mask] *= scale
        A = closed_loop.assemble_theta(t, gain_vector)
        rho = float(np.abs(np.linalg.eigvals(A)).max())
        if not np.isfinite(rho):
            return float("inf")
        worst = max(worst, rho)
    return worst
