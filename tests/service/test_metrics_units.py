"""The loop recorders, the process-gain estimate and the exporter's collector, without a real-time run."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from arsc_rt.config import load_checked
from arsc_rt.runtime.clock import Clock
from arsc_rt.runtime.engine import Job
from arsc_rt.runtime.loopstats import MARGIN, LoopRecorder
from arsc_rt.runtime.realtime import RealtimeRunner
from arsc_rt.runtime.sampler import SamplerLoop
from arsc_rt.runtime.tasks import ExecStats, RateLimitedLog
from arsc_rt.service.metrics import MetricsExporter, static_process_gain
from arsc_rt.service.metricsdata import TaskStats

ROOT = Path(__file__).resolve().parents[2]
JOB = ROOT / "configs" / "end_milling_al2024.yaml"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_drains_return_every_cycle_once_with_its_period(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rec = LoopRecorder("t", capacity=256)
    reader = rec.reader()
    starts = np.cumsum(rng.uniform(0.001, 0.004, 900))
    execs = rng.uniform(1e-5, 1e-3, 900)
    got_p, got_e = [], []
    i = 0
    while i < starts.size:
        k = int(rng.integers(0, 256 - MARGIN))  # never further behind than the ring allows
        for s, e in zip(starts[i : i + k], execs[i : i + k]):
            rec.record(float(s), float(e))
        i += k
        periods, exec_s, _, _ = reader.drain()
        got_p.append(periods)
        got_e.append(exec_s)
    assert reader.dropped == 0
    np.testing.assert_array_equal(np.concatenate(got_e), execs)
    np.testing.assert_allclose(np.concatenate(got_p), np.diff(starts))
    rec.close()


def test_a_reader_too_far_behind_counts_what_it_lost() -> None:
    rec = LoopRecorder("t", capacity=128)
    for j in range(300):
        rec.record(j * 0.01, 1e-4, 0.0)
    reader = rec.reader()
    periods, exec_s, _, start = reader.drain()
    assert exec_s.size == 128 - MARGIN and reader.dropped == 300 - (128 - MARGIN)
    np.testing.assert_allclose(start, np.arange(300 - exec_s.size, 300) * 0.01)
    assert periods.size == exec_s.size - 1  # no period across the gap
    rec.close()


def test_a_shared_recorder_is_read_through_another_mapping() -> None:
    writer = LoopRecorder.shared("sampler", capacity=256)
    assert writer.shm_name is not None
    other = LoopRecorder.attach("sampler", writer.shm_name, capacity=256)
    other.record(1.0, 2e-4, 3e-5)
    other.record(1.0025, 1e-4, 5e-5)
    periods, exec_s, late, _ = writer.reader().drain()
    np.testing.assert_allclose(periods, [0.0025])
    np.testing.assert_allclose(exec_s, [2e-4, 1e-4])
    np.testing.assert_allclose(late, [3e-5, 5e-5])
    other.close()
    writer.close()


@pytest.mark.parametrize("phi,b0,b1,bv", [(0.5, 0.05, 0.15, 0.8), (0.8, 0.0, 0.03, 0.3), (0.0, 0.4, 0.0, 0.1)])
def test_the_process_gain_is_the_steady_force_per_feed(phi: float, b0: float, b1: float, bv: float) -> None:
    cfg, _ = load_checked(JOB)
    # n = 1, m = 1, outputs (force, feed): force(t) = phi force(t-1) + b0 u(t-1) + b1 u(t-2),
    # feed(t) = 0.3 feed(t-1) + bv u(t-2). Steady state: force = (b0 + b1) / (1 - phi) u, feed = bv / 0.7 u.
    theta = [[phi, 0.0, b0, b1], [0.0, 0.3, 0.0, bv]]
    sf, sv = cfg.measurement.outputs[0].scale, cfg.measurement.outputs[1].scale
    want = (b0 + b1) / (1 - phi) * sf / (bv / 0.7 * sv)
    assert static_process_gain(np.ravel(theta), cfg) == pytest.approx(want, rel=1e-12)
    assert static_process_gain([1.0, 2.0], cfg) is None  # not this model's shape


def test_the_preset_model_gives_the_bench_process_gain_at_its_depth() -> None:
    """The shipped model, learned on the bench: its gain is the bench's coefficient × the learning depth."""
    cfg, _ = load_checked(JOB)
    gain = static_process_gain(np.ravel(cfg.model.theta0), cfg)
    coefficient = cfg.backend.sim.cutting.coefficient
    depth = cfg.backend.sim.depth_profile[0][1]
    assert gain == pytest.approx(coefficient * depth, rel=0.3)


class StallingClock(Clock):
    """A virtual clock whose sleep overshoots by ``stall_s`` once, at ``at_s``."""

    def __init__(self, at_s: float, stall_s: float) -> None:
        self.t, self.at_s, self.stall_s = 0.0, at_s, stall_s

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline_s: float) -> None:
        self.t = max(self.t, deadline_s)
        if self.at_s is not None and self.t >= self.at_s:
            self.t, self.at_s = self.t + self.stall_s, None


class CountingSampler:
    def __init__(self, clock: StallingClock) -> None:
        self.clock = clock
        self.loop: SamplerLoop | None = None
        self.ticks: list[float] = []
        self.last_tick_s = 0.0
        self.spc = 1  # samples per control period
        self.fault = None
        self.late_log = RateLimitedLog("late_command", task="sampler")

    def tick(self) -> None:
        self.ticks.append(self.clock.t)
        if len(self.ticks) >= 400 and self.loop is not None:
            self.loop.stop.set()


def exporter() -> tuple[MetricsExporter, CollectorRegistry]:
    cfg, raw = load_checked(JOB, ["metrics.enabled=true", "timing.sampler=thread", "metrics.labels.machine=m1"])
    job = Job(cfg, raw, None)
    m = MetricsExporter(cfg.metrics, job, RealtimeRunner(job))
    reg = CollectorRegistry(auto_describe=False)
    reg.register(m)
    return m, reg


def test_histogram_buckets_are_cumulative_and_hold_every_value() -> None:
    m, reg = exporter()
    rec = m.tasks[0].rec
    lateness = [0.0, 1e-5, 1.5e-5, 3e-3, 0.2]
    for j, late in enumerate(lateness):
        rec.record(j * 0.0025, 1e-4 * (j + 1), late)
    fams = {f.name: f for f in text_string_to_metric_families(generate_latest(reg).decode())}
    late = {
        s.labels["le"]: s.value
        for s in fams["arsc_sampler_wake_lateness_seconds"].samples
        if s.name.endswith("_bucket")
    }
    assert late["1e-05"] == 2 and late["2e-05"] == 3 and late["0.005"] == 4 and late["+Inf"] == 5
    execs = {
        s.labels["le"]: s.value
        for s in fams["arsc_task_execution_seconds"].samples
        if s.name.endswith("_bucket") and s.labels["task"] == "sampler"
    }
    assert execs["0.0001"] == 1 and execs["0.0002"] == 2 and execs["0.0005"] == 5
    skipped = [s.value for s in fams["arsc_overruns"].samples if s.labels["task"] == "sampler"]
    assert skipped == [int(0.2 // 0.0025) + 1]  # the 3 ms wake skipped one period, the 0.2 s one 80
    m.close()


def test_the_dashboard_shows_only_exported_metrics() -> None:
    m, reg = exporter()
    families = {f.name for f in text_string_to_metric_families(generate_latest(reg).decode())}
    m.close()
    dash = json.loads((ROOT / "docs" / "grafana" / "arsc-rt.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]
    used = {name for e in exprs for name in re.findall(r"\barsc_[a-z_]+", e)}
    family = {name: re.sub(r"_(total|bucket|count|sum)$", "", name) for name in used}
    assert used and set(family.values()) <= families, set(family.values()) - families
    names = {v["name"] for v in dash["templating"]["list"]}
    assert {"machine", "job"} <= names


def test_named_counters_are_read_through_another_mapping() -> None:
    writer = LoopRecorder.shared("sampler", capacity=256)
    assert writer.shm_name is not None
    child = LoopRecorder.attach("sampler", writer.shm_name, capacity=256)
    assert writer.counters() == {}
    child.publish({"frames": 10, "crc_errors": 0, "port": "/dev/pts/3"})  # a string is not a counter
    assert writer.counters() == {"frames": 10.0, "crc_errors": 0.0}
    child.publish({"frames": 25, "crc_errors": 2})
    assert writer.counters() == {"frames": 25.0, "crc_errors": 2.0}
    child.publish({"frames": 26, "crc_errors": 2, "reconnects": 1})  # a new name
    assert writer.counters() == {"frames": 26.0, "crc_errors": 2.0, "reconnects": 1.0}
    child.close()
    writer.close()


@pytest.mark.parametrize("at_s,stall_s", [(0.1, 0.0111), (0.3, 0.0026), (0.05, 0.1)])
def test_the_sampler_loop_records_every_tick_with_its_lateness(at_s: float, stall_s: float) -> None:
    """On a virtual clock that stalls once: one record per tick; the recorded lateness gives the loop's overruns."""
    period = 0.0025
    clock = StallingClock(at_s, stall_s)
    sampler = CountingSampler(clock)
    loop = SamplerLoop(sampler, clock, period, on_boundary=lambda b: None)  # type: ignore[arg-type]
    sampler.loop = loop
    loop.recorder = LoopRecorder("sampler", capacity=1024)
    stats = TaskStats("sampler", loop.recorder, period)
    loop.run()
    stats.drain()
    summary = loop.stats.summary()
    assert loop.recorder.count == summary["sample_ticks"] == len(sampler.ticks)
    assert stats.skipped == summary["sample_overruns"] > 0
    assert int(stats.late.counts.sum()) == summary["sample_ticks"]
    assert stats.period.sum == pytest.approx(sampler.ticks[-1] - sampler.ticks[0])
    loop.recorder.close()


def test_exec_stats_record_each_run_for_the_metrics() -> None:
    stats = ExecStats(0.01, "estimator")
    stats.add(0.001)  # not recorded: no recorder
    stats.recorder = LoopRecorder("estimator", capacity=256)
    for s in (0.002, 0.02, 0.003):
        stats.add(s)
    _, exec_s, _, _ = stats.recorder.reader().drain()
    np.testing.assert_allclose(exec_s, [0.002, 0.02, 0.003])
    assert stats.overruns == 1 and len(stats.times_s) == 4
    stats.recorder.close()


def test_the_shop_supervisors_values_reach_the_gauges_and_counters() -> None:
    from types import SimpleNamespace

    from arsc_rt.service.metrics import LawProvider, ShopAttributes

    m, reg = exporter()
    shop = SimpleNamespace(
        reaction_counts={"alarm": 2, "feed_hold": 1}, process_gain=float("nan"), wear_fraction=0.42, tool=7
    )
    m.provider = ShopAttributes(shop, fallback=LawProvider(m.job))  # how the supervision is wired
    fams = {f.name: f for f in text_string_to_metric_families(generate_latest(reg).decode())}
    assert {s.labels["kind"]: s.value for s in fams["arsc_reactions"].samples} == {"alarm": 2.0, "feed_hold": 1.0}
    assert [s.value for s in fams["arsc_wear_ratio"].samples] == [0.42]
    assert [s.value for s in fams["arsc_tool_number"].samples] == [7.0]
    law_gain = static_process_gain(m.job.law.theta(), m.job.cfg)
    assert [s.value for s in fams["arsc_process_gain_newtons_per_mm_per_minute"].samples] == [law_gain]
    shop.process_gain, shop.wear_fraction = 0.061, float("nan")  # the supervisor's estimate replaces the law's
    fams = {f.name: f for f in text_string_to_metric_families(generate_latest(reg).decode())}
    assert [s.value for s in fams["arsc_process_gain_newtons_per_mm_per_minute"].samples] == [0.061]
    assert fams["arsc_wear_ratio"].samples == []
    m.close()
