"""Controller gain structure and the compiled closed-loop matrix Φ̂(K).

The controller (docs/arsc.md §4) is::

    ε(t+1) = G0 ε(t) + G1 y_m(t) + G2 η(t)
    u(t)   = Ky y_m(t) + Kε ε(t) + Kη η(t)

and with ``X = [x; η; ε]`` the closed loop is (001 eq. 22)::

    Φ̂(K) = [[Φ + Γ Ky C_m,  Γ Kη,  Γ Kε],
             [B* C_reg C_m,  C*,    0   ],
             [G1 C_m,        G2,    G0  ]]

Every gain sits in exactly one column of Φ̂: a gain of ``Ky`` column ``i``,
``G1`` column ``i`` is in state column ``α(N-1)+i`` (through ``C_m``), of
``Kη``/``G2`` column ``l`` in ``αN+l`` and of ``Kε``/``G0`` column ``l`` in
``αN+pr+l``.  A unit change of gain ``g`` adds the rank-one term
``u_g e_(c_g)ᵀ``, with ``u_g = [Γ[:, j]; 0; 0]`` for a gain of input row ``j``
of ``Ky``, ``Kη`` or ``Kε``, and ``u_g = e_(αN+pr+a)`` for a gain of row ``a`` of
``G0``, ``G1`` or ``G2``.  :class:`ClosedLoop` precomputes columns and vectors
once so that Φ̂(K) is ``A0 + (U·diag K) E`` (one matmul).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .charpoly import PowerWorkspace, gather_index
from .errors import DimensionError, GainStructureError
from .internal_model import InternalModel
from .model import ModelStructure
from .realization import output_matrix, realize

__all__ = ["MATRIX_NAMES", "ClosedLoop", "GainStructure"]

MATRIX_NAMES: tuple[str, ...] = ("G0", "G1", "G2", "Ky", "Ke", "Kn")


def _parse(name: str, value: Any) -> np.ndarray:
    arr = np.array(value, dtype=object)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        # A 1-D sequence is one row; an empty one is resolved to its shape later.
        arr = arr.reshape(1, -1) if arr.size else arr.reshape(0, 0)
    if arr.ndim != 2:
        raise DimensionError(f"{name} has {arr.ndim} dimensions; expected a 2-D matrix")
    for idx, entry in np.ndenumerate(arr):
        if isinstance(entry, str):
            if not entry:
                raise GainStructureError(f"{name}[{idx[0]},{idx[1]}] is an empty gain name")
        elif isinstance(entry, bool) or not isinstance(entry, (int, float, np.integer, np.floating)):
            raise GainStructureError(
                f"{name}[{idx[0]},{idx[1]}] is {entry!r}; expected a number (fixed) or a str (free gain name)"
            )
        elif not np.isfinite(float(entry)):
            raise GainStructureError(f"{name}[{idx[0]},{idx[1]}] is {entry!r}; expected a finite number")
    return arr


class GainStructure:
    """Which controller gains are fixed numbers and which are free (named).

    Parameters
    ----------
    G0, G1, G2, Ky, Ke, Kn : array_like
        Matrices of shapes s×s, s×α, s×(p·r), β×α, β×s, β×(p·r).  Each entry
        is a float (fixed) or a str (the unique name of a free gain).  A scalar
        is a 1×1 matrix, a 1-D sequence is one row, an empty sequence is a
        matrix with a zero dimension (``s = 0`` is allowed).

    Raises
    ------
    DimensionError
        If the shapes are inconsistent with each other.
    GainStructureError
        If an entry is neither a finite number nor a non-empty str, or a name repeats.
    """

    def __init__(self, G0: Any, G1: Any, G2: Any, Ky: Any, Ke: Any, Kn: Any) -> None:
        raw = dict(zip(MATRIX_NAMES, (G0, G1, G2, Ky, Ke, Kn), strict=True))
        parsed = {name: _parse(name, raw[name]) for name in MATRIX_NAMES}
        ky, kn = parsed["Ky"], parsed["Kn"]
        if ky.size == 0:
            raise DimensionError("Ky has 0 entries; expected β×α with β, α >= 1")
        if kn.size == 0:
            raise DimensionError("Kn has 0 entries; expected β×(p·r) with p·r >= 1")
        beta, alpha = ky.shape
        pr = kn.shape[1]
        s = parsed["G0"].shape[0]
        expected = {
            "G0": (s, s, "s", "s"),
            "G1": (s, alpha, "s", "α"),
            "G2": (s, pr, "s", "p·r"),
            "Ky": (beta, alpha, "β", "α"),
            "Ke": (beta, s, "β", "s"),
            "Kn": (beta, pr, "β", "p·r"),
        }
        for name, (rows, cols, rl, cl) in expected.items():
            arr = parsed[name]
            if arr.size == 0 and rows * cols == 0:
                parsed[name] = np.empty((rows, cols), dtype=object)
                continue
            if arr.shape[0] != rows:
                raise DimensionError(f"{name} has {arr.shape[0]} rows; expected {rl}={rows}")
            if arr.shape[1] != cols:
                raise DimensionError(f"{name} has {arr.shape[1]} columns; expected {cl}={cols}")
        self._shape = {"alpha": alpha, "beta": beta, "pr": pr, "s": s}
        self._fixed: dict[str, np.ndarray] = {}
        self._slots: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        names: list[str] = []
        locations: list[tuple[str, int, int]] = []
        seen: dict[str, str] = {}
        for name in MATRIX_NAMES:
            arr = parsed[name]
            fixed = np.zeros(arr.shape)
            flat_idx: list[int] = []
            gain_idx: list[int] = []
            for (i, j), entry in np.ndenumerate(arr):
                if isinstance(entry, str):
                    where = f"{name}[{i},{j}]"
                    if entry in seen:
                        raise GainStructureError(f"gain name {entry!r} appears twice: {seen[entry]} and {where}")
                    seen[entry] = where
                    flat_idx.append(i * arr.shape[1] + j)
                    gain_idx.append(len(names))
                    names.append(entry)
                    locations.append((name, i, j))
                else:
                    fixed[i, j] = float(entry)
            fixed.setflags(write=False)
            self._fixed[name] = fixed
            self._slots[name] = (np.array(flat_idx, dtype=int), np.array(gain_idx, dtype=int))
        self._names = tuple(names)
        self._locations = tuple(locations)

    @property
    def free_names(self) -> tuple[str, ...]:
        """Names of the free gains, in the order G0, G1, G2, Ky, Ke, Kn, row-major."""
        return self._names

    @property
    def free_locations(self) -> tuple[tuple[str, int, int], ...]:
        """``(matrix, row, column)`` of each free gain, aligned with :attr:`free_names`."""
        return self._locations

    @property
    def n_free(self) -> int:
        """Number of free gains."""
        return len(self._names)

    @property
    def s(self) -> int:
        """Order of the stabilizing compensator."""
        return self._shape["s"]

    @property
    def fixed_values(self) -> dict[str, np.ndarray]:
        """The matrices with free entries set to 0 (read-only arrays)."""
        return dict(self._fixed)

    def validate(self, structure: ModelStructure, internal_model: InternalModel) -> None:
        """Check the shapes against a model and an internal model.

        Raises
        ------
        DimensionError
            Naming the matrix and the expected and actual size.
        """
        pr = internal_model.order * structure.n_regulated
        a, b, s = structure.n_outputs, structure.n_inputs, self.s
        expected = {  # Ky and Kn first: they define α, β and p·r of the structure
            "Ky": ((b, "β"), (a, "α")),
            "Kn": ((b, "β"), (pr, "p·r")),
            "G0": ((s, "s"), (s, "s")),
            "G1": ((s, "s"), (a, "α")),
            "G2": ((s, "s"), (pr, "p·r")),
            "Ke": ((b, "β"), (s, "s")),
        }
        for name, ((rows, rl), (cols, cl)) in expected.items():
            shape = self._fixed[name].shape
            if shape[1] != cols:
                raise DimensionError(f"{name} has {shape[1]} columns; expected {cl}={cols}")
            if shape[0] != rows:
                raise DimensionError(f"{name} has {shape[0]} rows; expected {rl}={rows}")

    def matrices(self, gain_vector: Any) -> dict[str, np.ndarray]:
        """Controller matrices for the free gains ``gain_vector`` (ordered as :attr:`free_names`)."""
        k = np.asarray(gain_vector, dtype=float).ravel()
        if k.size != self.n_free:
            raise DimensionError(f"gain vector has {k.size} entries; expected {self.n_free} free gains")
        out = {}
        for name in MATRIX_NAMES:
            mat = self._fixed[name].copy()
            flat_idx, gain_idx = self._slots[name]
            if flat_idx.size:
                mat.flat[flat_idx] = k[gain_idx]
            out[name] = mat
        return out


class ClosedLoop:
    """Closed-loop matrix Φ̂(K) compiled once for a model, internal model and gain structure.

    Parameters
    ----------
    structure : ModelStructure
    internal_model : InternalModel
    gains : GainStructure

    Notes
    -----
    The object is read-only after construction, so it can be shared by a
    control thread and a solver thread.  It owns one work buffer, the power
    stack of the gain solver (:attr:`workspace`), which a solve takes with
    :meth:`~arsc_rt.control.charpoly.PowerWorkspace.try_acquire`; a
    concurrent solve that does not get it uses a private one.
    """

    def __init__(self, structure: ModelStructure, internal_model: InternalModel, gains: GainStructure) -> None:
        gains.validate(structure, internal_model)
        self.structure = structure
        self.internal_model = internal_model
        self.gains = gains
        a, b, r = structure.n_outputs, structure.n_inputs, structure.n_regulated
        p, s = internal_model.order, gains.s
        nx = structure.n_states
        pr = p * r
        self.n_x, self.n_eta, self.n_eps = nx, pr, s
        self.M = nx + pr + s
        c_m = output_matrix(structure)
        c_star, b_star = internal_model.compensator(r)
        fixed = gains.fixed_values
        # Row β × M: u = L X for the fixed gains, so the top block is Φpad + Γ L.
        self._L_fixed = np.hstack([fixed["Ky"] @ c_m, fixed["Kn"], fixed["Ke"]])
        lower = np.zeros((pr + s, self.M))
        lower[:pr, :nx] = b_star @ structure.regulation_matrix() @ c_m
        lower[:pr, nx : nx + pr] = c_star
        lower[pr:, :nx] = fixed["G1"] @ c_m
        lower[pr:, nx : nx + pr] = fixed["G2"]
        lower[pr:, nx + pr :] = fixed["G0"]
        self._lower = lower
        col_offset = {"G0": nx + pr, "G1": nx - a, "G2": nx, "Ky": nx - a, "Ke": nx + pr, "Kn": nx}
        n_free = gains.n_free
        cols = np.empty(n_free, dtype=int)
        u_static = np.zeros((self.M, n_free))
        input_gain: list[int] = []
        input_row: list[int] = []
        for g, (name, i, j) in enumerate(gains.free_locations):
            cols[g] = col_offset[name] + j
            if name in ("Ky", "Ke", "Kn"):
                input_gain.append(g)
                input_row.append(i)
            else:
                u_static[nx + pr + i, g] = 1.0
        self.columns = cols
        self.columns.setflags(write=False)
        # Flat indices of W[i, g] = e_(c_g)ᵀ A^i u_g in [I; A; …; A^(M-1)]·U (solver hot path).
        self._jacobian_gather = gather_index(self.M, cols)
        self.workspace = PowerWorkspace(self.M)
        self._u_static = u_static
        self._input_gain = np.array(input_gain, dtype=int)
        self._input_row = np.array(input_row, dtype=int)
        self._select = np.zeros((n_free, self.M))
        self._select[np.arange(n_free), cols] = 1.0
        self._b = b
        self._gain_shape = (n_free,)
        self._compile_theta_map()

    def _compile_theta_map(self) -> None:
        """Precompute the linear map Θ ↦ (A0, U).

        Φ and Γ are linear in Θ and A0, U are linear in (Φ, Γ), so probing with
        unit parameter vectors gives the map exactly; on line it costs one
        small matmul instead of a realization and a block assembly.
        """
        st = self.structure
        n_theta = st.n_outputs * st.n_params
        M, G = self.M, self.n_free
        MM = M * M
        # Where u_g lands in vec(Φ̂): entry (m, c_g) of the matrix, i.e. flat index m·M + c_g.
        self._op_rows = np.arange(M)[:, None] * M + self.columns[None, :]
        self._op_cols = np.broadcast_to(np.arange(G)[None, :], (M, G)).copy()
        n_op = MM * (G + 1)
        zero = np.zeros((st.n_outputs, st.n_params))
        A0c, Uc = self.base(*realize(st, zero)[:2])
        const_ext = np.concatenate([self.operator(A0c, Uc).ravel(), Uc.ravel()])
        rows_ext = np.empty((n_theta, n_op + M * G))
        for q in range(n_theta):
            unit = zero.copy()
            unit.flat[q] = 1.0
            A0q, Uq = self.base(*realize(st, unit)[:2])
            rows_ext[q] = np.concatenate([self.operator(A0q, Uq).ravel(), Uq.ravel()]) - const_ext
        self._theta_map_ext = rows_ext
        self._theta_const_ext = const_ext
        self._n_op = n_op
        self._theta_shape = (st.n_outputs, st.n_params)
        self._op_shape = (MM, G + 1)
        self._u_shape = (M, G)

    def operator(self, A0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The affine map of the gains as one matrix: ``vec Φ̂(K) = L · [K; 1]``.

        Returns
        -------
        L : ndarray, shape (M·M, G+1)
            Column ``g < G`` is ``vec(u_g e_(c_g)ᵀ)``, the last column ``vec(A0)``.
        """
        M, G = self.M, self.n_free
        L = np.zeros((M * M, G + 1))
        L[:, G] = A0.reshape(-1)
        L[self._op_rows, self._op_cols] = U
        return L

    def operator_from_theta(self, theta: Any) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`operator` and ``U`` of :meth:`base` straight from Θ (one matmul through a precompiled map)."""
        if type(theta) is np.ndarray and theta.shape == self._theta_shape and theta.dtype == np.float64:
            th = theta  # already what check_theta would return
        else:
            th = self.structure.check_theta(theta)
        v = th.reshape(-1).dot(self._theta_map_ext)
        v += self._theta_const_ext
        n_op = self._n_op
        return v[:n_op].reshape(self._op_shape), v[n_op:].reshape(self._u_shape)

    @property
    def free_names(self) -> tuple[str, ...]:
        """Names of the free gains (the order of every gain vector)."""
        return self.gains.free_names

    @property
    def n_free(self) -> int:
        """Number of free gains."""
        return self.gains.n_free

    def _check(self, Phi: np.ndarray, Gamma: np.ndarray) -> None:
        nx = self.n_x
        if Phi.shape != (nx, nx):
            raise DimensionError(f"Phi has shape {Phi.shape}; expected (α·N, α·N)=({nx}, {nx})")
        if Gamma.shape != (nx, self._b):
            raise DimensionError(f"Gamma has shape {Gamma.shape}; expected (α·N, β)=({nx}, {self._b})")

    def base(self, Phi: Any, Gamma: Any) -> tuple[np.ndarray, np.ndarray]:
        """Φ̂ with every free gain at zero, and the rank-one vectors.

        Returns
        -------
        A0 : ndarray, shape (M, M)
            Φ̂(0) (fixed gains only).
        U : ndarray, shape (M, G)
            Column ``g`` is ``u_g``; Φ̂(K) = A0 + Σ_g K_g u_g e_(c_g)ᵀ.
        """
        Phi = np.asarray(Phi, dtype=float)
        Gamma = np.asarray(Gamma, dtype=float)
        self._check(Phi, Gamma)
        nx = self.n_x
        A0 = np.empty((self.M, self.M))
        np.matmul(Gamma, self._L_fixed, out=A0[:nx])
        A0[:nx, :nx] += Phi
        A0[nx:] = self._lower
        U = self._u_static.copy()
        if self._input_gain.size:
            U[:nx, self._input_gain] = Gamma[:, self._input_row]
        return A0, U

    def compose(self, A0: np.ndarray, U: np.ndarray, gain_vector: np.ndarray) -> np.ndarray:
        """Φ̂(K) from :meth:`base` output: ``A0 + (U·diag K) E`` in one matmul."""
        return A0 + (U * gain_vector) @ self._select

    def check_gains(self, gain_vector: Any) -> np.ndarray:
        """Return the gain vector as floats after checking its length."""
        k = gain_vector
        if type(k) is np.ndarray and k.shape == self._gain_shape and k.dtype == np.float64:
            return k
        k = np.asarray(gain_vector, dtype=float).ravel()
        if k.size != self.n_free:
            raise DimensionError(f"gain vector has {k.size} entries; expected {self.n_free} free gains")
        return k

    def assemble(self, Phi: Any, Gamma: Any, gain_vector: Any) -> np.ndarray:
        """Closed-loop matrix Φ̂(K) (001 eq. 22) for plant ``(Φ, Γ)`` and free gains ``K``."""
        A0, U = self.base(Phi, Gamma)
        return self.compose(A0, U, self.check_gains(gain_vector))

    def perturbed_stack(self, Phi: Any, Gamma: Any, gain_vector: Any) -> np.ndarray:
        """Stack ``[Φ̂(K), Φ̂(K + e_1), …, Φ̂(K + e_G)]`` of shape (G+1, M, M).

        Each unit perturbation adds ``u_g`` to column ``c_g``; the stack is built
        by one broadcast add, ready for :func:`~arsc_rt.control.charpoly.charpoly_batch`.
        """
        A0, U = self.base(Phi, Gamma)
        A = self.compose(A0, U, self.check_gains(gain_vector))
        G = self.n_free
        stack = np.broadcast_to(A, (G + 1, self.M, self.M)).copy()
        stack[np.arange(1, G + 1), :, self.columns] += U.T
        return stack

    def assemble_theta(self, theta: Any, gain_vector: Any) -> np.ndarray:
        """Φ̂(K) straight from model parameters Θ."""
        Phi, Gamma, _ = realize(self.structure, theta)
        return self.assemble(Phi, Gamma, gain_vector)
