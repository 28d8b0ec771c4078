"""The job: every runtime part wired together, run on a virtual clock or in real time.

:class:`Job` builds the backend, the sampler, the estimator/input task, the gain task and
the run record from a validated config. :meth:`Job.run_virtual` drives the three tasks in a
fixed order on a virtual clock (``simulate``, the tests); :mod:`arsc_rt.runtime.realtime`
drives the same objects from priority threads (``run``). Both go through the very same
``Sampler.tick``, ``InputTask.step`` and ``GainTask`` code.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from arsc_rt.backends import backend_class, create_backend
from arsc_rt.config.safety import safety_changes
from arsc_rt.config.schema import JobConfig
from arsc_rt.runtime import build
from arsc_rt.runtime.clock import VirtualClock
from arsc_rt.runtime.estimator import InputTask, StepRow
from arsc_rt.runtime.laws import Law
from arsc_rt.runtime.measure import MeasurementChain
from arsc_rt.runtime.ring import RingBuffer
from arsc_rt.runtime.sampler import (
    BackendPort,
    Boundary,
    CommandSlot,
    Sampler,
    SamplerLoop,
    SamplerPort,
)
from arsc_rt.runtime.summary import summarize
from arsc_rt.runtime.supervisor import Lifecycle, PeriodGuard, SampleGuard, State
from arsc_rt.runtime.tasks import GainJob, GainTask
from arsc_rt.service.record import RecordWriter, RunRecord
from hal.base import Backend, HalError

log = structlog.get_logger("arsc_rt.engine")

BASE_COLUMNS = ["t_s", "step", "mode", "reference", "output", "feed_mm_min", "u", "depth_mm"]

#: Config keys a reload (SIGHUP) applies to the running job, between two control steps.
#: A change to any other key (the safety values, the actuator and feed limits, timing,
#: backend, model) is refused: those are built into the running parts at start.
#: The keys a reload may change. ``control.pole_cases`` may change too: what a case's ``set``
#: applies lands on its own keys (the structure, the soft entry...), which are checked as such.
RELOADABLE = ("control.pole_case", "control.poles", "control.pole_cases", "setpoint.value", "setpoint.amplitude")


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, Mapping):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    if isinstance(data, (list, tuple)) and data and all(isinstance(v, (Mapping, list, tuple)) for v in data):
        out = {}
        for i, value in enumerate(data):
            out.update(_flatten(value, f"{prefix}[{i}]"))
        return out
    return {prefix: data}


def _nonfinite_keys(flat: Mapping[str, Any]) -> list[str]:
    def bad(v: Any) -> bool:
        if isinstance(v, float):
            return not math.isfinite(v)
        if isinstance(v, (list, tuple)):
            return any(bad(x) for x in v)
        return False

    return [k for k, v in flat.items() if bad(v)]


def sampler_channels(cfg: JobConfig, backend: Backend) -> tuple[str, ...]:
    """The backend's input channels (a network backend may learn them only from its section)."""
    return tuple(backend.channels) or tuple(backend_class(cfg.backend.name).channels)


def sampler_checks(cfg: JobConfig, channels: tuple[str, ...]) -> tuple[SampleGuard, MeasurementChain]:
    """The per-sample guard and measurement chain of the sampler, built from the config.

    :class:`Job` and the sampler process (:mod:`arsc_rt.runtime.procsampler`) both build
    them here, so a sampler in its own process checks and measures exactly as a thread does.
    """
    period_s = 1.0 / cfg.timing.sample_rate_hz
    force_index = channels.index(cfg.safety.force_channel) if cfg.safety.force_channel in channels else None
    guard = SampleGuard(force_index, cfg.safety.hard_force_limit_n, cfg.safety.stale_samples)
    tooth_hz = cfg.job.spindle_rpm / 60.0 * cfg.job.flutes
    chain = MeasurementChain(
        build.output_defs(cfg, channels),
        sample_period_s=period_s,
        tooth_hz=tooth_hz,
        teeth_per_window={"revolution": cfg.job.flutes, "tooth": 1}.get(cfg.measurement.window, 0),
    )
    return guard, chain


class Job:
    """One run of a cutting job.

    Parameters
    ----------
    cfg, raw:
        The validated config and the raw mapping it came from (copied into the record).
    out_dir:
        Run directory (``None``: no record is written).
    law:
        ``arsc`` (default) or a baseline (see :data:`arsc_rt.runtime.build.LAWS`).
    baseline:
        Baseline parameters (PI gains, constant feed).
    gain_cost_s:
        Virtual-clock fault injection: the simulated duration of each gain job.
    """

    def __init__(
        self,
        cfg: JobConfig,
        raw: Mapping[str, Any] | None = None,
        out_dir: str | Path | None = None,
        *,
        law: str = "arsc",
        baseline: dict[str, float] | None = None,
        gain_cost_s: Callable[[GainJob], float] | None = None,
        backend_factory: Callable[[], Any] | None = None,
    ) -> None:
        self.cfg = cfg
        self.law_kind = law
        self.period_s = 1.0 / cfg.timing.sample_rate_hz
        self.spc = cfg.samples_per_control()
        self.control_period_s = self.spc * self.period_s
        self.lifecycle = Lifecycle()
        self.fault_fields: dict[str, object] = {}
        self._fault_lock = threading.Lock()
        backend = (
            backend_factory()
            if backend_factory is not None
            else create_backend(cfg.backend.name, build.backend_section(cfg), sample_period_s=self.period_s)
        )
        #: The job's backend and sampler: in this process, or (after attach_sampler_process)
        #: the views of a sampler process's own.
        self.backend: BackendPort = backend
        self.sampler: SamplerPort = self._make_sampler(backend)
        self.law = self._make_law(law, baseline or {})
        solve = self.law.gain_solver()
        self.gain_task: GainTask | None = (
            None
            if solve is None
            else GainTask(
                solve,
                budget_s=cfg.timing.gain_budget_s,
                control_period_s=self.control_period_s,
                virtual_cost_s=gain_cost_s,
            )
        )
        self.period_guard = self._make_period_guard()
        self.rows: list[StepRow] = []
        self._raw_count = 0
        self.record: RunRecord | None = None
        self.writer: RecordWriter | None = None
        self.out_dir = Path(out_dir) if out_dir is not None else None
        if self.out_dir is not None:
            self.record = self._open_record(raw)
        self.estimator = self._make_input_task(backend.safe_command()[0])
        #: The shop-floor supervision (tool table, overload reactions, wear, history), if configured.
        self.shop = None
        if cfg.shop is not None:
            from arsc_rt.shop.supervisor import ShopSupervisor

            self.shop = ShopSupervisor.for_job(self)
        self.finished_reason: str | None = None
        self.wall_s = 0.0
        self.t_end_s = 0.0

    # -- construction helpers ------------------------------------------------------
    def _make_sampler(self, backend: Backend) -> Sampler:
        """The sampler of this process, with its guard, measurement chain, ring and command slot."""
        self.channels = sampler_channels(self.cfg, backend)
        self.guard, self.chain = sampler_checks(self.cfg, self.channels)
        self.ring = RingBuffer(self.cfg.timing.ring_samples, len(self.channels))
        self.slot = CommandSlot()
        self.local_sampler = Sampler(
            backend, self.chain, self.guard, self.ring, self.slot, samples_per_control=self.spc, on_fault=self._fault
        )
        return self.local_sampler

    def _make_period_guard(self) -> PeriodGuard:
        cfg = self.cfg
        return PeriodGuard(
            force_output=build.output_index(cfg, "force_peak"),
            feed_output=build.output_index(cfg, "feed"),
            air_cut_force_n=cfg.safety.air_cut_force_n,
            engaged_force_n=cfg.safety.engaged_force_n,
            breakage_drop=cfg.safety.breakage_drop_pct / 100.0,
            feed_min_mm_min=cfg.limits.feed_min_mm_min,
            feed_max_mm_min=cfg.limits.feed_max_mm_min,
            rate_v_per_period=cfg.actuator.rate_v_per_s * self.control_period_s,
            u_min_v=cfg.actuator.min_v,
            u_max_v=cfg.actuator.max_v,
            feed_per_volt_mm_min=cfg.actuator.feed_per_volt_mm_min,
            feed_max_tolerance=build.feed_max_tolerance(cfg, self.spc),
        )

    def _make_input_task(self, safe_v: float) -> InputTask:
        cfg = self.cfg
        return InputTask(
            law=self.law,
            guard=self.period_guard,
            slot=self.slot,
            gain_task=self.gain_task,
            reference=build.reference_fn(cfg),
            y_scales=np.array([o.scale for o in cfg.measurement.outputs]),
            u_scale_v=cfg.actuator.scale_v,
            regulated_output=cfg.model.regulated[0],
            feed_output=build.output_index(cfg, "feed"),
            period_s=self.control_period_s,
            budget_s=cfg.timing.estimator_budget_s,
            gain_every=cfg.control.gain_update_every,
            idle_feed_mm_min=cfg.safety.idle_feed_mm_min,
            manual_steps=cfg.control.manual_steps,
            manual_v=cfg.actuator.manual_v,
            on_fault=self._fault,
            on_row=self._on_row,
            safe_v=safe_v,
            entry_ramp_s=cfg.setpoint.entry_ramp_s,
            gain_wait_s=build.gain_wait_s(cfg),
        )

    def _open_record(self, raw: Mapping[str, Any] | None) -> RunRecord:
        cfg = self.cfg
        assert self.out_dir is not None
        return RunRecord(
            self.out_dir,
            self.columns(),
            flush_rows=cfg.record.flush_rows,
            config=raw if raw is not None else cfg.model_dump(mode="json"),
            raw_columns=["t_s", "seq", *self.channels] if cfg.record.raw_samples else None,
        )

    def start_record(self, *, threaded: bool) -> None:
        """Start writing the record: a writer thread (real time) or inline (virtual clock)."""
        if self.record is not None and self.writer is None:
            self.writer = RecordWriter(self.record, self._record_failed, threaded=threaded)

    def _record_failed(self, err: BaseException) -> None:
        self._fault("record_failed", {"task": "recorder", "error": f"{type(err).__name__}: {err}"})

    def _true_theta(self) -> np.ndarray:
        """The plant's frozen-time model at the present depth, in the configured structure.

        n = 1, m = 1: the exact control-rate model of the bench and its measurement chain
        (:func:`arsc_rt.sim.truth.lifted_theta`); n = 1, m = 0: the seeds' discrete plant.
        """
        from arsc_rt.sim.truth import cutting_theta, lifted_theta

        sim = self.cfg.backend.sim
        assert sim is not None
        outs = self.cfg.measurement.outputs
        depth = float(self.backend.truth()["depth_mm"])
        scales = dict(force_scale_n=outs[0].scale, feed_scale_mm_min=outs[1].scale, u_scale_v=self.cfg.actuator.scale_v)
        if self.cfg.model.m == 1:
            return lifted_theta(
                sim.model_dump(),
                self.cfg.job.model_dump(),
                sample_period_s=self.period_s,
                samples_per_control=self.spc,
                depth_mm=depth,
                window=self.cfg.measurement.window,
                **scales,
            )
        return cutting_theta(sim.model_dump(), period_s=self.cfg.control.period_s, depth_mm=depth, **scales)

    def _make_law(self, kind: str, baseline: dict[str, float]) -> Law:
        true_theta = self._true_theta if kind == "oracle" else None
        return build.build_law(self.cfg, kind, true_theta=true_theta, baseline=baseline)

    def columns(self) -> list[str]:
        outs = [f"y{i}_{o.kind}" for i, o in enumerate(self.cfg.measurement.outputs)]
        gains = [f"gain_{n}" for n in self.law.gain_names]
        return BASE_COLUMNS + outs + gains + list(self.law.theta_names)

    # -- events ------------------------------------------------------------------
    def _fault(self, reason: str, fields: dict[str, object]) -> None:
        """FAULT and feed hold; the first fault of a run wins (thread-safe: any task may call it)."""
        with self._fault_lock:
            if self.lifecycle.faulted or self.fault_fields:
                return
            # Samples in the ring when the fault was raised: the feed hold's latency is counted
            # from here (``ring_count`` of the ``feed_hold`` event).
            fields = {**fields, "at_sample": self.ring.count}
            self.fault_fields = {"reason": reason, **fields}
        log.error("fault", reason=reason, **fields)
        self.lifecycle.to(State.FAULT, reason)
        if self.sampler.fault is None:
            self.sampler.request_hold(reason)

    def task_failed(self, task: str, err: BaseException) -> None:
        """A task raised: FAULT and feed hold, one ``fault`` event naming the task and the exception."""
        tb = err.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        where = f"{tb.tb_frame.f_code.co_filename.rsplit('/', 1)[-1]}:{tb.tb_lineno}" if tb is not None else ""
        self._fault("task_failed", {"task": task, "error": f"{type(err).__name__}: {err}", "where": where})

    # -- reload ------------------------------------------------------------------------
    def reload(self, new_cfg: JobConfig) -> tuple[bool, dict[str, object]]:
        """Apply a reloaded config to the running job, or refuse it; never half of it.

        Only the :data:`RELOADABLE` keys can change while running: the new poles and set
        point are handed to the estimator task as one change, applied between two control
        steps. A config that changes any other key (a safety value, say) or holds a
        non-finite number is refused as a whole and the running values stay in force.
        Returns (applied, fields for the log line).
        """
        old = _flatten(self.cfg.model_dump(mode="python"))
        new = _flatten(new_cfg.model_dump(mode="python"))
        nonfinite = _nonfinite_keys(new)
        if nonfinite:
            return False, {"reason": "non-finite value", "keys": nonfinite}
        changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
        fixed = [k for k in changed if not any(k == r or k.startswith((r + "[", r + ".")) for r in RELOADABLE)]
        if fixed:
            safety = safety_changes(self.cfg, new_cfg)
            return False, {
                "reason": "these keys take effect only at start; restart the job to change them",
                "keys": fixed,
                "safety_keys": safety,
            }
        if not changed:
            return False, {"reason": "nothing reloadable changed", "keys": []}
        poles = new_cfg.control.pole_list()
        reference = build.reference_fn(new_cfg)
        probe = [reference(0.0)] + [c for p in poles for c in (complex(p).real, complex(p).imag)]
        if not all(math.isfinite(v) for v in probe):
            return False, {"reason": "non-finite set point or pole", "keys": changed}
        self.estimator.request_change(poles=poles, setpoint=reference)
        self.cfg = new_cfg
        return True, {"keys": changed, "poles": len(poles), "setpoint": new_cfg.setpoint.value}

    def _on_row(self, row: StepRow) -> None:
        truth = self.backend.truth()
        row.extra = truth
        self.rows.append(row)
        if self.record is not None:
            if self.writer is None:
                self.start_record(threaded=False)
            assert self.writer is not None
            depth = truth.get("depth_mm", math.nan)
            self.writer.row(
                [
                    row.t_s,
                    row.step,
                    row.mode,
                    row.reference,
                    row.output,
                    row.feed_mm_min,
                    row.u,
                    depth,
                    *row.outputs,
                    *self.law.gains(),
                    *self.law.theta(),
                ]
            )
            if self.cfg.record.raw_samples:
                # Every sample received since the last row: a streaming backend may deliver
                # more than one period's worth after a host stall.
                self.writer.raw(self.ring.since(self._raw_count))
                self._raw_count = self.ring.count

    # -- lifecycle ---------------------------------------------------------------------
    def configure(self) -> None:
        self.backend.configure()
        self.lifecycle.to(State.INACTIVE, "configured", backend=self.cfg.backend.name)

    def activate(self) -> None:
        self.backend.activate()
        self.lifecycle.to(State.ACTIVE, "activated")

    def done(self) -> str | None:
        """Why the run should end now (path finished, duration reached, fault), or None."""
        if self.lifecycle.faulted:
            return "fault"
        if self.shop is not None and self.shop.stop_reason is not None:
            return self.shop.stop_reason
        t = self.sampler.n * self.period_s
        run = self.cfg.run
        if run.duration_s > 0 and t >= run.duration_s - 1e-9:
            return "duration"
        if self.backend.finished():
            return "path_finished"
        if t >= run.max_time_s:
            return "max_time"
        return None

    def shutdown(self, reason: str) -> None:
        """Safe output, then the record, then the backend (the graceful-stop order)."""
        try:
            self.backend.write_safe()
        except HalError as err:
            log.error("safe_write_failed", error=str(err))
        else:
            if self.lifecycle.faulted and self.sampler.fault is None:
                # The sampler ended before it wrote the hold the fault asked for: this is it.
                log.info(
                    "feed_hold",
                    reason=self.lifecycle.fault_reason,
                    ring_count=self.ring.count,
                    by="shutdown",
                    command_v=list(self.backend.safe_command()),
                    written=True,
                )
        self.close_record()
        try:
            self.backend.close()
        except HalError as err:
            log.error("backend_close_failed", error=str(err))
        self.finished_reason = reason
        if not self.lifecycle.faulted:
            self.lifecycle.to(State.FINALIZED, reason)

    # -- sampler process (timing.sampler: process) ------------------------------------
    def attach_sampler_process(self, sampler: SamplerPort, backend: BackendPort, ring: RingBuffer) -> None:
        """Hand the sampler side to a child process: the job's sampler and backend become the
        process implementations of their ports.

        ``sampler`` and ``backend`` are the views of the child's sampler and backend (counters,
        fault, hold requests, truth, stats) and ``ring`` is the child's ring buffer in shared
        memory, so every other part of the job reads them exactly as in thread mode.
        """
        self.sampler = sampler
        self.backend = backend
        self.ring = ring

    def absorb_sampler_counters(self, counters: Mapping[str, int]) -> None:
        """Take the sampler process's final counters (the guard's totals) for the summary."""
        self.guard.nonfinite_total = int(counters["nonfinite_total"])
        self.guard.stale_total = int(counters["stale_total"])
        self.chain.nonfinite_samples = int(counters["chain_nonfinite_samples"])

    # -- virtual clock -------------------------------------------------------------
    def run_virtual(self, progress: Callable[[float], None] | None = None) -> dict[str, Any]:
        """Run the job to its end on a virtual clock; returns the summary."""
        t0 = time.perf_counter()
        self.start_record(threaded=False)
        self.configure()
        self.activate()
        step, gains = self.estimator.step, self.gain_task
        state: dict[str, str | None] = {"reason": None}

        def on_boundary(boundary: Boundary) -> None:
            # The three tasks in priority order, each to completion: sampler (done), input, gains.
            # A task that raises is a fault: feed hold from the next sample on.
            try:
                step(boundary)
            except Exception as err:  # noqa: BLE001 - supervised: any exception of a task is a fault
                self.task_failed("estimator", err)
            if gains is not None:
                try:
                    gains.run_pending_virtual()
                except Exception as err:  # noqa: BLE001
                    self.task_failed("gain", err)
            if progress is not None:
                progress(boundary.index * self.control_period_s)
            state["reason"] = self.done()
            if state["reason"] is not None:
                loop.stop.set()

        # The same absolute-deadline loop as in real time, on a clock that jumps to each deadline.
        loop = SamplerLoop(self.local_sampler, VirtualClock(), self.period_s, on_boundary)
        loop.run()
        reason = state["reason"] or self.done() or "stopped"
        self.t_end_s = self.sampler.n * self.period_s
        self.shutdown(reason)
        self.wall_s = time.perf_counter() - t0
        return self.finish()

    def discard_record(self) -> None:
        """Remove the record of a run that never started (no half-written run folder)."""
        if self.writer is not None:
            self.writer.close(timeout_s=1.0)
        if self.record is not None:
            self.record.discard()
            self.record = None

    def close_record(self) -> None:
        """Write what the record writer still holds, then flush and close the record."""
        if self.writer is not None:
            if not self.writer.close():
                log.error("record_writer_hung", note="the record may miss its last rows")
        elif self.record is not None:
            try:
                self.record.close()
            except OSError as err:
                self._record_failed(err)

    def finish(self, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        self.close_record()  # (a no-op after shutdown)
        summary = summarize(self, extra or {})
        if self.shop is not None:
            summary["shop"] = self.shop.finish(summary)
        if self.record is not None:
            self.record.write_summary(summary)
        return summary
