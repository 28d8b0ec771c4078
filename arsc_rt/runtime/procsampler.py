"""The sampler in its own process (``timing.sampler: process``).

Why a process: a sampler thread shares the interpreter with the estimator and gain
threads, and a deadline that falls while one of them computes waits for the GIL
(``bench/bench_sampler.py`` measures it in its ``gain+5ms`` rows). A child process has its
own interpreter, so nothing the parent computes can delay the sampler or its hard force
limit.

Who does what
-------------
The child owns the backend and runs the very same :class:`Sampler` ``tick`` under
:class:`SamplerLoop` (SCHED_FIFO at ``timing.realtime.sampler_priority`` where permitted,
``spin_us``, ``sampler_cpu``), writing raw samples into a :class:`RingBuffer` in
``multiprocessing.shared_memory``. It rebuilds its parts from the validated config dict
(``JobConfig.model_validate``), with the same builders as :class:`Job`. Before every tick
it takes what the parent sent: commands tagged with their boundary index go into its own
:class:`CommandSlot` (the command of boundary *j*'s window is written at *j*+1, or the
previous one is held and counted late), a hold request makes the next tick write the safe
command, a stop ends the loop. Faults it detects (HalError, hard force limit, stale/NaN
sensor) are answered with the safe command on the same sample by ``Sampler.tick`` itself
and reported with the boundary. At the end it writes the safe command, closes the backend
and sends its final report (jitter samples, counters, backend stats, truth).

The parent keeps the estimator and gain tasks. :class:`SamplerProcess` is its "sampler
thread": :meth:`SamplerProcess.run` relays boundaries into the estimator queue, and the
job's sampler and backend are :class:`RemoteSampler` and :class:`RemoteBackend`, the
process implementations of the job's :class:`~arsc_rt.runtime.sampler.SamplerPort` and
:class:`~arsc_rt.runtime.sampler.BackendPort` (the thread implementations are the
:class:`Sampler` and the backend themselves). Each updates itself from the child's
reports. A child lost without its final report (killed, crashed) is the fault
``sampler_process_lost``: the parent cannot reach the backend, so the feed hold is
unconfirmed. A child whose parent disappears stops in feed hold on its next sample.

Start method: ``spawn``. The parent may have threads by then (a test runner, an embedding
application, OpenBLAS's pool) and has open files (the run record, log streams); a forked
child would inherit locks held by those threads and duplicates of those descriptors, and
``fork`` would be correct only as long as nobody ever starts a thread earlier. A spawned
child starts from a clean interpreter, at the cost of ~0.6 s of imports once per run,
before READY. (``forkserver`` would pay the same start-up once more for its server.)

Wire protocol: one typed message dataclass per message, pickled over one duplex
``multiprocessing.Pipe``. parent → child: :class:`Request` (configure, activate, safe),
:class:`Start`, :class:`Command`, :class:`Hold`, :class:`WriteSafe`, :class:`Stop`.
child → parent: :class:`Ok`, :class:`Error`, :class:`RtReport`, :class:`BoundaryReport`,
:class:`LogEvent`, :class:`HostStop`, :class:`FinalReport`. A status array in shared
memory carries the child's last wake time
(watchdog) and the parent workers' busy flags (the child counts wakes that coincide).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import secrets
import select
import signal
import threading
import time
import traceback
from array import array
from collections.abc import Callable, Mapping
from ctypes import Array, c_double
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import structlog

from arsc_rt.config.schema import JobConfig
from arsc_rt.errors import ConfigError
from arsc_rt.runtime import build, scheduling
from arsc_rt.runtime.clock import MonotonicClock
from arsc_rt.runtime.engine import Job, sampler_channels, sampler_checks
from arsc_rt.runtime.loopstats import LoopRecorder
from arsc_rt.runtime.ring import RingBuffer
from arsc_rt.runtime.sampler import (
    Boundary,
    CommandSlot,
    JitterStats,
    Sampler,
    SamplerLoop,
)
from hal.base import (
    Backend,
    BackendUnavailable,
    HalConfigError,
    HalError,
    LifecycleState,
)

log = structlog.get_logger("arsc_rt.procsampler")

#: Cells of the shared status array.
LAST_WAKE, ESTIMATOR_BUSY, GAIN_BUSY = 0, 1, 2
_ERRORS: dict[str, type[HalError]] = {"HalConfigError": HalConfigError, "BackendUnavailable": BackendUnavailable}


def check_supported(job: Job) -> None:
    """Refuse, with a :class:`ConfigError`, a job the sampler process cannot run."""
    problem = job.backend.process_problem()
    if problem is not None:
        raise ConfigError(
            f"timing.sampler: got 'process' with {problem}; expected timing.sampler: thread, "
            f"or a backend setting other processes can reach"
        )
    if job.law_kind == "oracle":
        raise ConfigError(
            "timing.sampler: got 'process' with the oracle law, which reads the simulated plant "
            "in the parent; expected timing.sampler: thread"
        )
    cls = type(job.backend)
    if "<locals>" in cls.__qualname__:
        raise ConfigError(
            f"timing.sampler: got 'process' for a job whose backend class {cls.__qualname__} is "
            f"defined inside a function; the sampler process rebuilds the backend from its "
            f"module-level class; expected timing.sampler: thread"
        )


def backend_class_path(backend: Backend) -> tuple[str, str]:
    """Where the sampler process imports the job's backend class from: (module, class name)."""
    cls = type(backend)
    return cls.__module__, cls.__qualname__


def _import_backend_class(path: tuple[str, str]) -> type[Backend]:
    from arsc_rt.backends import import_backend_class

    return import_backend_class(*path)


# ============================================================================ messages
# Every message across the pipe is one of these (pickled): typed fields, no positional tuples.
@dataclass(frozen=True, slots=True)
class Request:
    """parent → idle child: ``configure``/``activate``/``safe`` the backend (answered Ok or Error)."""

    what: str


@dataclass(frozen=True, slots=True)
class Start:
    """parent → child: run the sampler loop."""


@dataclass(frozen=True, slots=True)
class Stop:
    """parent → child: end the loop (safe output, backend closed, final report)."""


@dataclass(frozen=True, slots=True)
class Command:
    """parent → child: the command for boundary ``index`` (CommandSlot semantics in the child)."""

    index: int
    values: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Hold:
    """parent → child: feed hold on the next sample (a parent task's fault)."""

    reason: str


@dataclass(frozen=True, slots=True)
class WriteSafe:
    """parent → running child: one safe write now (the next boundary command replaces it)."""


@dataclass(frozen=True, slots=True)
class Ok:
    """child → parent: request ``what`` done (``built``: the child's parts are built)."""

    what: str


@dataclass(frozen=True, slots=True)
class Error:
    """child → parent: ``stage`` failed with exception class ``kind`` and ``text``."""

    stage: str
    kind: str
    text: str


@dataclass(frozen=True, slots=True)
class RtReport:
    """child → parent: the real-time settings applied and refused in the child."""

    applied: list[str]
    problems: list[str]


@dataclass(frozen=True, slots=True)
class BoundaryReport:
    """child → parent: one boundary, with what the parent shows of the child's backend and sampler."""

    boundary: Boundary
    truth: dict[str, float]
    finished: bool
    late_commands: int
    #: The fields of a fault the child's sampler raised with this boundary (None: none).
    fault_fields: dict[str, object] | None


@dataclass(frozen=True, slots=True)
class LogEvent:
    """child → parent: one log event, re-emitted in the parent's stream."""

    method: str
    logger: str
    event: dict[str, Any]


@dataclass(frozen=True, slots=True)
class HostStop:
    """child → parent: the host ended the sampler process with ``signal`` as a normal stop."""

    signal: str


@dataclass(frozen=True, slots=True)
class FinalReport:
    """child → parent, last: the loop's statistics and counters, the backend's end state."""

    late_us: bytes
    overruns: int
    wakes_while_busy: int
    n: int
    late_commands: int
    boundary_index: int
    last_tick_s: float
    fault: str | None
    counters: dict[str, int]
    backend_stats: dict[str, float | int]
    truth: dict[str, float]
    safe_written: bool
    command_at_stop: tuple[float, ...] | None
    fault_command: tuple[float, ...] | None
    last_command: tuple[float, ...] | None
    parent_lost: bool


# ============================================================================ parent side
class RemoteSampler:
    """The parent's view of the child's sampler (a :class:`~arsc_rt.runtime.sampler.SamplerPort`).

    Its counters are the child's, as reported with each boundary, read from the shared
    status array (the last wake) and the ring (samples), and taken from the final report;
    a feed hold asked for here is sent to the child, which writes it on its next sample.
    """

    def __init__(self, link: "SamplerProcess") -> None:
        self._link = link
        self.n = 0
        self.boundary_index = 0
        self.fault: str | None = None
        self.late_commands = 0
        self.last_tick_s = 0.0
        self.command: tuple[float, ...] = ()

    def request_hold(self, reason: str) -> None:
        """Feed hold from a parent task (tool breakage): the child writes it on its next sample."""
        self._link.send(Hold(reason))

    def mirror(self, n: int, last_tick_s: float) -> None:
        self.n, self.last_tick_s = n, last_tick_s

    def take_boundary(self, report: BoundaryReport) -> None:
        b = report.boundary
        self.boundary_index = max(self.boundary_index, b.index)
        self.command = b.command_v
        self.late_commands = report.late_commands
        if b.fault is not None:
            self.fault = b.fault

    def take_final(self, report: FinalReport) -> None:
        self.n = report.n
        self.late_commands = report.late_commands
        self.boundary_index = report.boundary_index
        self.last_tick_s = report.last_tick_s
        self.fault = self.fault or report.fault


class RemoteBackend:
    """The parent's view of the child's backend (a :class:`~arsc_rt.runtime.sampler.BackendPort`).

    The lifecycle goes to the child by request; truth, path end, the last command written
    and the backend's statistics are what the child reported last.
    """

    def __init__(self, link: "SamplerProcess", real: Backend, channels: tuple[str, ...]) -> None:
        self._link = link
        self.channels = channels
        self.n_commands = real.n_commands
        self.sample_period_s = real.sample_period_s
        self._safe = real.safe_command()
        self._truth: dict[str, float] = {}
        self._finished = False
        self._stats: dict[str, float | int] = {}
        self._last_command: tuple[float, ...] | None = None

    @property
    def last_command(self) -> tuple[float, ...] | None:
        return self._last_command

    def configure(self) -> None:
        self._link.request("configure")

    def activate(self) -> None:
        """The child activates its backend (which writes the safe command), then one more safe write."""
        self._link.request("activate")
        self._link.write_safe()

    def write_safe(self) -> None:
        """Make the child write the safe command (after its final report it already has)."""
        self._link.write_safe()

    def close(self) -> None:
        self._link.close()

    def safe_command(self) -> tuple[float, ...]:
        return self._safe

    def finished(self) -> bool:
        return self._finished

    def truth(self) -> dict[str, float]:
        return self._truth

    def stats(self) -> dict[str, float | int]:
        return self._stats

    def take_boundary(self, report: BoundaryReport) -> None:
        self._truth = report.truth
        self._finished = report.finished
        self._last_command = report.boundary.command_v

    def take_final(self, report: FinalReport) -> None:
        self._stats = report.backend_stats
        self._truth = report.truth or self._truth
        self._last_command = report.last_command


class _StopEvent(threading.Event):
    """``stop`` of the relay: setting it also sends the stop to the child at once."""

    def __init__(self, on_set: Callable[[], None]) -> None:
        super().__init__()
        self._on_set = on_set

    def set(self) -> None:
        if not self.is_set():
            super().set()
            self._on_set()


class SamplerProcess:
    """Parent side of the sampler process; :meth:`run` is the parent's "sampler thread".

    Parameters
    ----------
    job:
        The job (process mode); :meth:`start` attaches the proxies to it.
    on_boundary:
        Receives every relayed :class:`Boundary` (the estimator queue's ``put``).
    on_start:
        Called first in the relay thread (its scheduling).
    start_timeout_s, stop_timeout_s:
        Bounds on the child's start-up/requests and on its final report after a stop.
    """

    def __init__(
        self,
        job: Job,
        on_boundary: Callable[[Boundary], None],
        *,
        on_start: Callable[[], None] | None = None,
        on_host_stop: Callable[[], None] | None = None,
        start_timeout_s: float = 30.0,
        stop_timeout_s: float = 5.0,
    ) -> None:
        check_supported(job)
        self.job = job
        self.on_boundary = on_boundary
        self.on_start = on_start
        self.on_host_stop = on_host_stop
        self.start_timeout_s = float(start_timeout_s)
        self.stop_timeout_s = float(stop_timeout_s)
        self.stop = _StopEvent(lambda: self.send(Stop()))
        self.stats = JitterStats()
        self.final: FinalReport | None = None
        self.rt_applied: list[str] = []
        self.rt_problems: list[str] = []
        self.error: str | None = None
        self.ring: RingBuffer | None = None
        self.sampler: RemoteSampler | None = None
        self.backend: RemoteBackend | None = None
        self._ctx = mp.get_context("spawn")
        self._status: Array[c_double] | None = None
        self._conn: Connection | None = None
        self._process: BaseProcess | None = None
        self._send_lock = threading.Lock()
        self._running = False
        self._closed = False
        #: Shared-memory name of a LoopRecorder for the child's sampler loop (None: none).
        self.loop_recorder: str | None = None

    # -- start-up ------------------------------------------------------------------
    def start(self) -> None:
        """Spawn the child, wait until it has built its parts, attach the proxies to the job."""
        job = self.job
        name = f"arsc_ring_{os.getpid()}_{secrets.token_hex(4)}"
        self.ring = RingBuffer(job.cfg.timing.ring_samples, len(job.channels), shm_name=name, create=True)
        self._status = self._ctx.RawArray("d", 3)
        self._conn, child_conn = self._ctx.Pipe(duplex=True)
        self._process = self._ctx.Process(
            target=child_main,
            args=(
                child_conn,
                job.cfg.model_dump(mode="json"),
                name,
                self._status,
                backend_class_path(job.backend),
                self.loop_recorder,
            ),
            name="arsc-sampler",
            daemon=True,  # daemon: multiprocessing's atexit ends it if the parent dies
        )
        try:
            self._process.start()
        finally:
            child_conn.close()  # only the child holds its end: the parent's exit is the child's EOF
        self._expect("built", self.start_timeout_s)
        assert isinstance(job.backend, Backend)
        self.backend = RemoteBackend(self, job.backend, job.channels)
        self.sampler = RemoteSampler(self)
        job.attach_sampler_process(self.sampler, self.backend, self.ring)

    def request(self, what: str, timeout_s: float | None = None) -> None:
        """Ask the idle child to ``configure``/``activate``/``safe`` its backend; raise its HalError."""
        if not self.send(Request(what)):
            raise HalError(f"sampler process is gone; cannot {what} the backend")
        self._expect(what, self.start_timeout_s if timeout_s is None else timeout_s)

    def _expect(self, what: str, timeout_s: float) -> None:
        assert self._conn is not None
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._conn.poll(remaining):
                raise HalError(f"sampler process did not answer {what!r} within {timeout_s:g} s")
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                raise HalError(f"sampler process exited before answering {what!r}") from None
            if isinstance(msg, Ok) and msg.what == what:
                return
            if isinstance(msg, Error) and msg.stage in (what, "build"):
                raise _ERRORS.get(msg.kind, HalError)(msg.text)
            self._dispatch(msg)

    # -- messages to the child -------------------------------------------------------
    def send(self, msg: object) -> bool:
        """Send one message (thread-safe); False once the child is gone."""
        conn = self._conn
        if conn is None or self._closed:
            return False
        with self._send_lock:
            try:
                conn.send(msg)
            except (OSError, ValueError):
                return False
        return True

    def post(self, boundary_index: int, values: tuple[float, ...]) -> None:
        """The command for ``boundary_index`` (CommandSlot semantics, in the child)."""
        self.send(Command(boundary_index, tuple(values)))

    def write_safe(self) -> None:
        """One safe write by the child, as ``Backend.write_safe`` (the next boundary command replaces it)."""
        if self.final is not None:
            return  # the child wrote the safe command before its final report
        if self._running:
            self.send(WriteSafe())
        else:
            self.request("safe")

    def wake_for_hold(self) -> None:
        """A stalled child (SIGSTOP, starved): resume it so that it writes the queued feed hold.

        The hold request is already in its pipe; SIGCONT undoes a stop and is harmless
        otherwise. A child that still does not answer is terminated at the stop.
        """
        proc = self._process
        if proc is not None and proc.pid is not None and proc.is_alive():
            try:
                os.kill(proc.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            log.warning("sampler_process_resumed", pid=proc.pid, note="to write the feed hold")

    def set_worker_busy(self, cell: int, busy: bool) -> None:
        """Publish a parent worker's busy flag (``ESTIMATOR_BUSY``/``GAIN_BUSY``) to the child."""
        if self._status is not None:
            self._status[cell] = 1.0 if busy else 0.0

    # -- the relay ---------------------------------------------------------------------
    def run(self) -> None:
        """Start the child's loop and relay its messages until its final report (or its loss)."""
        assert self._conn is not None
        if self.on_start is not None:
            self.on_start()
        self._running = True
        self.send(Start())
        log.info("sampler_process_started", pid=self._process.pid if self._process is not None else None)
        stop_deadline: float | None = None
        while self.final is None:
            if self.stop.is_set() and stop_deadline is None:
                stop_deadline = time.monotonic() + self.stop_timeout_s
            try:
                ready = self._conn.poll(0.02)
                msg = self._conn.recv() if ready else None
            except (EOFError, OSError):
                self._lost("the sampler process closed its link")
                return
            if msg is not None:
                self._dispatch(msg)
            self._mirror()
            if stop_deadline is not None and time.monotonic() > stop_deadline:
                self._lost(f"no final report within {self.stop_timeout_s:g} s of the stop")
                return
            if msg is None and not self._process.is_alive() and not self._conn.poll():
                self._lost(f"the sampler process exited (code {self._process.exitcode})")
                return

    def _mirror(self) -> None:
        """Live counters for the supervisor: samples from the ring, the last wake for the watchdog."""
        if self.sampler is not None and self.ring is not None and self._status is not None and self.final is None:
            self.sampler.mirror(self.ring.count, self._status[LAST_WAKE])

    def _lost(self, why: str) -> None:
        # The parent cannot reach the backend: without the child's final report the safe
        # output is unconfirmed, which is a fault (never a silent FINALIZED).
        self.error = self.error or why
        self.job._fault("sampler_process_lost", {"detail": why, "safe_output": "unconfirmed"})

    def _dispatch(self, msg: object) -> None:
        if isinstance(msg, BoundaryReport):
            self._boundary(msg)
        elif isinstance(msg, LogEvent):
            _reemit(msg.method, msg.logger, dict(msg.event))
        elif isinstance(msg, RtReport):
            self.rt_applied.extend(f"sampler process: {m}" for m in msg.applied)
            self.rt_problems.extend(f"sampler process: {m}" for m in msg.problems)
        elif isinstance(msg, Error):
            self.error = f"{msg.kind}: {msg.text}"
            log.error("sampler_process_error", stage=msg.stage, kind=msg.kind, error=msg.text)
            if msg.stage == "loop":
                # The child's sampler raised; it writes the safe command on its way out.
                last = msg.text.strip().splitlines()[-1] if msg.text.strip() else msg.kind
                self.job._fault("task_failed", {"task": "sampler", "error": last, "process": "sampler"})
        elif isinstance(msg, FinalReport):
            self._final(msg)
        elif isinstance(msg, HostStop):
            # The host stopped the sampler process with SIGTERM as a normal stop (its backend's
            # ``stopped_by_host_sigterm``): stop the whole job in order, as a SIGTERM here does.
            log.info("host_stop", signal=msg.signal, process="sampler")
            if self.on_host_stop is not None:
                self.on_host_stop()

    def _boundary(self, report: BoundaryReport) -> None:
        sampler, backend = self.sampler, self.backend
        assert sampler is not None and backend is not None
        backend.take_boundary(report)
        sampler.take_boundary(report)  # the fault first, so that Job._fault does not ask the child for a hold
        b = report.boundary
        if b.fault is not None and report.fault_fields is not None:
            self.job._fault(b.fault, report.fault_fields)
        self._mirror()
        self.on_boundary(b)

    def _final(self, report: FinalReport) -> None:
        self.stats.late_us = array("d")
        self.stats.late_us.frombytes(report.late_us)
        self.stats.overruns = report.overruns
        self.stats.wakes_while_busy = report.wakes_while_busy
        sampler, backend = self.sampler, self.backend
        assert sampler is not None and backend is not None
        sampler.take_final(report)
        if report.fault is not None and not self.job.lifecycle.faulted:
            # A fault the child ended on without a boundary to carry it (e.g. a signal).
            self.job._fault(
                report.fault,
                {"task": "sampler", "process": "sampler", "detail": "reported in the sampler's final report"},
            )
        backend.take_final(report)
        self.job.absorb_sampler_counters(report.counters)
        self.final = report

    # -- end -------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the child if it still runs, reap it (terminate/kill as a last resort), free the ring."""
        if self._closed:
            return
        proc = self._process
        if proc is not None and proc.is_alive():
            self.stop.set()
            self._drain_until_exit(time.monotonic() + self.stop_timeout_s)
            for ender in (proc.terminate, proc.kill):
                if proc.is_alive():
                    log.error("sampler_process_unresponsive", action=ender.__name__)
                    ender()
                    proc.join(2.0)
        self._closed = True
        if self._conn is not None:
            self._conn.close()
        if self.ring is not None:
            self.ring.close(unlink=True)

    def _drain_until_exit(self, deadline_s: float) -> None:
        """Read what the exiting child still sends (a full pipe would block its last send)."""
        proc, conn = self._process, self._conn
        assert proc is not None
        while proc.is_alive() and time.monotonic() < deadline_s:
            try:
                msg = conn.recv() if conn is not None and conn.poll(0.05) else None
            except (EOFError, OSError):
                conn = None
                msg = None
            if isinstance(msg, (LogEvent, Error)) or (isinstance(msg, FinalReport) and self.sampler is not None):
                self._dispatch(msg)
            elif conn is None:
                proc.join(max(0.0, deadline_s - time.monotonic()))


def _reemit(method: str, logger: str, event: dict[str, Any]) -> None:
    """Log a child's event in the parent's log stream, marked as coming from the sampler process."""
    name = event.pop("event", "event")
    level = method if method in ("debug", "info", "warning", "error", "critical") else "info"
    structlog.get_logger(logger or "arsc_rt.procsampler").log(
        logging.getLevelName(level.upper()), name, **event, process="sampler"
    )


# ============================================================================ child side
class _ChildSampler(Sampler):
    """The child's sampler: ``Sampler.tick``, after taking the parent's messages.

    ``last_tick_s`` (set by :class:`SamplerLoop` after each tick) lives in the shared status
    array, so the parent's watchdog sees every wake without a message per sample.
    """

    def __init__(self, *args: Any, inbox: Callable[[], None], status: Array[c_double], **kwargs: Any) -> None:
        self._status = status  # before Sampler.__init__, which sets last_tick_s
        self._inbox = inbox
        super().__init__(*args, **kwargs)

    @property  # type: ignore[override]
    def last_tick_s(self) -> float:
        return float(self._status[LAST_WAKE])

    @last_tick_s.setter
    def last_tick_s(self, value: float) -> None:
        self._status[LAST_WAKE] = value

    def tick(self) -> Boundary | None:
        self._inbox()
        return super().tick()


class _Child:
    """Everything of the sampler process: built from the config, driven by the parent's messages."""

    def __init__(
        self,
        conn: Connection,
        cfg_data: Mapping[str, Any],
        ring_name: str,
        status: Array[c_double],
        backend_path: tuple[str, str],
        loop_recorder: str | None = None,
    ) -> None:
        self.conn = conn
        # One poll object for the life of the process: Connection.poll builds a selector per call.
        self._poller = select.poll()
        self._poller.register(conn.fileno(), select.POLLIN)
        self.parent_lost = False
        self.running = False
        self.pending_fault: dict[str, object] | None = None
        self.fault_command: tuple[float, ...] | None = None
        self.host_stop_signal: str | None = None
        self._host_stop_sent = False
        cfg = self.cfg = JobConfig.model_validate(cfg_data)
        period_s = 1.0 / cfg.timing.sample_rate_hz
        # The very class the parent built (from the registry, an entry point or a job's factory),
        # rebuilt from the job's backend section.
        self.backend = _import_backend_class(backend_path)(build.backend_section(cfg), sample_period_s=period_s)
        channels = sampler_channels(cfg, self.backend)
        guard, chain = sampler_checks(cfg, channels)
        self.ring = RingBuffer(cfg.timing.ring_samples, len(channels), shm_name=ring_name, create=False)
        self.sampler = _ChildSampler(
            self.backend,
            chain,
            guard,
            self.ring,
            CommandSlot(),
            samples_per_control=cfg.samples_per_control(),
            on_fault=self._on_fault,
            inbox=self._drain,
            status=status,
        )
        self.loop = SamplerLoop(
            self.sampler,
            MonotonicClock(spin_s=cfg.timing.realtime.spin_us * 1e-6),
            period_s,
            self._send_boundary,
            busy=lambda: status[ESTIMATOR_BUSY] != 0.0 or status[GAIN_BUSY] != 0.0,
            on_start=self._realtime,
        )
        if loop_recorder is not None:
            self.loop.recorder = LoopRecorder.attach("sampler", loop_recorder)
        # Before the parent asks for the backend to go live: the collection takes a few periods.
        self._frozen = scheduling.freeze_heap() if cfg.timing.realtime.gc_freeze else None

    def host_stop(self, signame: str) -> None:
        """The host sent the termination signal as a normal stop: ask the parent for an orderly stop.

        Only flags it (a signal handler must not write to the pipe a send may be using); the
        next :meth:`_drain` sends it. Sampling goes on until the parent's stop arrives.
        """
        self.host_stop_signal = signame

    def terminated(self, signame: str) -> None:
        """The child was sent a termination signal: feed hold now, reported as a fault."""
        if self.sampler.fault is None and self.pending_fault is None:
            self.pending_fault = {"task": "sampler", "signal": signame, "process": "sampler"}
            self.sampler.request_hold("sampler_terminated")
        if not self.running:
            self.loop.stop.set()

    def send(self, msg: object) -> None:
        if not self.parent_lost:
            try:
                self.conn.send(msg)
            except OSError:
                self.parent_lost = True

    def serve(self) -> None:
        """Answer lifecycle requests, run the loop on ``start``, and always end with the final report."""
        try:
            self.send(Ok("built"))
            while True:
                msg = self.conn.recv()
                if isinstance(msg, Request):
                    self._request(msg.what)
                elif isinstance(msg, Start):
                    self.running = True
                    self.loop.run()
                    return
                elif isinstance(msg, Stop):
                    return
        except EOFError:
            self.parent_lost = True
        except BaseException as err:  # a bug must still end in feed hold and a report
            self.send(Error("loop", type(err).__name__, "".join(traceback.format_exception(err))))
        finally:
            self._finish()

    def _request(self, what: str) -> None:
        action = {
            "configure": self.backend.configure,
            "activate": self.backend.activate,
            "safe": self.backend.write_safe,
        }[what]
        try:
            action()
        except HalError as err:
            self.send(Error(what, type(err).__name__, str(err)))
            return
        self.send(Ok(what))

    def _realtime(self) -> None:
        cfg = self.cfg.timing.realtime
        results = []
        if cfg.sched_fifo:
            results.append(scheduling.set_fifo(cfg.sampler_priority))
        if cfg.sampler_cpu >= 0:
            results.append(scheduling.pin_cpu(cfg.sampler_cpu))
        if cfg.mlockall:
            results.append(scheduling.mlockall())
        if self._frozen is not None:
            results.append(self._frozen)
        self.send(RtReport([why for ok, why in results if ok], [why for ok, why in results if not ok]))

    def _drain(self) -> None:
        """Take every message the parent sent since the last sample (one poll when there is none)."""
        conn, poll = self.conn, self._poller.poll
        if self.host_stop_signal is not None and not self._host_stop_sent:
            self._host_stop_sent = True
            self.send(HostStop(self.host_stop_signal))
        while not self.parent_lost and poll(0):
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                self.parent_lost = True  # nobody computes commands any more: stop in feed hold
                self.loop.stop.set()
                return
            if isinstance(msg, Command):
                self.sampler.slot.post(msg.index, msg.values)
            elif isinstance(msg, Hold):
                self.sampler.request_hold(msg.reason)
            elif isinstance(msg, WriteSafe):
                try:
                    self.backend.write_safe()
                except HalError as err:
                    self.send(Error("safe", type(err).__name__, str(err)))
            elif isinstance(msg, Stop):
                self.loop.stop.set()

    def _on_fault(self, reason: str, fields: dict[str, object]) -> None:
        # Sampler._fault has written the safe command before calling this.
        self.pending_fault = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in fields.items()}
        self.fault_command = self.backend.last_command

    def _send_boundary(self, b: Boundary) -> None:
        backend = self.backend
        if self.loop.recorder is not None:
            self.loop.recorder.publish(backend.stats())  # the backend's counters, live for the metrics
        fields, self.pending_fault = self.pending_fault, None
        self.send(BoundaryReport(b, backend.truth(), bool(backend.finished()), self.sampler.late_commands, fields))

    def _finish(self) -> None:
        backend, sampler, stats = self.backend, self.sampler, self.loop.stats
        command_at_stop = backend.last_command
        live = backend.state in (LifecycleState.INACTIVE, LifecycleState.ACTIVE)
        safe_written = backend.state is LifecycleState.ACTIVE
        try:
            backend.write_safe()
        except HalError as err:
            safe_written = False
            self.send(Error("safe_output", type(err).__name__, str(err)))
        truth = backend.truth() if live else {}
        backend_stats = backend.stats()
        last_command = backend.last_command
        try:
            backend.close()
        except HalError as err:
            self.send(Error("close", type(err).__name__, str(err)))
        guard = sampler.guard
        self.send(
            FinalReport(
                late_us=stats.late_us.tobytes(),
                overruns=stats.overruns,
                wakes_while_busy=stats.wakes_while_busy,
                n=sampler.n,
                late_commands=sampler.late_commands,
                boundary_index=sampler.boundary_index,
                last_tick_s=sampler.last_tick_s,
                fault=sampler.fault,
                counters={
                    "nonfinite_total": guard.nonfinite_total,
                    "stale_total": guard.stale_total,
                    "chain_nonfinite_samples": sampler.chain.nonfinite_samples,
                },
                backend_stats=backend_stats,
                truth=truth,
                safe_written=safe_written,
                command_at_stop=command_at_stop,
                fault_command=self.fault_command,
                last_command=last_command,
                parent_lost=self.parent_lost,
            )
        )
        self.ring.close()
        if self.loop.recorder is not None:
            self.loop.recorder.close()
        self.conn.close()


class _NamedLogger(structlog.ReturnLogger):
    def __init__(self, name: str) -> None:
        super().__init__()
        self.name = name


class _ForwardLogs(logging.Handler):
    """Standard-library records of the child (python-can, pyserial) go to the parent too."""

    def __init__(self, child: _Child) -> None:
        super().__init__(logging.INFO)
        self.child = child

    def emit(self, record: logging.LogRecord) -> None:
        self.child.send(LogEvent(record.levelname.lower(), record.name, {"event": record.getMessage()}))


def _forward_logs(child: _Child) -> None:
    """Route the child's structlog events to the parent, which logs them in its own format."""

    def forward(logger: Any, method: str, event: Any) -> Any:
        plain = {k: (v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)) for k, v in event.items()}
        child.send(LogEvent(method, logger.name if isinstance(logger, _NamedLogger) else "", plain))
        raise structlog.DropEvent

    structlog.configure(
        processors=[forward],
        wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG),
        logger_factory=lambda *args: _NamedLogger(str(args[0]) if args else ""),
        cache_logger_on_first_use=False,
    )
    logging.getLogger().addHandler(_ForwardLogs(child))


def child_main(
    conn: Connection,
    cfg_data: Mapping[str, Any],
    ring_name: str,
    status: Array[c_double],
    backend_path: tuple[str, str],
    loop_recorder: str | None = None,
) -> None:
    """Entry point of the sampler process (spawned; see the module docstring)."""
    # Ctrl-C reaches the whole process group: the parent drives the stop, the child follows.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        child = _Child(conn, cfg_data, ring_name, status, backend_path, loop_recorder)
    except BaseException as err:
        try:
            conn.send(Error("build", type(err).__name__, str(err)))
        finally:
            conn.close()
        return
    # A SIGTERM sent to the sampler process itself is a fault: the service stops through its
    # main process (KillMode=mixed), so a sampler killed alone leaves the job without a
    # sampler. Feed hold on the next sample, reported to the parent as the fault.
    # A backend whose host ends the daemon with SIGTERM as a normal stop (a machine controller
    # shutting down its whole process group) makes that an orderly stop instead.
    if child.backend.stopped_by_host_sigterm:
        signal.signal(signal.SIGTERM, lambda *_: child.host_stop("SIGTERM"))
    else:
        signal.signal(signal.SIGTERM, lambda *_: child.terminated("SIGTERM"))
    _forward_logs(child)
    child.serve()
