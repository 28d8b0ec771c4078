"""The estimator/input task and the gain-update task (the papers' 140 ms and 50 ms routines).

Both are plain objects with a ``step``/``run_one`` method; the virtual runner calls them
in order, the real-time runner calls the very same methods from priority threads.

The gain task never blocks the input task: it works on an immutable snapshot
(``GainRequest``) and leaves its result in a one-slot mailbox; the estimator task picks
the result up at the start of its next step and offers it to the acceptance policy, so the
gain swap happens between two input computations (atomic by construction).
"""

from __future__ import annotations

import math
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog

from arsc_rt.runtime.loopstats import LoopRecorder

log = structlog.get_logger("arsc_rt.tasks")


class RateLimitedLog:
    """One warning event, at most once per ``interval_s``, with the count of what it stood for.

    The first occurrence is logged at once; later ones within the interval are counted and
    reported by the next logged line (``suppressed``) and by :meth:`final` (``total``), so a
    task that overruns every period cannot flood the log.
    """

    def __init__(self, event: str, *, interval_s: float = 1.0, **fixed: object) -> None:
        self.event = event
        self.interval_s = float(interval_s)
        self.fixed = fixed
        self.total = 0
        self._suppressed = 0
        self._next_s = -math.inf
        self._lock = threading.Lock()

    def hit(self, count: int = 1, **fields: object) -> None:
        now = time.monotonic()
        with self._lock:
            self.total += count
            if now < self._next_s:
                self._suppressed += count
                return
            suppressed, self._suppressed = self._suppressed, 0
            self._next_s = now + self.interval_s
        log.warning(self.event, **self.fixed, **fields, suppressed=suppressed, total=self.total)

    def final(self) -> None:
        """The closing count (logged only when there was anything to count)."""
        if self.total:
            log.warning(f"{self.event}_total", **self.fixed, total=self.total, suppressed=self._suppressed)


class ExecStats:
    """Execution times of a task against its budget (CPU wall time of the call)."""

    def __init__(self, budget_s: float, task: str = "") -> None:
        self.budget_s = float(budget_s)
        self.times_s = array("d")
        self.overruns = 0
        self.overrun_log = RateLimitedLog("overrun", task=task)
        #: Per-cycle timings for the metrics (None: not recorded).
        self.recorder: LoopRecorder | None = None

    def add(self, seconds: float, task: str = "") -> None:
        self.times_s.append(seconds)
        if self.recorder is not None:
            self.recorder.record_end(seconds)
        if seconds > self.budget_s:
            self.overruns += 1
            self.overrun_log.hit(exec_us=round(seconds * 1e6, 1), budget_us=round(self.budget_s * 1e6, 1))

    def summary(self, prefix: str) -> dict[str, float | int]:
        a = np.frombuffer(self.times_s, dtype=np.float64) if len(self.times_s) else np.zeros(1)
        return {
            f"{prefix}_exec_p50_us": float(np.percentile(a, 50) * 1e6),
            f"{prefix}_exec_p99_us": float(np.percentile(a, 99) * 1e6),
            f"{prefix}_exec_max_us": float(a.max() * 1e6),
            f"{prefix}_budget_us": self.budget_s * 1e6,
            f"{prefix}_overruns": int(self.overruns),
            f"{prefix}_runs": len(self.times_s),
        }


class Mailbox:
    """A one-slot mailbox: the newest posted item, taken (and cleared) by one reader.

    ``take`` reads and clears the slot under the same lock ``post`` writes it under, so a
    result posted while the reader takes the previous one is never cleared unseen. A post
    that replaces an item nobody took returns it (newer replaces older, by design).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: Any = None

    def post(self, item: Any) -> Any:
        with self._lock:
            replaced, self._item = self._item, item
        return replaced

    def take(self) -> Any:
        with self._lock:
            item, self._item = self._item, None
        return item


@dataclass(frozen=True)
class GainJob:
    step_index: int
    request: Any


@dataclass(frozen=True)
class GainOutcome:
    step_index: int
    result: Any
    exec_s: float


class GainTask:
    """Solves pole placement for snapshots; one pending job at most (newer replaces older).

    Parameters
    ----------
    solve:
        Pure function ``request -> PlacementResult`` (thread-safe: it touches no shared state).
    budget_s:
        The task's time budget; a solve that takes longer is counted as an overrun.
    virtual_cost_s:
        Under the virtual clock, a function giving the simulated duration of a job; a job
        whose duration exceeds the control period delivers its result that many periods
        late (fault injection for "a gain task delayed beyond its budget").
    """

    def __init__(
        self,
        solve: Callable[[Any], Any],
        *,
        budget_s: float,
        control_period_s: float,
        virtual_cost_s: Callable[[GainJob], float] | None = None,
    ) -> None:
        self.solve = solve
        self.stats = ExecStats(budget_s, "gain")
        self.control_period_s = float(control_period_s)
        self.virtual_cost_s = virtual_cost_s
        self._job: GainJob | None = None
        self._mailbox = Mailbox()
        self._delayed: list[tuple[int, GainOutcome]] = []
        self._cv = threading.Condition()
        self._stop = False
        self.busy = False
        self.dropped_jobs = 0
        #: Monotonic time the running solve started (0.0 while idle) and solves completed:
        #: what the supervisor's stall check reads.
        self.started_s = 0.0
        self.cycles = 0
        self._busy_hooks: list[Callable[[bool], None]] = []
        #: The step index of the newest finished solve, and whether a thread runs the solves
        #: (:meth:`run_thread`, set by the real-time driver before it starts the threads; else the
        #: virtual clock runs them, in :meth:`wait_for` or after the input task).
        self._done_step = -1
        self.threaded = False
        self._virtual_error: Exception | None = None
        #: Solves waited for in the same period (:meth:`wait_for`) that were back in time / not.
        self.same_period = 0
        self.late = 0

    def on_busy(self, hook: Callable[[bool], None]) -> None:
        """Call ``hook(True)`` before and ``hook(False)`` after every solve (e.g. to publish it)."""
        self._busy_hooks.append(hook)

    # -- shared ---------------------------------------------------------------
    def submit(self, job: GainJob) -> None:
        with self._cv:
            if self._job is not None:
                self.dropped_jobs += 1  # the previous snapshot was not started in time
            self._job = job
            self._cv.notify_all()

    def wait_for(self, step_index: int, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the solve submitted at ``step_index``; True if it is back.

        Called by the input task right after it submitted the snapshot of this period's estimate,
        so that the gains solved for it can be offered before the period's input. A solve not back
        by then is offered at the next step, as any other. Under the virtual clock the solve runs
        here, unless its simulated duration is longer than the wait.
        """
        if not self.threaded:
            job = self._job
            if job is None or job.step_index != step_index:
                return False
            if self.virtual_cost_s is not None and float(self.virtual_cost_s(job)) > timeout_s:
                self.late += 1
                return False  # it runs after the input task, as without a wait
            try:
                self.run_pending_virtual()
            except Exception as err:  # noqa: BLE001 - the gain task's fault, raised where it runs
                # The solve is the gain task's work even when run here: its failure is the gain
                # task's, raised by the next run_pending_virtual (right after the input task).
                self._virtual_error = err
                self.late += 1
                return False
            self.same_period += 1
            return True
        with self._cv:
            back = self._cv.wait_for(lambda: self._done_step >= step_index or self._stop, timeout=timeout_s)
        back = back and self._done_step >= step_index
        if back:
            self.same_period += 1
        else:
            self.late += 1
        return back

    def collect(self, step_index: int) -> GainOutcome | None:
        """Called by the estimator task at the start of its step ``step_index``."""
        if self._delayed:
            ready = [o for due, o in self._delayed if due <= step_index]
            self._delayed = [(due, o) for due, o in self._delayed if due > step_index]
            if ready:
                self._mailbox.post(ready[-1])
        return self._mailbox.take()

    def _execute(self, job: GainJob) -> GainOutcome:
        self.busy = True
        for hook in self._busy_hooks:
            hook(True)
        t0 = time.perf_counter()
        self.started_s = time.monotonic()
        try:
            result = self.solve(job.request)
        finally:
            self.busy = False
            self.started_s = 0.0
            for hook in self._busy_hooks:
                hook(False)
        exec_s = time.perf_counter() - t0
        self.stats.add(exec_s, "gain")
        return GainOutcome(job.step_index, result, exec_s)

    # -- virtual clock -------------------------------------------------------------
    def run_pending_virtual(self) -> None:
        if self._virtual_error is not None:
            err, self._virtual_error = self._virtual_error, None
            raise err
        job, self._job = self._job, None
        if job is None:
            return
        outcome = self._execute(job)
        if self.virtual_cost_s is not None:
            cost = float(self.virtual_cost_s(job))
            if cost > self.stats.budget_s and outcome.exec_s <= self.stats.budget_s:
                # (A solve whose real time was over budget is counted already.)
                self.stats.overruns += 1
                self.stats.overrun_log.hit(
                    virtual_cost_us=round(cost * 1e6, 1), budget_us=round(self.stats.budget_s * 1e6, 1)
                )
            late_steps = int(math.floor(cost / self.control_period_s))
            if late_steps > 0:
                self._delayed.append((job.step_index + 1 + late_steps, outcome))
                return
        self._mailbox.post(outcome)

    # -- real time -----------------------------------------------------------------
    def run_thread(self, on_start: Callable[[], None] | None = None) -> None:
        if on_start is not None:
            on_start()
        while True:
            with self._cv:
                while self._job is None and not self._stop:
                    self._cv.wait(timeout=0.5)
                if self._stop:
                    return
                job, self._job = self._job, None
            self._mailbox.post(self._execute(job))
            self.cycles += 1
            with self._cv:
                self._done_step = max(self._done_step, job.step_index)
                self._cv.notify_all()

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
