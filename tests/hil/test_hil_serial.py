"""Hardware in the loop over a real pseudo-terminal: the daemon and ``daq-sim`` as two processes.

What this shows for the serial DAQ: ``arsc-rt daq-sim configs/hil_serial.yaml
--serial`` serves the simulated bench behind the framed protocol on a new pty, and
``arsc-rt run configs/hil_serial.yaml --set backend.serial.port=/dev/pts/N`` regulates it for
20 s of real time. The force must stay within the regulation bound, and the link must show
zero CRC errors and zero lost frames in ``summary.json``.

The harness here (:class:`DaqSimProcess`, :func:`run_daemon`, :func:`figures`, …) is shared
with ``test_hil_faults.py`` and ``bench/bench_hil.py``.

The DAQ emulator stands in for DAQ hardware, which samples on its own clock whatever the
host does. It is given SCHED_FIFO above the daemon's sampler when the system allows it;
without that, its frames come late by up to a few periods whenever the daemon's
real-time threads take the CPUs. The daemon is started under SCHED_FIFO 50, as its systemd
unit starts it. If either is refused the runs go on, and the figures say so.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
HIL_SERIAL = CONFIGS / "hil_serial.yaml"
HIL_CAN = CONFIGS / "hil_can.yaml"
CUTTING = CONFIGS / "end_milling_al2024.yaml"

#: The acceptance bound: error after ``run.settle_s`` of closed loop, in % of the set point.
ERROR_MAX_PCT = 10.0
ERROR_RMS_PCT = 3.0
#: The HIL runs of the issue last 20 s of real time; the fault-injection run 10 s.
HIL_DURATION_S = 20.0
#: SCHED_FIFO priority of the DAQ emulator: above the daemon's sampler (80), as hardware is.
DAQ_PRIORITY = 85
#: The daemon starts under SCHED_FIFO 50, as systemd/arsc-rt@.service starts it
#: (CPUSchedulingPolicy=fifo, CPUSchedulingPriority=50); it then sets its own threads'
#: priorities. Started from a shell instead, its main thread would run under the normal
#: scheduler and, holding the GIL when CPU-bound processes preempt it, stall the sampler.
DAEMON_PRIORITY = 50
#: Bounds of every wait on a child process.
START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 10.0

pytestmark = pytest.mark.timeout(120)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def give_fifo(pid: int, priority: int = DAQ_PRIORITY) -> str:
    """Put process ``pid`` (its main thread) under SCHED_FIFO; returns what happened."""
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as err:
        return f"normal scheduler (SCHED_FIFO refused: {err})"
    return f"SCHED_FIFO {priority}"


# -- the DAQ emulator process ------------------------------------------------------------
@dataclass
class DaqSimProcess:
    """``python -m arsc_rt daq-sim JOB --serial ARGS`` in a child process.

    ``start()`` returns once the emulator printed its port; ``stop()`` asks it to stop
    (SIGTERM), waits for its summary line and parses it into ``stats``. The process is
    killed if it does not stop in time; use it as a context manager so that always happens.
    """

    args: Sequence[str] = ()
    job: Path = HIL_SERIAL
    port: str = ""
    started_s: float = 0.0
    scheduling: str = ""
    stats: dict[str, str] = field(default_factory=dict)
    summary_line: str = ""
    proc: subprocess.Popen[str] | None = None

    def start(self) -> "DaqSimProcess":
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "arsc_rt", "daq-sim", str(self.job), "--serial", *self.args],
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert self.proc.stdout is not None
            ready, _, _ = select.select([self.proc.stdout], [], [], START_TIMEOUT_S)
            assert ready, f"daq-sim printed nothing within {START_TIMEOUT_S} s"
            first = self.proc.stdout.readline().strip()
            self.started_s = time.time()
            assert first.startswith("port: /dev/"), f"daq-sim's first line is {first!r}; expected 'port: /dev/…'"
        except BaseException:
            self.stop()  # no context yet to do it
            raise
        self.port = first.split(" ", 1)[1]
        self.scheduling = give_fifo(self.proc.pid)
        return self

    def stop(self) -> dict[str, str]:
        proc = self.proc
        if proc is None:
            return self.stats
        try:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate(timeout=STOP_TIMEOUT_S)
        finally:
            self.proc = None
        lines = [line for line in out.splitlines() if line.startswith("daq-sim:")]
        if lines:
            self.summary_line = lines[-1]
            _, _, fields = self.summary_line.partition("; ")
            self.stats = dict(item.split("=", 1) for item in fields.split() if "=" in item)
        return self.stats

    def freeze(self) -> float:
        """Stop the emulator dead (SIGSTOP): the pty stays open, frames stop. Returns the wall time."""
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGSTOP)
        return time.time()

    def __enter__(self) -> "DaqSimProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        proc = self.proc
        if proc is not None and proc.poll() is None:
            try:
                os.kill(proc.pid, signal.SIGCONT)  # a frozen emulator cannot act on SIGTERM
            except ProcessLookupError:
                pass
        self.stop()


# -- the daemon process ---------------------------------------------------------------------
@dataclass
class DaemonRun:
    """What one ``arsc-rt run`` left behind: exit code, summary, log events, record."""

    returncode: int
    out_dir: Path
    events: list[dict[str, Any]]
    stderr_other: list[str]
    stdout: str
    scheduling: str = ""

    @property
    def summary(self) -> dict[str, Any]:
        return json.loads((self.out_dir / "summary.json").read_text(encoding="utf-8"))

    def named(self, event: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("event") == event]


def parse_json_log(text: str) -> tuple[list[dict[str, Any]], list[str]]:
    """JSON log lines → events; anything else (a traceback, say) is returned apart."""
    events, other = [], []
    for line in text.splitlines():
        try:
            item = json.loads(line)
        except json.JSONDecodeError:
            other.append(line)
            continue
        (events if isinstance(item, dict) else other).append(item)
    return events, other


def daemon_command(
    port: str, out_dir: Path, duration_s: float, overrides: Sequence[str] = (), port_key: str = "backend.serial.port"
) -> list[str]:
    """``arsc-rt run configs/hil_serial.yaml --set PORT_KEY=PORT … --log json``.

    ``port_key`` ``backend.port`` is the issue's short spelling of ``backend.serial.port``.
    """
    sets = [f"{port_key}={port}", *overrides]
    return [
        sys.executable,
        "-m",
        "arsc_rt",
        "run",
        str(HIL_SERIAL),
        *(a for s in sets for a in ("--set", s)),
        "--duration-s",
        str(duration_s),
        "--out",
        str(out_dir),
        "--log",
        "json",
    ]


def run_daemon(
    port: str,
    out_dir: Path,
    duration_s: float,
    overrides: Sequence[str] = (),
    *,
    timeout_s: float | None = None,
    port_key: str = "backend.serial.port",
) -> DaemonRun:
    """Run the daemon on ``port`` to its end (bounded by ``timeout_s``)."""
    daemon = DaemonProcess(port, out_dir, duration_s, overrides, port_key=port_key)
    try:
        return daemon.finish(timeout_s or duration_s + 40.0)
    finally:
        daemon.kill()


class DaemonProcess:
    """The daemon as a child whose JSON log is read while it runs (for mid-run failures)."""

    def __init__(
        self,
        port: str,
        out_dir: Path,
        duration_s: float,
        overrides: Sequence[str] = (),
        *,
        port_key: str = "backend.serial.port",
    ) -> None:
        self.out_dir = out_dir
        self.proc = subprocess.Popen(
            daemon_command(port, out_dir, duration_s, overrides, port_key),
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        # Its main thread, before it starts any other: every thread it starts inherits this.
        self.scheduling = give_fifo(self.proc.pid, DAEMON_PRIORITY)
        self._buf = b""
        self._lines: list[str] = []
        self._stdout = b""

    def _pump(self, deadline_s: float) -> bool:
        """Read what stderr holds (waiting until ``deadline_s``); False at end of file."""
        assert self.proc.stderr is not None
        fd = self.proc.stderr.fileno()
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline_s - time.monotonic()))
        if not ready:
            return True
        chunk = os.read(fd, 65536)
        if not chunk:
            return False
        self._buf += chunk
        *complete, self._buf = self._buf.split(b"\n")
        self._lines.extend(c.decode("utf-8", "replace") for c in complete)
        return True

    def wait_for_event(self, event: str, timeout_s: float, **fields: Any) -> dict[str, Any]:
        """Wait (bounded) for the first log event named ``event`` with these field values."""
        deadline_s = time.monotonic() + timeout_s
        seen = 0
        while True:
            events, _ = parse_json_log("\n".join(self._lines[seen:]))
            seen = len(self._lines)
            for e in events:
                if e.get("event") == event and all(e.get(k) == v for k, v in fields.items()):
                    return e
            if time.monotonic() >= deadline_s or not self._pump(deadline_s):
                raise AssertionError(f"no {event!r} event {fields} from the daemon within {timeout_s} s")

    def finish(self, timeout_s: float) -> DaemonRun:
        """Wait (bounded) for the daemon to exit; returns its run."""
        deadline_s = time.monotonic() + timeout_s
        while self._pump(deadline_s):
            if time.monotonic() >= deadline_s:
                raise AssertionError(f"the daemon did not exit within {timeout_s} s")
        assert self.proc.stdout is not None
        self._stdout = self.proc.stdout.read()
        returncode = self.proc.wait(timeout=max(0.1, deadline_s - time.monotonic()))
        events, other = parse_json_log("\n".join(self._lines + [self._buf.decode("utf-8", "replace")]))
        return DaemonRun(
            returncode, self.out_dir, events, other, self._stdout.decode("utf-8", "replace"), self.scheduling
        )

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=STOP_TIMEOUT_S)
        for pipe in (self.proc.stdout, self.proc.stderr):
            if pipe is not None:
                pipe.close()


def event_time_s(event: Mapping[str, Any]) -> float:
    """The wall time of a JSON log event (its ISO-8601 UTC timestamp)."""
    return datetime.fromisoformat(str(event["timestamp"]).replace("Z", "+00:00")).timestamp()


# -- figures ------------------------------------------------------------------------------------
def reference_figures(duration_s: float, settle_s: float | None = None, job: Path = HIL_SERIAL) -> dict[str, Any]:
    """The in-process simulation of the same job and plant (backend sim, virtual clock)."""
    from arsc_rt.config import load_job
    from arsc_rt.runtime.engine import Job

    overrides = ["backend.name=sim", f"run.duration_s={duration_s}"]
    if settle_s is not None:
        overrides.append(f"run.settle_s={settle_s}")
    cfg, _ = load_job(job, overrides)
    s = Job(cfg).run_virtual()
    return {k: s[k] for k in ("error_max_pct", "error_rms_pct", "error_samples", "closed_loop_start_s")}


def figures(summary: Mapping[str, Any]) -> dict[str, Any]:
    """The figures a HIL run is judged and reported by."""
    stats = summary.get("backend_stats") or {}
    out: dict[str, Any] = {
        "error_max_pct": summary["error_max_pct"],
        "error_rms_pct": summary["error_rms_pct"],
        "error_samples": summary["error_samples"],
        "closed_loop_start_s": summary["closed_loop_start_s"],
        "sample_jitter_p50_us": summary.get("sample_jitter_p50_us"),
        "sample_jitter_p99_us": summary.get("sample_jitter_p99_us"),
        "sample_jitter_max_us": summary.get("sample_jitter_max_us"),
        "sample_overruns": summary.get("sample_overruns"),
        "sample_ticks": summary.get("sample_ticks"),
        "stale_samples": summary["stale_samples"],
        "late_commands": summary["late_commands"],
    }
    # passed_over: samples that arrived while the sampler was late (it measured them on its
    # next tick); a stall of the host shows here and in the jitter maximum.
    for key in (
        "crc_errors",
        "lost_frames",
        "truncated",
        "garbage_bytes",
        "resyncs",
        "rejected_frames",
        "stale_reads",
        "reconnects",
        "frames",
        "error_frames",
        "rejected",
        "timeouts",
        "passed_over",
    ):
        if key in stats:
            out[key] = stats[key]
    return out


def report(name: str, measured: Mapping[str, Any], reference: Mapping[str, Any] | None = None, **extra: Any) -> str:
    """One line of figures (printed: visible with ``pytest -s`` or ``-rP``)."""

    def fmt(v: Any) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    parts = [f"{k}={fmt(v)}" for k, v in measured.items()]
    if reference is not None:
        parts += [f"reference_{k}={fmt(reference[k])}" for k in ("error_max_pct", "error_rms_pct", "error_samples")]
    parts += [f"{k}={fmt(v)}" for k, v in extra.items()]
    line = f"{name}: " + " ".join(parts)
    print(line)
    return line


def assert_regulated(measured: Mapping[str, Any], min_samples: int) -> None:
    """The acceptance bound, over enough closed-loop periods to mean something."""
    assert measured["error_samples"] >= min_samples, measured
    assert measured["error_max_pct"] <= ERROR_MAX_PCT, measured
    assert measured["error_rms_pct"] <= ERROR_RMS_PCT, measured


def assert_complete_record(out_dir: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """steps.csv parses with every row whole, summary.json is valid JSON with every key."""
    from arsc_rt.service.record import read_steps

    text = (out_dir / "summary.json").read_text(encoding="utf-8")
    summary = json.loads(text)
    for key in (
        "error_max_pct",
        "final_state",
        "fault",
        "control_steps",
        "last_command_v",
        "safe_command_v",
        "state_history",
        "backend_stats",
        "sample_ticks",
        "finished_reason",
    ):
        assert key in summary, f"summary.json lacks {key!r}"
    header, rows = read_steps(out_dir / "steps.csv")
    assert header[:3] == ["t_s", "step", "mode"]
    assert rows and len(rows) == summary["control_steps"], (len(rows), summary["control_steps"])
    steps_text = (out_dir / "steps.csv").read_text(encoding="utf-8")
    assert steps_text.endswith("\n"), "steps.csv ends in a torn line"
    return summary, rows


# -- tests ----------------------------------------------------------------------------------------
def _same_job_sections(path: Path) -> dict[str, Any]:
    from arsc_rt.config import load_job

    cfg, _ = load_job(path)
    dump = cfg.model_dump(mode="json")
    dump["job"].pop("name")
    dump["timing"].pop("sampler")  # where the sampler runs is the bench's choice, not the job's
    sim = dump["backend"]["sim"]
    return {**{k: v for k, v in dump.items() if k != "backend"}, "sim": sim}


def test_hil_configs_pass_check_and_are_the_cutting_job(cli) -> None:
    for path, backend in ((HIL_SERIAL, "serial"), (HIL_CAN, "can")):
        proc = cli("check", str(path.relative_to(ROOT)), timeout=60)
        assert proc.returncode == 0, proc.stderr
        assert f"backend {backend}" in proc.stdout
        # Same job, model, gains, poles, safety, and the same plant as the simulated job.
        assert _same_job_sections(path) == _same_job_sections(CUTTING)
    from arsc_rt.config import load_job

    # A virtual bus is in-process only: the CAN job's sampler must be a thread.
    assert load_job(HIL_CAN)[0].timing.sampler == "thread"


def test_serial_hil_two_processes_regulates_within_the_bound(tmp_path: Path) -> None:
    reference = reference_figures(HIL_DURATION_S)
    with DaqSimProcess() as daq:
        run = run_daemon(daq.port, tmp_path / "run", HIL_DURATION_S)
        daq_stats = daq.stop()
    assert run.returncode == 0, run.stderr_other[-20:]
    summary, _ = assert_complete_record(run.out_dir)
    measured = figures(summary)
    report(
        "serial HIL 20 s",
        measured,
        reference,
        daq=daq.scheduling,
        daq_overruns=daq_stats.get("overruns"),
        daq_tx_dropped=daq_stats.get("tx_dropped"),
        daemon_main=run.scheduling,
        daemon_threads=";".join(summary["realtime_applied"] + summary["realtime_unavailable"]) or "-",
    )
    assert summary["final_state"] == "FINALIZED" and summary["finished_reason"] == "duration"
    assert summary["backend"] == "serial"
    # --duration-s is wall time; machining_time_s counts the sampler's ticks, which fall short of
    # it by the ticks a loaded host passed over (their frames are still measured, in the next read).
    assert HIL_DURATION_S - 1.0 <= summary["machining_time_s"] <= HIL_DURATION_S + 0.2
    assert not run.named("fault")
    # The force is regulated within the bound of the in-process simulation …
    assert_regulated(measured, min_samples=reference["error_samples"] - 5)
    # … and the link was clean: both counters are in summary.json.
    assert summary["backend_stats"]["crc_errors"] == 0
    assert summary["backend_stats"]["lost_frames"] == 0
    assert summary["backend_stats"]["reconnects"] == 0
    # A stale sample is a tick with no new frame within timeout_s (10 ms), and the guard holds the
    # feed after stale_samples of them in a row. With nothing lost on the link, a frame that late
    # comes from the host, not from the daemon: the emulator skipped periods (daq_overruns), or the
    # pseudo-terminal's hand-over to the reader (a kernel worker at normal priority) waited
    # behind the other test worker. Rare, and counted: at most 0.5 % of the ticks.
    assert summary["stale_samples"] <= 0.005 * summary["sample_ticks"], summary["stale_samples"]


def test_a_learning_cut_over_the_serial_daq_runs_with_the_set_up_heap_frozen(monkeypatch) -> None:
    """A learning cut on a real backend is paced by the machine, as a run is: the heap is frozen
    before the backend goes live and given back after the cut (the simulated bench is not paced)."""
    import gc

    from arsc_rt.config import load_job
    from arsc_rt.runtime import learn, scheduling

    seen: list[tuple[str, int]] = []
    freeze, thaw = scheduling.freeze_heap, scheduling.thaw_heap

    def recorded_freeze() -> tuple[bool, str]:
        out = freeze()
        seen.append(("freeze", gc.get_freeze_count()))
        return out

    def recorded_thaw() -> None:
        thaw()
        seen.append(("thaw", gc.get_freeze_count()))

    monkeypatch.setattr(scheduling, "freeze_heap", recorded_freeze)
    monkeypatch.setattr(scheduling, "thaw_heap", recorded_thaw)
    with DaqSimProcess() as daq:
        cfg, _ = load_job(HIL_SERIAL, [f"backend.serial.port={daq.port}"])
        record = learn.run_cut(cfg, None, steps=40, seed=1)
    assert len(record.y) >= 30 and float(record.y[:, 0].max()) > 0.0
    assert [what for what, _ in seen] == ["freeze", "thaw"]
    assert seen[0][1] > 1000 and seen[1][1] == 0
    # The simulated bench's cut freezes nothing.
    seen.clear()
    learn.run_cut(load_job(CUTTING)[0], 0.5, steps=40, seed=1)
    assert seen == []
