"""Recursive least squares with dead zone, covariance reset, forgetting and masks.

Per output ``i`` (001 eq. 37–38, docs/arsc.md "Estimation")::

    e = y_i − φᵀθ_i ;  s = λ_i + φᵀ P_i φ
    if e²/s > δ²:  θ_i += P_i φ e / s ;  P_i = (P_i − P_i φ φᵀ P_i / s) / λ_i

with λ_i = 1 in the seeds.  All outputs share φ, so the α covariances and
estimates are one stack ``Z`` of shape ``(α, p+1, p)``, ``Z_i = [P_i; θ_iᵀ]``
(the one layout of the estimator), updated with batched numpy in about a
dozen calls: ``v_i = Z_i φ = [Pφ; φᵀθ_i]`` gives the gain direction and the
prediction at once, and with ``u_i = [Pφ; −e] / √s`` the whole update is the
rank-one downdate ``Z_i ← Z_i − u_i (Pφ/√s)ᵀ``, i.e. ``P − w wᵀ`` with
``w = Pφ/√s`` (exactly symmetric in floating point, ``w_j w_k == w_k w_j``)
and ``θ + (e/√s) w = θ + Pφ e / s``.  Positive definiteness is checked on the
diagonal after every update (an output whose covariance lost it is reset to
``I/k0``) and the trace is bounded.  A parameter that is not adapted (mask
False) has a zero row and column in ``P_i``: its gain is exactly zero, so it
keeps its initial value, and its contribution is still part of the
prediction ``φᵀθ_i`` (the same as subtracting it from ``y_i`` and running RLS
over the adapted subset only).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import DimensionError, InvalidParameterError
from .model import ModelStructure

__all__ = ["RLSEstimator", "RLSUpdate"]


@dataclass(frozen=True)
class RLSUpdate:
    """Outcome of one estimator sample.

    Attributes
    ----------
    updated : ndarray of bool, shape (α,)
        Outputs whose θ and P changed (dead zone passed).
    errors : ndarray, shape (α,)
        A-priori prediction errors ``y − φᵀθ`` (NaN if rejected).
    rejected : bool
        True if the sample had NaN/inf and was ignored.
    reset : bool
        True if the covariance was reset after this sample.
    """

    updated: np.ndarray
    errors: np.ndarray
    rejected: bool
    reset: bool = False


def _check_scalars(dead_zone: float, k0: float, reset_period: int, trace_max: float) -> None:
    if not (math.isfinite(dead_zone) and dead_zone >= 0):
        raise InvalidParameterError(f"dead_zone must be >= 0; got {dead_zone!r}")
    if not (math.isfinite(k0) and k0 > 0):
        raise InvalidParameterError(f"k0 must be > 0; got {k0!r}")
    if isinstance(reset_period, bool) or int(reset_period) != reset_period or reset_period < 0:
        raise InvalidParameterError(f"reset_period must be a non-negative integer; got {reset_period!r}")
    if not (trace_max > 0 and math.isfinite(trace_max)):
        raise InvalidParameterError(f"trace_max must be > 0; got {trace_max!r}")


def _forgetting_factors(forgetting: float | Sequence[float], a: int) -> np.ndarray:
    """λ per output, checked to be in (0, 1]."""
    lam = np.asarray(forgetting, dtype=float)
    lam = np.full(a, float(lam)) if lam.ndim == 0 else lam.ravel()
    if lam.size != a:
        raise DimensionError(f"forgetting has {lam.size} entries; expected α={a}")
    if np.any(~(lam > 0)) or np.any(lam > 1):
        raise InvalidParameterError(f"forgetting factors must be in (0, 1]; got {lam.tolist()}")
    return lam


def _adapt_mask(adapt_mask: Any, a: int, p: int) -> np.ndarray:
    """The adaptation mask as a fresh bool array of shape (α, p) (all True if None)."""
    if adapt_mask is None:
        return np.ones((a, p), dtype=bool)
    mask = np.asarray(adapt_mask, dtype=bool)
    if mask.shape != (a, p):
        raise DimensionError(f"adapt_mask has shape {mask.shape}; expected (α, n_params)=({a}, {p})")
    return mask.copy()


def _initial_covariance(
    mask: np.ndarray, adapt_directions: Sequence[Any] | None, k0: float
) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """``(mask, P0, projectors)``: ``P0_i = diag(mask_i) / k0``, or ``Σ d̂ d̂ᵀ / k0`` where
    directions are given, with then the orthogonal projector onto their span per output.

    A direction row replaces output ``i``'s mask: the parameters it touches adapt.
    """
    a, p = mask.shape
    P0 = np.zeros((a, p, p))
    projectors: dict[int, np.ndarray] = {}
    for i in range(a):
        P0[i][np.diag(mask[i])] = 1.0 / k0
    if adapt_directions is None:
        return mask, P0, projectors
    if len(adapt_directions) != a:
        raise DimensionError(f"adapt_directions has {len(adapt_directions)} entries; expected α={a}")
    for i, dirs in enumerate(adapt_directions):
        if dirs is None:
            continue
        D = np.atleast_2d(np.asarray(dirs, dtype=float))
        if D.shape[1] != p or D.shape[0] < 1:
            raise DimensionError(f"adapt_directions[{i}] has shape {D.shape}; expected (r, n_params={p})")
        norms = np.linalg.norm(D, axis=1)
        if not (np.all(np.isfinite(D)) and np.all(norms > 0)):
            raise InvalidParameterError(f"adapt_directions[{i}] must be finite, non-zero vectors")
        D = D / norms[:, None]
        P0[i] = D.T @ D / k0
        mask[i] = np.abs(D).max(axis=0) > 0
        if not np.all(np.isin(np.abs(D), (0.0, 1.0)).all(axis=1) & (np.count_nonzero(D, axis=1) == 1)):
            # Not unit (mask) directions: round-off would leave their span (below).
            Q, _ = np.linalg.qr(D.T)
            projectors[i] = Q @ Q.T
    return mask, P0, projectors


class RLSEstimator:
    """Output-decoupled RLS estimator of Θ.

    Parameters
    ----------
    structure : ModelStructure
    theta0 : array_like, shape (α, n_params)
        Initial estimate; the value of every fixed parameter.
    dead_zone : float, default 0.0
        δ; a sample updates output ``i`` only if ``e²/s > δ²``.  With δ = 0 every
        finite sample updates (classic RLS).
    k0 : float, default 1.0
        Covariance reset value ``P = I / k0`` (on the adapted parameters).
    reset_period : int, default 0
        Reset the covariance every this many accepted samples (0 = never).
    forgetting : float or sequence of float, default 1.0
        λ in ``(0, 1]``, scalar or one per output.
    adapt_mask : array_like of bool, shape (α, n_params), optional
        False marks a parameter fixed at its ``theta0`` value (e.g. θ01 = 0).
    adapt_directions : sequence of (None or array_like of shape (r_i, n_params)), optional
        One entry per output.  Where given, output ``i`` adapts only along these
        directions: ``θ_i = θ0_i + Σ_k w_k d_k``, e.g. the line along which the depth of cut
        moves the model.  It is RLS with the initial (and reset) covariance
        ``P_i = Σ_k d̂_k d̂_kᵀ / k0`` (d̂ = d/|d|): the gain ``P_i φ`` then stays in the span
        of the directions, so the estimate never leaves ``θ0_i + span(d)``.  A mask is
        the special case of unit directions.  It replaces ``adapt_mask[i]``.
    trace_max : float, default 1e6
        Upper bound of ``trace(P_i)``; a larger covariance is rescaled to it.
    """

    def __init__(
        self,
        structure: ModelStructure,
        theta0: Any,
        *,
        dead_zone: float = 0.0,
        k0: float = 1.0,
        reset_period: int = 0,
        forgetting: float | Sequence[float] = 1.0,
        adapt_mask: Any = None,
        trace_max: float = 1e6,
        adapt_directions: Sequence[Any] | None = None,
    ) -> None:
        self.structure = structure
        th = structure.check_theta(theta0, "theta0")
        if not np.all(np.isfinite(th)):
            raise InvalidParameterError("theta0 must be finite")
        a, p = structure.n_outputs, structure.n_params
        _check_scalars(dead_zone, k0, reset_period, trace_max)
        lam = _forgetting_factors(forgetting, a)
        mask, self._P0, projectors = _initial_covariance(_adapt_mask(adapt_mask, a, p), adapt_directions, float(k0))
        # Outputs adapted along directions that are not parameter axes: every update is
        # projected back onto θ_anchor + span(d) (θ) and span(d) (P). In exact arithmetic the
        # gain Pφ already stays in the span; in floating point each downdate leaves a round-off
        # component outside it, which forgetting then multiplies by 1/λ every sample (with
        # λ = 0.9, by 1e13 in 300 samples) until the estimate walks off its line.
        self._proj_rows = np.array(sorted(projectors), dtype=int)
        self._proj = np.array([projectors[i] for i in sorted(projectors)]).reshape(-1, p, p)
        self._anchor = th[self._proj_rows].copy()
        self._mask = mask
        self._mask.setflags(write=False)
        self._dead_zone_sq = float(dead_zone) ** 2
        self._k0 = float(k0)
        self._reset_period = int(reset_period)
        self._lam = lam
        self._lam_col = lam[:, None, None].copy()
        self._trace_max = float(trace_max)
        self._forgetting = bool(np.any(lam != 1.0))
        self._all_outputs = np.ones(a, dtype=bool)
        self._all_outputs.setflags(write=False)
        self._n_outputs, self._n_params = a, p
        self._adapted = [[j for j in range(p) if mask[i, j]] for i in range(a)]
        Z = np.empty((a, p + 1, p))
        Z[:, :p] = self._P0
        Z[:, p] = th
        self._Z = Z
        self.n_updates = 0
        self.n_rejected = 0
        self.n_resets = 0
        self.n_repairs = 0

    @property
    def theta(self) -> np.ndarray:
        """Current estimate Θ (a copy)."""
        return self._Z[:, self._n_params].copy()

    @property
    def adapt_mask(self) -> np.ndarray:
        """Which parameters adapt (read-only)."""
        return self._mask

    @property
    def P(self) -> list[np.ndarray]:  # noqa: N802 - the papers' name
        """Covariance per output over its adapted parameters (copies, mask order)."""
        P = self._Z[:, : self._n_params]
        return [P[i][np.ix_(self._mask[i], self._mask[i])].copy() for i in range(self.structure.n_outputs)]

    @property
    def P_full(self) -> np.ndarray:  # noqa: N802
        """Covariance stack ``(α, p, p)`` with zero rows/columns for fixed parameters (copy)."""
        return self._Z[:, : self._n_params].copy()

    def update(self, phi: Any, y_m: Any) -> RLSUpdate:
        """Process one sample ``y_m(t) = Θ φ(t-1) + w``.

        Parameters
        ----------
        phi : array_like, shape (n_params,)
            Regressor φ(t-1) (see :class:`~arsc_rt.control.model.Regressor`).
        y_m : array_like, shape (α,)
            Measurement of tick ``t``.

        Returns
        -------
        RLSUpdate
            A sample with NaN/inf is rejected and leaves θ and P bit-identical.
        """
        f = np.asarray(phi, dtype=float).ravel()
        y = np.asarray(y_m, dtype=float).ravel()
        a, p = self._n_outputs, self._n_params
        if f.size != p:
            raise DimensionError(f"phi has {f.size} entries; expected n_params={p}")
        if y.size != a:
            raise DimensionError(f"y_m has {y.size} entries; expected α={a}")
        yl = y.tolist()
        fl = f.tolist()
        if not math.isfinite(sum(fl) + sum(yl)):
            return self._reject(a)
        return self._update(f, y)

    def _update_lists(self, f: list[float], y: list[float]) -> RLSUpdate:
        """:meth:`update` for lists of floats of the right sizes (hot path of :class:`AdaptiveServo`)."""
        if not math.isfinite(sum(f) + sum(y)):
            return self._reject(self._n_outputs)
        return self._update(np.array(f), np.array(y))

    def _finish(self, upd: np.ndarray, el: list[float]) -> RLSUpdate:
        self.n_updates += 1
        reset = False
        if self._reset_period and self.n_updates % self._reset_period == 0:
            self._reset_P()
            self.n_resets += 1
            reset = True
        return RLSUpdate(upd, np.array(el), False, reset)

    def _reset_P(self) -> None:  # noqa: N802
        """``P = I/k0`` for every output; Θ kept."""
        Z = self._Z.copy()
        Z[:, : self._n_params] = self._P0
        self._Z = Z

    def _update(self, f: np.ndarray, y: np.ndarray) -> RLSUpdate:
        a, p = self._n_outputs, self._n_params
        Z = self._Z
        v = Z.dot(f)  # (α, p+1): [Pφ, φᵀθ] per output
        s = v[:, :p].dot(f)
        s += self._lam
        v[:, p] -= y  # now [Pφ, −e]
        sl = s.tolist()
        el = [-x for x in v[:, p].tolist()]
        if self._dead_zone_sq > 0.0:
            dz2 = self._dead_zone_sq
            flags = [e * e > dz2 * si for e, si in zip(el, sl)]
            any_update = any(flags)
            upd = self._all_outputs if all(flags) else np.array(flags)
        else:
            upd = self._all_outputs
            any_update = True
        if any_update:
            u = v / np.sqrt(s)[:, None]  # [w, −e/√s] with w = Pφ/√s
            Z_new = Z - u[:, :, None] * u[:, None, :p]
            if self._forgetting:
                Z_new[:, :p] /= self._lam_col
            diag = Z_new.reshape(a, -1)[:, : p * p : p + 1]
            dl = diag.tolist()
            tr = [sum(row) for row in dl]
            if max(tr) > self._trace_max:
                Z_new[:, :p] *= np.minimum(1.0, self._trace_max / np.array(tr))[:, None, None]
                dl = diag.tolist()
            if not math.isfinite(float(Z_new.sum())):
                return self._reject(a)
            # Round-off can make a tiny covariance indefinite: repair that output by a reset.
            for i in range(a):
                row = dl[i]
                if min(row) <= 0.0 and any(row[j] <= 0.0 for j in self._adapted[i]):
                    Z_new[i, :p] = self._P0[i]
                    self.n_repairs += 1
            if self._proj_rows.size:
                self._project(Z_new)
            if upd is self._all_outputs:
                self._Z = Z_new
            else:
                self._Z = np.where(upd[:, None, None], Z_new, Z)
        return self._finish(upd, el)

    def _project(self, Z: np.ndarray) -> None:
        """Project the directed outputs' ``P`` onto span(d) and θ onto θ_anchor + span(d), in place."""
        rows, proj, p = self._proj_rows, self._proj, self._n_params
        P = proj @ Z[rows, :p] @ proj
        Z[rows, :p] = 0.5 * (P + P.transpose(0, 2, 1))
        dev = Z[rows, p] - self._anchor
        Z[rows, p] = self._anchor + np.einsum("rjk,rk->rj", proj, dev)

    def _reject(self, a: int) -> RLSUpdate:
        self.n_rejected += 1
        return RLSUpdate(np.zeros(a, dtype=bool), np.full(a, np.nan), True, False)

    def reset_covariance(self) -> None:
        """Set ``P = I / k0`` on the adapted parameters now."""
        self._reset_P()
        self.n_resets += 1

    def state(self) -> dict[str, Any]:
        """Snapshot (copies) of θ, P and the counters."""
        return {
            "theta": self.theta,
            "P": self.P_full,
            "n_updates": self.n_updates,
            "n_rejected": self.n_rejected,
            "n_resets": self.n_resets,
            "n_repairs": self.n_repairs,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a snapshot taken with :meth:`state`."""
        th = self.structure.check_theta(state["theta"], "state theta")
        P = np.asarray(state["P"], dtype=float)
        if P.shape != self._P0.shape:
            raise DimensionError(f"state P has shape {P.shape}; expected {self._P0.shape}")
        p = self._n_params
        Z = np.empty((self._n_outputs, p + 1, p))
        Z[:, :p] = P
        Z[:, p] = th
        self._Z = Z
        self._anchor = th[self._proj_rows].copy()
        self.n_updates = int(state["n_updates"])
        self.n_rejected = int(state["n_rejected"])
        self.n_resets = int(state["n_resets"])
        self.n_repairs = int(state.get("n_repairs", 0))
