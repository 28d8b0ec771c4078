"""The estimator raising, over a real pty with the DAQ emulator: the feed hold reaches the wire.

The emulator (:class:`arsc_rt.daqsim.SerialDaqSim`, what ``arsc-rt daq-sim --serial`` runs)
serves the simulated bench on a new pseudo-terminal in this process and keeps every command
frame it receives; the daemon runs ``configs/hil_serial.yaml`` on that pty in a subprocess
with an estimator that raises at boundary 10. The last command on the wire must be the safe
command, the drive having been commanded above it before.
"""

from __future__ import annotations

import pytest

from arsc_rt.config import load_job
from arsc_rt.daqsim import SerialDaqSim
from tests.faults.harness import Daemon, event_s
from tests.hil.test_hil_serial import HIL_SERIAL

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_an_estimator_fault_puts_the_safe_command_last_on_the_wire(tmp_path, mode):
    cfg, _ = load_job(HIL_SERIAL)
    with SerialDaqSim(cfg) as daq:
        with Daemon(
            tmp_path / "run",
            spec="estimator:raise:10",
            job=HIL_SERIAL,
            sets=(f"backend.serial.port={daq.port}", f"timing.sampler={mode}"),
        ) as d:
            d.finish()
        received = list(daq.commands)
    assert d.returncode == 3, d.other[-10:]
    summary = d.summary
    (fault,) = d.named("fault")
    assert fault["task"] == "estimator" and "InjectedFault" in fault["error"]
    safe_v = summary["safe_command_v"][0]
    assert received and max(received) > safe_v + 0.5  # the drive was commanded above the safe value
    assert received[-1] == pytest.approx(safe_v, abs=1e-3)
    hold = [e for e in d.named("feed_hold") if e.get("written")][0]
    print(
        f"\nFIGURES pty {mode}: {len(received)} commands on the wire, last {received[-1]:.3f} V "
        f"(safe {safe_v} V, max before {max(received):.2f} V), hold {1e3 * (event_s(hold) - event_s(fault)):.1f} ms "
        f"after the fault, {(hold['ring_count'] - fault['at_sample']) / 60:.2f} periods"
    )


def test_a_stopped_parent_makes_the_sampler_process_hold_the_feed_on_its_own(tmp_path):
    """SIGSTOP of the daemon's main process (process mode): nobody computes commands any more.

    The sampler process counts the control periods without a new command and, past
    ``QUIET_K`` of them, writes the feed hold itself: checked on the wire while the parent
    is still stopped.
    """
    import os
    import signal
    import time

    from arsc_rt.runtime.supervisor import QUIET_K

    cfg, _ = load_job(HIL_SERIAL)
    period_s = cfg.control.period_s
    with SerialDaqSim(cfg) as daq:
        with Daemon(
            tmp_path / "run",
            job=HIL_SERIAL,
            notify=False,
            sets=(f"backend.serial.port={daq.port}", "timing.sampler=process"),
        ) as d:
            d.wait_event("mode_change", new="AUTO")
            time.sleep(0.6)
            before_v = daq.command_v
            os.kill(d.proc.pid, signal.SIGSTOP)
            try:
                time.sleep((QUIET_K + 2) * period_s + 0.3)
                during_v = daq.command_v
            finally:
                os.kill(d.proc.pid, signal.SIGCONT)
            d.finish()
    assert d.returncode == 3, d.other[-10:]
    (fault,) = d.named("fault")
    assert fault["reason"] == "task_stalled" and fault["task"] == "estimator", fault
    assert fault["quiet_periods"] == QUIET_K + 1
    safe_v = d.summary["safe_command_v"][0]
    assert before_v > safe_v + 0.5
    assert during_v == pytest.approx(safe_v, abs=1e-3)
    print(
        f"\nFIGURES parent SIGSTOP: drive {before_v:.2f} V before, {during_v:.3f} V while the parent was stopped "
        f"(held after {fault['quiet_periods']} periods without a command, {fault['stalled_s']} s)"
    )
