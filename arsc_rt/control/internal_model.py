"""Internal model of the reference and disturbance modes (the servo compensator).

The mode polynomial is ``μ^p + δ_p μ^(p-1) + … + δ_1`` and ``C`` is its
companion matrix in the form of 001 eq. 10 (ones on the superdiagonal, last row
``[-δ_1 … -δ_p]``).  The servo compensator is
``η(t+1) = C* η(t) + B* (y(t) − y_r(t))`` with one copy of ``(C, b)`` per
regulated output (docs/arsc.md §4).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .charpoly import poly_from_roots
from .errors import DimensionError, InvalidParameterError

__all__ = ["InternalModel"]


def _companion(coeffs: np.ndarray) -> np.ndarray:
    p = coeffs.size - 1
    c = np.zeros((p, p))
    if p > 1:
        c[:-1, 1:] = np.eye(p - 1)
    # Last row [-δ_1, …, -δ_p]; coeffs is [1, δ_p, …, δ_1].
    c[-1, :] = -coeffs[:0:-1]
    return c


def _controllable(c: np.ndarray, b: np.ndarray) -> bool:
    p = c.shape[0]
    krylov = np.empty((p, p))
    v = b.copy()
    for k in range(p):
        krylov[:, k] = v
        v = c @ v
    sv = np.linalg.svd(krylov, compute_uv=False)
    return bool(sv[-1] > 1e-9 * max(1.0, sv[0]))


@dataclass(frozen=True)
class InternalModel:
    """Modes of the reference/disturbance signals that are tracked or rejected exactly.

    Parameters
    ----------
    coeffs : tuple of float
        Monic mode polynomial ``[1, δ_p, …, δ_1]`` (highest power first).
    input_vector : tuple of float
        ``b`` of one compensator copy, ``η_i(t+1) = C η_i(t) + b e_i(t)``.

    Notes
    -----
    Use the constructors.  ``(C, b)`` must be controllable, otherwise the
    servo states cannot be stabilized and the closed loop has fixed modes on
    the reference modes; construction checks it.

    The default ``b`` of :meth:`from_polynomial` is the last unit vector
    ``e_p``.  For the companion form of 001 eq. 10 the left eigenvector of a
    root λ is the coefficient vector of ``χ(μ)/(μ − λ)``, whose last entry is 1,
    so ``e_p`` is never orthogonal to it: ``(C, e_p)`` is controllable for every
    monic polynomial, repeated roots included.  ``b = ones`` (the seeds' choice
    for the sinusoid, kept by :meth:`sinusoid`) gives ``wᵀb = χ(1)/(1 − λ)``,
    which vanishes as soon as ``μ = 1`` is a root beside another mode (e.g. a
    constant plus a sinusoid), so it is not a safe general default.
    """

    coeffs: tuple[float, ...]
    input_vector: tuple[float, ...]

    def __post_init__(self) -> None:
        c = np.asarray(self.coeffs, dtype=float).ravel()
        if c.size < 2:
            raise InvalidParameterError(f"mode polynomial must have degree >= 1; got coefficients {c.tolist()}")
        if not np.all(np.isfinite(c)):
            raise InvalidParameterError(f"mode polynomial coefficients must be finite; got {c.tolist()}")
        if c[0] != 1.0:
            raise InvalidParameterError(f"mode polynomial must be monic (leading 1); got leading {c[0]!r}")
        b = np.asarray(self.input_vector, dtype=float).ravel()
        if b.size != c.size - 1:
            raise DimensionError(f"input_vector has {b.size} entries; expected p={c.size - 1}")
        if not _controllable(_companion(c), b):
            raise InvalidParameterError(
                f"(C, b) is not controllable for modes {np.roots(c).tolist()} and b={b.tolist()}"
            )
        object.__setattr__(self, "coeffs", tuple(float(x) for x in c))
        object.__setattr__(self, "input_vector", tuple(float(x) for x in b))

    @classmethod
    def constant(cls) -> InternalModel:
        """Constant references and step disturbances: ``C* = [1]``, ``B* = [1]`` (000 eq. 7)."""
        return cls((1.0, -1.0), (1.0,))

    @classmethod
    def sinusoid(cls, omega_rad_per_sample: float) -> InternalModel:
        """Sinusoid of ``Ω·T`` rad per sample: ``C = [[0, 1], [−1, 2cos ΩT]]``, ``b = [1, 1]ᵀ`` (001 eq. 52).

        Parameters
        ----------
        omega_rad_per_sample : float
            Angular frequency times the sampling period, in ``(0, π]``.
        """
        w = float(omega_rad_per_sample)
        if not (0.0 < w <= math.pi):
            raise InvalidParameterError(f"omega_rad_per_sample must be in (0, π]; got {w}")
        return cls((1.0, -2.0 * math.cos(w), 1.0), (1.0, 1.0))

    @classmethod
    def from_polynomial(cls, coeffs: Sequence[float], input_vector: Sequence[float] | None = None) -> InternalModel:
        """Internal model from a monic polynomial ``[1, δ_p, …, δ_1]``.

        Parameters
        ----------
        coeffs : sequence of float
            Monic polynomial, highest power first.
        input_vector : sequence of float, optional
            ``b``; default ``e_p`` (always controllable, see the class notes).
        """
        c = np.asarray(coeffs, dtype=float).ravel()
        if input_vector is None:
            b = np.zeros(max(c.size - 1, 0))
            if b.size:
                b[-1] = 1.0
        else:
            b = np.asarray(input_vector, dtype=float).ravel()
        return cls(tuple(c.tolist()), tuple(b.tolist()))

    @classmethod
    def from_modes(cls, roots: Sequence[complex], input_vector: Sequence[float] | None = None) -> InternalModel:
        """Internal model from its modes (complex modes must come in conjugate pairs)."""
        return cls.from_polynomial(poly_from_roots(roots).tolist(), input_vector)

    @property
    def order(self) -> int:
        """p, the degree of the mode polynomial."""
        return len(self.coeffs) - 1

    def modes(self) -> np.ndarray:
        """Roots of the mode polynomial."""
        return np.roots(np.asarray(self.coeffs))

    def companion(self) -> np.ndarray:
        """The p × p companion matrix ``C`` of 001 eq. 10."""
        return _companion(np.asarray(self.coeffs))

    def compensator(self, n_regulated: int) -> tuple[np.ndarray, np.ndarray]:
        """Block-diagonal servo compensator for ``r`` regulated outputs.

        Parameters
        ----------
        n_regulated : int
            r, the number of regulated outputs.

        Returns
        -------
        Cstar : ndarray, shape (p·r, p·r)
            ``blockdiag(C, …, C)``.
        Bstar : ndarray, shape (p·r, r)
            ``blockdiag(b, …, b)``; column ``i`` feeds the error of regulated output ``i``.
        """
        r = int(n_regulated)
        if r < 1:
            raise DimensionError(f"n_regulated is {r}; expected at least 1")
        p = self.order
        c = self.companion()
        b = np.asarray(self.input_vector)
        c_star = np.zeros((p * r, p * r))
        b_star = np.zeros((p * r, r))
        for i in range(r):
            c_star[i * p : (i + 1) * p, i * p : (i + 1) * p] = c
            b_star[i * p : (i + 1) * p, i] = b
        return c_star, b_star

    def contains(self, z: complex, tol: float = 1e-6) -> bool:
        """True if ``z`` is within ``tol`` of a mode."""
        return bool(np.any(np.abs(self.modes() - complex(z)) <= tol))

    def describe(self) -> dict[str, Any]:
        """Plain-data description (coefficients and input vector)."""
        return {"coeffs": list(self.coeffs), "input_vector": list(self.input_vector)}
