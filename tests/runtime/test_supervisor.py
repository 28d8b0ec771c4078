"""Supervisor policies on the virtual clock, the RT fallback, and --set aliases."""

from __future__ import annotations

import os

import pytest
from structlog.testing import capture_logs

from arsc_rt.runtime import build
from arsc_rt.runtime import scheduling as rt
from arsc_rt.runtime.engine import Job
from arsc_rt.runtime.realtime import RealtimeRunner
from arsc_rt.runtime.supervisor import PeriodGuard
from tests.conftest import CUTTING, load


def run(*overrides: str, **kw) -> tuple[Job, dict]:
    cfg, raw = load(CUTTING, *overrides)
    job = Job(cfg, raw, None, **kw)
    return job, job.run_virtual()


def test_rate_limit_bounds_every_command_step():
    rate = 2.0  # V/s → 0.3 V per 150 ms period
    job, s = run(f"actuator.rate_v_per_s={rate}", "run.duration_s=20")
    us = [r.u for r in job.rows]
    steps = [abs(b - a) for a, b in zip(us, us[1:])]
    assert max(steps) <= rate * job.control_period_s + 1e-9
    assert s["supervisor_clamps"].get("rate", 0) > 0


def test_feed_max_override_never_lets_the_feed_run_past_it():
    job, s = run("limits.feed_max_mm_min=1200")
    feeds = [r.feed_mm_min for r in job.rows]
    settled = [r.feed_mm_min for r in job.rows if r.t_s > 3]
    assert s["supervisor_clamps"].get("feed_max", 0) > 0
    # The governor acts on the measured feed, one period late: the start-up transient may
    # pass the limit briefly (the drive's own limit is the hard one); after it, within 10 %.
    assert max(settled) <= 1200 * 1.1
    assert max(feeds) <= 1200 * 1.35
    # Capped feed means a longer job than the unconstrained 61.5 s.
    assert s["machining_time_s"] > 65


def _guard(tolerance: float, **changes: float) -> PeriodGuard:
    settings = {
        "feed_max_mm_min": 3600.0,
        "u_max_v": 1.0,
        "feed_per_volt_mm_min": 3600.0,
        "feed_max_tolerance": tolerance,
        **changes,
    }
    return PeriodGuard(
        force_output=0,
        feed_output=1,
        air_cut_force_n=10.0,
        engaged_force_n=50.0,
        breakage_drop=0.6,
        feed_min_mm_min=0.0,
        rate_v_per_period=0.0,
        u_min_v=0.0,
        **settings,
    )


@pytest.mark.parametrize("over", [0.002, 0.006, 0.015, 0.03])
def test_the_feed_governor_ignores_a_reading_over_the_maximum_within_its_tolerance(over):
    """A feed programmed at exactly the maximum reads a little over it now and then (the slope's
    sampling): inside the tolerance the ceiling holds; past it, it drops in proportion."""
    tolerance = 2.0 / 60  # the default at 400 Hz and 0.15 s
    guard = _guard(tolerance)
    for _ in range(20):
        assert guard.governor([150.0, 3600.0 * (1 + over)], 1.0) == 1.0
        assert guard.limit(1.0, 1.0, [150.0, 3600.0 * (1 + over)], 0) == 1.0
    assert "feed_max" not in guard.clamp_events
    # A real over-speed, past the tolerance: the ceiling drops at once to the maximum's share.
    for feed in (3600.0 * (1 + tolerance) * 1.01, 4000.0, 7200.0):
        guard = _guard(tolerance)
        assert guard.governor([150.0, feed], 1.0) == pytest.approx(3600.0 / feed)
        assert guard.limit(1.0, 1.0, [150.0, feed], 0) == pytest.approx(3600.0 / feed)
    # Without a tolerance any reading over the maximum cuts the ceiling (the old strict rule).
    strict = _guard(0.0)
    assert strict.governor([150.0, 3600.0 * (1 + over)], 1.0) == pytest.approx(1 / (1 + over))


def test_the_feed_governor_ceiling_creeps_up_only_while_it_holds_the_command():
    """An air cut at idle feed (command well below the ceiling, feed below the maximum) leaves the
    ceiling at the no-load command of the maximum feed, so the loop's first inputs after the entry
    cannot run the feed past it; a ceiling that holds the command under load creeps up."""
    guard = _guard(0.0, feed_max_mm_min=1200.0, u_max_v=10.0, feed_per_volt_mm_min=450.0)
    start = guard.feed_ceiling_v
    assert start == pytest.approx(1200.0 / 450.0)
    for _ in range(50):  # the air cut: 600 mm/min at 1.33 V
        assert guard.governor([2.0, 600.0], 600.0 / 450.0) == pytest.approx(start)
    # Cutting slows the feed to 1000 mm/min with the command on the ceiling: it creeps up.
    up = guard.governor([150.0, 1000.0], start)
    assert start < up < 10.0 and up == pytest.approx(start + 0.2 * 200.0 / 450.0)


def test_the_feed_governor_tolerance_is_the_feed_slopes_resolution_unless_set():
    cfg, _ = load(CUTTING)
    spc = round(cfg.control.period_s * 400.0)
    assert build.feed_max_tolerance(cfg, spc) == pytest.approx(2.0 / spc)
    cfg, _ = load(CUTTING, "limits.feed_max_tolerance_pct=0.5")
    assert build.feed_max_tolerance(cfg, spc) == pytest.approx(0.005)
    job, _ = run("run.duration_s=1")
    assert job.period_guard.feed_max_tolerance == pytest.approx(2.0 / job.spc)


def test_degraded_gain_health_switches_to_the_conservative_law_and_logs_it():
    # An acceptance bound no gain set can meet: every on-line update is rejected.
    cfg, raw = load(CUTTING, "run.duration_s=20", "safety.degraded=fixed_law", "safety.degraded_after=5")
    job = Job(cfg, raw, None)
    job.law.servo.policy = type(job.law.servo.policy)(max_gain=1e-3)
    with capture_logs() as events:
        s = job.run_virtual()
    # The one accepted set is the initial design, made before the bound was tightened.
    assert s["gain_updates_rejected"] >= 5 and s["gain_updates_accepted"] == 1
    assert any(e["event"] == "gain_health_degraded" and e["action"] == "fixed_law" for e in events)
    assert "FALLBACK" in {r.mode for r in job.rows}
    assert len([e for e in events if e["event"] == "gain_rejected"]) == s["gain_updates_rejected"]
    assert s["all_finite"] and s["final_state"] == "FINALIZED"


def test_hold_gains_keeps_the_last_good_gains():
    cfg, raw = load(CUTTING, "run.duration_s=10")
    job = Job(cfg, raw, None)
    initial = list(job.law.gains())
    job.law.servo.policy = type(job.law.servo.policy)(max_gain=1e-3)
    s = job.run_virtual()
    assert job.law.gains() == initial  # never replaced by a rejected set
    # No fallback law (hold_gains): ARSC drives with the initial gains throughout. Frozen at the
    # starting depth's design they need not hold the loop over the whole depth range; if they do
    # not, the supervisor stops the job with feed hold, never a faster feed.
    modes = [r.mode for r in job.rows]
    assert "FALLBACK" not in modes
    if s["final_state"] == "FAULT":
        assert s["last_command_v"] == s["safe_command_v"]
        assert all(m == "HOLD" for m in modes[modes.index("HOLD") :])
    else:
        assert set(modes) <= {"AIRCUT", "AUTO"}


def test_transfer_into_automatic_is_bumpless():
    job, _ = run("run.duration_s=3")
    i = next(k for k, r in enumerate(job.rows) if r.mode == "AUTO")
    idle = job.rows[i - 1].u
    # The first automatic command continues from the idle command instead of jumping to the
    # value the servo states (η = 0) would give.
    assert abs(job.rows[i].u - idle) < 0.35 * idle + 1.0


def test_sched_fifo_refused_falls_back_with_one_warning(monkeypatch):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert rt.set_fifo(50)[0] is False
    cfg, raw = load(CUTTING, "run.duration_s=1")
    job = Job(cfg, raw, None)
    with capture_logs() as events:
        s = RealtimeRunner(job, duration_s=1.0).run()
    warnings = [e for e in events if e["event"] == "realtime_unavailable"]
    assert len(warnings) == 1 and "not permitted" in " ".join(warnings[0]["problems"])
    assert s["final_state"] == "FINALIZED" and s["control_steps"] >= 6
    assert s["realtime_unavailable"]


def test_set_aliases_reach_the_backend_sections():
    cfg, _ = load(CUTTING, "sim.noise_pct=3", "sim.seed=9")
    assert cfg.backend.sim.noise_pct == 3 and cfg.backend.sim.seed == 9


def test_entry_ramp_leads_the_reference_from_the_entry_force_to_the_set_point():
    job, s = run("setpoint.entry_ramp_s=1.5", "run.duration_s=8")
    auto = [r for r in job.rows if r.mode == "AUTO"]
    first = auto[0]
    # The first closed-loop step tracks what was measured at the entry, not the full set point.
    assert first.reference == first.output < 0.5 * 150.0
    ramp = [r.reference for r in auto if r.t_s < first.t_s + 1.5 - 1e-9]
    assert len(ramp) == 10
    assert all(b > a for a, b in zip(ramp, ramp[1:]))
    assert all(r.reference == 150.0 for r in auto if r.t_s >= first.t_s + 1.5 - 1e-9)
    plain, _ = run("run.duration_s=8", "setpoint.entry_ramp_s=0")
    assert next(r for r in plain.rows if r.mode == "AUTO").reference == 150.0
    assert s["final_state"] == "FINALIZED"
