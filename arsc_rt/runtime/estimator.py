"""The input task: one step per control period (the papers' estimator/input routine).

Per step, in this order:

1. pick up a finished gain solve and offer it to the acceptance policy (the swap happens
   here, between two input computations);
2. take what the machine says about the operation (:class:`hal.base.Operation`, with the
   boundary): a tool change is announced to the ``on_tool_change`` subscribers, a set
   point from the program replaces the job's reference;
3. judge the period: fault → HOLD; tool breakage → FAULT; operation disabled by the
   program → PAUSED (the backend's manual command, the law frozen, bumpless re-entry);
   manual phase; air cut → idle feed with the controller frozen (no integrator windup);
   otherwise automatic;
4. compute the next input with the law, then the supervisor's limits (rate, feed,
   actuator range, never faster on a window with bad samples). With ``gain_wait_s`` > 0
   (the default) the law's estimator runs first, its estimate goes to the gain task, and
   the gains solved for it are offered before the input is computed, if they are back within
   the wait (the papers' order: estimate, gains, input); otherwise they are offered at the
   next step;
5. post it for the NEXT boundary (computational delay 1), record the row, and (if the
   step did not already) hand a gain request to the gain task.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog

from arsc_rt.runtime.laws import ControlLaw
from arsc_rt.runtime.sampler import Boundary, CommandSlot
from arsc_rt.runtime.supervisor import Mode, PeriodGuard
from arsc_rt.runtime.tasks import ExecStats, GainJob, GainTask, Mailbox
from hal.base import Operation

log = structlog.get_logger("arsc_rt.estimator")


@dataclass
class StepRow:
    t_s: float
    step: int
    mode: str
    reference: float
    output: float
    feed_mm_min: float
    u: float
    outputs: list[float]
    extra: dict[str, float] = field(default_factory=dict)


class InputTask:
    """The control task: from each boundary's window, the next actuator command (see the module)."""

    def __init__(
        self,
        *,
        law: ControlLaw,
        guard: PeriodGuard,
        slot: CommandSlot,
        gain_task: GainTask | None,
        reference: Callable[[float], float],
        y_scales: np.ndarray,
        u_scale_v: float,
        regulated_output: int,
        feed_output: int | None,
        period_s: float,
        budget_s: float,
        gain_every: int,
        idle_feed_mm_min: float,
        manual_steps: int,
        manual_v: float,
        on_fault: Callable[[str, dict[str, object]], None],
        on_row: Callable[[StepRow], None],
        safe_v: float,
        entry_ramp_s: float = 0.0,
        gain_wait_s: float = 0.0,
    ) -> None:
        self.law = law
        #: How long a step waits for the gains of its own estimate (0: they act a period later).
        self.gain_wait_s = float(gain_wait_s)
        self._submitted = -1
        self.entry_ramp_s = float(entry_ramp_s)
        self._ramp: tuple[float, float] | None = None  # (t at entry, regulated output at entry)
        self.guard = guard
        self.slot = slot
        self.gain_task = gain_task
        self.reference = reference
        self.y_scales = np.asarray(y_scales, dtype=float)
        self.u_scale_v = float(u_scale_v)
        self.reg = int(regulated_output)
        self.feed = feed_output
        self.period_s = float(period_s)
        self.stats = ExecStats(budget_s, "estimator")
        self.gain_every = int(gain_every)
        self.idle_v = guard.idle_command_v(idle_feed_mm_min)
        self.manual_steps = int(manual_steps)
        self.manual_v = float(manual_v)
        self.on_fault = on_fault
        self.on_row = on_row
        self.mode = Mode.MANUAL if manual_steps > 0 else Mode.AIRCUT
        self.u_last_v = float(safe_v)
        self.safe_v = float(safe_v)
        self.busy = False
        self.gain_accepted = 0
        self.gain_rejected = 0
        self.last_reject_reason = ""
        self.closed_loop_start_s: float | None = None
        self.degraded_logged = False
        #: A reload's new (poles, set point), handed over as one reference: applied whole,
        #: between two control steps.
        self._change = Mailbox()
        #: The shop-floor supervision (arsc_rt.shop.supervisor.ShopSupervisor), or None.
        self.shop: Any = None
        #: Subscribers to tool changes reported by the backend's operation, called in order
        #: from the input task with the new tool (``None``: unknown).
        self.tool_change_hooks: list[Callable[[int | None], None]] = []
        self.tool: int | None = None
        self._program_setpoint: float | None = None
        #: Gain solves submitted before this step are dropped unoffered: they were solved for a
        #: model the law no longer runs (a tool's model re-seeded at a tool change).
        self.reseed_step = -1

    def on_tool_change(self, tool: int | None) -> None:
        """The tool in the spindle changed: tell every subscriber (see ``tool_change_hooks``)."""
        for hook in self.tool_change_hooks:
            hook(tool)

    def _take_operation(self, op: Operation | None, step: int) -> None:
        if op is None:
            return
        if op.tool != self.tool:
            log.info("tool_change", step=step, old=self.tool, new=op.tool)
            self.tool = op.tool
            self.on_tool_change(op.tool)
        if op.setpoint != self._program_setpoint:
            self._program_setpoint = op.setpoint
            log.info("program_setpoint", step=step, value=op.setpoint)

    def _reference_at(self, t: float, op: Operation | None) -> float:
        """The reference at ``t``: the program's set point while it gives one, else the job's."""
        if op is not None and op.setpoint is not None:
            return float(op.setpoint)
        return self.reference(t)

    def request_change(
        self, *, poles: list[complex] | None = None, setpoint: Callable[[float], float] | None = None
    ) -> None:
        """Apply new poles and/or a new set point at the start of the next step (a reload)."""
        self._change.post((list(poles) if poles is not None else None, setpoint))

    def _set_mode(self, mode: Mode, t_s: float) -> None:
        if mode is not self.mode:
            log.info("mode_change", old=self.mode.value, new=mode.value, t_s=round(t_s, 4))
            self.mode = mode

    def _offer(self, step_index: int) -> None:
        if self.gain_task is None:
            return
        outcome = self.gain_task.collect(step_index)
        if outcome is None:
            return
        if outcome.step_index < self.reseed_step:
            log.info("gain_dropped", step=step_index, reason="solved for the model before the re-seed")
            return
        accepted, reason = self.law.offer(outcome.result)
        if accepted:
            self.gain_accepted += 1
        else:
            self.gain_rejected += 1
            self.last_reject_reason = reason
            log.warning("gain_rejected", step=step_index, reason=reason)
        if self.law.degraded and not self.degraded_logged:
            self.degraded_logged = True
            log.warning(
                "gain_health_degraded",
                consecutive_rejections=self.law.consecutive_rejections,
                action=self.law.degraded_mode,
            )
        elif not self.law.degraded:
            self.degraded_logged = False

    def step(self, b: Boundary) -> None:
        self.busy = True
        t0 = time.perf_counter()
        try:
            self._step(b)
        finally:
            self.stats.add(time.perf_counter() - t0, "estimator")
            self.busy = False

    def _step(self, b: Boundary) -> None:
        j = b.index
        t = j * self.period_s
        if b.fault is not None:
            self._set_mode(Mode.HOLD, t)
            self.u_last_v = self.safe_v
            self._row(b, t, math.nan, self.safe_v)
            return
        self._apply_change(j, t)
        self._offer(j)
        op = b.operation
        self._take_operation(op, j)
        applied_v = b.command_v[0] if b.command_v else self.safe_v
        y_phys = b.outputs
        # The shop supervision first: a tool change applies its set point from this period on.
        held = self.shop is not None and self.shop.period(t, y_phys, op)
        r_phys = self._ramped(t, self._reference_at(t, op))
        y = np.asarray(y_phys, dtype=float) / self.y_scales
        u_applied = np.array([applied_v / self.u_scale_v])
        u_prev_v = self.u_last_v
        self._cap_law(y_phys, u_prev_v, b.bad_samples)
        if held:
            self._shop_hold(b, t, y, r_phys, u_applied)
            return
        if not np.all(np.isfinite(y)):
            u_v = min(u_prev_v, applied_v)  # doubtful data: never faster
        elif self.guard.breakage(y_phys) and b.bad_samples == 0:
            # (A window holding bad samples is judged by the sample guard, not as a breakage.)
            self._tool_breakage(b, t, r_phys)
            return
        else:
            u_v, r_phys = self._law_or_mode_command(b, t, y, r_phys, u_applied, u_prev_v)
        self._post(b, t, y, r_phys, u_v, u_prev_v)

    def _apply_change(self, j: int, t: float) -> None:
        """A reload's new poles and set point, taken whole between two steps."""
        change = self._change.take()
        if change is None:
            return
        poles, setpoint = change
        if poles is not None:
            self.law.set_poles(poles)
            log.info("poles_changed", step=j, poles=[str(p) for p in poles])
        if setpoint is not None:
            self.reference = setpoint
            log.info("setpoint_changed", step=j, value=self.reference(t))

    def _cap_law(self, y_phys: list[float], u_prev_v: float, bad_samples: int) -> None:
        """The feed governor's ceiling is the law's upper input limit for this period, and so is
        the last command on a window with bad samples (never faster on doubtful data): the law
        stops integrating against it as at the drive's limit, instead of being re-aligned."""
        ceiling_v = self.guard.governor(y_phys, u_prev_v)
        if bad_samples:
            ceiling_v = min(ceiling_v, u_prev_v)
        self.law.cap(ceiling_v / self.u_scale_v)

    def _shop_hold(self, b: Boundary, t: float, y: np.ndarray, r_phys: float, u_applied: np.ndarray) -> None:
        """An overload reaction of the shop supervision holds the feed: the law paused as in an air cut."""
        if np.all(np.isfinite(y)):
            self.law.observe(y, u_applied)
        self._set_mode(Mode.HOLD, t)
        self.u_last_v = self.safe_v
        self.slot.post(b.index + 1, (self.safe_v,))
        self._row(b, t, r_phys, self.safe_v)

    def _tool_breakage(self, b: Boundary, t: float, r_phys: float) -> None:
        """Tool breakage: alarm, FAULT, and the safe command for the next boundary."""
        j, force = b.index, b.outputs[self.reg]
        self.guard.breakage_events += 1
        log.error("alarm", kind="tool_breakage", step=j, force_n=force)
        self.on_fault("tool_breakage", {"step": j, "force_n": force})
        self._set_mode(Mode.HOLD, t)
        self.u_last_v = self.safe_v
        self.slot.post(j + 1, (self.safe_v,))
        self._row(b, t, r_phys, self.safe_v)

    def _law_or_mode_command(
        self, b: Boundary, t: float, y: np.ndarray, r_phys: float, u_applied: np.ndarray, u_prev_v: float
    ) -> tuple[float, float]:
        """The command of this period's mode, in volts, and the reference it was computed for."""
        op = b.operation
        teach_v = self.shop.teach_in_v if self.shop is not None else None
        if teach_v is not None:
            # A tool's teach-in cut: control off at the programmed feed, the law kept up to
            # date as in PAUSED (re-entry is bumpless).
            self._set_mode(Mode.PAUSED, t)
            self.law.observe(y, u_applied)
            return teach_v, r_phys
        if op is not None and not op.enabled:
            # The program disabled control: the backend's manual command, the law kept up to
            # date but not driving (re-entry is bumpless, as after an air cut).
            self._set_mode(Mode.PAUSED, t)
            self.law.observe(y, u_applied)
            return (b.manual_command[0] if b.manual_command else self.safe_v), r_phys
        if b.index <= self.manual_steps:
            self._set_mode(Mode.MANUAL, t)
            self.law.observe(y, u_applied)
            return self.manual_v, r_phys
        if self.guard.air_cut(b.outputs):
            self._set_mode(Mode.AIRCUT, t)
            self.law.observe(y, u_applied)
            return self.idle_v, r_phys
        # The estimator first. A window that held bad samples (non-finite or stale, as the sample
        # guard counts them) is doubtful data: the loop uses it (never faster, see _cap_law), the
        # estimate does not learn from it.
        self.law.estimate(y, u_applied, adapt=b.bad_samples == 0)
        if self._gains_first(b.index):
            # The papers' order: this period's estimate, the gains placed for it, then the input
            # (on a re-entry the bumpless start below aligns the compensator with those gains).
            self._submit(b.index)
            self.gain_task.wait_for(b.index, self.gain_wait_s)  # type: ignore[union-attr]
            self._offer(b.index)
        if self.mode in (Mode.AIRCUT, Mode.MANUAL, Mode.PAUSED):
            self.law.resume(y, np.array([u_prev_v / self.u_scale_v]))
            if self.closed_loop_start_s is None:
                self.closed_loop_start_s = t
            if self.entry_ramp_s > 0.0:
                # Soft entry: the reference starts at the output measured now and reaches the
                # set point in entry_ramp_s, so that the loop is not hit by a full set-point step.
                self._ramp = (t, float(b.outputs[self.reg]))
                r_phys = self._ramped(t, self._reference_at(t, op))
        r = np.array([r_phys / self.y_scales[self.reg]])
        u_nd = self.law.step(y, r, u_applied)
        self._set_mode(Mode.FALLBACK if self.law.using_fallback else Mode.AUTO, t)
        return float(u_nd[0]) * self.u_scale_v, r_phys

    def _post(self, b: Boundary, t: float, y: np.ndarray, r_phys: float, u_v: float, u_prev_v: float) -> None:
        """The supervisor's limits, the command for the next boundary, the row, the gain request."""
        j = b.index
        u_cmd = self.guard.limit(u_v, u_prev_v, b.outputs, b.bad_samples)
        if self.mode is Mode.AUTO and abs(u_cmd - u_v) > 1e-12:
            # The supervisor clamped the law's command: re-align the law's integrator with what
            # is really applied (back-calculation), so that it does not wind up behind a clamp.
            self.law.track(y, np.array([u_cmd / self.u_scale_v]))
        if self.shop is not None:
            u_cmd = self.shop.command(t, j, self.mode.value, b.outputs, r_phys, u_cmd)
        self.u_last_v = u_cmd
        self.slot.post(j + 1, (u_cmd,))
        self._row(b, t, r_phys, u_cmd)
        if (
            self.gain_task is not None
            and self.law.uses_gain_task
            and self.mode in (Mode.AUTO, Mode.FALLBACK)
            and j % self.gain_every == 0
            and self._submitted != j
        ):
            self._submit(j)

    def _gains_first(self, j: int) -> bool:
        """Whether this period's gains are solved for its own estimate before its input."""
        return (
            self.gain_wait_s > 0.0
            and self.gain_task is not None
            and self.law.uses_gain_task
            and j % self.gain_every == 0
        )

    def _submit(self, j: int) -> None:
        assert self.gain_task is not None
        self.gain_task.submit(GainJob(j, self.law.request()))
        self._submitted = j

    def _ramped(self, t: float, r_phys: float) -> float:
        if self._ramp is None:
            return r_phys
        t0, y0 = self._ramp
        w = (t - t0) / self.entry_ramp_s
        if w >= 1.0:
            self._ramp = None
            return r_phys
        return y0 + w * (r_phys - y0)

    def _row(self, b: Boundary, t: float, r_phys: float, u_v: float) -> None:
        outs = list(b.outputs) if b.outputs else [math.nan] * len(self.y_scales)
        feed = outs[self.feed] if self.feed is not None else math.nan
        self.on_row(StepRow(t, b.index, self.mode.value, r_phys, outs[self.reg], feed, u_v, outs))
