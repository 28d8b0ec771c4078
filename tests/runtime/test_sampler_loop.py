"""The sampler loop on absolute deadlines: skip ahead by whole periods, never burst."""

from __future__ import annotations

from arsc_rt.runtime.clock import Clock
from arsc_rt.runtime.sampler import SamplerLoop
from arsc_rt.runtime.tasks import RateLimitedLog


class StallingClock(Clock):
    """A virtual clock whose sleep overshoots by ``stall_s`` once, at ``at_s``."""

    def __init__(self, at_s: float, stall_s: float) -> None:
        self.t = 0.0
        self.at_s, self.stall_s = at_s, stall_s

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline_s: float) -> None:
        self.t = max(self.t, deadline_s)
        if self.at_s is not None and self.t >= self.at_s:
            self.t += self.stall_s
            self.at_s = None


class CountingSampler:
    def __init__(self, clock: StallingClock, loop_box: list) -> None:
        self.clock, self.loop_box = clock, loop_box
        self.ticks: list[float] = []
        self.last_tick_s = 0.0
        self.spc = 1
        self.late_log = RateLimitedLog("overrun", task="test")

    def tick(self):
        self.ticks.append(self.clock.t)
        if len(self.ticks) >= 400:
            self.loop_box[0].stop.set()
        return None


def test_an_overrun_skips_whole_periods_and_never_bursts():
    period = 0.0025
    clock = StallingClock(at_s=0.1, stall_s=0.0111)  # 4.44 periods late once
    box: list = []
    sampler = CountingSampler(clock, box)
    loop = SamplerLoop(sampler, clock, period, on_boundary=lambda b: None)  # type: ignore[arg-type]
    box.append(loop)
    loop.run()
    s = loop.stats.summary()
    assert s["sample_overruns"] == 4
    gaps = [b - a for a, b in zip(sampler.ticks, sampler.ticks[1:])]
    # After the stall the next tick is on the next whole-period deadline: no catch-up burst.
    assert min(gaps) >= period * 0.5
    assert s["sample_jitter_max_us"] >= 11000
    # Deadlines stay on the original grid.
    late = [t for t in sampler.ticks if t > 0.12]
    assert all(abs((t / period) - round(t / period)) < 1e-6 for t in late)
