"""Test-and-learning stage: open-loop excitation and a batch least-squares fit.

The seeds obtain their initial estimates (001 eq. 64, 000 eq. 29) from an
open-loop run with a test input.  :func:`excitation_signal` makes such an input
deterministically and :func:`fit_initial` fits Θ to the record in one batch.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import DimensionError, InvalidParameterError
from .model import ModelStructure

__all__ = [
    "FitResult",
    "StructureChoice",
    "excitation_signal",
    "fit_initial",
    "fit_records",
    "regression_matrix",
    "residual_whiteness",
    "select_structure",
    "simulate_record",
]


@dataclass(frozen=True)
class FitResult:
    """Batch fit of Θ.

    Attributes
    ----------
    theta : ndarray, shape (α, n_params)
    rms_error : ndarray, shape (α,)
        Root-mean-square one-step prediction error per output.
    r2 : ndarray, shape (α,)
        Coefficient of determination per output (1 = perfect; NaN if the output is constant).
    condition : float
        Largest condition number over the outputs' regression matrices (adapted columns).
    n_samples : int
        Number of equations (samples with a complete regressor).
    std_errors : ndarray, shape (α, n_params), optional
        Standard error of each fitted parameter, ``σ̂ √diag((ΦᵀΦ)⁻¹)`` with ``σ̂`` the
        residual standard deviation (0 for parameters held fixed).
    whiteness : ndarray, shape (α,), optional
        Per output, the largest normalized residual autocorrelation over lags 1..10;
        below ``1.96/√N`` (≈ 0.1 for 400 samples) the residual is white at the 5 % level.
    """

    theta: np.ndarray
    rms_error: np.ndarray
    r2: np.ndarray
    condition: float
    n_samples: int
    std_errors: np.ndarray | None = None
    whiteness: np.ndarray | None = None


def regression_matrix(structure: ModelStructure, y_record: Any, u_record: Any) -> tuple[np.ndarray, np.ndarray]:
    """Stack φ(t-1)ᵀ and y(t) for every tick with a complete regressor.

    Parameters
    ----------
    structure : ModelStructure
        Model orders and delays.
    y_record : array_like, shape (T, α)
        Measurements ``y_m(t)``.
    u_record : array_like, shape (T, β)
        Input applied at each tick ``ua(t)``.

    Returns
    -------
    Phi : ndarray, shape (T − t0, n_params)
    Y : ndarray, shape (T − t0, α)
        With ``t0 = max(n, d + m)``.
    """
    a, b = structure.n_outputs, structure.n_inputs
    y = np.asarray(y_record, dtype=float)
    u = np.asarray(u_record, dtype=float)
    y = y.reshape(-1, 1) if y.ndim == 1 and a == 1 else y
    u = u.reshape(-1, 1) if u.ndim == 1 and b == 1 else u
    if y.ndim != 2 or y.shape[1] != a:
        raise DimensionError(f"y_record has shape {y.shape}; expected (T, α={a})")
    if u.ndim != 2 or u.shape[1] != b:
        raise DimensionError(f"u_record has shape {u.shape}; expected (T, β={b})")
    if u.shape[0] != y.shape[0]:
        raise DimensionError(f"u_record has {u.shape[0]} samples; expected T={y.shape[0]} like y_record")
    T = y.shape[0]
    t0 = structure.history_ticks
    if T - t0 < 1:
        raise DimensionError(f"record has {T} samples; expected more than {t0}")
    cols = [y[t0 - k : T - k] for k in range(1, structure.n + 1)]
    cols += [u[t0 - structure.d - j : T - structure.d - j] for j in range(structure.m + 1)]
    return np.hstack(cols), y[t0:]


def fit_initial(
    structure: ModelStructure,
    y_record: Any,
    u_record: Any,
    adapt_mask: Any = None,
    theta_fixed: Any = None,
) -> FitResult:
    """Least-squares Θ from an open-loop record.

    Parameters
    ----------
    structure : ModelStructure
        Model orders and delays.
    y_record : array_like, shape (T, α)
        Measurements ``y_m(t)`` of the open-loop run.
    u_record : array_like, shape (T, β)
        Inputs actually applied, ``u_record[t] = ua(t)``.
    adapt_mask : array_like of bool, shape (α, n_params), optional
        False = parameter not fitted but held at ``theta_fixed`` (whose
        contribution is subtracted from the output before the fit).
    theta_fixed : array_like, shape (α, n_params), optional
        Values of the fixed parameters (zeros if omitted).

    Returns
    -------
    FitResult
    """
    return fit_records(structure, [(y_record, u_record)], adapt_mask, theta_fixed)


def _solve(
    Phi: np.ndarray, Y: np.ndarray, mask: np.ndarray, fixed: np.ndarray, segments: Sequence[int] | None = None
) -> FitResult:
    a, p = mask.shape
    theta = np.where(mask, 0.0, fixed)
    rms = np.empty(a)
    r2 = np.empty(a)
    se = np.zeros((a, p))
    white = np.empty(a)
    worst = 1.0
    for i in range(a):
        cols = mask[i]
        target = Y[:, i] - Phi[:, ~cols] @ fixed[i, ~cols]
        X = Phi[:, cols]
        if cols.any():
            sol, _, _, sv = np.linalg.lstsq(X, target, rcond=None)
            theta[i, cols] = sol
            worst = max(worst, float(sv[0] / sv[-1]) if sv[-1] > 0 else np.inf)
        resid = Y[:, i] - Phi @ theta[i]
        rms[i] = float(np.sqrt(np.mean(resid**2)))
        spread = float(np.sum((Y[:, i] - Y[:, i].mean()) ** 2))
        r2[i] = 1.0 - float(np.sum(resid**2)) / spread if spread > 0 else np.nan
        dof = max(len(resid) - int(cols.sum()), 1)
        if cols.any():
            gram = X.T @ X
            try:
                cov = np.linalg.inv(gram) * float(resid @ resid) / dof
                se[i, cols] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
            except np.linalg.LinAlgError:
                se[i, cols] = np.inf
        white[i] = residual_whiteness(resid, segments=segments)
    return FitResult(
        theta=theta, rms_error=rms, r2=r2, condition=worst, n_samples=int(Y.shape[0]), std_errors=se, whiteness=white
    )


def residual_whiteness(residual: Any, max_lag: int = 10, segments: Sequence[int] | None = None) -> float:
    """Largest |normalized autocorrelation| of a residual over lags 1..``max_lag``.

    ``segments`` (lengths summing to the record length) keeps lags from crossing the
    boundary between two separately recorded cuts. A white residual of N samples stays
    below ``1.96/√N`` at the 5 % level.
    """
    e = np.asarray(residual, dtype=float).ravel()
    e = e - e.mean()
    denom = float(e @ e)
    if e.size < 3 or denom <= 0.0:
        return float("nan")
    bounds = np.cumsum([0, *(segments or [e.size])])
    worst = 0.0
    for lag in range(1, max_lag + 1):
        acc = 0.0
        for lo, hi in itertools.pairwise(bounds):
            if hi - lo > lag:
                acc += float(e[lo + lag : hi] @ e[lo : hi - lag])
        worst = max(worst, abs(acc) / denom)
    return worst


def fit_records(
    structure: ModelStructure,
    records: Sequence[tuple[Any, Any]],
    adapt_mask: Any = None,
    theta_fixed: Any = None,
) -> FitResult:
    """:func:`fit_initial` over several separately recorded runs (no regressor spans two)."""
    if not records:
        raise DimensionError("fit_records needs at least one record")
    blocks = [regression_matrix(structure, y, u) for y, u in records]
    Phi = np.vstack([b[0] for b in blocks])
    Y = np.vstack([b[1] for b in blocks])
    a, p = structure.n_outputs, structure.n_params
    mask = np.ones((a, p), dtype=bool) if adapt_mask is None else np.asarray(adapt_mask, dtype=bool)
    if mask.shape != (a, p):
        raise DimensionError(f"adapt_mask has shape {mask.shape}; expected (α, n_params)=({a}, {p})")
    fixed = np.zeros((a, p)) if theta_fixed is None else structure.check_theta(theta_fixed, "theta_fixed")
    if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(Y))):
        raise InvalidParameterError("excitation record contains NaN or inf")
    return _solve(Phi, Y, mask, fixed, segments=[len(b[1]) for b in blocks])


def simulate_record(structure: ModelStructure, theta: Any, y_record: Any, u_record: Any) -> np.ndarray:
    """Free-run simulation of Θ over a record: outputs from the model, inputs from the record.

    The first ``history_ticks`` outputs are taken from the record; returns the simulated
    outputs from then on, shape ``(T − history_ticks, α)``.
    """
    th = structure.check_theta(theta, "theta")
    y = np.array(y_record, dtype=float, copy=True)
    u = np.asarray(u_record, dtype=float).reshape(len(y), -1)
    t0, n, m, d, a = structure.history_ticks, structure.n, structure.m, structure.d, structure.n_outputs
    for t in range(t0, len(y)):
        phi = np.concatenate([y[t - k] for k in range(1, n + 1)] + [u[t - d - j] for j in range(m + 1)])
        y[t] = th @ phi
        if not np.all(np.isfinite(y[t])) or np.abs(y[t]).max() > 1e6:
            y[t:] = 1e6  # a diverging model: a huge error, not an overflow
            break
    return y[t0:, :a]


@dataclass(frozen=True)
class StructureChoice:
    """Outcome of :func:`select_structure`.

    Attributes
    ----------
    n, m, d : int
        The chosen orders and delay.
    validation : dict
        ``(n, m, d) → hold-out rms simulation error`` of each output, summed over outputs
        after dividing by each output's spread (so both outputs count alike).
    reason : str
        Why this structure was chosen, in one sentence.
    """

    n: int
    m: int
    d: int
    validation: dict[tuple[int, int, int], float]
    reason: str


def select_structure(
    base: ModelStructure,
    records: Sequence[tuple[Any, Any]],
    candidates: Sequence[tuple[int, int, int]],
    *,
    holdout: float = 0.3,
    tolerance: float = 0.05,
) -> StructureChoice:
    """Choose n, m, d by hold-out validation error.

    Each record is split in time: the first ``1 − holdout`` fits every candidate structure,
    the rest validates it by its simulation error: the model runs free from the first
    measured outputs of the hold-out, driven by the measured input only. Unlike a one-step
    prediction, this does not reward a bigger ARX model for fitting the measurement noise. The chosen structure is the one with
    the fewest parameters whose validation error is within ``tolerance`` (relative) of the
    best: a bigger model must earn its parameters on data it was not fitted to.
    """
    scores: dict[tuple[int, int, int], float] = {}
    for n, m, d in candidates:
        st = ModelStructure(
            n_outputs=base.n_outputs,
            n_inputs=base.n_inputs,
            n=n,
            m=m,
            d=d,
            comp_delay=base.comp_delay,
            regulated=base.regulated,
        )
        fit_part, val_part = [], []
        for y, u in records:
            y, u = np.asarray(y, dtype=float), np.asarray(u, dtype=float)
            cut = round(len(y) * (1.0 - holdout))
            fit_part.append((y[:cut], u[:cut]))
            val_part.append((y[cut - st.history_ticks :], u[cut - st.history_ticks :]))
        err = np.zeros(base.n_outputs)
        spread = np.zeros(base.n_outputs)
        try:
            # Each record (e.g. one learning cut at one depth) gets its own fit.
            for part, (y, u) in zip(fit_part, val_part, strict=True):
                fit = fit_records(st, [part])
                Y = y[st.history_ticks :]
                err += np.sum((Y - simulate_record(st, fit.theta, y, u)) ** 2, axis=0)
                spread += np.sum((Y - Y.mean(axis=0)) ** 2, axis=0)
        except (DimensionError, InvalidParameterError):
            continue
        scores[(n, m, d)] = float(np.sum(np.sqrt(err / np.maximum(spread, 1e-300))))
    if not scores:
        raise DimensionError("no candidate structure could be fitted to the records")
    best = min(scores.values())
    size = {k: (k[0] + k[1] + 1, k[2]) for k in scores}
    ok = [k for k, v in scores.items() if v <= best * (1.0 + tolerance)]
    n, m, d = min(ok, key=lambda k: (size[k], scores[k]))
    best_key = min(scores, key=lambda k: scores[k])
    if (n, m, d) == best_key:
        reason = f"n={n}, m={m}, d={d} has the smallest hold-out error ({best:.4g})"
    else:
        reason = (
            f"n={n}, m={m}, d={d} is the smallest structure within {tolerance:.0%} of the best hold-out "
            f"error ({scores[(n, m, d)]:.4g} against {best:.4g} for n={best_key[0]}, m={best_key[1]}, "
            f"d={best_key[2]})"
        )
    return StructureChoice(n=n, m=m, d=d, validation=scores, reason=reason)


def excitation_signal(n_steps: int, seed: int, levels: Sequence[float], hold: int, *, n_inputs: int = 1) -> np.ndarray:
    """Deterministic PRBS-like multilevel test input.

    The signal is piecewise constant: every ``hold`` ticks each input jumps to
    a level drawn at random from ``levels``, never the level it is leaving,
    so every segment excites the plant.

    Parameters
    ----------
    n_steps : int
        Length of the record.
    seed : int
        Seed of ``numpy.random.default_rng`` (same seed, same signal).
    levels : sequence of float
        At least two distinct input levels.
    hold : int
        Ticks each level is held (>= 1).
    n_inputs : int, default 1
        β, number of independent input channels.

    Returns
    -------
    ndarray, shape (n_steps, n_inputs)
    """
    lv = np.unique(np.asarray(levels, dtype=float).ravel())
    if lv.size < 2 or not np.all(np.isfinite(lv)):
        raise InvalidParameterError(f"levels must hold at least two distinct finite values; got {list(levels)}")
    for name, value, low in (("n_steps", n_steps, 1), ("hold", hold, 1), ("n_inputs", n_inputs, 1)):
        if isinstance(value, bool) or int(value) != value or value < low:
            raise InvalidParameterError(f"{name} must be an integer >= {low}; got {value!r}")
    rng = np.random.default_rng(seed)
    n_seg = -(-int(n_steps) // int(hold))
    idx = np.empty((n_seg, int(n_inputs)), dtype=int)
    idx[0] = rng.integers(0, lv.size, size=int(n_inputs))
    for k in range(1, n_seg):
        # A shift in 1..L-1 guarantees a change of level at each segment boundary.
        idx[k] = (idx[k - 1] + rng.integers(1, lv.size, size=int(n_inputs))) % lv.size
    return np.repeat(lv[idx], int(hold), axis=0)[: int(n_steps)]
