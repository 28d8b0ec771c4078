"""Hardware in the loop, broken on purpose: a link lost mid-run, and bad input on a live link.

What it shows:

- *Mid-run failure*: a pty closed or a CAN bus gone mid-run gives feed hold within one sample,
  the FAULT state, one clear log event and an intact record. The sampler meets the
  ``HalError`` in ``read()`` and answers on that same tick: it writes the safe command (where
  the link can still carry it), enters FAULT and takes no further sample.
- *Bad input never crashes the daemon*: fuzzed bytes, wrong CRCs, truncated frames and
  out-of-range values from ``daq-sim``'s fault hooks are counted and rejected, the run
  completes, and the force stays within the regulation bound.

The serial runs are two processes over a real pty, the CAN runs python-can's ``virtual`` bus
in this process (see ``test_hil_serial.py`` and ``test_hil_can.py`` for the harness).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest

from arsc_rt.config import load_job
from arsc_rt.daqsim import LinkFaults
from hal.can_bus import CanPeer
from tests.hil.test_hil_can import BenchCanDaqSim, run_can_job
from tests.hil.test_hil_serial import (
    HIL_CAN,
    HIL_DURATION_S,
    HIL_SERIAL,
    DaemonProcess,
    DaqSimProcess,
    assert_complete_record,
    assert_regulated,
    event_time_s,
    figures,
    reference_figures,
    report,
    run_daemon,
)

pytestmark = pytest.mark.timeout(120)

EXIT_OK, EXIT_FAULT = 0, 3  # arsc_rt.cli
#: The fault-injection runs are about bad frames handled safely while the loop regulates, so
#: the error is measured at the set point: after the preset's soft entry (the reference ramps
#: for setpoint.entry_ramp_s from the closed-loop start) and 6 s to settle, over 6 s. Bad frames
#: slow the entry itself (a window holding one never gives a faster command): at these rates
#: most windows hold one, and 4 s after the ramp the CAN run was still at 6-9 % max.
_ENTRY_RAMP_S = load_job(HIL_SERIAL)[0].setpoint.entry_ramp_s
FUZZ_SETTLE_S = _ENTRY_RAMP_S + 6.0
FUZZ_DURATION_S = FUZZ_SETTLE_S + 6.0
#: "Modest" per-frame probabilities of each kind of bad input.
FUZZ_RATE = 0.02


def _enough(reference: dict[str, Any]) -> int:
    """Closed-loop periods a bad-input run must be judged on: two thirds of the fault-free run's
    window (periods whose force window held no valid frame have no error sample)."""
    return int(2 * reference["error_samples"] / 3)


def _serial_cfg() -> Any:
    cfg, _ = load_job(HIL_SERIAL)
    return cfg


def assert_feed_hold_on_the_failing_sample(summary: dict[str, Any], rows: list[dict[str, Any]], reason: str) -> None:
    """FAULT for ``reason``, and the tick that met the failure was the last one, holding the feed."""
    assert summary["final_state"] == "FAULT", summary["state_history"]
    assert summary["state_history"][-1] == ["ACTIVE", "FAULT", reason]
    fault = summary["fault"]
    assert fault["reason"] == reason
    # The failing sample's tick was the last tick of the run: no sample was read and no
    # command written after it. (``fault.sample`` of a backend_error counts the samples taken
    # before the read that raised; of a guard fault it numbers the offending sample itself.)
    failing = fault["sample"] + 1 if reason == "backend_error" else fault["sample"]
    assert summary["sample_ticks"] == failing, (summary["sample_ticks"], fault)
    # The estimator's row of that boundary is the feed hold, at the backend's safe command.
    assert rows[-1]["mode"] == "HOLD"
    assert rows[-1]["u"] == summary["safe_command_v"][0]


def _one_fault_event(events: list[dict[str, Any]], reason: str) -> dict[str, Any]:
    faults = [e for e in events if e.get("event") == "fault"]
    assert len(faults) == 1, faults
    assert faults[0]["reason"] == reason
    return faults[0]


# -- serial: the link lost mid-run -----------------------------------------------------------
def test_serial_pty_closed_mid_run_holds_feed_on_that_sample(tmp_path: Path) -> None:
    close_after_s = 4.0
    with DaqSimProcess(args=["--close-after-s", str(close_after_s)]) as daq:
        run = run_daemon(daq.port, tmp_path / "run", HIL_DURATION_S)
        daq_stats = daq.stop()
    assert run.returncode == EXIT_FAULT, run.stderr_other[-20:]
    assert "closed" in daq.summary_line, daq.summary_line
    summary, rows = assert_complete_record(run.out_dir)
    assert_feed_hold_on_the_failing_sample(summary, rows, "backend_error")
    event = _one_fault_event(run.events, "backend_error")
    assert "link lost" in event["error"] and daq.port in event["error"]
    hold_s = event_time_s(event) - (daq.started_s + close_after_s)
    report(
        "serial pty closed",
        {
            "fault_sample": summary["fault"]["sample"],
            "hold_after_close_s": hold_s,
            "last_command_v": summary["last_command_v"][0],
        },
        daq_frames_sent=daq_stats.get("frames_sent"),
    )
    # The reconnect policy (2 × 5 ms) runs inside that one read, then the feed is held.
    assert -0.05 < hold_s < 0.5, hold_s
    # The pty is gone, so the safe command could not be delivered: the fault says so rather
    # than claim a write that never happened (the drive's own watchdog must hold it).
    assert "link lost" in summary["fault"]["safe_write_error"]
    assert rows[-2]["mode"] == "AUTO"  # the failure hit a regulating run


def test_serial_daq_frozen_mid_run_holds_feed_within_the_stale_budget(tmp_path: Path) -> None:
    cfg = _serial_cfg()
    assert cfg.backend.serial is not None
    # Each stale read waits timeout_s for a frame; the guard tolerates stale_samples of them.
    budget_s = (cfg.safety.stale_samples + 1) * cfg.backend.serial.timeout_s
    with DaqSimProcess() as daq:
        daemon = DaemonProcess(daq.port, tmp_path / "run", HIL_DURATION_S)
        try:
            daemon.wait_for_event("mode_change", timeout_s=30.0, new="AUTO")
            frozen_s = daq.freeze()  # the DAQ stops dead: the pty stays open, no frame comes
            run = daemon.finish(timeout_s=30.0)
        finally:
            daemon.kill()
    assert run.returncode == EXIT_FAULT, run.stderr_other[-20:]
    summary, rows = assert_complete_record(run.out_dir)
    assert_feed_hold_on_the_failing_sample(summary, rows, "stale_sensor")
    event = _one_fault_event(run.events, "stale_sensor")
    hold_s = event_time_s(event) - frozen_s
    report(
        "serial DAQ frozen",
        {
            "fault_sample": summary["fault"]["sample"],
            "hold_after_freeze_s": hold_s,
            "stale_budget_s": budget_s,
            "stale_samples": summary["stale_samples"],
        },
    )
    assert 0.0 < hold_s < budget_s + 0.15, (hold_s, budget_s)
    # The link is up, so the feed hold went out on it.
    assert summary["last_command_v"] == summary["safe_command_v"]
    assert "safe_write_error" not in summary["fault"]


# -- CAN: the bus gone mid-run ------------------------------------------------------------------
class _FaultWatch:
    """Polls the job's lifecycle from a helper thread: when did FAULT come?"""

    def __init__(self) -> None:
        self.fault_s: float | None = None
        self.injected_s: float | None = None

    def watch(self, job: Any, done: threading.Event) -> None:
        while not done.is_set() and self.fault_s is None:
            if job.lifecycle.faulted:
                self.fault_s = time.monotonic()
            time.sleep(0.0005)


def test_can_daq_gone_mid_run_holds_feed_on_that_sample(tmp_path: Path) -> None:
    cfg, _ = load_job(HIL_CAN)
    assert cfg.backend.can is not None
    watch = _FaultWatch()
    closed: dict[str, float] = {}

    class LeavingDaq(BenchCanDaqSim):
        def close_link(self) -> None:
            closed.setdefault("s", time.monotonic())
            super().close_link()

    def during(job: Any, channel: str, done: threading.Event) -> None:
        watch.watch(job, done)

    run = run_can_job(
        tmp_path / "run",
        HIL_DURATION_S,
        faults=LinkFaults(close_after_s=3.0),
        during=during,
        daq_class=LeavingDaq,
        can_timeout_s=None,  # the job's own timeout is what this test measures
    )
    assert run.daq.stop_reason == "closed"
    summary, rows = assert_complete_record(run.out_dir)
    assert_feed_hold_on_the_failing_sample(summary, rows, "backend_error")
    event = _one_fault_event(run.events, "backend_error")
    assert "no sample frame" in event["error"]
    assert watch.fault_s is not None and "s" in closed
    hold_s = watch.fault_s - closed["s"]
    report(
        "CAN DAQ gone",
        {
            "fault_sample": summary["fault"]["sample"],
            "hold_after_close_s": hold_s,
            "timeout_s": cfg.backend.can.timeout_s,
        },
    )
    # A quiet bus is told from a late frame only by waiting timeout_s (counted from the last
    # frame, up to a period before the close); then the feed is held on that tick.
    period_s = 1.0 / cfg.timing.sample_rate_hz
    timeout_s = cfg.backend.can.timeout_s
    assert timeout_s - 2 * period_s < hold_s < timeout_s + 0.1, hold_s
    # The bus itself is still there, so the feed hold went out on it.
    assert summary["last_command_v"] == summary["safe_command_v"]
    assert "safe_write_error" not in summary["fault"]


def test_can_bus_off_mid_run_holds_feed_on_that_sample(tmp_path: Path) -> None:
    watch = _FaultWatch()

    def during(job: Any, channel: str, done: threading.Event) -> None:
        deadline_s = time.monotonic() + 20.0
        while job.estimator.closed_loop_start_s is None and time.monotonic() < deadline_s and not done.is_set():
            time.sleep(0.005)
        time.sleep(0.5)  # well into closed loop
        cfg = job.cfg.backend.can
        peer = CanPeer(cfg)
        try:
            watch.injected_s = time.monotonic()
            peer.send_error_frame(0x040)  # the SocketCAN error class of a controller gone bus-off
        finally:
            peer.shutdown()
        watch.watch(job, done)

    run = run_can_job(tmp_path / "run", HIL_DURATION_S, during=during)
    summary, rows = assert_complete_record(run.out_dir)
    assert_feed_hold_on_the_failing_sample(summary, rows, "backend_error")
    event = _one_fault_event(run.events, "backend_error")
    assert "bus-off" in event["error"]
    assert watch.fault_s is not None and watch.injected_s is not None
    hold_s = watch.fault_s - watch.injected_s
    period_s = 1.0 / run.job.cfg.timing.sample_rate_hz
    report(
        "CAN bus-off",
        {"fault_sample": summary["fault"]["sample"], "hold_after_error_frame_s": hold_s, "sample_period_s": period_s},
    )
    assert hold_s < 0.05, hold_s  # the next read meets the error frame
    assert summary["backend_stats"]["error_frames"] == 1
    # The feed hold went out on the bus and reached the drive.
    assert summary["last_command_v"] == summary["safe_command_v"]
    assert run.daq.commands and run.daq.commands[-1] == pytest.approx(summary["safe_command_v"][0], abs=1e-3)


# -- a late sampler -----------------------------------------------------------------------------
#: How late the sampler is made: about 20 frames queue up meanwhile.
LATE_S = 0.05


def _late_tick(job: Any) -> tuple[list[int], int]:
    """One tick, a stall of LATE_S, one more tick: the seqs in the ring, and the backend's passed_over."""
    job.configure()
    job.activate()
    try:
        assert job.sampler.tick() is None
        time.sleep(LATE_S)  # the stall itself: a descheduled sampler, a late pty, a busy bus
        assert job.sampler.tick() is None
        rows = job.ring.last(job.ring.count)
        return [int(seq) for seq in rows[:, 1]], job.backend.stats()["passed_over"]
    finally:
        job.shutdown("test")


def _assert_every_frame_taken(seqs: list[int], passed_over: int) -> None:
    # read() returned only the newest frame; the ones queued behind it went through the guard
    # and into the ring and the measurement chain all the same: no sample is missing.
    assert len(seqs) >= 10 and passed_over == len(seqs) - 2, (seqs, passed_over)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), seqs


def test_a_late_sampler_still_takes_every_frame_of_the_pty() -> None:
    from arsc_rt.runtime.engine import Job

    with DaqSimProcess() as daq:
        cfg, raw = load_job(HIL_SERIAL, [f"backend.port={daq.port}"])
        seqs, passed_over = _late_tick(Job(cfg, raw))
    report("serial late sampler", {"samples": len(seqs), "passed_over": passed_over})
    _assert_every_frame_taken(seqs, passed_over)


def test_a_late_sampler_still_takes_every_frame_of_the_bus() -> None:
    from arsc_rt.runtime.engine import Job
    from tests.hil.test_hil_can import unique_channel

    channel = unique_channel()
    cfg, raw = load_job(HIL_CAN, [f"backend.channel={channel}"])
    daq = BenchCanDaqSim(cfg, channel, duration_s=10.0).start()
    try:
        seqs, passed_over = _late_tick(Job(cfg, raw))
    finally:
        daq.stop()
    report("CAN late sampler", {"samples": len(seqs), "passed_over": passed_over})
    _assert_every_frame_taken(seqs, passed_over)


# -- bad input on a live link --------------------------------------------------------------------
def test_serial_bad_input_is_counted_and_rejected_while_regulating(tmp_path: Path) -> None:
    reference = reference_figures(FUZZ_DURATION_S, FUZZ_SETTLE_S)
    hooks = ["--garbage-rate", "--crc-error-rate", "--truncate-rate", "--out-of-range-rate"]
    args = [a for flag in hooks for a in (flag, str(FUZZ_RATE))] + ["--fault-seed", "5"]
    with DaqSimProcess(args=args) as daq:
        # The spelling of the port: --set backend.port=/dev/pts/N.
        run = run_daemon(
            daq.port, tmp_path / "run", FUZZ_DURATION_S, [f"run.settle_s={FUZZ_SETTLE_S}"], port_key="backend.port"
        )
        daq_stats = daq.stop()
    assert run.returncode == EXIT_OK, (run.named("fault"), run.stderr_other[-20:])
    assert not run.stderr_other, run.stderr_other[-20:]  # no traceback, nothing but log events
    summary, _ = assert_complete_record(run.out_dir)
    measured = figures(summary)
    injected = {k: v for k, v in daq_stats.items() if k.startswith("injected_")}
    report(f"serial bad input {FUZZ_DURATION_S:g} s", measured, reference, **injected)
    assert summary["final_state"] == "FINALIZED" and summary["finished_reason"] == "duration"
    assert not run.named("fault")
    stats = summary["backend_stats"]
    # Every kind of bad input was met, counted and rejected (never returned as a sample).
    for key in ("crc_errors", "truncated", "rejected_frames", "garbage_bytes", "resyncs", "lost_frames"):
        assert stats[key] > 0, (key, stats)
    assert stats["rejected_frames"] <= int(injected["injected_out_of_range"])
    assert summary["nonfinite_samples"] == 0 and summary["peak_output"] < 300.0
    assert_regulated(measured, min_samples=_enough(reference))


def test_can_bad_input_is_counted_and_rejected_while_regulating(tmp_path: Path) -> None:
    reference = reference_figures(FUZZ_DURATION_S, FUZZ_SETTLE_S, job=HIL_CAN)
    faults = LinkFaults(out_of_range_rate=FUZZ_RATE, drop_rate=FUZZ_RATE, seed=5)
    run = run_can_job(tmp_path / "run", FUZZ_DURATION_S, [f"run.settle_s={FUZZ_SETTLE_S}"], faults=faults)
    summary, _ = assert_complete_record(run.out_dir)
    measured = figures(summary)
    injected = {f"injected_{k}": v for k, v in run.daq.injected.items()}
    report(f"CAN bad input {FUZZ_DURATION_S:g} s", measured, reference, **injected)
    assert summary["final_state"] == "FINALIZED" and summary["finished_reason"] == "duration", summary["fault"]
    assert not run.named("fault")
    stats = summary["backend_stats"]
    # Out-of-range values (saturated at the signal's limit) are rejected and counted.
    assert 0 < stats["rejected"] <= run.daq.injected["out_of_range"]
    assert stats["timeouts"] == 0 and stats["error_frames"] == 0
    assert summary["peak_output"] < 300.0
    assert_regulated(measured, min_samples=_enough(reference))
