"""The backend's operation contract: control enabled by the program, its set point, the tool.

A tiny test backend (the simulated bench, plus an operation schedule on its own sample
clock) reports :class:`hal.base.Operation`; the input task must pause the law and apply the
backend's manual command while disabled (bumpless re-entry), follow a set point from the
program, and announce tool changes to its subscribers.
"""

from __future__ import annotations

import math

import pytest

from arsc_rt.runtime import build
from arsc_rt.runtime.engine import Job
from arsc_rt.sim.backend import SimBench
from hal.base import Backend, Operation
from tests.conftest import CUTTING, load


class ScheduledOperation(SimBench):
    """The simulated bench; ``schedule`` lists (from t_s, Operation or None), in time order."""

    schedule: tuple[tuple[float, Operation | None], ...] = ()
    manual_v: tuple[float, ...] = (1.0,)

    def operation(self) -> Operation | None:
        current: Operation | None = None
        for t0, op in self.schedule:
            if self.plant.t_s + 1e-9 >= t0:
                current = op
        return current

    def manual_command(self) -> tuple[float, ...]:
        return self.manual_v


def job_with(schedule, *overrides: str, manual_v=(1.0,)) -> Job:
    cfg, raw = load(CUTTING, "run.duration_s=30", "timing.sampler=thread", *overrides)

    def factory() -> Backend:
        b = ScheduledOperation(build.backend_section(cfg), sample_period_s=1.0 / cfg.timing.sample_rate_hz)
        b.schedule = tuple(schedule)
        b.manual_v = tuple(manual_v)
        return b

    return Job(cfg, raw, None, backend_factory=factory)


def rows_between(job: Job, t0: float, t1: float):
    return [r for r in job.rows if t0 <= r.t_s < t1]


def test_the_default_backend_says_nothing_and_a_silent_operation_changes_nothing():
    assert Backend.operation is not None
    plain_cfg, raw = load(CUTTING, "run.duration_s=30", "timing.sampler=thread")
    plain = Job(plain_cfg, raw, None)
    assert plain.backend.operation() is None
    assert plain.backend.manual_command() == plain.backend.safe_command()
    assert type(plain.backend).stopped_by_host_sigterm is False
    plain.run_virtual()
    silent = job_with([(0.0, None)])
    silent.run_virtual()
    enabled = job_with([(0.0, Operation())])  # enabled, no set point, no tool: the job's config rules
    enabled.run_virtual()
    key = [(r.step, r.mode, r.u, r.output) for r in plain.rows]
    assert key == [(r.step, r.mode, r.u, r.output) for r in silent.rows]
    assert key == [(r.step, r.mode, r.u, r.output) for r in enabled.rows]


@pytest.mark.parametrize("manual_v", [0.4, 0.8, 1.6])
@pytest.mark.parametrize("window", [(12.0, 16.0), (17.0, 20.0)])
def test_disabled_operation_pauses_the_law_applies_the_manual_command_and_reenters_bumplessly(manual_v, window):
    t_off, t_on = window
    job = job_with([(0.0, Operation()), (t_off, Operation(enabled=False)), (t_on, Operation())], manual_v=(manual_v,))
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    period = job.control_period_s
    before = rows_between(job, t_off - 2.0, t_off - period)
    assert before and all(r.mode in ("AUTO", "FALLBACK") for r in before)
    paused = rows_between(job, t_off + period, t_on - period)
    assert paused and all(r.mode == "PAUSED" for r in paused)
    assert all(math.isclose(r.u, manual_v) for r in paused)  # (no rate limit in this job)
    # Re-entry is bumpless, as after an air cut: the law's first command is the manual one it
    # takes over from (not the command it gave before the pause), and the loop then
    # regulates again.
    after = [r for r in job.rows if r.t_s >= t_on - 1e-9 and r.mode != "PAUSED"]
    first = after[0]
    assert first.mode in ("AUTO", "FALLBACK") and first.t_s < t_on + 2 * period
    assert math.isclose(first.u, manual_v, rel_tol=1e-9)
    assert not math.isclose(before[-1].u, manual_v, rel_tol=0.05)
    assert all(math.isfinite(r.u) for r in after)
    settled = [r.output for r in after if r.t_s >= t_on + 7.0]
    assert settled and abs(sum(settled) / len(settled) - job.cfg.setpoint.value) < 0.1 * job.cfg.setpoint.value


def test_the_law_estimates_do_not_move_while_paused():
    job = job_with([(0.0, Operation()), (12.0, Operation(enabled=False)), (18.0, Operation())], manual_v=(1.2,))
    thetas: list[tuple[float, list[float]]] = []
    on_row = job.estimator.on_row

    def spy(row):
        thetas.append((row.t_s, list(job.law.theta())))
        on_row(row)

    job.estimator.on_row = spy
    job.run_virtual()
    period = job.control_period_s
    paused = [th for t, th in thetas if 12.0 + 2 * period <= t < 18.0 - period]
    assert len(paused) > 10
    assert all(th == paused[0] for th in paused)
    moving = [th for t, th in thetas if 19.0 <= t < 25.0]
    assert any(th != moving[0] for th in moving)  # adaptation resumes after re-entry


@pytest.mark.parametrize("program_n", [110.0, 190.0])
def test_a_set_point_from_the_program_replaces_the_reference_and_is_followed(program_n):
    job = job_with([(0.0, Operation()), (8.0, Operation(setpoint=program_n)), (24.0, Operation())])
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    period = job.control_period_s
    program = rows_between(job, 8.0 + period, 24.0 - period)
    assert program and all(r.reference == program_n for r in program if r.mode in ("AUTO", "FALLBACK"))
    settled = [r.output for r in rows_between(job, 18.0, 24.0)]
    mean = sum(settled) / len(settled)
    assert abs(mean - program_n) < 0.1 * program_n
    back = rows_between(job, 24.0 + period, 30.0)
    assert back and all(r.reference == job.cfg.setpoint.value for r in back)


def test_tool_changes_reach_every_subscriber_once_per_change_in_order():
    job = job_with(
        [
            (0.0, Operation(tool=1)),
            (6.0, Operation(tool=2)),
            (9.0, Operation(tool=2)),
            (12.0, Operation(tool=None)),
            (15.0, Operation(tool=5)),
        ]
    )
    seen_a: list[tuple[int | None, int]] = []
    seen_b: list[int | None] = []
    task = job.estimator
    task.tool_change_hooks.append(lambda tool: seen_a.append((tool, len(job.rows) + 1)))  # the step being computed
    task.tool_change_hooks.append(seen_b.append)
    job.run_virtual()
    assert [t for t, _ in seen_a] == seen_b == [1, 2, None, 5]
    period = job.control_period_s
    at = [n * period for _, n in seen_a]
    for got, want in zip(at, [0.0, 6.0, 12.0, 15.0]):
        assert want <= got <= want + 2 * period
    assert task.tool == 5


def test_no_subscriber_is_a_no_op():
    job = job_with([(0.0, Operation(tool=3)), (5.0, Operation(tool=4))])
    assert job.estimator.tool_change_hooks == []
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED" and job.estimator.tool == 4


def test_the_operation_reaches_the_input_task_in_real_time_too():
    """Thread mode, monotonic clock: the same plumbing as on the virtual clock."""
    import threading

    from arsc_rt.runtime.realtime import RealtimeRunner

    job = job_with(
        [(0.0, Operation(tool=7)), (0.9, Operation(enabled=False, tool=8))], "run.duration_s=1.8", manual_v=(0.5,)
    )
    tools: list[int | None] = []
    job.estimator.tool_change_hooks.append(tools.append)
    runner = RealtimeRunner(job)
    guard = threading.Timer(20.0, runner.stop.set)
    guard.daemon = True
    guard.start()
    try:
        s = runner.run()
    finally:
        guard.cancel()
    assert s["final_state"] == "FINALIZED" and s["sampler_mode"] == "thread"
    assert tools == [7, 8]
    paused = [r for r in job.rows if r.mode == "PAUSED"]
    assert paused and all(r.u == 0.5 for r in paused)
    assert all(r.mode != "PAUSED" for r in job.rows if r.t_s < 0.9 - 1e-9)


class HostStopped(ScheduledOperation):
    """A backend whose host ends the daemon with SIGTERM as a normal stop."""

    stopped_by_host_sigterm = True
    schedule = ((0.0, Operation(tool=3)), (0.6, Operation(enabled=False, tool=3)))
    manual_v = (0.7,)


class NotHostStopped(HostStopped):
    stopped_by_host_sigterm = False


def _sigterm_the_sampler_process(backend_cls: type[Backend]) -> tuple[dict, Job]:
    """Run in process mode and send SIGTERM to the sampler process alone, after a few steps."""
    import os
    import signal
    import threading
    import time

    from arsc_rt.runtime.realtime import RealtimeRunner

    cfg, raw = load(CUTTING, "run.duration_s=20", "timing.sampler=process")
    job = Job(cfg, raw, None, backend_factory=lambda: backend_cls(build.backend_section(cfg), sample_period_s=1 / 400))
    runner = RealtimeRunner(job)
    guard = threading.Timer(40.0, runner.stop.set)
    guard.daemon = True

    def kill_child() -> None:
        deadline = time.monotonic() + 30.0
        while len(job.rows) < 8 and time.monotonic() < deadline:
            time.sleep(0.01)
        proc = runner.process._process if runner.process is not None else None
        assert proc is not None and proc.pid is not None
        os.kill(proc.pid, signal.SIGTERM)

    killer = threading.Thread(target=kill_child, daemon=True)
    guard.start()
    killer.start()
    try:
        summary = runner.run()
    finally:
        guard.cancel()
        killer.join(timeout=5.0)
    return summary, job


def test_sigterm_of_the_sampler_process_is_an_orderly_stop_when_the_host_stops_that_way():
    s, job = _sigterm_the_sampler_process(HostStopped)
    assert s["sampler_mode"] == "process"
    assert s["final_state"] == "FINALIZED" and not s.get("fault")
    assert job.finished_reason == "stopped"
    assert 8 <= len(job.rows) < 20 / job.control_period_s  # stopped by the signal, not by the duration
    # The operation travelled through the pipe with the boundaries.
    assert any(r.mode == "PAUSED" and r.u == 0.7 for r in job.rows)
    assert job.estimator.tool == 3


def test_sigterm_of_the_sampler_process_stays_a_fault_for_other_backends():
    s, _ = _sigterm_the_sampler_process(NotHostStopped)
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "sampler_terminated"
