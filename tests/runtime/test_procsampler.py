"""The sampler in its own process (``timing.sampler: process``), on the real monotonic clock.

These runs are short (about 1–2 s of real time each) and bounded: the job's own
``run.duration_s`` ends them, and a watchdog timer stops any run that overstays. Nothing
here asserts a wall-clock latency (those figures belong to ``bench/bench_sampler.py``);
the sim backend advances one sample per read, so the control steps do not depend on when
the samples were taken, only on the commands arriving in time (``late_commands == 0``).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from arsc_rt.errors import ConfigError
from arsc_rt.runtime.engine import Job
from arsc_rt.runtime.realtime import RealtimeRunner
from arsc_rt.service.record import read_steps
from tests.conftest import CUTTING, load

PROCESS = "timing.sampler=process"
THREAD = "timing.sampler=thread"
#: Ends between two control boundaries (1.5 s and 1.65 s): the supervisor, which polls
#: every 20 ms, stops every real-time run after the same 10 boundaries.
SHORT = "run.duration_s=1.575"
SAFE = (0.0,)
SPIKE = "backend.sim.faults=[{kind: spike, at_s: 0.5, value: 500}]"
#: A breakage once the tool is engaged (the force over ``safety.engaged_force_n``): 4 s is
#: inside the preset's soft entry, where the force has passed the engaged level (checked below).
BREAKAGE_AT_S = 4.0
BREAKAGE = f"backend.sim.faults=[{{kind: breakage, at_s: {BREAKAGE_AT_S}, value: 0.05}}]"


class Run:
    """One finished real-time run: its summary, job and runner."""

    def __init__(self, summary: dict[str, Any], job: Job, runner: RealtimeRunner) -> None:
        self.summary = summary
        self.job = job
        self.runner = runner

    @property
    def final(self) -> dict[str, Any]:
        assert self.runner.process is not None and self.runner.process.final is not None
        return dataclasses.asdict(self.runner.process.final)

    def steps(self) -> np.ndarray:
        return step_table(self.job)


def step_table(job: Job) -> np.ndarray:
    """The per-step rows that must not depend on the sampler mode: t_s, output, u, feed."""
    return np.array([(r.t_s, r.output, r.u, r.feed_mm_min) for r in job.rows], dtype=float)


def run_realtime(
    *overrides: str, out: Path | None = None, stop_after_rows: int | None = None, limit_s: float = 30.0
) -> Run:
    """Run the cutting job in real time; ``stop_after_rows`` stops it like SIGTERM does."""
    cfg, raw = load(CUTTING, *overrides)
    job = Job(cfg, raw, out)
    runner = RealtimeRunner(job)
    guard = threading.Timer(limit_s, runner.stop.set)  # bounds a run that would not end by itself
    guard.daemon = True
    guard.start()
    stopper: threading.Thread | None = None
    if stop_after_rows is not None:

        def stop_when_rows() -> None:
            deadline = time.monotonic() + limit_s
            while len(job.rows) < stop_after_rows and time.monotonic() < deadline:
                time.sleep(0.01)
            runner.stop.set()

        stopper = threading.Thread(target=stop_when_rows, daemon=True)
        stopper.start()
    try:
        summary = runner.run()
    finally:
        guard.cancel()
        runner.stop.set()
        if stopper is not None:
            stopper.join(timeout=5.0)
    return Run(summary, job, runner)


def require_commands_in_time(*runs: Run) -> None:
    """Identical steps need every command in time; a host stall beyond a control period is not a bug."""
    late = [r.summary["late_commands"] for r in runs]
    if any(late):
        pytest.skip(f"the host stalled beyond a 150 ms control period (late_commands={late})")


@pytest.fixture(autouse=True)
def _no_leftovers() -> Iterator[None]:
    """Every test reaps its sampler process and unlinks its shared ring buffer."""
    shm = Path("/dev/shm")
    # Only this test's segments count (the ring is named after the process that creates it):
    # other processes on the machine, another test run among them, may own others.
    mine = f"arsc_ring_{os.getpid()}_*"
    before = set(shm.glob(mine)) if shm.is_dir() else set()
    yield
    assert multiprocessing.active_children() == []
    if shm.is_dir():
        assert not set(shm.glob(mine)) - before


@pytest.fixture(scope="module")
def process_run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return run_realtime(PROCESS, SHORT, out=tmp_path_factory.mktemp("process"))


@pytest.fixture(scope="module")
def thread_run() -> Run:
    return run_realtime(THREAD, SHORT)


def test_process_mode_run_completes_with_the_timing_summary(process_run: Run) -> None:
    s = process_run.summary
    assert s["sampler_mode"] == "process"
    assert s["final_state"] == "FINALIZED" and s["finished_reason"] == "duration"
    for key in (
        "sample_jitter_p50_us",
        "sample_jitter_p99_us",
        "sample_jitter_max_us",
        "estimator_exec_p99_us",
        "gain_exec_p99_us",
        "estimator_budget_us",
        "gain_budget_us",
    ):
        assert isinstance(s[key], float), key
    assert isinstance(s["sample_overruns"], int)
    assert s["sample_ticks"] >= 600  # 1.575 s at 400 Hz, whatever the skipped deadlines
    assert s["control_steps"] == len(process_run.job.rows) >= 9
    assert s["estimator_runs"] == s["control_steps"] and s["gain_runs"] > 0
    # The child reported its scheduling, applied or not.
    assert any(m.startswith("sampler process:") for m in s["realtime_applied"] + s["realtime_unavailable"])
    assert process_run.runner.process is not None and process_run.runner.process.error is None
    # The child's counters reached the parent's summary.
    assert s["machining_time_s"] == pytest.approx(process_run.final["n"] * 0.0025)
    out = process_run.job.out_dir
    assert out is not None
    _, rows = read_steps(out / "steps.csv")
    assert len(rows) == s["control_steps"]
    assert json.loads((out / "summary.json").read_text())["sampler_mode"] == "process"


def test_process_and_thread_modes_give_identical_steps(process_run: Run, thread_run: Run) -> None:
    require_commands_in_time(process_run, thread_run)
    assert thread_run.summary["sampler_mode"] == "thread"
    proc, thread = process_run.steps(), thread_run.steps()
    n = min(len(proc), len(thread))
    assert n >= 9
    np.testing.assert_array_equal(proc[:n], thread[:n])
    # And both are the virtual-clock run's steps: the same task code in every mode.
    cfg, raw = load(CUTTING, SHORT)
    virtual = Job(cfg, raw)
    virtual.run_virtual()
    np.testing.assert_array_equal(proc[:n], step_table(virtual)[:n])


def test_both_processes_freeze_their_set_up_heap_and_the_parent_thaws_it_after_the_run(
    process_run: Run, thread_run: Run
) -> None:
    """A full collection during the run would hold the GIL for the whole set-up heap."""
    import gc

    for run, prefixes in ((process_run, ("process: ", "sampler process: ")), (thread_run, ("process: ",))):
        applied = run.summary["realtime_applied"]
        for prefix in prefixes:
            frozen = [m for m in applied if m.startswith(f"{prefix}gc: ")]
            assert len(frozen) == 1, applied
            assert int(frozen[0].split()[-4]) > 1000, frozen
    # The run's thread (pytest's here) gets its heap back: nothing stays frozen after the run.
    assert gc.get_freeze_count() == 0


def test_gc_freeze_off_leaves_the_heap_alone() -> None:
    run = run_realtime(THREAD, SHORT, "timing.realtime.gc_freeze=false")
    assert run.summary["final_state"] == "FINALIZED"
    assert not [m for m in run.summary["realtime_applied"] if "gc: " in m], run.summary["realtime_applied"]


def test_a_force_spike_in_the_child_faults_with_the_safe_command_on_that_sample(tmp_path: Path) -> None:
    with capture_logs() as events:
        run = run_realtime(PROCESS, SPIKE, "run.duration_s=5", out=tmp_path)
    s, final = run.summary, run.final
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "hard_force_limit"
    # The same sample, time and force as on the virtual clock.
    cfg, raw = load(CUTTING, SPIKE, "run.duration_s=5")
    assert s["fault"] == Job(cfg, raw).run_virtual()["fault"]
    assert s["fault"]["sample"] == round(0.5 / 0.0025)  # sample k is taken at t = k·0.0025 s
    # The child wrote the safe command while handling the spike sample, took no good sample
    # after it, and wrote nothing else before stopping.
    assert final["fault_command"] == SAFE
    assert final["n"] == s["fault"]["sample"] - 1
    assert final["command_at_stop"] == SAFE and final["fault"] == "hard_force_limit"
    assert [e["reason"] for e in events if e["event"] == "fault"] == ["hard_force_limit"]
    assert run.job.rows[-1].mode == "HOLD" and run.job.rows[-1].u == 0.0
    _, rows = read_steps(tmp_path / "steps.csv")
    assert rows[-1]["mode"] == "HOLD"


def test_tool_breakage_in_the_parent_makes_the_child_hold(tmp_path: Path) -> None:
    run = run_realtime(PROCESS, BREAKAGE, "run.duration_s=5", out=tmp_path)
    require_commands_in_time(run)
    s, final = run.summary, run.final
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "tool_breakage"
    assert final["fault"] == "tool_breakage"  # the hold request reached the child's sampler
    assert final["command_at_stop"] == SAFE
    cfg, raw = load(CUTTING, BREAKAGE, "run.duration_s=5")
    virtual = Job(cfg, raw)
    virtual.run_virtual()
    # The test's premise: the tool was engaged when it broke (a drop below the engaged level is
    # an air cut by design, see tests/runtime/test_faults.py).
    before = [r.output for r in virtual.rows if r.t_s < BREAKAGE_AT_S]
    assert before[-1] >= cfg.safety.engaged_force_n, before[-1]
    expected = step_table(virtual)
    np.testing.assert_array_equal(run.steps()[: len(expected)], expected)
    # The virtual run ends on the breakage step; in real time the child's hold boundary may
    # still be relayed before the supervisor stops, as one more HOLD row in feed hold.
    assert all(r.mode == "HOLD" and r.u == 0.0 for r in run.job.rows[len(expected) - 1 :])


def test_stop_leaves_the_safe_output_and_a_complete_record(tmp_path: Path) -> None:
    run = run_realtime(PROCESS, "run.duration_s=30", out=tmp_path, stop_after_rows=4)
    s, final = run.summary, run.final
    assert s["finished_reason"] == "stopped" and s["final_state"] == "FINALIZED"
    assert final["command_at_stop"] != SAFE  # a live command was out when the stop came
    assert final["safe_written"] and final["last_command"] == SAFE
    assert s["last_command_v"] == [0.0]
    assert run.runner.process is not None and run.runner.process._process.exitcode == 0
    _, rows = read_steps(tmp_path / "steps.csv")
    assert len(rows) == s["control_steps"] == len(run.job.rows) >= 4
    assert json.loads((tmp_path / "summary.json").read_text())["finished_reason"] == "stopped"


def test_a_killed_sampler_process_is_a_fault_not_a_clean_end() -> None:
    import os
    import signal

    cfg, raw = load(CUTTING, PROCESS, "run.duration_s=30")
    job = Job(cfg, raw)
    runner = RealtimeRunner(job)

    def kill_child_after_two_rows() -> None:
        deadline = time.monotonic() + 30.0
        while len(job.rows) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        proc = runner.process._process if runner.process is not None else None
        if proc is not None and proc.pid is not None:
            os.kill(proc.pid, signal.SIGKILL)
        else:
            runner.stop.set()

    killer = threading.Thread(target=kill_child_after_two_rows, daemon=True)
    killer.start()
    s = runner.run()
    killer.join(timeout=5.0)
    # The parent cannot reach the backend, so the feed hold is unconfirmed: FAULT, exit code 3.
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "sampler_process_lost"
    assert s["fault"]["safe_output"] == "unconfirmed"


def test_process_mode_refuses_the_in_process_virtual_can_bus() -> None:
    cfg, raw = load(CUTTING, PROCESS, "backend.name=can", "backend.can={interface: virtual}")
    with pytest.raises(ConfigError, match="virtual"):
        RealtimeRunner(Job(cfg, raw))


def test_a_sampler_process_closed_before_its_loop_started_is_reaped_in_feed_hold() -> None:
    # The error path of RealtimeRunner.run: something fails after the spawn, before the relay runs.
    from arsc_rt.runtime.procsampler import SamplerProcess

    cfg, raw = load(CUTTING, PROCESS)
    job = Job(cfg, raw)
    proc = SamplerProcess(job, lambda b: None, stop_timeout_s=10.0)
    proc.start()
    try:
        job.configure()
        job.activate()
    finally:
        proc.close()
    assert proc.final is not None and proc.final.safe_written and proc.final.last_command == SAFE
    assert proc.final.n == 0 and proc._process is not None and proc._process.exitcode == 0
