"""Every task of the daemon killed or stalled in turn, in thread mode and in process mode.

Each case runs ``arsc-rt run`` (the cutting preset on the simulated bench) in a subprocess
with one fault injected (:mod:`tests.faults.inject`: test-only subclasses of the real tasks)
or one signal sent to the sampler process, under a real ``NOTIFY_SOCKET`` with
``WATCHDOG_USEC``. Each must end:

- in FAULT, exit 3, with summary.json written and parsing;
- with exactly one ``fault`` event, naming the task (and the exception, for a raise);
- with the feed hold written: for a raise within 2 control periods of the fault (counted in
  samples: the ``feed_hold``'s ``ring_count`` against the fault's ``at_sample``); for a stall detected
  within the task's stall budget (``STALL_K`` × its deadline) plus two supervision polls;
- with the safe command the last one the backend was given;
- with no ``WATCHDOG=1`` after the fault (and some before it), and a ``STATUS=`` naming it.
"""

from __future__ import annotations

import os
import signal
import time
from typing import Any

import pytest

from arsc_rt.runtime.realtime import MIN_STALL_S, RECORD_STALL_S, SUPERVISE_S
from arsc_rt.runtime.supervisor import STALL_K
from tests.faults.harness import Daemon, event_s, sampler_pids

pytestmark = pytest.mark.timeout(60)

EXIT_FAULT = 3
SPC = 60  # samples per control period of the cutting preset (400 Hz, 0.15 s)

# (id, mode, spec, signal to the sampler process, reason, task, kind)
CASES = [
    ("estimator-raise", "thread", "estimator:raise:8", None, "task_failed", "estimator", "raise"),
    ("gain-raise", "thread", "gain:raise:3", None, "task_failed", "gain", "raise"),
    ("recorder-raise", "thread", "recorder:raise:8", None, "record_failed", "recorder", "raise"),
    ("full-disk", "thread", "recorder:enospc:8", None, "record_failed", "recorder", "raise"),
    ("sampler-raise", "thread", "sampler:raise:400", None, "task_failed", "sampler", "raise"),
    ("sampler-stall", "thread", "sampler:stall:400:3", None, "task_stalled", "sampler", "stall"),
    ("estimator-stall", "thread", "estimator:stall:8:3", None, "task_stalled", "estimator", "stall"),
    ("recorder-stall", "thread", "recorder:stall:8:4", None, "record_failed", "recorder", "stall"),
    ("estimator-raise", "process", "estimator:raise:8", None, "task_failed", "estimator", "raise"),
    ("gain-raise", "process", "gain:raise:3", None, "task_failed", "gain", "raise"),
    ("recorder-raise", "process", "recorder:raise:8", None, "record_failed", "recorder", "raise"),
    ("full-disk", "process", "recorder:enospc:8", None, "record_failed", "recorder", "raise"),
    ("sampler-sigstop", "process", "none", signal.SIGSTOP, "task_stalled", "sampler", "stall"),
    ("sampler-sigterm", "process", "none", signal.SIGTERM, "sampler_terminated", "sampler", "signal"),
    ("estimator-stall", "process", "estimator:stall:8:3", None, "task_stalled", "estimator", "stall"),
]


def assert_watchdog_stopped_at_the_fault(d: Daemon, fault_wall_s: float) -> dict[str, Any]:
    lines = d.notify_lines()
    texts = [m for _, m in lines]
    fault_status = [i for i, m in enumerate(texts) if m.startswith("STATUS=state=FAULT")]
    assert fault_status, f"no STATUS= naming the fault; got {texts[-6:]}"
    first = fault_status[0]
    assert d.summary["fault"]["reason"] in texts[first] and f"task={d.summary['fault']['task']}" in texts[first]
    before = [m for m in texts[:first] if m == "WATCHDOG=1"]
    after = [m for m in texts[first:] if m == "WATCHDOG=1"]
    assert before, "the watchdog was never fed: the check below would prove nothing"
    assert after == [], f"{len(after)} WATCHDOG=1 after the fault"
    return {"pings_before": len(before), "pings_after": len(after), "status": texts[first]}


@pytest.mark.parametrize("name, mode, spec, sig, reason, task, kind", CASES, ids=[f"{c[1]}-{c[0]}" for c in CASES])
def test_a_task_fault_ends_in_fault_with_feed_hold_and_no_watchdog(tmp_path, name, mode, spec, sig, reason, task, kind):
    with Daemon(tmp_path / "run", spec=spec, sets=(f"timing.sampler={mode}",)) as d:
        sent_s = None
        if sig is not None:
            d.wait_event("mode_change", new="AUTO")
            time.sleep(0.45)
            (pid,) = sampler_pids(d)
            os.kill(pid, sig)
            sent_s = time.time()
        d.finish()
    assert d.returncode == EXIT_FAULT, (d.returncode, d.other[-10:])
    assert not [line for line in d.other if "Traceback" in line], d.other[-20:]
    summary = d.summary
    assert summary["final_state"] == "FAULT"
    assert summary["fault"]["reason"] == reason and summary["fault"]["task"] == task, summary["fault"]
    faults = d.named("fault")
    assert len(faults) == 1, faults
    fault = faults[0]
    if spec.startswith(("estimator:raise", "gain:raise", "recorder:raise", "sampler:raise")):
        assert "InjectedFault" in fault["error"], fault
    if "enospc" in spec:
        assert "No space left on device" in fault["error"], fault
    assert summary["last_command_v"] == summary["safe_command_v"]
    holds = [e for e in d.named("feed_hold") if e.get("written")]
    assert holds, "no feed hold written"
    hold = holds[0]
    figures: dict[str, Any] = {"fault": fault["reason"], "task": fault["task"]}
    if kind == "raise":
        periods = (hold["ring_count"] - fault["at_sample"]) / SPC
        figures["hold_latency_periods"] = round(periods, 3)
        figures["hold_after_fault_ms"] = round((event_s(hold) - event_s(fault)) * 1e3, 2)
        assert 0 <= periods <= 2, figures
    elif kind == "stall":
        figures["stalled_s"], figures["budget_s"] = fault["stalled_s"], fault["budget_s"]
        expected = RECORD_STALL_S if task == "recorder" else max(STALL_K * 0.15, MIN_STALL_S)
        assert fault["budget_s"] == pytest.approx(expected)
        assert fault["stalled_s"] <= fault["budget_s"] + 2 * SUPERVISE_S + 0.05, figures
        if sent_s is not None:
            figures["hold_after_sigstop_s"] = round(event_s(hold) - sent_s, 3)
            assert event_s(hold) - sent_s <= fault["budget_s"] + 0.5, figures
    else:
        assert fault.get("signal") == "SIGTERM"
        figures["hold_after_sigterm_s"] = round(event_s(hold) - sent_s, 3)
        assert event_s(hold) - sent_s < 0.1, figures
    figures.update(assert_watchdog_stopped_at_the_fault(d, event_s(fault)))
    print(f"\nFIGURES {mode}-{name}: {figures}")
