"""Safety: the lifecycle, the per-sample guard in the sampler, and the per-period guard.

The rule throughout: a fault means feed hold (the backend's safe command), never a faster
feed. The per-sample guard runs inside the sampler, so the hard force limit and a stale or
non-finite sensor are answered on the very sample that shows them.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import structlog

log = structlog.get_logger("arsc_rt.supervisor")

#: A task is stalled when its cycle has not completed within STALL_K × its deadline (the
#: runner's supervision, on the wall clock).
STALL_K = 4
#: The sampler's own backstop, for when the runner cannot check (its process stopped, its
#: estimator thread never scheduled): more than QUIET_K control periods with no command
#: posted is a stall. Longer than STALL_K: meanwhile every sample is still checked against
#: the hard force limit, and a loaded host must not trip it on its own.
QUIET_K = 2 * STALL_K


class State(enum.Enum):
    UNCONFIGURED = "UNCONFIGURED"
    INACTIVE = "INACTIVE"
    ACTIVE = "ACTIVE"
    FAULT = "FAULT"
    FINALIZED = "FINALIZED"


_ALLOWED = {
    State.UNCONFIGURED: {State.INACTIVE, State.FAULT, State.FINALIZED},
    State.INACTIVE: {State.ACTIVE, State.FAULT, State.FINALIZED},
    State.ACTIVE: {State.INACTIVE, State.FAULT, State.FINALIZED},
    State.FAULT: {State.FINALIZED},
    State.FINALIZED: set(),
}


class Lifecycle:
    """UNCONFIGURED → INACTIVE → ACTIVE → FAULT / FINALIZED; every transition is logged."""

    def __init__(self, on_change: Callable[[State, State, str], None] | None = None) -> None:
        self.state = State.UNCONFIGURED
        self.history: list[tuple[str, str, str]] = []
        self.fault_reason: str | None = None
        self._on_change = on_change

    def to(self, new: State, reason: str, **fields: Any) -> bool:
        old = self.state
        if new is old:
            return False
        if new not in _ALLOWED[old]:
            return False
        self.state = new
        if new is State.FAULT:
            self.fault_reason = reason
        self.history.append((old.value, new.value, reason))
        log.info("state_change", old=old.value, new=new.value, reason=reason, **fields)
        if self._on_change is not None:
            self._on_change(old, new, reason)
        return True

    @property
    def faulted(self) -> bool:
        return self.state is State.FAULT


@dataclass
class SampleGuard:
    """Checks each sample in the sampler: hard force limit, non-finite and stale sensors.

    A sample is stale when the backend's sequence number did not advance, or when every
    channel repeats the previous sample bit for bit while the force is non-zero (a frozen
    DAQ; a noisy live dynamometer never repeats exactly, while an idle one may read 0).
    """

    force_index: int | None
    hard_force_limit_n: float
    stale_samples: int
    bad_run: int = 0
    bad_in_period: int = 0
    nonfinite_total: int = 0
    stale_total: int = 0
    _last_seq: int | None = None
    _last_values: tuple[float, ...] | None = None

    def check(self, seq: int, values: tuple[float, ...]) -> str | None:
        """Return a fault reason, or None when the sample is acceptable."""
        finite = True
        for v in values:
            if v != v or v == math.inf or v == -math.inf:
                finite = False
                break
        stale = False
        if finite:
            if seq == self._last_seq:
                stale = True
            elif values == self._last_values and self.force_index is not None and values[self.force_index] != 0.0:
                stale = True
        self._last_seq = seq
        self._last_values = values
        if not finite or stale:
            self.bad_run += 1
            self.bad_in_period += 1
            if finite:
                self.stale_total += 1
            else:
                self.nonfinite_total += 1
            if self.bad_run > self.stale_samples:
                return "nan_sensor" if not finite else "stale_sensor"
            return None
        self.bad_run = 0
        if self.force_index is not None and abs(values[self.force_index]) > self.hard_force_limit_n:
            return "hard_force_limit"
        return None

    def end_period(self) -> int:
        bad, self.bad_in_period = self.bad_in_period, 0
        return bad


class Mode(enum.Enum):
    MANUAL = "MANUAL"  # open loop before automatic control
    AIRCUT = "AIRCUT"  # no load: idle feed, controller frozen
    AUTO = "AUTO"  # the adaptive law
    FALLBACK = "FALLBACK"  # degraded: conservative fixed law
    HOLD = "HOLD"  # fault: feed hold
    PAUSED = "PAUSED"  # the program disabled control: the backend's manual command, law frozen


@dataclass
class PeriodGuard:
    """Per-control-period decisions: air cut, tool breakage, feed limits, rate limit."""

    force_output: int | None
    feed_output: int | None
    air_cut_force_n: float
    engaged_force_n: float
    breakage_drop: float
    feed_min_mm_min: float
    feed_max_mm_min: float
    rate_v_per_period: float
    u_min_v: float
    u_max_v: float
    feed_per_volt_mm_min: float
    #: The feed measurement's relative uncertainty: the governor cuts the ceiling only for a feed
    #: over ``feed_max_mm_min × (1 + feed_max_tolerance)``, so that a reading jittered over the
    #: limit by the sampling (a feed programmed at exactly the limit) does not cut the feed.
    feed_max_tolerance: float = 0.0
    last_force_n: float = math.nan
    feed_ceiling_v: float = math.inf
    breakage_events: int = 0
    clamp_events: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Start the feed governor at the no-load command for the maximum feed: cutting force
        # only lowers the feed below it, and the ceiling then creeps up to where it belongs.
        self.feed_ceiling_v = min(self.u_max_v, self.feed_max_mm_min / self.feed_per_volt_mm_min)

    def breakage(self, y_phys: list[float]) -> bool:
        """A sudden force drop while engaged: the tool has broken.

        The force of the previous period must be at least ``engaged_force_n`` and this period's
        force below ``1 − breakage_drop`` of it. During a soft entry this applies as it does at
        the set point, but the force after a breakage decays with the cutting dynamics, over
        more than one period: the drop is caught on the period whose predecessor is still
        engaged, so a breakage is only recognised from a force a few times ``engaged_force_n``.
        Below that, the force falls under ``air_cut_force_n`` without an alarm and the loop
        takes it for an air cut: idle feed, controller frozen, never a faster feed, and the hard
        force limit still guards every sample.
        """
        if self.force_output is None:
            return False
        force = y_phys[self.force_output]
        prev, self.last_force_n = self.last_force_n, force
        if not (prev == prev and force == force):
            return False
        return prev >= self.engaged_force_n and force < (1.0 - self.breakage_drop) * prev

    def air_cut(self, y_phys: list[float]) -> bool:
        if self.force_output is None or self.air_cut_force_n <= 0:
            return False
        force = y_phys[self.force_output]
        return force == force and force < self.air_cut_force_n

    def idle_command_v(self, idle_feed_mm_min: float) -> float:
        return min(max(idle_feed_mm_min / self.feed_per_volt_mm_min, self.u_min_v), self.u_max_v)

    def governor(self, y_phys: list[float], u_prev_v: float) -> float:
        """Update the feed governor from this period's measured feed; return the command ceiling.

        The ceiling drops at once in proportion when the feed is over its maximum by more than
        the measurement's tolerance, holds inside the tolerance, and creeps back up while the
        feed is below the maximum with the command on the ceiling. It is computed before the law runs, so that the law can take
        it as its own input limit (anti-windup as at the drive's limit) and :meth:`limit` then
        rarely has to cut the law's command.
        """
        if self.feed_output is not None:
            feed = y_phys[self.feed_output]
            if feed == feed:
                if feed > self.feed_max_mm_min * (1.0 + self.feed_max_tolerance):
                    self.feed_ceiling_v = min(self.feed_ceiling_v, u_prev_v) * self.feed_max_mm_min / feed
                elif feed < self.feed_max_mm_min and u_prev_v >= self.feed_ceiling_v * (1.0 - 1e-9):
                    # Only a ceiling that holds the command creeps up (the load slows the feed
                    # below the no-load map); one the command is below stays where it is, so
                    # that an air cut at idle feed does not carry it to the drive's top before
                    # the loop starts.
                    gap_v = (self.feed_max_mm_min - feed) / self.feed_per_volt_mm_min
                    self.feed_ceiling_v = min(self.u_max_v, self.feed_ceiling_v + 0.2 * gap_v)
            return self.feed_ceiling_v
        return math.inf

    def limit(self, u_v: float, u_prev_v: float, y_phys: list[float], bad_samples: int) -> float:
        """Apply the rate limit, the feed limits (the ceiling of the last :meth:`governor` call)
        and the actuator range to a new command."""
        u = u_v
        if self.rate_v_per_period > 0:
            lo, hi = u_prev_v - self.rate_v_per_period, u_prev_v + self.rate_v_per_period
            if u < lo or u > hi:
                self._count("rate")
                u = min(max(u, lo), hi)
        if self.feed_output is not None:
            if u >= self.feed_ceiling_v and self.feed_ceiling_v < self.u_max_v:
                # The governor holds the command (a law that took the ceiling as its limit
                # sits exactly on it; another one is cut down to it).
                self._count("feed_max")
                u = self.feed_ceiling_v
            floor_v = self.feed_min_mm_min / self.feed_per_volt_mm_min
            if u < floor_v:
                self._count("feed_min")
                u = floor_v
        if bad_samples and u > u_prev_v:
            # The window held bad samples: never speed up on doubtful data.
            self._count("bad_window")
            u = u_prev_v
        if u < self.u_min_v or u > self.u_max_v:
            self._count("actuator")
            u = min(max(u, self.u_min_v), self.u_max_v)
        return u

    def _count(self, key: str) -> None:
        self.clamp_events[key] = self.clamp_events.get(key, 0) + 1
