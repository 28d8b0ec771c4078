"""Plant model structure and the estimator's regressor.

The plant is the output-decoupled ARMA vector model of docs/arsc.md §1 (Estimation)::

    y(t) = -A1 y(t-1) - ... - An y(t-n) + B0 ua(t-d) + ... + Bm ua(t-d-m) + w(t)

with α measured outputs, β inputs and ``ua`` the input actually applied.  The
parameter matrix Θ has shape ``(α, n_params)``; row ``i`` is row ``i`` of
``[-A1 … -An, B0 … Bm]``, so output ``i`` is predicted by ``φ(t-1)ᵀ Θ[i]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import DimensionError, InvalidParameterError

__all__ = ["ModelStructure", "Regressor"]


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidParameterError(f"{name} must be an integer; got {value!r}")
    if value < minimum:
        raise InvalidParameterError(f"{name} must be >= {minimum}; got {value}")
    return int(value)


@dataclass(frozen=True)
class ModelStructure:
    """Orders and delays of the ARMA plant model.

    Parameters
    ----------
    n_outputs : int
        α, the number of measured outputs ``y_m``.
    n_inputs : int
        β, the number of plant inputs ``u``.
    n : int
        Order of ``A(q⁻¹)`` (number of past outputs in the regressor).
    m : int, default 0
        Order of ``B(q⁻¹)`` (``m + 1`` input matrices ``B0 … Bm``).
    d : int, default 1
        Plant delay in control ticks, counted from the *applied* input.
    comp_delay : int, default 1
        Computational delay in ticks: the input computed from the measurement of
        tick ``t`` is applied at tick ``t + comp_delay`` (docs/arsc.md §2, Timing).
    regulated : tuple of int, default (0,)
        Indices of the measured outputs that track a reference (``C_reg``).

    Raises
    ------
    InvalidParameterError
        If an order or delay is not a non-negative integer in range.
    DimensionError
        If a regulated index is outside ``[0, α)`` or repeated.
    """

    n_outputs: int
    n_inputs: int
    n: int
    m: int = 0
    d: int = 1
    comp_delay: int = 1
    regulated: tuple[int, ...] = (0,)

    def __post_init__(self) -> None:
        _check_int("n_outputs", self.n_outputs, 1)
        _check_int("n_inputs", self.n_inputs, 1)
        _check_int("n", self.n, 1)
        _check_int("m", self.m, 0)
        _check_int("d", self.d, 1)
        _check_int("comp_delay", self.comp_delay, 0)
        try:
            regulated = tuple(int(_check_int("regulated index", r, 0)) for r in self.regulated)
        except TypeError as err:
            raise InvalidParameterError(
                f"regulated must be a sequence of output indices; got {self.regulated!r}"
            ) from err
        if not regulated:
            raise DimensionError("regulated has 0 entries; expected at least 1 regulated output")
        for r in regulated:
            if r >= self.n_outputs:
                raise DimensionError(
                    f"regulated output index {r} is out of range; expected 0 <= index < α={self.n_outputs}"
                )
        if len(set(regulated)) != len(regulated):
            raise DimensionError(f"regulated has repeated output indices {regulated}; expected distinct")
        object.__setattr__(self, "regulated", regulated)

    @property
    def alpha(self) -> int:
        """α, the number of measured outputs."""
        return self.n_outputs

    @property
    def beta(self) -> int:
        """β, the number of inputs."""
        return self.n_inputs

    @property
    def d_total(self) -> int:
        """Delay of the design model: plant delay plus computational delay."""
        return self.d + self.comp_delay

    @property
    def N(self) -> int:  # noqa: N802 - the papers' name
        """Number of α-blocks of the realization, ``max(n, d_total + m)``."""
        return max(self.n, self.d_total + self.m)

    @property
    def n_states(self) -> int:
        """Plant state dimension ``α·N`` of the block observable realization."""
        return self.n_outputs * self.N

    @property
    def n_params(self) -> int:
        """Parameters per output, ``α·n + β·(m+1)``."""
        return self.n_outputs * self.n + self.n_inputs * (self.m + 1)

    @property
    def n_regulated(self) -> int:
        """r, the number of regulated outputs."""
        return len(self.regulated)

    @property
    def history_ticks(self) -> int:
        """Ticks of history needed before the regressor is fully defined."""
        return max(self.n, self.d + self.m)

    def regulation_matrix(self) -> np.ndarray:
        """Return ``C_reg`` (r × α), the 0/1 matrix selecting the regulated outputs."""
        c_reg = np.zeros((self.n_regulated, self.n_outputs))
        c_reg[np.arange(self.n_regulated), list(self.regulated)] = 1.0
        return c_reg

    def param_names(self, i: int) -> tuple[str, ...]:
        """Names of the entries of Θ row ``i``.

        Parameters
        ----------
        i : int
            Output index in ``[0, α)``.

        Returns
        -------
        tuple of str
            ``("-A1[i,0]", …, "-An[i,α-1]", "B0[i,0]", …, "Bm[i,β-1]")``.
        """
        if not 0 <= int(i) < self.n_outputs:
            raise DimensionError(f"output index {i} is out of range; expected 0 <= i < α={self.n_outputs}")
        names = [f"-A{k}[{i},{j}]" for k in range(1, self.n + 1) for j in range(self.n_outputs)]
        names += [f"B{k}[{i},{j}]" for k in range(self.m + 1) for j in range(self.n_inputs)]
        return tuple(names)

    def check_theta(self, theta: Any, name: str = "theta") -> np.ndarray:
        """Return Θ as a float array after checking its shape ``(α, n_params)``."""
        arr = np.asarray(theta, dtype=float)
        if arr.ndim != 2:
            raise DimensionError(f"{name} has {arr.ndim} dimensions; expected 2 (α × n_params)")
        if arr.shape[0] != self.n_outputs:
            raise DimensionError(f"{name} has {arr.shape[0]} rows; expected α={self.n_outputs}")
        if arr.shape[1] != self.n_params:
            raise DimensionError(f"{name} has {arr.shape[1]} columns; expected n_params={self.n_params}")
        return arr


def _as_vector(name: str, value: Any, size: int, label: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim > 1:
        raise DimensionError(f"{name} has {arr.ndim} dimensions; expected a vector of {label}={size}")
    arr = arr.reshape(-1)
    if arr.size != size:
        raise DimensionError(f"{name} has {arr.size} entries; expected {label}={size}")
    return arr


class Regressor:
    """Delay line that builds the regressor φ from measurements and applied inputs.

    The runtime calls :meth:`push` once per control tick ``t`` with the
    measurement ``y_m(t)`` and the input ``ua(t)`` applied at that tick (the one
    written at the tick boundary, i.e. the input computed at tick ``t-1``).

    After the pushes of ticks ``…, t-1``, :meth:`phi` returns the regressor that
    predicts the measurement of tick ``t``::

        φ(t-1) = [y(t-1)ᵀ, …, y(t-n)ᵀ, ua(t-d)ᵀ, …, ua(t-d-m)ᵀ]

    entry block ``k`` (k = 1..n) is the output pushed ``k`` ticks before ``t``,
    entry block ``n + 1 + j`` (j = 0..m) is the applied input pushed ``d + j``
    ticks before ``t``.  So the estimator sequence at tick ``t`` is
    ``phi = reg.phi(); rls.update(phi, y_m(t)); reg.push(y_m(t), ua(t))``.
    Samples before the first push are zero.

    Parameters
    ----------
    structure : ModelStructure
        Orders and delays of the model.
    """

    def __init__(self, structure: ModelStructure) -> None:
        self._structure = structure
        self._alpha = structure.n_outputs
        self._beta = structure.n_inputs
        # _y holds [y(t-1) … y(t-n)], _u holds [ua(t-1) … ua(t-d-m)] (newest first), as
        # Python lists of floats: a shift is one list slice, cheaper than numpy calls here.
        self._ny = structure.n * self._alpha
        self._nu = (structure.d + structure.m) * self._beta
        self._y = [0.0] * self._ny
        self._u = [0.0] * self._nu
        self._u_lo = (structure.d - 1) * self._beta
        self._ready_at = structure.history_ticks
        self._n_pushed = 0

    @property
    def structure(self) -> ModelStructure:
        """The model structure."""
        return self._structure

    @property
    def n_pushed(self) -> int:
        """Number of ticks pushed since construction or :meth:`reset`."""
        return self._n_pushed

    @property
    def ready(self) -> bool:
        """True once every entry of φ comes from a pushed sample."""
        return self._n_pushed >= self._ready_at

    def push(self, y_m: Any, u_applied: Any) -> None:
        """Shift in the measurement and the applied input of the current tick.

        Parameters
        ----------
        y_m : array_like, shape (α,)
            Measurement of this tick.
        u_applied : array_like, shape (β,)
            Input applied at this tick.  Non-finite values are stored as given;
            the estimator rejects every regressor that contains them.
        """
        y = _as_vector("y_m", y_m, self._alpha, "α")
        u = _as_vector("u_applied", u_applied, self._beta, "β")
        self._push_lists(y.tolist(), u.tolist())

    def _push_lists(self, y: list[float], u: list[float]) -> None:
        """:meth:`push` for already checked lists of floats (hot path of :class:`AdaptiveServo`)."""
        self._y = (y + self._y)[: self._ny]
        self._u = (u + self._u)[: self._nu]
        self._n_pushed += 1

    def phi(self) -> np.ndarray:
        """Return a new array φ(t-1) for the measurement that is pushed next."""
        return np.array(self._y + self._u[self._u_lo :])

    def _phi_list(self) -> list[float]:
        """φ(t-1) as a new list of floats."""
        return self._y + self._u[self._u_lo :]

    def reset(self) -> None:
        """Forget the history (all samples zero, :attr:`ready` false)."""
        self._y = [0.0] * self._ny
        self._u = [0.0] * self._nu
        self._n_pushed = 0

    def state(self) -> dict[str, Any]:
        """Snapshot of the delay line (copies)."""
        return {"y": np.array(self._y), "u": np.array(self._u), "n_pushed": self._n_pushed}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a snapshot taken with :meth:`state`."""
        y = np.asarray(state["y"], dtype=float)
        u = np.asarray(state["u"], dtype=float)
        if y.shape != (self._ny,):
            raise DimensionError(f"regressor state y has shape {y.shape}; expected {(self._ny,)}")
        if u.shape != (self._nu,):
            raise DimensionError(f"regressor state u has shape {u.shape}; expected {(self._nu,)}")
        self._y = y.tolist()
        self._u = u.tolist()
        self._n_pushed = int(state["n_pushed"])
