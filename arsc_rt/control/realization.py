"""Block observable canonical realization of the design model (docs/arsc.md §3).

With ``N = max(n, d_total + m)``, ``Bt_k = B_(k-d_total)`` for
``k ∈ [d_total, d_total+m]`` (zero otherwise) and ``A_k = 0`` for ``k > n``::

    x_1(t+1) = -A_N y(t) + Bt_N u(t)
    x_j(t+1) = x_(j-1)(t) - A_(N-j+1) y(t) + Bt_(N-j+1) u(t)     j = 2..N
    y(t)     = x_N(t)

so ``Φ = [[0 … 0 -A_N], [I 0 … -A_(N-1)], …, [0 … I -A_1]]``,
``Γ = [Bt_N; …; Bt_1]`` and ``C_m = [0 … 0 I]``.  ``u`` is the *computed* input,
so the computational delay is part of ``d_total``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import DimensionError
from .model import ModelStructure

__all__ = ["output_matrix", "realize", "split_theta", "theta_from_matrices"]


def split_theta(structure: ModelStructure, theta: Any) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Split Θ into the model matrices.

    Parameters
    ----------
    structure : ModelStructure
        Model orders.
    theta : array_like, shape (α, n_params)
        Row ``i`` is row ``i`` of ``[-A1 … -An, B0 … Bm]``.

    Returns
    -------
    A : list of ndarray
        ``[A1, …, An]`` (with their own sign, each α × α).
    B : list of ndarray
        ``[B0, …, Bm]`` (each α × β).
    """
    th = structure.check_theta(theta)
    a, b, n = structure.n_outputs, structure.n_inputs, structure.n
    A = [-th[:, k * a : (k + 1) * a] for k in range(n)]
    B = [th[:, n * a + j * b : n * a + (j + 1) * b].copy() for j in range(structure.m + 1)]
    return A, B


def theta_from_matrices(structure: ModelStructure, A: Sequence[Any], B: Sequence[Any]) -> np.ndarray:
    """Build Θ from ``A = [A1 … An]`` and ``B = [B0 … Bm]`` (inverse of :func:`split_theta`)."""
    a, b = structure.n_outputs, structure.n_inputs
    if len(A) != structure.n:
        raise DimensionError(f"A has {len(A)} matrices; expected n={structure.n}")
    if len(B) != structure.m + 1:
        raise DimensionError(f"B has {len(B)} matrices; expected m+1={structure.m + 1}")
    blocks = []
    for k, Ak in enumerate(A, start=1):
        arr = np.asarray(Ak, dtype=float).reshape(a, -1) if np.ndim(Ak) < 2 else np.asarray(Ak, dtype=float)
        if arr.shape != (a, a):
            raise DimensionError(f"A{k} has shape {arr.shape}; expected (α, α)=({a}, {a})")
        blocks.append(-arr)
    for j, Bj in enumerate(B):
        arr = np.asarray(Bj, dtype=float).reshape(a, -1) if np.ndim(Bj) < 2 else np.asarray(Bj, dtype=float)
        if arr.shape != (a, b):
            raise DimensionError(f"B{j} has shape {arr.shape}; expected (α, β)=({a}, {b})")
        blocks.append(arr)
    return np.hstack(blocks)


def output_matrix(structure: ModelStructure) -> np.ndarray:
    """Return ``C_m = [0 … 0 I]`` (α × α·N)."""
    a = structure.n_outputs
    c_m = np.zeros((a, structure.n_states))
    c_m[:, -a:] = np.eye(a)
    return c_m


def realize(structure: ModelStructure, theta: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Realize Θ in block observable canonical form.

    Parameters
    ----------
    structure : ModelStructure
        Orders and delays; the realization uses ``d_total = d + comp_delay``.
    theta : array_like, shape (α, n_params)
        Model parameters.

    Returns
    -------
    Phi : ndarray, shape (α·N, α·N)
    Gamma : ndarray, shape (α·N, β)
    Cm : ndarray, shape (α, α·N)

    Examples
    --------
    Robot (001 eq. 48): ``Φ = [[0, -φ2], [1, -φ1]]``, ``Γ = [θ0, 0]ᵀ``.

    >>> s = ModelStructure(1, 1, n=2)
    >>> Phi, Gamma, Cm = realize(s, [[1.89, -0.88, 0.35]])
    >>> Phi.tolist(), Gamma.ravel().tolist()
    ([[0.0, -0.88], [1.0, 1.89]], [0.35, 0.0])
    """
    th = structure.check_theta(theta)
    a, b, n, N = structure.n_outputs, structure.n_inputs, structure.n, structure.N
    nx = a * N
    phi = np.zeros((nx, nx))
    if N > 1:
        phi[a:, :-a] = np.eye(nx - a)
    # Block row j (0-based) holds -A_(N-j); Θ stores -A_k in columns (k-1)α … kα.
    for k in range(1, n + 1):
        j = N - k
        phi[j * a : (j + 1) * a, -a:] = th[:, (k - 1) * a : k * a]
    gamma = np.zeros((nx, b))
    d_total = structure.d_total
    for jb in range(structure.m + 1):
        j = N - (d_total + jb)
        gamma[j * a : (j + 1) * a, :] = th[:, n * a + jb * b : n * a + (jb + 1) * b]
    return phi, gamma, output_matrix(structure)
