"""Robust servo control law with saturation, anti-windup and bumpless start.

Per tick, from the measurement ``y_m(t)`` and the reference ``y_r(t)``
(docs/arsc.md §4)::

    u(t)   = Ky y_m(t) + Kε ε(t) + Kη η(t)          (applied at tick t+1)
    ε(t+1) = G0 ε(t) + G1 y_m(t) + G2 η(t)
    η(t+1) = C* η(t) + B* (C_reg y_m(t) − y_r(t))

Law and transition are one stacked matrix over ``z = [y_m; ε; η; y_r]``, so a
tick is a single matvec; the compensator state, the limits and the last input
are kept as Python floats (clipping and anti-windup of a few channels cost
less in Python than in numpy calls).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from .errors import DimensionError, InvalidParameterError, NonFiniteError
from .internal_model import InternalModel
from .model import ModelStructure
from .structure import GainStructure

__all__ = ["ServoController"]


class _GainSet(NamedTuple):
    vector: np.ndarray
    stacked: np.ndarray  # (β+s+pr) × (α+s+pr+r): [law; transition] over z = [y_m; ε; η; y_r]
    law: np.ndarray  # β rows of ``stacked``: u = [Ky, Kε, Kη, 0] z
    transition: np.ndarray  # the other rows: next [ε; η] = transition z
    k_eta: np.ndarray  # β × pr view of the law


def _limits(name: str, value: Any, beta: int) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (beta,)).copy() if np.ndim(value) == 0 else None
    if arr is None:
        arr = np.asarray(value, dtype=float).ravel()
        if arr.size != beta:
            raise DimensionError(f"{name} has {arr.size} entries; expected β={beta}")
    if np.any(np.isnan(arr)):
        raise InvalidParameterError(f"{name} contains NaN")
    return arr


class ServoController:
    """The robust servo controller of one model and gain structure.

    Parameters
    ----------
    structure : ModelStructure
    internal_model : InternalModel
    gain_structure : GainStructure
    u_min, u_max : array_like
        Input limits per input (nondimensional; scalars broadcast; ±inf allowed).
    gains : array_like, optional
        Initial free gains (ordered as ``gain_structure.free_names``); zeros if omitted.
    anti_windup : bool, default True
        Hold η while saturated when integrating would deepen the saturation.

    Notes
    -----
    Anti-windup rule (conditional integration).  When the computed input is
    clipped on some channel ``j``, the servo update ``Δη = η(t+1) − η(t)`` is
    discarded (η is held) if it would push the unclipped input further past
    that limit, i.e. if ``(Kη Δη)_j`` has the sign of ``u_raw_j − u_j`` for any
    clipped ``j``.  Otherwise η integrates normally, so the loop leaves
    saturation as soon as the error changes sign.  ε always updates.
    """

    def __init__(
        self,
        structure: ModelStructure,
        internal_model: InternalModel,
        gain_structure: GainStructure,
        *,
        u_min: Any,
        u_max: Any,
        gains: Any = None,
        anti_windup: bool = True,
    ) -> None:
        gain_structure.validate(structure, internal_model)
        self.structure = structure
        self.internal_model = internal_model
        self.gain_structure = gain_structure
        a, b = structure.n_outputs, structure.n_inputs
        self._alpha, self._beta = a, b
        self._s = gain_structure.s
        c_star, b_star = internal_model.compensator(structure.n_regulated)
        self._pr = c_star.shape[0]
        self._c_star, self._b_star = c_star, b_star
        self._b_reg = b_star @ structure.regulation_matrix()
        self._n_reg = structure.n_regulated
        lo, hi = _limits("u_min", u_min, b), _limits("u_max", u_max, b)
        if np.any(lo > hi):
            raise InvalidParameterError(f"u_min {lo.tolist()} exceeds u_max {hi.tolist()}")
        self._set_limits(lo, hi)
        self.anti_windup = bool(anti_windup)
        self._compile_layout()
        initial = np.zeros(gain_structure.n_free) if gains is None else gains
        first = self._compile(initial)
        if first is None:
            raise NonFiniteError("initial gains must be finite")
        self._gains: _GainSet = first
        self._xs = [0.0] * (self._s + self._pr)  # [ε; η] as Python floats
        self._u = [0.0] * b
        self._saturated = False

    def _compile_layout(self) -> None:
        """Fixed parts and index maps of the stacked law/transition matrices."""
        gs = self.gain_structure
        a, s, pr, r = self._alpha, self._s, self._pr, self._n_reg
        width = a + s + pr + r
        fixed = gs.fixed_values
        law = np.zeros((self._beta, width))
        law[:, :a], law[:, a : a + s], law[:, a + s : a + s + pr] = fixed["Ky"], fixed["Ke"], fixed["Kn"]
        tr = np.zeros((s + pr, width))
        tr[:s, :a], tr[:s, a : a + s], tr[:s, a + s : a + s + pr] = fixed["G1"], fixed["G0"], fixed["G2"]
        tr[s:, :a] = self._b_reg
        tr[s:, a + s : a + s + pr] = self._c_star
        tr[s:, a + s + pr :] = -self._b_star
        # Where each free gain lands: (row, column offset) inside law or transition.
        place = {
            "Ky": ("law", 0, 0),
            "Ke": ("law", 0, a),
            "Kn": ("law", 0, a + s),
            "G1": ("tr", 0, 0),
            "G0": ("tr", 0, a),
            "G2": ("tr", 0, a + s),
        }
        law_idx, law_g, tr_idx, tr_g = [], [], [], []
        for g, (name, i, j) in enumerate(gs.free_locations):
            target, r0, c0 = place[name]
            if target == "law":
                law_idx.append((r0 + i) * width + c0 + j)
                law_g.append(g)
            else:
                tr_idx.append((r0 + i) * width + c0 + j)
                tr_g.append(g)
        # One matrix for the law and the transition: a tick is then a single matvec.
        stacked = np.vstack([law, tr])
        stacked.setflags(write=False)
        self._stacked_fixed = stacked
        offset = self._beta * width
        # Every free gain has exactly one slot: order the slots by gain index, so that
        # compiling a gain vector is one put of the vector itself.
        slot_of_gain = dict(zip(law_g + tr_g, law_idx + [offset + i for i in tr_idx], strict=True))
        self._slot_idx = np.array([slot_of_gain[g] for g in range(gs.n_free)], dtype=int)
        self._eta_cols = (a + s, a + s + pr)
        self._n_free = gs.n_free

    def _compile(self, gain_vector: Any) -> _GainSet | None:
        k = np.asarray(gain_vector, dtype=float).ravel()
        if k.size != self._n_free:
            raise DimensionError(f"gain vector has {k.size} entries; expected {self._n_free} free gains")
        if not math.isfinite(sum(k.tolist())):
            return None
        vec = k.copy()
        vec.setflags(write=False)
        stacked = self._stacked_fixed.copy()
        stacked.put(self._slot_idx, vec)
        stacked.setflags(write=False)
        b = self._beta
        lo, hi = self._eta_cols
        return _GainSet(vec, stacked, stacked[:b], stacked[b:], stacked[:b, lo:hi])

    def _set_limits(self, lo: np.ndarray, hi: np.ndarray) -> None:
        lo.setflags(write=False)
        hi.setflags(write=False)
        self._u_min, self._u_max = lo, hi
        self._u_min_l, self._u_max_l = lo.tolist(), hi.tolist()

    @property
    def u_min(self) -> np.ndarray:
        """Lower input limits (read-only; assign a new value to change them)."""
        return self._u_min

    @u_min.setter
    def u_min(self, value: Any) -> None:
        lo = _limits("u_min", value, self._beta)
        if np.any(lo > self._u_max):
            raise InvalidParameterError(f"u_min {lo.tolist()} exceeds u_max {self._u_max.tolist()}")
        self._set_limits(lo, self._u_max.copy())

    @property
    def u_max(self) -> np.ndarray:
        """Upper input limits (read-only; assign a new value to change them)."""
        return self._u_max

    @u_max.setter
    def u_max(self, value: Any) -> None:
        hi = _limits("u_max", value, self._beta)
        if np.any(self._u_min > hi):
            raise InvalidParameterError(f"u_min {self._u_min.tolist()} exceeds u_max {hi.tolist()}")
        self._set_limits(self._u_min.copy(), hi)

    @property
    def gains(self) -> np.ndarray:
        """The free gains in use (read-only)."""
        return self._gains.vector

    @property
    def saturated(self) -> bool:
        """True if the last computed input was clipped."""
        return self._saturated

    @property
    def u(self) -> np.ndarray:
        """Last computed (clipped) input."""
        return np.array(self._u)

    def set_gains(self, gain_vector: Any) -> bool:
        """Replace all gain matrices at once.

        Returns
        -------
        bool
            False (and the old set is kept) if the vector is not finite.
        """
        new = self._compile(gain_vector)
        if new is None:
            return False
        self._gains = new  # a single reference swap: readers see the old or the new set, never a mix
        return True

    def _reference(self, y_ref: Any) -> list[float]:
        if type(y_ref) is float or type(y_ref) is int:
            return [float(y_ref)] * self._n_reg
        r = np.asarray(y_ref, dtype=float)
        if r.ndim == 0:
            return [float(r)] * self._n_reg
        r = r.ravel()
        if r.size != self._n_reg:
            raise DimensionError(f"y_ref has {r.size} entries; expected r={self._n_reg}")
        return r.tolist()

    def step(self, y_m: Any, y_ref: Any) -> np.ndarray:
        """Compute the input for the next tick and advance the compensator states.

        Parameters
        ----------
        y_m : array_like, shape (α,)
            Measurement of this tick.
        y_ref : array_like, shape (r,) or scalar
            Reference of the regulated outputs at this tick.

        Returns
        -------
        ndarray, shape (β,)
            Input clipped to ``[u_min, u_max]``, to be applied at the next tick.

        Raises
        ------
        NonFiniteError
            If ``y_m`` or ``y_ref`` is not finite (the state is left unchanged).
        """
        y = np.asarray(y_m, dtype=float).reshape(-1)
        if y.size != self._alpha:
            raise DimensionError(f"y_m has {y.size} entries; expected α={self._alpha}")
        return np.array(self._step_lists(y.tolist(), self._reference(y_ref)))

    def _step_lists(self, y: list[float], ref: list[float]) -> list[float]:
        """:meth:`step` for checked lists of floats; returns the input as a new list."""
        if not math.isfinite(sum(y) + sum(ref)):
            raise NonFiniteError(f"measurement {y} or reference {ref} is not finite")
        g = self._gains
        xs = self._xs
        out = g.stacked.dot(np.array(y + xs + ref)).tolist()
        b = self._beta
        u_raw, nxt = out[:b], out[b:]
        # np.clip semantics: max then min (a NaN stays NaN).
        u = list(map(min, map(max, u_raw, self._u_min_l), self._u_max_l))
        saturated = u != u_raw
        if saturated and self.anti_windup:
            s = self._s
            push = g.k_eta.dot(np.subtract(nxt[s:], xs[s:])).tolist()
            if any((r - c) * q > 0.0 for r, c, q in zip(u_raw, u, push)):
                nxt[s:] = xs[s:]
        self._xs = nxt
        self._u = u
        self._saturated = saturated
        return u[:]

    def bumpless_start(self, y_m: Any, u_current: Any) -> np.ndarray:
        """Choose the compensator state so that the next :meth:`step` with this ``y_m`` returns
        ``u_current``, and the steps after it move on from there without a jump.

        ε is put at its rest for this measurement, ``ε = G0 ε + G1 y_m + G2 η``, i.e.
        ``ε = M (G1 y_m + G2 η)`` with ``M = (I − G0)⁻¹``, and η is the minimum-norm solution
        of ``(Kη + Kε M G2) η = u_current − (Ky + Kε M G1) y_m`` (pseudo-inverse; least
        squares if that matrix has rank < β). A compensator state left from before a pause
        or an air cut would otherwise give the first input right and the second one far off:
        ε moves at once towards its rest for the new measurement, and Kε carries that to u.
        Where ``I − G0`` is singular, or the combined matrix is zero, ε is kept and η solves
        ``Kη η = u_current − Ky y_m − Kε ε``.

        Returns
        -------
        ndarray, shape (β,)
            The input the next step will produce (before clipping).
        """
        y = np.asarray(y_m, dtype=float).ravel()
        if y.size != self._alpha:
            raise DimensionError(f"y_m has {y.size} entries; expected α={self._alpha}")
        u0 = np.asarray(u_current, dtype=float).ravel()
        if u0.size != self._beta:
            raise DimensionError(f"u_current has {u0.size} entries; expected β={self._beta}")
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(u0))):
            raise NonFiniteError("bumpless start needs a finite measurement and input")
        g = self._gains
        law, k_eta = g.law, g.k_eta
        a, s = self._alpha, self._s
        eps = np.array(self._xs[:s])
        k_y, k_eps = law[:, :a], law[:, a : a + s]
        placed = False
        if s:
            tr = g.transition[:s]
            g1, g0, g2 = tr[:, :a], tr[:, a : a + s], tr[:, a + s : a + s + self._pr]
            i_g0 = np.eye(s) - g0
            if np.linalg.cond(i_g0) < 1e8:
                m = np.linalg.inv(i_g0)
                k_all = k_eta + k_eps @ m @ g2
                if np.abs(k_all).max() > 1e-12:
                    eta = np.linalg.pinv(k_all) @ (u0 - (k_y + k_eps @ m @ g1) @ y)
                    eps = m @ (g1 @ y + g2 @ eta)
                    placed = bool(np.all(np.isfinite(eps)) and np.all(np.isfinite(eta)))
        if not placed:
            eps = np.array(self._xs[:s])
            eta = np.linalg.pinv(k_eta) @ (u0 - k_y @ y - k_eps @ eps)
        self._xs = eps.tolist() + eta.tolist()
        self._u = u0.tolist()
        self._saturated = False
        return law[:, :a] @ y + law[:, a : a + s] @ eps + k_eta @ eta

    def reset(self) -> None:
        """Zero the compensator states and the last input (gains are kept)."""
        self._xs = [0.0] * (self._s + self._pr)
        self._u = [0.0] * self._beta
        self._saturated = False

    def state(self) -> dict[str, Any]:
        """Snapshot (copies) of η, ε, the last input, the saturation flag and the gains."""
        return {
            "eta": np.array(self._xs[self._s :]),
            "eps": np.array(self._xs[: self._s]),
            "u": np.array(self._u),
            "saturated": self._saturated,
            "gains": np.array(self._gains.vector),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a snapshot taken with :meth:`state`."""
        eta = np.asarray(state["eta"], dtype=float).ravel()
        eps = np.asarray(state["eps"], dtype=float).ravel()
        u = np.asarray(state["u"], dtype=float).ravel()
        if eta.size != self._pr:
            raise DimensionError(f"state eta has {eta.size} entries; expected p·r={self._pr}")
        if eps.size != self._s:
            raise DimensionError(f"state eps has {eps.size} entries; expected s={self._s}")
        if u.size != self._beta:
            raise DimensionError(f"state u has {u.size} entries; expected β={self._beta}")
        if not self.set_gains(state["gains"]):
            raise NonFiniteError("state gains are not finite")
        self._xs = eps.tolist() + eta.tolist()
        self._u = u.tolist()
        self._saturated = bool(state["saturated"])
