"""Characteristic polynomial coefficients, fast and reference.

All functions return the coefficients ``[1, d1, …, dM]`` of
``det(μI − A) = μ^M + d1 μ^(M-1) + … + dM`` (highest power first, the numpy
``poly`` convention).

The fast method is Faddeev–LeVerrier written through power sums: the powers of
``Â = A / σ`` (σ a power of two with ``‖Â‖∞ ≤ 1``, so the scaling is exact and
the powers stay bounded) are built by repeated doubling with batched matmul,
their traces give the power sums ``p_k`` and Newton's identities give the
coefficients, ``d_k = σ^k d̂_k``.  The same powers give the adjugate
``adj(μI − A) = Σ_k μ^(M-1-k) B_k`` with ``B_k = Σ_{j≤k} d_j A^(k-j)``, which is
what :func:`charpoly_jacobian` uses: for a rank-one change ``A + u e_cᵀ``

    det(μI − A − u e_cᵀ) = det(μI − A) − e_cᵀ adj(μI − A) u,

an exact polynomial identity, so the coefficient change is
``−e_cᵀ B_k u`` for ``d_(k+1)`` with no linearization error.

The gain solver's hot path (:class:`PowerWorkspace`, :func:`stack_jacobian`)
is the same method arranged for the fewest numpy calls: a 2-D power stack,
owned by the :class:`~arsc_rt.control.structure.ClosedLoop`, whose row blocks
are written by plain ``dot`` calls into views made once, no σ scaling (exact,
so the same bits, with the scaled :func:`charpoly_with_powers` as the
fallback when a power overflows), and Newton's identities in Python floats
(:func:`newton_identities`).  Everything here is public numpy; nothing is
cached between calls (see docs/arsc.md, "Numerics").
"""

from __future__ import annotations

import math
import threading
from itertools import combinations
from typing import Any, NamedTuple

import numpy as np

from .errors import DimensionError, PoleError

__all__ = [
    "PowerStack",
    "PowerWorkspace",
    "charpoly",
    "charpoly_batch",
    "charpoly_jacobian",
    "charpoly_minors",
    "charpoly_with_powers",
    "gather_index",
    "newton_identities",
    "poly_from_roots",
    "rank_one_jacobian",
    "stack_jacobian",
    "toeplitz_index",
]


def _check_square_stack(As: np.ndarray, name: str) -> None:
    if As.ndim < 2 or As.shape[-1] != As.shape[-2]:
        raise DimensionError(f"{name} has shape {As.shape}; expected square matrices (…, M, M)")


def toeplitz_index(M: int) -> np.ndarray:
    """Index matrix ``idx[k, i] = k - i`` for ``i ≤ k`` and ``M`` (a zero slot) otherwise."""
    k = np.arange(M)[:, None]
    i = np.arange(M)[None, :]
    idx = np.where(i <= k, k - i, M)
    idx.setflags(write=False)
    return idx


def newton_identities(p: list[float]) -> list[float]:
    """Newton's identities in Python floats: ``[p_1, …, p_M]`` ↦ ``[1, d_1, …, d_M]``.

    ``d_k = −(p_k + d_1 p_(k-1) + … + d_(k-1) p_1) / k``, summed left to right
    (cheaper than numpy calls for M ≲ 16).
    """
    ch = [1.0]
    for k in range(1, len(p) + 1):
        acc = p[k - 1]  # p_k, then + d_1 p_(k-1) + … in that order
        for j in range(1, k):
            acc += ch[j] * p[k - 1 - j]
        ch.append(-acc / k)
    return ch


def _power_of_two_scale(norms: np.ndarray) -> np.ndarray:
    """Return 2**ceil(log2(norm)) (1 where the norm is 0 or not finite)."""
    safe = np.where(np.isfinite(norms) & (norms > 0.0), norms, 1.0)
    return np.exp2(np.ceil(np.log2(safe)))


def _powers(Ah: np.ndarray, top: int) -> np.ndarray:
    """Stack ``[I, Â, Â², …, Â^top]`` along axis -3 using doubling (log2(top) matmuls)."""
    M = Ah.shape[-1]
    S = np.empty(Ah.shape[:-2] + (top + 1, M, M))
    S[..., 0, :, :] = np.eye(M)
    if top >= 1:
        S[..., 1, :, :] = Ah
    filled = 1
    while filled < top:
        k = min(filled, top - filled)
        # Â^(filled+i) = Â^i · Â^filled for i = 1..k, all in one batched matmul.
        np.matmul(
            S[..., 1 : 1 + k, :, :], S[..., filled : filled + 1, :, :], out=S[..., filled + 1 : filled + 1 + k, :, :]
        )
        filled += k
    return S


def _newton_identities(p: np.ndarray) -> np.ndarray:
    """Coefficients from power sums; ``p[..., i] = tr(A^(i+1))``, returns ``[..., M+1]``."""
    M = p.shape[-1]
    c = np.zeros(p.shape[:-1] + (M + 1,))
    c[..., 0] = 1.0
    for k in range(1, M + 1):
        c[..., k] = -np.sum(c[..., :k] * p[..., k - 1 :: -1], axis=-1) / k
    return c


def charpoly_batch(As: Any) -> np.ndarray:
    """Characteristic polynomial coefficients of a stack of matrices.

    Parameters
    ----------
    As : array_like, shape (B, M, M)
        Stack of square matrices (any leading batch shape is accepted).

    Returns
    -------
    ndarray, shape (B, M+1)
        ``[1, d1, …, dM]`` per matrix.
    """
    A = np.asarray(As, dtype=float)
    _check_square_stack(A, "As")
    M = A.shape[-1]
    if M == 0:
        return np.ones(A.shape[:-2] + (1,))
    sigma = _power_of_two_scale(np.abs(A).sum(axis=-1).max(axis=-1))
    Ah = A / sigma[..., None, None]
    S = _powers(Ah, M)
    p = np.trace(S[..., 1:, :, :], axis1=-2, axis2=-1)
    c = _newton_identities(p)
    c *= sigma[..., None] ** np.arange(M + 1)
    return c


def charpoly(A: Any) -> np.ndarray:
    """Characteristic polynomial coefficients ``[1, d1, …, dM]`` of one square matrix (fast)."""
    arr = np.asarray(A, dtype=float)
    if arr.ndim != 2:
        raise DimensionError(f"A has {arr.ndim} dimensions; expected a square 2-D matrix")
    return charpoly_batch(arr[None])[0]


def charpoly_minors(A: Any) -> np.ndarray:
    """Reference coefficients by Theorem 2.1 of 001: ``d_k = (−1)^k Σ`` principal k×k minors.

    The cost grows as ``2^M`` determinants; use it to check the fast methods.
    """
    arr = np.asarray(A, dtype=float)
    if arr.ndim != 2:
        raise DimensionError(f"A has {arr.ndim} dimensions; expected a square 2-D matrix")
    _check_square_stack(arr, "A")
    M = arr.shape[0]
    c = np.zeros(M + 1)
    c[0] = 1.0
    for k in range(1, M + 1):
        idx = np.array(list(combinations(range(M), k)))
        minors = arr[idx[:, :, None], idx[:, None, :]]
        c[k] = (-1.0) ** k * float(np.sum(np.linalg.det(minors)))
    return c


class PowerStack(NamedTuple):
    """Scaled powers ``[I, Â, …, Â^M]`` with ``A = σ Â`` and the scaled coefficients of ``Â``."""

    powers: np.ndarray
    scaled_coeffs: list[float]
    scale: np.ndarray


def charpoly_with_powers(A: np.ndarray) -> tuple[np.ndarray, PowerStack]:
    """Coefficients of one matrix, keeping the power stack for :func:`rank_one_jacobian`.

    About eight numpy calls for any ``M``: doubling matmuls for the powers of
    ``Â``, one strided sum for the power sums, Newton's identities in floats.

    Parameters
    ----------
    A : ndarray, shape (M, M)
        The matrix (float64).

    Returns
    -------
    coeffs : ndarray, shape (M+1,)
        ``[1, d1, …, dM]``.
    powers : PowerStack
        Reusable intermediate results.
    """
    M = A.shape[0]
    # σ = 2^e ≥ ‖A‖∞ (submultiplicative): exact scaling that keeps every entry of every
    # power of Â bounded by 1.  (The ∞-norm, unlike ‖A‖_F through Σa², does not overflow
    # for entries above 1e154; this is the fallback of the hot path for exactly such A.)
    norm = float(np.abs(A).sum(axis=1).max()) if M else 0.0
    e = math.frexp(norm)[1] if 0.0 < norm < math.inf else 0
    sigma = math.ldexp(1.0, e)
    S = np.empty((M + 1, M, M))
    S[0] = np.eye(M)
    np.multiply(A, 1.0 / sigma, out=S[1])
    filled = 1
    while filled < M:
        k = min(filled, M - filled)
        np.matmul(S[1 : 1 + k], S[filled], out=S[filled + 1 : filled + 1 + k])
        filled += k
    p = S.reshape(M + 1, M * M)[1:, :: M + 1].sum(axis=1).tolist()
    ch = newton_identities(p)
    scale = sigma ** np.arange(M + 1, dtype=float)
    # d_k = σ^k d̂_k, exact, without forming σ^k (which can overflow when d_k does not).
    coeffs = np.array([math.ldexp(c, e * k) for k, c in enumerate(ch)])
    return coeffs, PowerStack(S, ch, scale)


def rank_one_jacobian(powers: PowerStack, columns: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Exact coefficient change for unit rank-one perturbations ``A + u_g e_(c_g)ᵀ``.

    Parameters
    ----------
    powers : PowerStack
        From :func:`charpoly_with_powers` of ``A``.
    columns : ndarray of int, shape (G,)
        Column ``c_g`` touched by perturbation ``g``.
    vectors : ndarray, shape (M, G)
        Column ``g`` is the vector ``u_g``.

    Returns
    -------
    ndarray, shape (M, G)
        ``J[k-1, g] = d_k(A + u_g e_(c_g)ᵀ) − d_k(A) = −σ^(k-1) e_(c_g)ᵀ B̂_(k-1) u_g``.
    """
    S, ch, scale = powers
    M = S.shape[1]
    # W[i, g] = e_(c_g)ᵀ Â^i u_g for i = 0..M-1, one batched matmul and one gather.
    W = np.matmul(S[:M], vectors)[:, columns, np.arange(vectors.shape[1])]
    ext = np.array(ch[:M] + [0.0])
    J = ext[toeplitz_index(M)] @ W
    J *= -scale[:M, None]
    return J


class PowerWorkspace:
    """Work arrays of the hot-path coefficient evaluation for one ``M``.

    ``S`` has shape ((M+1)·M, M), rows ``iM … iM+M-1`` for ``A^i``, ``I`` in the
    first block (never overwritten); the caller writes ``vec(A)`` into
    ``A_flat`` and calls :meth:`coefficients`, which fills in ``A², …, A^M`` by
    doubling (``⌈log2 M⌉`` dots, ``[A^(f+1) … A^(f+k)] = [A … A^k] A^f``: row
    blocks of a 2-D array are contiguous 2-D views, so each is a plain 2-D
    ``dot`` into a view made once here), gets the power sums
    ``p_k = vec(A^k)·vec(I)`` in one more dot and the coefficients by
    :func:`newton_identities`.

    No σ scaling: scaling by a power of two is exact, so it would give the
    same bits unless a power overflows; then (non-finite power sums)
    :meth:`coefficients` returns None and the caller uses the scaled
    :func:`charpoly_with_powers`.  The arrays are overwritten by the next
    evaluation, so one user at a time: a :class:`ClosedLoop` owns one and
    lends it through :meth:`try_acquire` / :meth:`release` (a caller that
    does not get it builds a private one).
    """

    __slots__ = ("A", "A_flat", "M", "S", "_lock", "eye", "head", "steps", "toeplitz", "trace_rows")

    def __init__(self, M: int) -> None:
        self.M = M
        self._lock = threading.Lock()
        S = np.zeros(((M + 1) * M, M))
        S[:M] = np.eye(M)
        self.S = S
        self.A = S[M : 2 * M]
        self.A_flat = self.A.reshape(M * M)
        self.head = S[: M * M]  # [I; A; …; A^(M-1)]
        steps = []
        filled = 1
        while filled < M:
            k = min(filled, M - filled)
            source, factor = S[M : (1 + k) * M], S[filled * M : (filled + 1) * M]
            steps.append((source, factor, S[(filled + 1) * M : (filled + 1 + k) * M]))
            filled += k
        self.steps = tuple(steps)
        self.trace_rows = S[M:].reshape(M, M * M)
        self.eye = np.eye(M).reshape(-1)
        self.toeplitz = toeplitz_index(M)

    def __reduce__(self) -> tuple[type[PowerWorkspace], tuple[int]]:
        # Scratch arrays and a lock: a copy (pickle, deepcopy) is a fresh workspace.
        return PowerWorkspace, (self.M,)

    def try_acquire(self) -> bool:
        """Take the arrays for one solve; False if another solve holds them (never blocks)."""
        return self._lock.acquire(blocking=False)

    def release(self) -> None:
        """Give the arrays back (after :meth:`try_acquire` returned True)."""
        self._lock.release()

    @property
    def busy(self) -> bool:
        """True while a solve holds the arrays."""
        return self._lock.locked()

    def coefficients(self) -> list[float] | None:
        """``[1, d1, …, dM]`` of the matrix in ``A`` (None if a power overflowed)."""
        for a, b, out in self.steps:
            a.dot(b, out)
        p = self.trace_rows.dot(self.eye).tolist()
        if not math.isfinite(sum(p)):
            return None
        return newton_identities(p)


def gather_index(M: int, columns: Any) -> np.ndarray:
    """Flat indices of ``W[i, g] = e_(c_g)ᵀ A^i u_g`` in ``[I; A; …; A^(M-1)]·U`` (for :func:`stack_jacobian`)."""
    cols = np.asarray(columns, dtype=int)
    G = cols.size
    idx = (np.arange(M)[:, None] * M + cols[None, :]) * G + np.arange(G)[None, :]
    idx.setflags(write=False)
    return idx


def stack_jacobian(ws: PowerWorkspace, coeffs: list[float], gather: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """``−J`` of :func:`rank_one_jacobian`, from the unscaled powers of a :class:`PowerWorkspace`.

    ``ws.head`` is ``[I; A; …; A^(M-1)]`` (shape (M·M, M)), so
    ``W[i, g] = e_(c_g)ᵀ A^i u_g`` is one dot ``head · U`` and one gather
    (``gather`` from :func:`gather_index`), and
    ``−J[k-1, g] = Σ_(i<k) d_(k-1-i) W[i, g]`` is one Toeplitz dot.  The sign
    is left to the caller (the solver flips its right-hand side instead).
    """
    M = ws.M
    W = ws.head.dot(vectors).take(gather)
    ext = coeffs[:M]
    ext.append(0.0)
    return np.array(ext).take(ws.toeplitz).dot(W)


def charpoly_jacobian(A: np.ndarray, columns: np.ndarray, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients of ``A`` and their exact change under unit rank-one perturbations.

    Parameters
    ----------
    A : ndarray, shape (M, M)
        The matrix (float64).
    columns : ndarray of int, shape (G,)
        Column ``c_g`` touched by perturbation ``g``.
    vectors : ndarray, shape (M, G)
        Column ``g`` is the vector ``u_g`` of perturbation ``g``.

    Returns
    -------
    coeffs : ndarray, shape (M+1,)
        ``[1, d1, …, dM]`` of ``A``.
    J : ndarray, shape (M, G)
        ``J[k-1, g] = d_k(A + u_g e_(c_g)ᵀ) − d_k(A)``, exact because the
        coefficients are affine in each rank-one term (see the module notes).
    """
    coeffs, powers = charpoly_with_powers(np.asarray(A, dtype=float))
    return coeffs, rank_one_jacobian(powers, np.asarray(columns, dtype=int), np.asarray(vectors, dtype=float))


def poly_from_roots(roots: Any, *, tol: float = 1e-9) -> np.ndarray:
    """Real monic polynomial ``Π(μ − r_i)`` from roots whose complex members pair.

    Parameters
    ----------
    roots : array_like of complex
        Roots; each complex root needs its conjugate in the list.
    tol : float, default 1e-9
        Relative tolerance for "real" and for matching conjugates.

    Returns
    -------
    ndarray, shape (len(roots)+1,)
        ``[1, c1, …]`` built from real linear and quadratic factors.

    Raises
    ------
    PoleError
        If a root is not finite or a complex root has no conjugate partner.
    """
    r = np.atleast_1d(np.asarray(roots, dtype=complex)).ravel()
    if not np.all(np.isfinite(r)):
        raise PoleError(f"roots must be finite; got {r.tolist()}")
    coeffs = np.array([1.0])
    upper = []
    lower = []
    for z in r:
        if abs(z.imag) <= tol * max(1.0, abs(z)):
            coeffs = np.convolve(coeffs, [1.0, -z.real])
        elif z.imag > 0:
            upper.append(z)
        else:
            lower.append(z)
    for z in upper:
        if not lower:
            raise PoleError(f"complex root {z:.6g} has no conjugate partner")
        dist = [abs(w - np.conj(z)) for w in lower]
        best = int(np.argmin(dist))
        if dist[best] > tol * max(1.0, abs(z)):
            raise PoleError(f"complex root {z:.6g} has no conjugate partner (closest {lower[best]:.6g})")
        w = lower.pop(best)
        zm = 0.5 * (z + np.conj(w))
        coeffs = np.convolve(coeffs, [1.0, -2.0 * zm.real, abs(zm) ** 2])
    if lower:
        raise PoleError(f"complex root {lower[0]:.6g} has no conjugate partner")
    return coeffs
