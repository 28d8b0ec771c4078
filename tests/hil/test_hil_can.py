"""Hardware in the loop over python-can's ``virtual`` bus: the daemon's job and the CAN DAQ emulator.

What this shows for the CAN backend: the job of ``configs/hil_can.yaml`` regulates
the simulated bench served by :class:`arsc_rt.daqsim.CanDaqSim` for 20 s of real time, within
the same bound as the in-process simulation. A virtual bus exists only inside one process,
so the emulator runs in a thread and the daemon's :class:`Job` and :class:`RealtimeRunner`
(thread sampler) in this pytest process; every frame still goes through python-can.

The harness here (:class:`BenchCanDaqSim`, :func:`run_can_job`) is shared with
``test_hil_faults.py`` and ``bench/bench_hil.py``.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from arsc_rt.daqsim import CanDaqSim, LinkFaults
from arsc_rt.runtime import scheduling as rt
from tests.hil.test_hil_serial import (
    DAEMON_PRIORITY,
    DAQ_PRIORITY,
    HIL_CAN,
    HIL_DURATION_S,
    assert_complete_record,
    assert_regulated,
    figures,
    reference_figures,
    report,
)

pytestmark = pytest.mark.timeout(120)

#: ``backend.can.timeout_s`` of these runs (the job's own is 0.05 s). A virtual bus puts the
#: emulator in the daemon's process, so anything that stops the process (the host not running
#: it, a long hold of the GIL) silences the "DAQ" too; when the process resumes, the daemon's
#: reader can wake before the emulator has sent the frame of the gap and take the silence for a
#: lost DAQ. A DAQ on its own clock keeps sending meanwhile, so the frames of the gap are queued.
#: 0.25 s is the floor of the runtime's own stall budgets (``MIN_STALL_S``): below it, the
#: host's scheduling noise alone would trip them. The CAN timeout fault itself is tested with
#: the job's 0.05 s (``test_can_daq_gone_mid_run_holds_feed_on_that_sample``).
IN_PROCESS_TIMEOUT_S = 0.25


class BenchCanDaqSim(CanDaqSim):
    """:class:`CanDaqSim` whose thread runs under SCHED_FIFO above the daemon's sampler.

    DAQ hardware samples on its own clock; a plain Python thread in the daemon's process
    is late whenever the daemon's real-time threads hold the CPUs or the GIL (its frames
    then arrive up to tens of milliseconds late, close to ``timeout_s``).
    """

    scheduling = "not started"

    def _run_thread(self) -> None:
        ok, why = rt.set_fifo(DAQ_PRIORITY)
        self.scheduling = why if ok else f"normal scheduler ({why})"
        super()._run_thread()


def unique_channel() -> str:
    """A virtual channel of its own, so no other test's frames cross this run."""
    return f"arsc_hil_{uuid.uuid4().hex[:8]}"


@dataclass
class CanRun:
    summary: dict[str, Any]
    events: list[dict[str, Any]]
    daq: BenchCanDaqSim
    job: Any
    out_dir: Path
    scheduling: str = ""

    def named(self, event: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("event") == event]


def run_can_job(
    out_dir: Path,
    duration_s: float,
    overrides: Sequence[str] = (),
    *,
    faults: LinkFaults | None = None,
    during: Callable[[Any, str, threading.Event], None] | None = None,
    daq_class: type[BenchCanDaqSim] = BenchCanDaqSim,
    can_timeout_s: float | None = IN_PROCESS_TIMEOUT_S,
) -> CanRun:
    """Run the job of ``configs/hil_can.yaml`` against the emulator on a fresh virtual channel.

    ``can_timeout_s`` replaces the job's ``backend.can.timeout_s`` (None keeps the job's own).

    ``during(job, channel, done)``, if given, runs in a thread next to the daemon (to break
    the bus mid-run); it must return once ``done`` is set.
    """
    from arsc_rt.config import load_job
    from arsc_rt.runtime.engine import Job
    from arsc_rt.runtime.realtime import RealtimeRunner

    channel = unique_channel()
    timeout = [] if can_timeout_s is None else [f"backend.can.timeout_s={can_timeout_s}"]
    cfg, raw = load_job(HIL_CAN, [f"backend.can.channel={channel}", *timeout, *overrides])
    daq = daq_class(cfg, channel, faults=faults, duration_s=duration_s + 30.0)
    done = threading.Event()
    helper = None
    job = None
    daq.start()
    # This thread is the daemon's main thread here: SCHED_FIFO 50, as the systemd unit starts it.
    main_ok, main_why = rt.set_fifo(DAEMON_PRIORITY)
    try:
        with capture_logs() as events:
            job = Job(cfg, raw, out_dir)
            runner = RealtimeRunner(job, duration_s=duration_s)
            if during is not None:
                helper = threading.Thread(target=during, args=(job, channel, done), daemon=True)
                helper.start()
            summary = runner.run()
    finally:
        if main_ok:
            rt.set_normal()
        done.set()
        if helper is not None:
            helper.join(timeout=5.0)
        _let_the_drive_take_the_last_command(daq, job)
        daq.stop()
    return CanRun(summary, events, daq, job, out_dir, main_why if main_ok else f"normal scheduler ({main_why})")


def _let_the_drive_take_the_last_command(daq: CanDaqSim, job: Any, timeout_s: float = 1.0) -> None:
    """Wait (bounded) until the emulator has polled every command the daemon sent."""
    if job is None:
        return
    sent = int(job.backend.stats().get("commands_sent", 0))
    deadline_s = time.monotonic() + timeout_s
    while daq.running and daq.commands_received < sent and time.monotonic() < deadline_s:
        time.sleep(0.005)


# -- tests -----------------------------------------------------------------------------------------
def test_can_config_frames_are_those_of_the_dbc() -> None:
    """The signal map in hil_can.yaml and configs/hil_can.dbc put the same bytes on the bus."""
    from arsc_rt.config import load_job
    from arsc_rt.config.schema import CanSection
    from hal.can_bus import DbcCodec, MapCodec, make_codec

    cfg, _ = load_job(HIL_CAN)
    assert cfg.backend.can is not None
    assert (cfg.backend.can.interface, cfg.backend.can.channel) == ("virtual", "arsc_hil")
    mapped = make_codec(cfg.backend.can)
    dbc = make_codec(CanSection(dbc_file=str(HIL_CAN.parent / "hil_can.dbc")))
    assert isinstance(mapped, MapCodec) and isinstance(dbc, DbcCodec)
    values = {"force_n": 151.234, "position_mm": 512.5}
    assert [m.data for m in mapped.encode_samples(values)] == [m.data for m in dbc.encode_samples(values)]
    assert mapped.encode_command(3.25).data == dbc.encode_command(3.25).data
    assert mapped.sample_ids == dbc.sample_ids and mapped.command_id == dbc.command_id


def test_can_hil_virtual_bus_regulates_within_the_bound(tmp_path: Path) -> None:
    reference = reference_figures(HIL_DURATION_S, job=HIL_CAN)
    run = run_can_job(tmp_path / "run", HIL_DURATION_S)
    summary, _ = assert_complete_record(run.out_dir)
    measured = figures(summary)
    daq = run.daq.stats()
    report(
        "CAN HIL 20 s",
        measured,
        reference,
        daq=run.daq.scheduling,
        daq_overruns=daq["overruns"],
        daq_frames_sent=daq["frames_sent"],
        daq_commands_received=daq["commands_received"],
        daemon_main=run.scheduling,
        daemon_threads=";".join(summary["realtime_applied"] + summary["realtime_unavailable"]) or "-",
    )
    assert run.daq.error is None, run.daq.error
    assert summary["final_state"] == "FINALIZED" and summary["finished_reason"] == "duration", (
        summary["final_state"],
        summary["finished_reason"],
        summary.get("fault"),
    )
    assert summary["backend"] == "can"
    # The duration is wall time; the tick count falls short of it by the ticks a loaded host passed over.
    assert HIL_DURATION_S - 1.0 <= summary["machining_time_s"] <= HIL_DURATION_S + 0.2
    assert not run.named("fault")
    assert_regulated(measured, min_samples=reference["error_samples"] - 5)
    stats = summary["backend_stats"]
    assert stats["error_frames"] == 0 and stats["rejected"] == 0 and stats["timeouts"] == 0
    # Every command the daemon sent reached the drive; the last is the feed hold of the shutdown.
    assert daq["commands_received"] == stats["commands_sent"]
    assert run.daq.commands[-1] == pytest.approx(summary["last_command_v"][0], abs=1e-3)
