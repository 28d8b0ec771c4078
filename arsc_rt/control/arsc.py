"""The on-line ARSC algorithm: estimation, next input, gain updating (000 Fig. 14).

:class:`AdaptiveServo` is transport-agnostic and does no threading itself.  A
runtime typically does, per tick::

    servo.input_applied(u_written)          # what the actuator really got
    step = servo.control_step(y_m, y_ref)   # RLS + next input
    ... write step.u at the next tick boundary ...

and, as often as it likes (every tick or every N ticks, in the same thread or
in a worker)::

    request = servo.request_gains()         # immutable snapshot, control thread
    result = AdaptiveServo.solve(request)   # pure, any thread
    verdict = servo.offer_gains(result)     # policy + atomic swap, control thread

A gain set offered there acts from the next tick on, one estimate behind. The
papers' order (001 §3: estimate θ̂(k), place the gains for θ̂(k), then compute
u(k)) splits the tick in two around the gain update::

    servo.input_applied(u_written)
    servo.estimate(y_m)                                  # RLS + regressor shift
    servo.offer_gains(AdaptiveServo.solve(servo.request_gains()))
    step = servo.control_step(y_m, y_ref, estimated=True)  # next input only

so that the gains in use at a process change are those of the estimate that
has just seen it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .controller import ServoController
from .errors import DimensionError, GainRejectedError, InvalidParameterError, NonFiniteError
from .internal_model import InternalModel
from .model import ModelStructure, Regressor
from .policy import AcceptancePolicy, Verdict
from .rls import RLSEstimator, RLSUpdate
from .solver import PlacementResult, desired_coefficients, place_poles_theta
from .structure import ClosedLoop, GainStructure

__all__ = ["AdaptiveServo", "ControlStep", "GainRequest"]


@dataclass(frozen=True)
class ControlStep:
    """Outcome of one control tick.

    Attributes
    ----------
    u : ndarray, shape (β,)
        Input to apply at the next tick (clipped to the limits).
    saturated : bool
        True if ``u`` was clipped.
    rls : RLSUpdate or None
        Estimator outcome (None while the regressor is still filling).
    measurement_valid : bool
        False if ``y_m`` was not finite: then ``u`` is the previous input held,
        and the compensator did not advance.
    """

    u: np.ndarray
    saturated: bool
    rls: RLSUpdate | None
    measurement_valid: bool = True


@dataclass(frozen=True)
class GainRequest:
    """Everything a gain solve needs, as an immutable snapshot.

    Attributes
    ----------
    closed_loop : ClosedLoop
        Compiled structure (read-only, shareable between threads).
    theta : ndarray
        Copy of the estimate at request time.
    warm_start : ndarray
        Last accepted gains.
    desired : ndarray
        Target coefficients ``[1, d1*, …, dM*]``.
    sequence : int
        Increasing request number.
    max_iter : int
    tol : float
    """

    closed_loop: ClosedLoop
    theta: np.ndarray
    warm_start: np.ndarray
    desired: np.ndarray
    sequence: int
    max_iter: int = 8
    tol: float = 1e-10


def _frozen(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


def _frozen_owned(arr: np.ndarray) -> np.ndarray:
    """Mark a fresh float array (a copy nobody else holds) read-only."""
    arr.setflags(write=False)
    return arr


class AdaptiveServo:
    """Adaptive robust servo controller (RLS + robust servo law + on-line pole placement).

    Parameters
    ----------
    structure : ModelStructure
    internal_model : InternalModel
    gain_structure : GainStructure
    theta0 : array_like, shape (α, n_params)
        Initial estimate (e.g. from :func:`~arsc_rt.control.learning.fit_initial`).
    poles : sequence of complex
        Desired closed-loop poles (M of them; complex ones in conjugate pairs).
    u_min, u_max : array_like
        Input limits.
    y_ref : array_like or float, default 0.0
        Reference used when :meth:`control_step` gets none.
    gains : array_like, optional
        Initial gains.  If omitted they are solved for ``theta0`` now and must
        pass the policy (else :class:`GainRejectedError`).
    policy : AcceptancePolicy, optional
    dead_zone, k0, reset_period, forgetting, adapt_mask, trace_max, adapt_directions
        Passed to :class:`~arsc_rt.control.rls.RLSEstimator`.
    anti_windup : bool, default True
    max_iter : int, default 8
    tol : float, default 1e-10
        Newton settings of the gain solve.
    """

    def __init__(
        self,
        structure: ModelStructure,
        internal_model: InternalModel,
        gain_structure: GainStructure,
        theta0: Any,
        poles: Sequence[complex],
        *,
        u_min: Any,
        u_max: Any,
        y_ref: Any = 0.0,
        gains: Any = None,
        policy: AcceptancePolicy | None = None,
        dead_zone: float = 0.0,
        k0: float = 1.0,
        reset_period: int = 0,
        forgetting: float | Sequence[float] = 1.0,
        adapt_mask: Any = None,
        trace_max: float = 1e6,
        adapt_directions: Sequence[Any] | None = None,
        anti_windup: bool = True,
        max_iter: int = 8,
        tol: float = 1e-10,
    ) -> None:
        self.structure = structure
        self.closed_loop = ClosedLoop(structure, internal_model, gain_structure)
        self.policy = policy if policy is not None else AcceptancePolicy()
        self.estimator = RLSEstimator(
            structure,
            theta0,
            dead_zone=dead_zone,
            k0=k0,
            reset_period=reset_period,
            forgetting=forgetting,
            adapt_mask=adapt_mask,
            trace_max=trace_max,
            adapt_directions=adapt_directions,
        )
        self.regressor = Regressor(structure)
        self._max_iter, self._tol = int(max_iter), float(tol)
        self._desired = self._coefficients(poles)
        self.controller = ServoController(
            structure, internal_model, gain_structure, u_min=u_min, u_max=u_max, anti_windup=anti_windup
        )
        self.set_reference(y_ref)
        self._alpha, self._beta, self._r = structure.n_outputs, structure.n_inputs, structure.n_regulated
        self._u_pending = [0.0] * structure.n_inputs  # Python floats, like the estimator's hot path
        #: :meth:`estimate` ran in this tick (and its outcome), for ``control_step(estimated=True)``.
        self._estimated = False
        self._estimated_update: RLSUpdate | None = None
        self._sequence = 0
        self.n_accepted = 0
        self.n_rejected = 0
        self.last_reason = ""
        self.last_result: PlacementResult | None = None
        if gains is not None:
            if not self.controller.set_gains(gains):
                raise NonFiniteError("initial gains must be finite")
            self._warm = _frozen(self.controller.gains)
        else:
            self._warm = _frozen(np.zeros(self.closed_loop.n_free))
            verdict = self.offer_gains(self.solve(self.request_gains()))
            if not verdict.accepted:
                raise GainRejectedError(f"initial gains for theta0 rejected: {verdict.reason}")

    def _coefficients(self, poles: Sequence[complex]) -> np.ndarray:
        coeffs = desired_coefficients(poles)
        if coeffs.size != self.closed_loop.M + 1:
            raise DimensionError(f"poles has {coeffs.size - 1} entries; expected M={self.closed_loop.M}")
        return coeffs  # read-only, and it carries the poles' radius for the solver

    @property
    def desired(self) -> np.ndarray:
        """Current target coefficients (read-only)."""
        return self._desired

    @property
    def theta(self) -> np.ndarray:
        """Current estimate (copy)."""
        return self.estimator.theta

    @property
    def gains(self) -> np.ndarray:
        """Gains in use (read-only)."""
        return self.controller.gains

    @property
    def y_ref(self) -> np.ndarray:
        """Reference used when :meth:`control_step` gets none (copy)."""
        return self._y_ref.copy()

    def set_poles(self, poles: Sequence[complex]) -> None:
        """Change the desired poles on line; the next :meth:`request_gains` uses them."""
        self._desired = self._coefficients(poles)

    def set_reference(self, y_ref: Any) -> None:
        """Change the default reference on line (no reset)."""
        ref = np.asarray(y_ref, dtype=float)
        r = self.structure.n_regulated
        ref = np.full(r, float(ref)) if ref.ndim == 0 else ref.ravel()
        if ref.size != r:
            raise DimensionError(f"y_ref has {ref.size} entries; expected r={r}")
        if not np.all(np.isfinite(ref)):
            raise NonFiniteError(f"y_ref {ref.tolist()} is not finite")
        self._y_ref = ref
        self._y_ref_list = ref.tolist()

    def input_applied(self, u: Any) -> None:
        """Tell the servo which input the actuator really received at this tick.

        Call it before :meth:`control_step` of the same tick; without it the
        last computed input is assumed applied.
        """
        ul = np.asarray(u, dtype=float).ravel().tolist()
        if len(ul) != self._beta:
            raise DimensionError(f"u has {len(ul)} entries; expected β={self._beta}")
        if not math.isfinite(sum(ul)):
            raise NonFiniteError(f"applied input {ul} is not finite")
        self._u_pending = ul

    def _estimate(self, yl: list[float], adapt: bool = True) -> RLSUpdate | None:
        update = None
        regressor = self.regressor
        if regressor.ready and adapt:
            update = self.estimator._update_lists(regressor._phi_list(), yl)
        # The delay line keeps its timing even for a bad sample; RLS rejects regressors holding it.
        regressor._push_lists(yl, self._u_pending)
        return update

    def estimate(self, y_m: Any, *, adapt: bool = True) -> RLSUpdate | None:
        """The estimator half of a tick: RLS update with ``y_m``, regressor shift.

        Call :meth:`input_applied` first, and :meth:`control_step` with ``estimated=True``
        after it in the same tick (a gain update may come in between: see the module).
        With ``adapt`` False the measurement only enters the regressor (a doubtful one, e.g. a
        window that held rejected samples: the loop uses it, the estimate does not learn from
        it). Returns the estimator's outcome (None while the regressor is still filling, or
        when not adapting).
        """
        yl = np.asarray(y_m, dtype=float).reshape(-1).tolist()
        if len(yl) != self._alpha:
            raise DimensionError(f"y_m has {len(yl)} entries; expected α={self._alpha}")
        update = self._estimate(yl, adapt)
        self._estimated, self._estimated_update = True, update
        return update

    def control_step(self, y_m: Any, y_ref: Any = None, *, estimated: bool = False) -> ControlStep:
        """One tick: estimator update, regressor shift, next input.

        Parameters
        ----------
        y_m : array_like, shape (α,)
            Measurement of this tick.
        y_ref : array_like, optional
            Reference of this tick (default: :meth:`set_reference` value).
        estimated : bool, default False
            :meth:`estimate` has run on ``y_m`` in this tick already: only the next input
            is computed here.

        Returns
        -------
        ControlStep
        """
        yl = np.asarray(y_m, dtype=float).reshape(-1).tolist()
        if len(yl) != self._alpha:
            raise DimensionError(f"y_m has {len(yl)} entries; expected α={self._alpha}")
        if y_ref is None:
            ref = self._y_ref_list
        else:  # validate before any state changes
            ref_arr = np.asarray(y_ref, dtype=float)
            r = self._r
            ref = [float(ref_arr)] * r if ref_arr.ndim == 0 else ref_arr.reshape(-1).tolist()
            if len(ref) != r:
                raise DimensionError(f"y_ref has {len(ref)} entries; expected r={r}")
            if not math.isfinite(sum(ref)):
                raise NonFiniteError(f"y_ref {ref} is not finite")
        if estimated:
            if not self._estimated:
                raise InvalidParameterError("control_step(estimated=True) needs estimate() of this tick first")
            update = self._estimated_update
            self._estimated, self._estimated_update = False, None
        else:
            update = self._estimate(yl)
        if not math.isfinite(sum(yl)):
            return ControlStep(np.array(self._u_pending), self.controller.saturated, update, False)
        u = self.controller._step_lists(yl, ref)
        self._u_pending = u
        return ControlStep(np.array(u), self.controller.saturated, update, True)

    def bumpless_start(self, y_m: Any, u_current: Any) -> np.ndarray:
        """Hand over from manual input ``u_current`` without a bump (see :meth:`ServoController.bumpless_start`)."""
        out = self.controller.bumpless_start(y_m, u_current)
        self._u_pending = np.asarray(u_current, dtype=float).ravel().tolist()
        return out

    def request_gains(self) -> GainRequest:
        """Snapshot for a gain solve (call from the control thread)."""
        self._sequence += 1
        return GainRequest(
            self.closed_loop,
            _frozen_owned(self.estimator.theta),
            self._warm,
            self._desired,
            self._sequence,
            self._max_iter,
            self._tol,
        )

    @staticmethod
    def solve(request: GainRequest) -> PlacementResult:
        """Pure gain computation for a request (safe to call from another thread)."""
        return place_poles_theta(
            request.closed_loop,
            request.theta,
            request.desired,
            request.warm_start,
            max_iter=request.max_iter,
            tol=request.tol,
        )

    def offer_gains(self, result: PlacementResult) -> Verdict:
        """Judge a result; if accepted, swap the controller gains atomically.

        A result computed for other poles than the current ones (``set_poles``
        in between) or for another gain structure is rejected as stale.
        """
        self.last_result = result
        names = self.closed_loop.free_names
        if result.names is not names and tuple(result.names) != names:
            verdict = Verdict(False, "stale: gain names differ from this controller's structure")
        elif result.desired is not self._desired and not np.array_equal(result.desired, self._desired):
            verdict = Verdict(False, "stale: desired poles changed since the request")
        else:
            verdict = self.policy.judge(result)
            if verdict.accepted and self.policy.checks_loop:
                # Against the estimate as it stands now: is this gain set safe for the plant we
                # now believe in (a stable compensator, a margin for the process gain)?
                verdict = self.policy.judge_loop(self.closed_loop, self.estimator.theta, result.gains)
        if verdict.accepted and self.controller.set_gains(result.gains):
            self._warm = result.gains if not result.gains.flags.writeable else _frozen(result.gains)
            self.n_accepted += 1
        else:
            self.n_rejected += 1
        self.last_reason = verdict.reason
        return verdict

    def update_gains(self) -> Verdict:
        """Synchronous request → solve → offer."""
        return self.offer_gains(self.solve(self.request_gains()))

    def state(self) -> dict[str, Any]:
        """Snapshot of estimator, regressor, controller and pending input."""
        return {
            "estimator": self.estimator.state(),
            "regressor": self.regressor.state(),
            "controller": self.controller.state(),
            "u_pending": np.array(self._u_pending),
            "warm_start": np.array(self._warm),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a snapshot taken with :meth:`state`."""
        self.estimator.set_state(state["estimator"])
        self.regressor.set_state(state["regressor"])
        self.controller.set_state(state["controller"])
        self._u_pending = np.asarray(state["u_pending"], dtype=float).ravel().tolist()
        self._warm = _frozen(state["warm_start"])
