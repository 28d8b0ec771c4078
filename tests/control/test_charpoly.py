"""Acceptance point 6: fast characteristic polynomial versus the principal-minor sum."""

from __future__ import annotations

import numpy as np
import pytest

from arsc_rt.control import (
    PoleError,
    charpoly,
    charpoly_batch,
    charpoly_minors,
    jury_stable,
    poly_from_roots,
)


@pytest.mark.parametrize("M", [7, 12])
def test_fast_matches_minors(M: int) -> None:
    rng = np.random.default_rng(M)
    for _ in range(10):
        A = rng.normal(size=(M, M)) / np.sqrt(M)
        fast = charpoly(A)
        ref = charpoly_minors(A)
        # Entries ~N(0,1)/√M give coefficients of order 1, so an absolute tolerance is relative to their scale.
        scale = max(1.0, np.abs(ref).max())
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-10 * scale)


def test_batch_matches_single_and_numpy_on_large_entries() -> None:
    rng = np.random.default_rng(1)
    As = rng.normal(scale=30.0, size=(6, 7, 7))
    batch = charpoly_batch(As)
    for A, c in zip(As, batch, strict=True):
        ref = charpoly_minors(A)
        np.testing.assert_allclose(c, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
        np.testing.assert_array_equal(charpoly(A), c)


def test_known_polynomials() -> None:
    np.testing.assert_allclose(charpoly(np.diag([1.0, 2.0, 3.0])), [1, -6, 11, -6])
    np.testing.assert_allclose(charpoly(np.zeros((3, 3))), [1, 0, 0, 0])
    assert charpoly(np.zeros((0, 0))).tolist() == [1.0]


def test_poly_from_roots_pairs_conjugates() -> None:
    z = 0.5 * np.exp(0.7j)
    np.testing.assert_allclose(poly_from_roots([0.1, z, np.conj(z)]), np.real(np.poly([0.1, z, np.conj(z)])))
    with pytest.raises(PoleError, match="conjugate"):
        poly_from_roots([z, 0.3])
    with pytest.raises(PoleError, match="finite"):
        poly_from_roots([np.nan])


def test_jury_agrees_with_roots() -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        roots = rng.uniform(0.2, 1.3, size=4) * np.exp(1j * rng.uniform(0, np.pi, size=4))
        coeffs = poly_from_roots(np.r_[roots, np.conj(roots)])
        assert jury_stable(coeffs) == bool(np.abs(roots).max() < 1.0)
    assert not jury_stable([1.0, -1.0])  # root on the unit circle
