"""The gain timing of the input task: this period's estimate, its gains, then its input.

With ``timing.gain_wait_s`` > 0 (the default) every input is computed with the gains placed
for the estimate that has seen the period's measurement, as in the papers (estimate θ̂(k),
gains for θ̂(k), input u(k)). With 0, or a solve slower than the wait, they act a period later.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from arsc_rt.control import AdaptiveServo
from arsc_rt.errors import ConfigError
from arsc_rt.runtime.engine import Job
from arsc_rt.runtime.tasks import GainJob, GainTask
from tests.conftest import CUTTING, load


def traced_job(*overrides: str, **kw) -> tuple[Job, list[tuple[int, np.ndarray, np.ndarray]]]:
    """A virtual job whose law reports (step, estimate, gains in use) after every input."""
    cfg, raw = load(CUTTING, "run.duration_s=20", *overrides)
    job = Job(cfg, raw, None, **kw)
    trace: list[tuple[int, np.ndarray, np.ndarray]] = []
    law = job.law
    real_step = law.step

    def step(y, r, u_applied):
        out = real_step(y, r, u_applied)
        trace.append((len(trace), law.servo.theta.copy(), law.servo.gains.copy()))
        return out

    law.step = step  # type: ignore[method-assign]
    return job, trace


def _placed(job: Job, theta: np.ndarray, warm: np.ndarray) -> np.ndarray:
    s = job.law.servo
    req = s.request_gains()
    req = replace(req, theta=theta, warm_start=warm)
    return np.asarray(AdaptiveServo.solve(req).gains)


def _moving(trace):
    """Steps where the estimate moved since the step before (the gains then differ by order)."""
    return [i for i in range(1, len(trace)) if np.abs(trace[i][1] - trace[i - 1][1]).max() > 1e-6]


def test_by_default_each_input_uses_the_gains_placed_for_its_own_estimate():
    job, trace = traced_job()
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    moving = _moving(trace)
    assert len(moving) > 50
    for i in moving:
        _, theta, used = trace[i]
        np.testing.assert_allclose(used, _placed(job, theta, trace[i - 1][2]), atol=1e-7)
    assert s["gain_same_period"] >= len(trace) - 1 and s["gain_late"] == 0


def test_with_no_wait_the_gains_of_an_estimate_act_from_the_next_period():
    job, trace = traced_job("timing.gain_wait_s=0")
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    moving = [i for i in _moving(trace) if i >= 2]
    assert len(moving) > 50
    behind = own = 0
    for i in moving:
        _, theta, used = trace[i]
        behind += np.allclose(used, _placed(job, trace[i - 1][1], trace[i - 2][2]), atol=1e-7)
        own += np.allclose(used, _placed(job, theta, trace[i - 1][2]), atol=1e-7)
    assert behind == len(moving) and own == 0
    assert s["gain_same_period"] == 0


def test_a_solve_slower_than_the_wait_acts_from_the_next_period_and_is_counted_late():
    # 30 ms of simulated solve time against a 10 ms wait (and a 150 ms period): never in time.
    job, trace = traced_job("timing.gain_wait_s=0.01", gain_cost_s=lambda gain_job: 0.03)
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    assert s["gain_same_period"] == 0 and s["gain_late"] >= len(trace) - 1
    moving = [i for i in _moving(trace) if i >= 2]
    for i in moving:
        np.testing.assert_allclose(trace[i][2], _placed(job, trace[i - 1][1], trace[i - 2][2]), atol=1e-7)


def test_a_wait_that_does_not_fit_the_input_task_budget_is_refused():
    with pytest.raises(ConfigError, match="gain_wait_s"):
        load(CUTTING, "timing.gain_wait_s=0.2")


def test_the_threaded_wait_returns_once_the_solve_is_back_and_gives_up_at_the_timeout():
    delay = {"s": 0.0}

    def solve(request):
        time.sleep(delay["s"])
        return request

    task = GainTask(solve, budget_s=0.05, control_period_s=0.15)
    task.threaded = True
    worker = threading.Thread(target=task.run_thread, daemon=True)
    worker.start()
    try:
        task.submit(GainJob(1, "a"))
        assert task.wait_for(1, 5.0)
        assert task.collect(2).result == "a"
        delay["s"] = 0.3
        task.submit(GainJob(2, "b"))
        assert not task.wait_for(2, 0.01)  # still solving: the input goes on without it
        assert task.collect(2) is None
        assert task.wait_for(2, 5.0)  # back later: offered at the next step
        assert task.collect(3).result == "b"
        assert (task.same_period, task.late) == (2, 1)
    finally:
        task.stop()
        worker.join(timeout=5)


def test_a_window_that_held_bad_samples_does_not_move_the_estimate():
    """A few NaN samples (fewer than safety.stale_samples: no fault) spoil one window: the loop goes
    on (never faster), and the estimator does not learn from that window."""
    at_s = 15.0
    job, trace = traced_job(f"backend.sim.faults=[{{kind: nan, at_s: {at_s}, duration_s: 0.005}}]")
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    period = job.control_period_s
    # The boundary whose window held the NaN samples: the first one after them.
    k = next(i for i, r in enumerate(job.rows) if r.t_s > at_s)
    auto = [i for i, r in enumerate(job.rows) if r.mode == "AUTO"]
    j = auto.index(k)  # law steps are the AUTO rows, in order
    np.testing.assert_array_equal(trace[j][1], trace[j - 1][1])
    # Around it the estimate moves as usual.
    assert any(np.abs(trace[i][1] - trace[i - 1][1]).max() > 0 for i in range(j - 5, j))
    assert job.rows[k].t_s - at_s < period + 1e-9
