"""Real-time driver: the job's tasks in three priority threads on the monotonic clock.

- sampler (highest priority): :class:`SamplerLoop` at 400 Hz on absolute deadlines, as a
  thread (``timing.sampler: thread``) or in its own process (``process``, see
  :mod:`arsc_rt.runtime.procsampler`: the child owns the backend, and a relay thread here
  takes the sampler thread's place);
- input thread: one ``InputTask.step`` per control boundary;
- gain thread (lowest): ``GainTask.run_thread``. The input thread waits for it only within a
  period, up to ``timing.gain_wait_s``, for the gains of the estimate it has just made; a solve
  not back by then acts from the next period.

The main thread handles signals, the systemd notify protocol (READY once the backend is
active, WATCHDOG while every task is alive and on time, STATUS, STOPPING) and the graceful
stop: safe output → record flushed → backend closed. In process mode the sampler process
writes the safe output and closes the backend as soon as it is told to stop, then the
record is flushed here.

Supervision. Every task (sampler or sampler relay, estimator, gain, record writer) runs
under a guard: an exception in it is the fault ``task_failed`` naming the task and the
exception, with feed hold. The main thread checks every ``SUPERVISE_S`` that each task is
alive and on time: a task that has not completed its cycle within its stall budget
(``STALL_K`` × its deadline, at least ``MIN_STALL_S``) is the fault ``task_stalled``.
The deadlines: one control period for the sampler (a boundary per period; in process mode
the child's last wake, read from shared memory on the wall clock) and for the estimator
(a step per boundary), the gain budget or one control period, whichever is longer, for a
gain solve, and ``RECORD_STALL_S`` for one write of the record.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import structlog

from arsc_rt.runtime import scheduling
from arsc_rt.runtime.clock import MonotonicClock
from arsc_rt.runtime.engine import Job
from arsc_rt.runtime.procsampler import ESTIMATOR_BUSY, GAIN_BUSY, SamplerProcess
from arsc_rt.runtime.sampler import Boundary, SamplerLoop
from arsc_rt.runtime.supervisor import STALL_K

log = structlog.get_logger("arsc_rt.realtime")

#: Floor of every stall budget: below it, the host's scheduling noise alone would trip it.
MIN_STALL_S = 0.25
#: Stall budget of one write of the record (a disk may pause; the queue absorbs that).
RECORD_STALL_S = 2.0
#: How often the main thread checks the tasks.
SUPERVISE_S = 0.02


class Notifier(Protocol):
    def ready(self) -> None: ...
    def watchdog(self) -> None: ...
    def status(self, text: str) -> None: ...
    def stopping(self) -> None: ...


class _NullNotifier:
    def ready(self) -> None: ...
    def watchdog(self) -> None: ...
    def status(self, text: str) -> None: ...
    def stopping(self) -> None: ...


class RealtimeRunner:
    """Run a :class:`Job` in real time until its end, a fault, ``duration_s`` or ``stop``.

    ``timing.sampler`` chooses the sampler thread or the sampler process; a job the
    process cannot run (python-can's in-process ``virtual`` bus, the oracle law) is
    refused here with a :class:`~arsc_rt.errors.ConfigError`.
    """

    def __init__(
        self,
        job: Job,
        *,
        duration_s: float | None = None,
        notifier: Notifier | None = None,
        watchdog_period_s: float | None = None,
        status_every_s: float = 1.0,
        stop: threading.Event | None = None,
        on_reload: Callable[[], None] | None = None,
        reload_requested: threading.Event | None = None,
    ) -> None:
        self.job = job
        self.duration_s = duration_s
        self.notifier: Notifier = notifier or _NullNotifier()
        self.watchdog_period_s = watchdog_period_s
        self.pinger: Any = None
        self.status_every_s = status_every_s
        self.stop = stop or threading.Event()
        #: Set (by a signal handler, or :meth:`request_reload`) to run ``on_reload`` on the main
        #: thread, between two supervision checks; ``on_reload`` applies it with ``Job.reload``.
        self.reload_requested = reload_requested or threading.Event()
        self.on_reload = on_reload
        self.rt_problems: list[str] = []
        self.rt_applied: list[str] = []
        self._heap_frozen = False
        self._queue: queue.SimpleQueue[Boundary | None] = queue.SimpleQueue()
        #: Monotonic time the estimator took the boundary it is working on (0.0: idle).
        self._estimator_since = 0.0
        self._threads: dict[str, threading.Thread] = {}
        self._t_sampling_s = 0.0
        control_s = job.control_period_s
        gain_s = max(job.cfg.timing.gain_budget_s, control_s)
        #: Stall budget of each task, in seconds (see the module docstring).
        self.stall_budget_s = {
            "sampler": max(STALL_K * control_s, MIN_STALL_S),
            "estimator": max(STALL_K * control_s, MIN_STALL_S),
            "gain": max(STALL_K * gain_s, MIN_STALL_S),
            "recorder": RECORD_STALL_S,
        }
        #: True once the tasks run (an exception before that is a failed start-up).
        self.started = False
        cfg = job.cfg.timing.realtime
        self.mode = job.cfg.timing.sampler
        self.process: SamplerProcess | None = None
        self.loop: SamplerLoop | SamplerProcess
        if self.mode == "process":
            # The relay thread is on the input path (boundary in, command out): estimator priority.
            self.process = self.loop = SamplerProcess(
                job,
                self._queue.put,
                on_start=lambda: self._thread_rt("sampler relay", cfg.estimator_priority),
                on_host_stop=self.stop.set,
            )
        else:
            self.loop = SamplerLoop(
                job.local_sampler,
                MonotonicClock(spin_s=cfg.spin_us * 1e-6),
                job.period_s,
                self._queue.put,
                busy=self._workers_busy,
                on_start=lambda: self._thread_rt("sampler", cfg.sampler_priority, cfg.sampler_cpu),
            )

    def request_reload(self) -> None:
        """Ask for ``on_reload`` to run on the main thread (what SIGHUP does)."""
        self.reload_requested.set()

    def _workers_busy(self) -> bool:
        g = self.job.gain_task
        return self.job.estimator.busy or (g is not None and g.busy)

    def _thread_rt(self, name: str, priority: int, cpu: int = -1) -> None:
        cfg = self.job.cfg.timing.realtime
        if cfg.sched_fifo:
            ok, why = scheduling.set_fifo(priority)
            (self.rt_applied if ok else self.rt_problems).append(f"{name}: {why}")
        if cpu >= 0:
            ok, why = scheduling.pin_cpu(cpu)
            (self.rt_applied if ok else self.rt_problems).append(f"{name}: {why}")

    def _guarded(self, task: str, target: Callable[[], None]) -> Callable[[], None]:
        """``target`` under supervision: an exception in it is a fault naming ``task``."""

        def run() -> None:
            try:
                target()
            except BaseException as err:  # noqa: BLE001 - every exception of a task is a fault
                if task == "sampler" and self.process is None:
                    # The sampler thread owned the backend: write the hold here, on its way out.
                    try:
                        self.job.local_sampler.fail("task_failed", task=task, error=f"{type(err).__name__}: {err}")
                    except Exception:  # noqa: BLE001 - the backend is broken too: the supervisor holds
                        pass
                self.job.task_failed(task, err)  # (a no-op when the line above reported it)

        return run

    def _estimator_thread(self) -> None:
        self._thread_rt("estimator", self.job.cfg.timing.realtime.estimator_priority)
        step, proc, slot = self.job.estimator.step, self.process, self.job.slot
        while True:
            b = self._queue.get()
            if b is None:
                return
            self._estimator_since = time.monotonic()
            if proc is None:
                step(b)
                self._estimator_since = 0.0
                continue
            proc.set_worker_busy(ESTIMATOR_BUSY, True)
            try:
                step(b)
            finally:
                proc.set_worker_busy(ESTIMATOR_BUSY, False)
            self._estimator_since = 0.0
            # The sampler process has its own command slot: forward what the step posted.
            command = slot.take(b.index + 1)
            if command is not None:
                proc.post(b.index + 1, command)

    def _flag_gain_solves(self, proc: SamplerProcess) -> None:
        """Publish when the gain task computes, so the child can count wakes that coincide."""
        if self.job.gain_task is not None:
            self.job.gain_task.on_busy(lambda busy: proc.set_worker_busy(GAIN_BUSY, busy))

    def run(self) -> dict[str, Any]:
        """Run the job; in process mode the sampler process is reaped whatever happens."""
        try:
            return self._run()
        finally:
            if self._heap_frozen:
                scheduling.thaw_heap()
                self._heap_frozen = False
            if self.process is not None:
                self.process.close()

    def _run(self) -> dict[str, Any]:
        job, cfg = self.job, self.job.cfg
        t_start = time.perf_counter()
        if cfg.timing.realtime.gc_freeze:
            # Before the backend goes live (the collection itself takes a few sample periods):
            # the job is built, so its set-up heap leaves the collector's walk.
            self._heap_frozen, why = scheduling.freeze_heap()
            self.rt_applied.append(f"process: {why}")
        if self.process is not None:
            self.process.start()  # spawn; the job's sampler and backend become views of the child's
            self._flag_gain_solves(self.process)
        job.configure()
        job.activate()
        job.start_record(threaded=True)
        self.notifier.ready()
        if self.watchdog_period_s:
            from arsc_rt.service.notify import WatchdogPinger

            self.pinger = WatchdogPinger(self.notifier, self._healthy, self.watchdog_period_s)
        # The GIL hand-over period matters only while the sampler is a thread of this interpreter.
        old_switch = (
            scheduling.set_switch_interval(cfg.timing.realtime.switch_interval_s) if self.process is None else None
        )
        if cfg.timing.realtime.mlockall:
            ok, why = scheduling.mlockall()
            (self.rt_applied if ok else self.rt_problems).append(f"process: {why}")
        threads = [
            threading.Thread(
                target=self._guarded("estimator", self._estimator_thread), name="arsc-estimator", daemon=True
            )
        ]
        self._threads["estimator"] = threads[0]
        if job.gain_task is not None:
            gain_prio = cfg.timing.realtime.gain_priority
            gain_task = job.gain_task
            gain_task.threaded = True
            threads.append(
                threading.Thread(
                    target=self._guarded(
                        "gain", lambda: gain_task.run_thread(on_start=lambda: self._thread_rt("gain", gain_prio))
                    ),
                    name="arsc-gain",
                    daemon=True,
                )
            )
            self._threads["gain"] = threads[-1]
        sampler_thread = threading.Thread(
            target=self._guarded("sampler", self.loop.run), name="arsc-sampler", daemon=True
        )
        self._threads["sampler"] = sampler_thread
        for t in threads:
            t.start()
        self._t_sampling_s = time.monotonic()
        sampler_thread.start()
        self.started = True
        reason = self._supervise(sampler_thread)
        if job.lifecycle.faulted:
            self.notifier.status(self._fault_status())
            # Let the sampler write the feed hold itself on its next sample (it may be inside a
            # read that waits for a frame) before its loop is told to stop.
            deadline = time.monotonic() + max(0.1, 4 * job.period_s)
            while (
                self.process is None
                and job.sampler.fault is None
                and sampler_thread.is_alive()
                and time.monotonic() < deadline
            ):
                time.sleep(job.period_s / 4)
        self.notifier.stopping()
        self.loop.stop.set()
        # The relay ends with the child's final report (safe output written, backend closed).
        sampler_thread.join(timeout=2.0 if self.process is None else self.process.stop_timeout_s + 1.0)
        self._queue.put(None)
        if job.gain_task is not None:
            job.gain_task.stop()
        for t in threads:
            t.join(timeout=2.0)
        job.t_end_s = job.sampler.n * job.period_s
        job.estimator.stats.overrun_log.final()
        if job.gain_task is not None:
            job.gain_task.stats.overrun_log.final()
        job.shutdown(reason)
        if old_switch is not None:
            scheduling.set_switch_interval(old_switch)
        job.wall_s = time.perf_counter() - t_start
        if self.process is not None:
            self.rt_applied += self.process.rt_applied
            self.rt_problems += self.process.rt_problems
        return job.finish(
            {
                **self.loop.stats.summary(),
                "realtime": True,
                "sampler_mode": self.mode,
                "realtime_applied": self.rt_applied,
                "realtime_unavailable": self.rt_problems,
            }
        )

    def _healthy(self) -> bool:
        """Every task alive and on time, and no fault: what the systemd watchdog is fed on."""
        job = self.job
        return not job.lifecycle.faulted and job.sampler.fault is None and self.check_tasks() is None

    def check_tasks(self, now: float | None = None) -> tuple[str, dict[str, object]] | None:
        """The first task that died or stalled, as (fault reason, fields); None when all are well."""
        now = time.monotonic() if now is None else now
        job = self.job
        for task, thread in self._threads.items():
            if not thread.is_alive():
                return "task_exited", {"task": task, "detail": "the task's thread ended"}
        budget = self.stall_budget_s
        last = job.sampler.last_tick_s
        since = last if last > 0.0 else self._t_sampling_s
        if since > 0.0 and now - since > budget["sampler"]:
            return "task_stalled", {
                "task": "sampler",
                "stalled_s": round(now - since, 3),
                "budget_s": budget["sampler"],
            }
        started = self._estimator_since
        if started > 0.0 and now - started > budget["estimator"]:
            return "task_stalled", {
                "task": "estimator",
                "stalled_s": round(now - started, 3),
                "budget_s": budget["estimator"],
            }
        gain = job.gain_task
        started = gain.started_s if gain is not None else 0.0
        if started > 0.0 and now - started > budget["gain"]:
            return "task_stalled", {"task": "gain", "stalled_s": round(now - started, 3), "budget_s": budget["gain"]}
        writer = job.writer
        if writer is not None:
            if not writer.alive and writer.failed is None:
                return "record_failed", {"task": "recorder", "error": "the record writer thread ended"}
            started = writer.busy_since
            if started > 0.0 and now - started > budget["recorder"]:
                return "record_failed", {
                    "task": "recorder",
                    "error": "a write did not complete",
                    "stalled_s": round(now - started, 3),
                    "budget_s": budget["recorder"],
                }
        return None

    def _fault_status(self) -> str:
        f = self.job.fault_fields
        detail = " ".join(f"{k}={f[k]}" for k in ("task", "error", "stalled_s") if k in f)
        return f"state=FAULT reason={f.get('reason', self.job.lifecycle.fault_reason)} {detail} feed hold".strip()

    def _on_problem(self, reason: str, fields: dict[str, object]) -> None:
        """A task died or stalled: FAULT and feed hold, by whatever path still reaches the backend."""
        job = self.job
        job._fault(reason, fields)
        if fields.get("task") != "sampler":
            return
        if self.process is not None:
            self.process.wake_for_hold()  # the hold is queued for the child: let it write it
        else:
            # The sampler thread is stuck: write the hold from here (the shutdown writes it again).
            try:
                job.backend.write_safe()
            except Exception as err:  # noqa: BLE001 - the fault stands whatever the backend says
                log.error("safe_write_failed", error=f"{type(err).__name__}: {err}")
            else:
                log.info(
                    "feed_hold",
                    reason=reason,
                    ring_count=job.ring.count,
                    by="supervisor",
                    command_v=list(job.backend.safe_command()),
                    written=True,
                )

    def _supervise(self, sampler_thread: threading.Thread) -> str:
        job = self.job
        next_status = time.monotonic()
        warned = False
        prev_s = time.monotonic()
        while True:
            time.sleep(SUPERVISE_S)
            now = time.monotonic()
            gap, prev_s = now - prev_s, now
            if job.lifecycle.faulted:
                return "fault"
            if gap > MIN_STALL_S:
                # This thread was itself stopped (the whole process, say): the other tasks'
                # clocks are as stale as its own. Let them report what happened meanwhile first.
                time.sleep(4 * SUPERVISE_S)
                prev_s = time.monotonic()
                continue
            problem = self.check_tasks(now)
            if problem is not None:
                self._on_problem(*problem)
                return "fault"
            problems = self.rt_problems + (self.process.rt_problems if self.process is not None else [])
            if problems and not warned:
                warned = True
                log.warning("realtime_unavailable", problems=problems, note="running under the normal scheduler")
            if self.stop.is_set():
                return "stopped"
            if self.reload_requested.is_set():
                self.reload_requested.clear()
                if self.on_reload is not None:
                    try:
                        self.on_reload()
                    except Exception as err:  # noqa: BLE001 - a failed reload keeps the running job
                        log.error(
                            "reload_failed",
                            error=f"{type(err).__name__}: {err}",
                            note="the running job keeps its config",
                        )
            if self.duration_s is not None and now - self._t_sampling_s >= self.duration_s:
                return "duration"  # wall time since sampling started
            reason = job.done()
            if reason is not None:
                return reason
            if self.pinger is not None:
                self.pinger.tick(now)
            if now >= next_status:
                next_status = now + self.status_every_s
                last = job.rows[-1] if job.rows else None
                if last is not None:
                    self.notifier.status(
                        f"state={job.lifecycle.state.value} mode={last.mode} force={last.output:.1f}N "
                        f"feed={last.feed_mm_min:.0f}mm/min"
                    )
