"""The sampler: read → guard → ring buffer → measurement chain, on absolute deadlines.

:class:`Sampler` holds the per-sample work (``tick``) and is the same object under the
virtual clock and in real time. :class:`SamplerLoop` is the real-time driver: absolute
deadlines of a monotonic clock, skip-ahead by whole periods on an overrun (never a burst
to catch up), and jitter statistics.

Timing convention (see docs/arsc.md): the command computed from the window that ends at
control boundary j is written at boundary j+1, on the boundary sample itself, so the
computational delay is exactly one control period whatever the task timing was.
"""

from __future__ import annotations

import math
import threading
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import structlog

from arsc_rt.runtime.clock import Clock
from arsc_rt.runtime.loopstats import LoopRecorder
from arsc_rt.runtime.measure import MeasurementChain
from arsc_rt.runtime.ring import RingBuffer
from arsc_rt.runtime.supervisor import QUIET_K, SampleGuard
from arsc_rt.runtime.tasks import RateLimitedLog
from hal.base import Backend, HalError, Operation, Sample

log = structlog.get_logger("arsc_rt.sampler")

#: Largest sequence gap (in samples) filled for the measurement chain; a longer one is a
#: restart of the sample clock, not a few lost frames.
MAX_GAP_FILL = 4096

#: The sampler's overrun budget: a sampler that skipped more than this fraction of its
#: sample periods over OVERRUN_WINDOW_S (or two control periods, if longer) cannot keep
#: its rate, and faults instead of running on with a control step now and then.
OVERRUN_BUDGET = 0.5
OVERRUN_WINDOW_S = 1.0


@dataclass(frozen=True, slots=True)
class Boundary:
    """What the sampler hands the estimator task at the end of a control period."""

    index: int
    t_s: float
    outputs: list[float]
    bad_samples: int
    fault: str | None
    command_v: tuple[float, ...]
    #: The newest :class:`~hal.base.Operation` the backend reported (None: it says nothing).
    operation: Operation | None = None
    #: The backend's manual command, read while the operation is disabled (else empty).
    manual_command: tuple[float, ...] = ()


class SamplerPort(Protocol):
    """What the job reads of its sampler: a :class:`Sampler` in a thread, or the view of one in
    the sampler process (:class:`arsc_rt.runtime.procsampler.RemoteSampler`)."""

    n: int
    boundary_index: int
    fault: str | None
    late_commands: int
    last_tick_s: float

    def request_hold(self, reason: str) -> None: ...


class BackendPort(Protocol):
    """What the job does with its backend: a :class:`hal.base.Backend` in this process, or the
    view of the sampler process's one (:class:`arsc_rt.runtime.procsampler.RemoteBackend`)."""

    channels: tuple[str, ...]

    @property
    def last_command(self) -> tuple[float, ...] | None: ...

    def configure(self) -> None: ...
    def activate(self) -> None: ...
    def write_safe(self) -> None: ...
    def close(self) -> None: ...
    def safe_command(self) -> tuple[float, ...]: ...
    def stats(self) -> dict[str, float | int]: ...
    def truth(self) -> dict[str, float]: ...
    def finished(self) -> bool: ...


class CommandSlot:
    """One pending command, tagged with the boundary it is meant for (single writer, single reader)."""

    def __init__(self) -> None:
        self._slot: tuple[int, tuple[float, ...]] | None = None

    def post(self, boundary_index: int, values: tuple[float, ...]) -> None:
        self._slot = (boundary_index, values)  # one reference assignment: atomic under the GIL

    def latest_index(self) -> int | None:
        """The boundary the newest posted command is for (None: nothing posted yet)."""
        slot = self._slot
        return slot[0] if slot is not None else None

    def take(self, boundary_index: int) -> tuple[float, ...] | None:
        slot = self._slot
        if slot is not None and slot[0] == boundary_index:
            return slot[1]
        return None


class Sampler:
    """Per-sample work. Owns the backend while the run is active."""

    def __init__(
        self,
        backend: Backend,
        chain: MeasurementChain,
        guard: SampleGuard,
        ring: RingBuffer,
        slot: CommandSlot,
        *,
        samples_per_control: int,
        on_fault: Callable[[str, dict[str, object]], None],
    ) -> None:
        self.backend = backend
        self.chain = chain
        self.guard = guard
        self.ring = ring
        self.slot = slot
        self.spc = int(samples_per_control)
        self.on_fault = on_fault
        self.n = 0
        self.boundary_index = 0
        self.fault: str | None = None
        self.late_commands = 0
        #: Consecutive boundaries at which nothing new had been posted, and the last post seen.
        self.quiet_run = 0
        self._seen_post: int | None = None
        self.force_index = guard.force_index
        self.command: tuple[float, ...] = backend.safe_command()
        self._hold: str | None = None
        #: The sample count at which a requested feed hold was written (None: not yet).
        self.hold_sample: int | None = None
        self.late_log = RateLimitedLog("overrun", task="estimator", action="held previous command")
        self.last_tick_s = 0.0
        self._last_seq: int | None = None
        #: The newest operation the backend reported, read after every sample.
        self.operation: Operation | None = None

    def request_hold(self, reason: str) -> None:
        """Ask for feed hold from another task (tool breakage): written on the next sample."""
        self._hold = reason

    def fail(self, reason: str, **fields: object) -> None:
        """A fault seen by the sampler (or its supervisor): feed hold on this sample, then report it."""
        self._fault(reason, **fields)

    def _fault(self, reason: str, **fields: object) -> None:
        if self.fault is not None:
            return
        self.fault = reason
        written = True
        try:
            self.backend.write_safe()
        except HalError as err:
            written = False
            fields["safe_write_error"] = str(err)
        self.command = self.backend.safe_command()
        self.hold_sample = self.n
        self.on_fault(reason, dict(fields))
        log.info(
            "feed_hold",
            reason=reason,
            sample=self.n,
            ring_count=self.ring.count,
            boundary=self.boundary_index,
            command_v=list(self.command),
            written=written,
        )

    def _check(self, sample: Sample) -> Boundary | None:
        """The per-sample guard; on a fault, feed hold now and the fault boundary."""
        values = sample.values
        reason = self.guard.check(sample.seq, values)
        if reason is None:
            return None
        fields: dict[str, object] = {"sample": self.n + 1, "t_s": sample.t_s}
        if self.force_index is not None:
            fields["force_n"] = values[self.force_index]
        self._fault(reason, **fields)
        return Boundary(self.boundary_index + 1, sample.t_s, [], 0, self.fault, self.command)

    def _measure(self, sample: Sample) -> None:
        values = sample.values
        self.ring.append(sample.t_s, sample.seq, values)
        last, self._last_seq = self._last_seq, sample.seq
        if last is not None and 1 < sample.seq - last <= MAX_GAP_FILL:
            # A frame lost or rejected on the link is a sample that could not be read: push
            # it as nan, so the chain's tooth phase and feed slope stay on the DAQ's sample
            # clock instead of slipping one sample per lost frame.
            missing = (math.nan,) * len(values)
            for _ in range(sample.seq - last - 1):
                self.chain.push(missing)
        self.chain.push(values)

    def tick(self) -> Boundary | None:
        """One sample. Returns a :class:`Boundary` at the end of each control period or on a fault."""
        if self.fault is not None:
            return None
        if self._hold is not None:
            return self._write_hold()
        try:
            sample = self.backend.read()
        except HalError as err:
            self._fault("backend_error", error=str(err), sample=self.n)
            return Boundary(self.boundary_index + 1, math.nan, [], 0, self.fault, self.command)
        # Samples a streaming backend decoded while this sampler was late: checked and measured
        # too, oldest first, so the hard force limit sees every sample and the chain misses none.
        for older in self.backend.take_passed_over():
            fault = self._check(older)
            if fault is not None:
                return fault
            self._measure(older)
        fault = self._check(sample)
        if fault is not None:
            return fault
        self._measure(sample)
        self.operation = self.backend.operation()
        self.n += 1
        if self.n % self.spc:
            return None
        # Control boundary: write the command computed one period ago, then hand over the window.
        self.boundary_index += 1
        command = self.slot.take(self.boundary_index)
        if self._hold is not None:
            return self._write_hold()  # asked for while this tick read (a stalled read, say)
        posted = self.slot.latest_index()
        if posted != self._seen_post or self.boundary_index <= 1:
            self._seen_post, self.quiet_run = posted, 0
        else:
            self.quiet_run += 1
            if self.quiet_run > QUIET_K:
                # Nothing posted for more than QUIET_K periods (late commands still count as
                # posted): the estimator, or with a sampler process the whole parent, has
                # stopped. Never hold the feed on.
                control_s = self.spc * self.backend.sample_period_s
                self._fault(
                    "task_stalled",
                    task="estimator",
                    detail="no command from the estimator",
                    stalled_s=round(self.quiet_run * control_s, 3),
                    budget_s=round(QUIET_K * control_s, 3),
                    quiet_periods=self.quiet_run,
                )
                return Boundary(self.boundary_index, sample.t_s, [], 0, self.fault, self.command)
        if command is None:
            if self.boundary_index > 1:
                self.late_commands += 1  # estimator late or absent: hold the previous command
                self.late_log.hit(boundary=self.boundary_index)
        else:
            try:
                self.backend.write(command)
            except HalError as err:
                self._fault("backend_error", error=str(err), sample=self.n)
                return Boundary(self.boundary_index, sample.t_s, [], 0, self.fault, self.command)
            self.command = command
        op = self.operation
        manual = self.backend.manual_command() if op is not None and not op.enabled else ()
        return Boundary(
            self.boundary_index,
            sample.t_s,
            self.chain.take(),
            self.guard.end_period(),
            None,
            self.command,
            op,
            manual,
        )

    def _write_hold(self) -> Boundary:
        """Write the feed hold another task asked for; the fault boundary."""
        self.fault = self._hold  # already reported by the task that asked for it
        written = True
        try:
            self.backend.write_safe()
        except HalError as err:
            written = False
            log.error("safe_write_failed", reason=self.fault, error=str(err))
        self.command = self.backend.safe_command()
        self.hold_sample = self.n
        log.info(
            "feed_hold",
            reason=self.fault,
            sample=self.n,
            ring_count=self.ring.count,
            boundary=self.boundary_index,
            command_v=list(self.command),
            written=written,
        )
        return Boundary(self.boundary_index + 1, math.nan, [], 0, self.fault, self.command)


class JitterStats:
    """Wake-up lateness of every sampler tick, in microseconds."""

    def __init__(self) -> None:
        self.late_us = array("d")
        self.overruns = 0
        self.wakes_while_busy = 0

    def summary(self) -> dict[str, float | int]:
        import numpy as np

        if not len(self.late_us):
            return {
                "sample_jitter_p50_us": 0.0,
                "sample_jitter_p99_us": 0.0,
                "sample_jitter_max_us": 0.0,
                "sample_overruns": self.overruns,
                "sample_ticks": 0,
                "wakes_while_worker_busy": 0,
            }
        a = np.frombuffer(self.late_us, dtype=np.float64)
        return {
            "sample_jitter_p50_us": float(np.percentile(a, 50)),
            "sample_jitter_p99_us": float(np.percentile(a, 99)),
            "sample_jitter_max_us": float(a.max()),
            "sample_overruns": int(self.overruns),
            "sample_ticks": int(a.size),
            "wakes_while_worker_busy": int(self.wakes_while_busy),
        }


class SamplerLoop:
    """Drive a :class:`Sampler` on absolute deadlines until ``stop`` is set or it faults."""

    def __init__(
        self,
        sampler: Sampler,
        clock: Clock,
        period_s: float,
        on_boundary: Callable[[Boundary], None],
        *,
        busy: Callable[[], bool] = lambda: False,
        on_start: Callable[[], None] | None = None,
    ) -> None:
        self.sampler = sampler
        self.clock = clock
        self.period_s = float(period_s)
        self.on_boundary = on_boundary
        self.busy = busy
        self.on_start = on_start
        self.stop = threading.Event()
        self.stats = JitterStats()
        self.overrun_log = RateLimitedLog("overrun", task="sampler")
        #: Per-cycle timings for the metrics (None: not recorded).
        self.recorder: LoopRecorder | None = None

    def run(self) -> None:
        try:
            self._run()
        finally:
            self.overrun_log.final()
            self.sampler.late_log.final()

    def _run(self) -> None:
        if self.on_start is not None:
            self.on_start()
        clock, period, sampler, stats = self.clock, self.period_s, self.sampler, self.stats
        late_append = stats.late_us.append
        rec = self.recorder
        deadline = clock.now() + period
        window_s = max(OVERRUN_WINDOW_S, 2 * sampler.spc * period)
        window_end, window_skipped = deadline + window_s, 0
        while not self.stop.is_set():
            clock.sleep_until(deadline)
            now = clock.now()
            if self.busy():
                stats.wakes_while_busy += 1
            late = now - deadline
            late_append(late * 1e6)
            if late >= period:
                skipped = int(late // period)
                stats.overruns += skipped
                window_skipped += skipped
                deadline += skipped * period
                self.overrun_log.hit(skipped, late_us=round(late * 1e6, 1))
            if now >= window_end:
                if window_skipped > OVERRUN_BUDGET * (window_s + now - window_end) / period:
                    boundary = self._overrun_fault(window_skipped, window_s + now - window_end)
                    if boundary is not None:
                        self.on_boundary(boundary)
                    break
                window_end, window_skipped = now + window_s, 0
            boundary = sampler.tick()
            sampler.last_tick_s = now
            if rec is not None:
                rec.record(now, clock.now() - now, late)
            if boundary is not None:
                self.on_boundary(boundary)
                if boundary.fault is not None:
                    break
            deadline += period

    def _overrun_fault(self, skipped: int, window_s: float) -> Boundary | None:
        """Feed hold: the sampler missed more than its overrun budget of sample periods."""
        sampler = self.sampler
        if sampler.fault is not None:
            return None
        expected = max(1, int(round(window_s / self.period_s)))
        sampler.fail(
            "sampler_overrun",
            task="sampler",
            skipped=skipped,
            expected=expected,
            window_s=round(window_s, 3),
            budget=OVERRUN_BUDGET,
        )
        return Boundary(sampler.boundary_index + 1, math.nan, [], 0, sampler.fault, sampler.command)
