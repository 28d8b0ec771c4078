"""Control laws the estimator task can run: ARSC, and the baselines it is compared with.

All laws work on nondimensional signals (outputs divided by their scales, the input by
``actuator.scale_v``) and share one small interface, so the runtime, the records and the
``compare`` table treat them alike:

- ``arsc``: the adaptive robust servocontroller (:class:`~arsc_rt.control.AdaptiveServo`);
- ``pi``: a fixed-gain PI on the regulated output, tuned at one depth;
- ``constant_feed``: the programmer's constant conservative feed, held by a feed PI loop;
- ``oracle``: the robust servo with gains placed, every period, for the TRUE frozen-time
  model of the simulated plant (see docs/arsc.md) — a bound, not a product.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from arsc_rt.control import (
    AcceptancePolicy,
    AdaptiveServo,
    ClosedLoop,
    GainStructure,
    InternalModel,
    ModelStructure,
    RLSEstimator,
    ServoController,
    desired_coefficients,
)
from arsc_rt.control.errors import GainRejectedError
from arsc_rt.control.solver import place_poles_theta


def _column_name(param: str) -> str:
    """'-A1[0,1]' → 'mA1_0_1': a CSV-safe column name for a model parameter."""
    out = param.replace("-", "m").replace("[", "_").replace(",", "_").replace("]", "")
    return out


class ControlLaw(Protocol):
    """What the input task needs of a law (nondimensional signals); :class:`Law` implements it."""

    name: str
    gain_names: tuple[str, ...]
    theta_names: tuple[str, ...]
    uses_gain_task: bool
    #: The law's gain health: True after ``degraded_after`` consecutive rejected gain sets.
    degraded: bool
    consecutive_rejections: int
    #: What the law does while degraded (``fixed_law``: its fallback drives), for the log.
    degraded_mode: str

    @property
    def using_fallback(self) -> bool: ...

    def gain_solver(self) -> Callable[[Any], Any] | None: ...
    def resume(self, y: np.ndarray, u_current: np.ndarray) -> None: ...
    def observe(self, y: np.ndarray, u_applied: np.ndarray) -> None: ...
    def track(self, y: np.ndarray, u_applied: np.ndarray) -> None: ...
    def cap(self, u_max: float) -> None: ...
    def estimate(self, y: np.ndarray, u_applied: np.ndarray, *, adapt: bool = True) -> None: ...
    def step(self, y: np.ndarray, r: np.ndarray, u_applied: np.ndarray) -> np.ndarray: ...
    def request(self) -> Any: ...
    def offer(self, result: Any) -> tuple[bool, str]: ...
    def gains(self) -> list[float]: ...
    def theta(self) -> list[float]: ...
    def set_poles(self, poles: Sequence[complex]) -> None: ...


class Law:
    """Base: a law that needs no history and has no gains."""

    name = "law"
    gain_names: tuple[str, ...] = ()
    theta_names: tuple[str, ...] = ()
    uses_gain_task = False
    degraded = False
    consecutive_rejections = 0
    degraded_mode = ""

    @property
    def using_fallback(self) -> bool:
        """True while a conservative fallback law drives instead of this one."""
        return False

    def gain_solver(self) -> Callable[[Any], Any] | None:
        """The pure gain solve the gain task runs for this law (None: the law has no gain task)."""
        return None

    def resume(self, y: np.ndarray, u_current: np.ndarray) -> None:
        """Bumpless entry into automatic control from ``u_current``."""

    def observe(self, y: np.ndarray, u_applied: np.ndarray) -> None:
        """Keep histories up to date while another mode drives the actuator."""

    def track(self, y: np.ndarray, u_applied: np.ndarray) -> None:
        """The supervisor applied ``u_applied`` instead of the law's output: stop windup."""
        self.resume(y, u_applied)

    def cap(self, u_max: float) -> None:
        """The supervisor's command ceiling for this period (nondimensional; ``inf``: none).

        A law with an input limit treats the ceiling as its own upper limit, with the same
        anti-windup as at the drive's limit, so that a feed governor below the set point's
        need gives a loop sitting at the ceiling, not a compensator re-aligned every period.
        """

    def estimate(self, y: np.ndarray, u_applied: np.ndarray, *, adapt: bool = True) -> None:
        """The estimator half of this period's :meth:`step`, run before it so that the gains of
        the new estimate can be offered in between; with ``adapt`` False the measurement enters
        the history only (laws without an estimator: nothing)."""

    def step(self, y: np.ndarray, r: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        raise TypeError(f"{type(self).__name__} must implement step")

    def request(self) -> Any:
        return None

    def offer(self, result: Any) -> tuple[bool, str]:
        return False, "this law has no gains"

    def gains(self) -> list[float]:
        return []

    def theta(self) -> list[float]:
        return []

    def set_poles(self, poles: Sequence[complex]) -> None:
        """Laws without pole placement ignore new poles."""

    def reseed(self, theta0: np.ndarray, **estimator: Any) -> tuple[bool, str]:
        """Laws without an estimated model keep running as they are (see :meth:`ArscLaw.reseed`)."""
        return False, "this law has no estimated model"

    @property
    def counts(self) -> tuple[int, int]:
        return 0, 0


class PILaw(Law):
    """Velocity-form PI: u(k) = u(k−1) + kp (e(k) − e(k−1)) + ki e(k), e = r − y[out]."""

    name = "pi"

    def __init__(
        self, kp: float, ki: float, *, output: int, u_min: float, u_max: float, target: float | None = None
    ) -> None:
        self.kp, self.ki = float(kp), float(ki)
        self.output = int(output)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self._u_max_drive = self.u_max
        self.target = target
        self._u = 0.0
        self._e = 0.0

    def _error(self, y: np.ndarray, r: np.ndarray) -> float:
        ref = self.target if self.target is not None else float(r[0])
        return ref - float(y[self.output])

    def resume(self, y: np.ndarray, u_current: np.ndarray) -> None:
        self._u = float(u_current[0])
        self._e = float("nan")

    def cap(self, u_max: float) -> None:
        self.u_max = max(self.u_min, min(self._u_max_drive, float(u_max)))

    def step(self, y: np.ndarray, r: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        e = self._error(y, r)
        de = 0.0 if self._e != self._e else e - self._e
        u = self._u + self.kp * de + self.ki * e
        u = min(max(u, self.u_min), self.u_max)  # clamping doubles as anti-windup
        self._u, self._e = u, e
        return np.array([u])


class ArscLaw(Law):
    """The adaptive robust servocontroller, with a conservative fallback law.

    The fallback (a :class:`PILaw`) drives the actuator while no gain set has been
    accepted yet (for example when the initial design is structurally singular), and,
    with ``degraded: fixed_law``, after ``degraded_after`` consecutive rejections.
    """

    name = "arsc"
    uses_gain_task = True
    _RLS_KEYS = ("dead_zone", "k0", "reset_period", "forgetting", "adapt_mask", "adapt_directions", "trace_max")

    def __init__(
        self,
        servo_kwargs: dict[str, Any],
        *,
        fallback: PILaw,
        initial_gains: dict[str, float],
        degraded_mode: str,
        degraded_after: int,
    ) -> None:
        self.fallback = fallback
        #: The estimator settings the law was built with (the defaults of a re-seed).
        self._rls_kwargs = {k: servo_kwargs[k] for k in self._RLS_KEYS if k in servo_kwargs}
        mask = servo_kwargs.get("adapt_mask")
        self._fixed = mask is not None and not np.any(mask) and servo_kwargs.get("adapt_directions") is None
        self.degraded_mode = degraded_mode
        self.degraded_after = int(degraded_after)
        self.initial_design_reason = "accepted"
        try:
            self.servo = AdaptiveServo(**servo_kwargs)
            self.good = True
        except GainRejectedError as err:
            gs: GainStructure = servo_kwargs["gain_structure"]
            start = [float(initial_gains.get(n, 0.0)) for n in gs.free_names]
            self.servo = AdaptiveServo(**servo_kwargs, gains=start)
            self.good = bool(initial_gains)
            self.initial_design_reason = str(err)
        s = self.servo.structure
        self.gain_names = tuple(self.servo.closed_loop.free_names)
        self.theta_names = tuple(
            f"theta{i}_{_column_name(name)}" for i in range(s.n_outputs) for name in s.param_names(i)
        )
        self.consecutive_rejections = 0
        self.degraded = False
        self._using_fallback = not self.good
        self._u_max_drive = self.servo.controller.u_max.copy()
        #: :meth:`estimate` ran for this period's :meth:`step`.
        self._estimated = False

    def cap(self, u_max: float) -> None:
        c = self.servo.controller
        c.u_max = np.maximum(c.u_min, np.minimum(self._u_max_drive, float(u_max)))
        self.fallback.cap(u_max)

    @property
    def using_fallback(self) -> bool:
        return self._using_fallback

    def gain_solver(self) -> Callable[[Any], Any]:
        return self.servo.solve

    def resume(self, y: np.ndarray, u_current: np.ndarray) -> None:
        self.servo.bumpless_start(y, u_current)
        self.fallback.resume(y, u_current)

    def observe(self, y: np.ndarray, u_applied: np.ndarray) -> None:
        self.servo.regressor.push(y, u_applied)
        self.servo.input_applied(u_applied)

    def estimate(self, y: np.ndarray, u_applied: np.ndarray, *, adapt: bool = True) -> None:
        self.servo.input_applied(u_applied)
        self.servo.estimate(y, adapt=adapt)
        self._estimated = True

    def step(self, y: np.ndarray, r: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        estimated, self._estimated = self._estimated, False
        self.servo.input_applied(u_applied)
        want_fallback = (not self.good) or (self.degraded and self.degraded_mode == "fixed_law")
        if self._using_fallback and not want_fallback:
            # Hand back to ARSC without a bump, from the input the fallback was giving.
            self.servo.bumpless_start(y, u_applied)
        elif want_fallback and not self._using_fallback:
            self.fallback.resume(y, u_applied)
        self._using_fallback = want_fallback
        out = self.servo.control_step(y, r, estimated=estimated)
        if want_fallback:
            return self.fallback.step(y, r, u_applied)
        return out.u

    def request(self) -> Any:
        return self.servo.request_gains()

    def offer(self, result: Any) -> tuple[bool, str]:
        verdict = self.servo.offer_gains(result)
        if verdict.accepted:
            self.good = True
            self.consecutive_rejections = 0
            self.degraded = False
        else:
            self.consecutive_rejections += 1
            if self.consecutive_rejections >= self.degraded_after:
                self.degraded = True
        return bool(verdict.accepted), str(verdict.reason)

    def gains(self) -> list[float]:
        return self.servo.gains.tolist()

    def theta(self) -> list[float]:
        return self.servo.theta.ravel().tolist()

    def set_poles(self, poles: Sequence[complex]) -> None:
        self.servo.set_poles(poles)

    def reseed(self, theta0: np.ndarray, **estimator: Any) -> tuple[bool, str]:
        """Another model from now on (a tool's learned model at a tool change).

        The estimator starts again at ``theta0`` with its initial covariance (``estimator``:
        the RLS settings of the new model, e.g. ``adapt_directions``, ``k0``, ``forgetting``;
        those not given are the law's own), the regressor keeps the measured history, and the
        gains are designed for ``theta0`` with the poles in force. A design the acceptance
        policy rejects leaves the gains in use. A law built without adaptation (all of
        ``adapt_mask`` false) stays without. Call :meth:`resume` before the next step (the
        re-entry is bumpless). Returns the design's verdict (accepted, reason).
        """
        kwargs = {**self._rls_kwargs, **{k: v for k, v in estimator.items() if k in self._RLS_KEYS}}
        if self._fixed:
            kwargs["adapt_mask"] = np.zeros_like(np.asarray(theta0, dtype=float), dtype=bool)
            kwargs["adapt_directions"] = None
        s = self.servo
        s.estimator = RLSEstimator(s.structure, np.asarray(theta0, dtype=float), **kwargs)
        # The compensator starts afresh, as at the start of a job: its error integral belongs
        # to the old loop, whose gains weighed it differently.
        s.controller.reset()
        verdict = s.update_gains()
        if verdict.accepted:
            self.good = True
            self.consecutive_rejections = 0
            self.degraded = False
        return bool(verdict.accepted), str(verdict.reason)

    @property
    def counts(self) -> tuple[int, int]:
        return self.servo.n_accepted, self.servo.n_rejected


class OracleLaw(Law):
    """The robust servo law with gains placed each period for the true frozen-time model."""

    name = "oracle"

    def __init__(
        self,
        structure: ModelStructure,
        internal_model: InternalModel,
        gain_structure: GainStructure,
        poles: Sequence[complex],
        true_theta: Callable[[], np.ndarray],
        *,
        u_min: float,
        u_max: float,
        policy: AcceptancePolicy,
    ) -> None:
        self.closed_loop = ClosedLoop(structure, internal_model, gain_structure)
        self.controller = ServoController(structure, internal_model, gain_structure, u_min=u_min, u_max=u_max)
        self.desired = desired_coefficients(poles)
        self.true_theta = true_theta
        self.policy = policy
        self.gain_names = tuple(self.closed_loop.free_names)
        self._warm = np.zeros(len(self.gain_names))
        self.accepted = 0
        self.rejected = 0
        self._u_max_drive = self.controller.u_max.copy()

    def cap(self, u_max: float) -> None:
        c = self.controller
        c.u_max = np.maximum(c.u_min, np.minimum(self._u_max_drive, float(u_max)))

    def _place(self) -> None:
        result = place_poles_theta(self.closed_loop, self.true_theta(), self.desired, self._warm)
        if self.policy.judge(result).accepted and self.controller.set_gains(result.gains):
            self._warm = np.array(result.gains)
            self.accepted += 1
        else:
            self.rejected += 1

    def resume(self, y: np.ndarray, u_current: np.ndarray) -> None:
        self._place()
        self.controller.bumpless_start(y, u_current)

    def step(self, y: np.ndarray, r: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        self._place()
        return self.controller.step(y, r)

    def gains(self) -> list[float]:
        return self.controller.gains.tolist()

    def set_poles(self, poles: Sequence[complex]) -> None:
        self.desired = desired_coefficients(poles)

    @property
    def counts(self) -> tuple[int, int]:
        return self.accepted, self.rejected
