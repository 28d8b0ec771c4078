"""Supervisor fault tests on the virtual clock: feed hold, never a faster feed."""

from __future__ import annotations

import json

import pytest
from structlog.testing import capture_logs

from arsc_rt.runtime.engine import Job
from tests.conftest import CUTTING, load

DT = 0.0025


def spied_job(*overrides: str, out=None, **kw) -> tuple[Job, list[tuple[int, float]]]:
    """A real job whose backend records (sample number, command) for every write."""
    cfg, raw = load(CUTTING, *overrides)
    job = Job(cfg, raw, out, **kw)
    writes: list[tuple[int, float]] = []
    real_write = job.backend._write

    def spy(command: tuple[float, ...]) -> None:
        plant = getattr(job.backend, "plant", None)
        writes.append((plant.k if plant is not None else -1, command[0]))
        real_write(command)

    job.backend._write = spy  # type: ignore[method-assign]
    return job, writes


def faults(*specs: str) -> str:
    return "backend.sim.faults=[" + ",".join(specs) + "]"


def test_force_spike_above_the_hard_limit_gives_the_safe_output_on_that_sample():
    job, writes = spied_job(faults("{kind: spike, at_s: 12.0, duration_s: 0.01, value: 400}"))
    s = job.run_virtual()
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "hard_force_limit"
    spike_sample = round(12.0 / DT)
    assert s["fault"]["sample"] == spike_sample
    # The first safe write after the run started is on the spike sample itself.
    after = [(k, u) for k, u in writes if k >= spike_sample]
    assert after[0] == (spike_sample, 0.0)
    assert s["last_command_v"] == s["safe_command_v"] == [0.0]


@pytest.mark.parametrize("kind,reason", [("nan", "nan_sensor"), ("stale", "stale_sensor")])
@pytest.mark.parametrize("k_limit", [8, 150])
def test_bad_sensor_gives_feed_hold_within_k_samples_and_never_a_faster_feed(kind, reason, k_limit):
    # With K = 150 (> one control period of 60 samples) boundaries fall inside the bad run,
    # so the "never faster on a window with bad samples" rule is exercised too.
    job, writes = spied_job(faults(f"{{kind: {kind}, at_s: 15.0, duration_s: 2.0}}"), f"safety.stale_samples={k_limit}")
    s = job.run_virtual()
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == reason
    first_bad = round(15.0 / DT)
    fault_sample = writes[-1][0]
    assert writes[-1][1] == 0.0  # feed hold
    assert first_bad <= fault_sample <= first_bad + k_limit
    # A command written at boundary k was computed one period earlier, at k - spc.
    computed_before = [u for k, u in writes if k - job.spc < first_bad]
    computed_on_bad_data = [u for k, u in writes[:-1] if k - job.spc >= first_bad]
    assert all(u <= computed_before[-1] for u in computed_on_bad_data)
    if k_limit > job.spc:
        assert computed_on_bad_data, "the test must cover a boundary inside the bad run"


def test_a_late_gain_task_leaves_the_input_task_on_time_with_the_previous_gains():
    # Every gain job "takes" 0.4 s of virtual time: beyond its 50 ms budget and 2 periods late.
    job, _ = spied_job("run.duration_s=30", gain_cost_s=lambda gain_job: 0.4)
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    assert s["late_commands"] == 0  # the input went out at every boundary
    assert s["gain_overruns"] == s["gain_runs"] > 100
    # The late results still arrive (and are judged); in between the previous set is used,
    # and regulation still holds.
    assert s["gain_updates_accepted"] > 100
    assert s["error_max_pct"] <= 15.0


def test_air_cut_and_re_entry_overshoot_at_most_30_pct():
    profile = "backend.sim.depth_profile=[[0,0.5],[300,0.5],[300.01,0.0],[420,0.0],[420.01,0.5],[1000,0.5]]"
    job, _ = spied_job(profile)
    with capture_logs() as events:
        s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    modes = [r.mode for r in job.rows]
    first_air = next(i for i, r in enumerate(job.rows) if r.mode == "AIRCUT" and r.t_s > 5)
    re_entry = next(i for i in range(first_air, len(modes)) if modes[i] == "AUTO")
    assert any(e["event"] == "mode_change" and e["new"] == "AIRCUT" for e in events)
    # During the air cut the idle feed is commanded and the integrator does not wind up.
    idle_v = job.cfg.safety.idle_feed_mm_min / job.cfg.actuator.feed_per_volt_mm_min
    assert all(abs(r.u - idle_v) < 1e-9 for r in job.rows[first_air + 1 : re_entry])
    peak = max(r.output for r in job.rows[re_entry : re_entry + 40])
    assert peak <= 1.3 * 150.0, peak


def test_tool_breakage_gives_feed_hold_and_an_alarm():
    job, writes = spied_job(faults("{kind: breakage, at_s: 20.0, value: 0.05}"))
    with capture_logs() as events:
        s = job.run_virtual()
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "tool_breakage"
    assert s["tool_breakage_events"] == 1
    assert [e for e in events if e["event"] == "alarm"][0]["kind"] == "tool_breakage"
    assert writes[-1][1] == 0.0 and s["last_command_v"] == [0.0]
    # Hold within one control period of the drop (plus the sample that carried the request).
    assert writes[-1][0] <= round(20.0 / DT) + 2 * job.spc + 1


def test_backend_disconnect_mid_run_is_one_fault_event_and_an_intact_record(tmp_path):
    from arsc_rt.service.record import read_steps

    job, writes = spied_job(faults("{kind: disconnect, at_s: 8.0}"), out=tmp_path)
    with capture_logs() as events:
        s = job.run_virtual()
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "backend_error"
    assert len([e for e in events if e["event"] == "fault"]) == 1
    header, rows = read_steps(tmp_path / "steps.csv")
    assert rows and rows[-1]["mode"] == "HOLD"
    assert json.loads((tmp_path / "summary.json").read_text())["final_state"] == "FAULT"
    assert s["last_command_v"] == [0.0]


def test_lifecycle_transitions_are_logged():
    job, _ = spied_job("run.duration_s=2")
    with capture_logs() as events:
        s = job.run_virtual()
    changes = [(e["old"], e["new"]) for e in events if e["event"] == "state_change"]
    assert changes == [("UNCONFIGURED", "INACTIVE"), ("INACTIVE", "ACTIVE"), ("ACTIVE", "FINALIZED")]
    assert s["state_history"][-1][1] == "FINALIZED"


#: A soft entry for the tests of a breakage during it (the preset's pole case 1 has none).
SOFT = "setpoint.entry_ramp_s=8"


def _soft_entry_rows():
    """The fault-free soft entry of the job: the closed-loop rows whose reference is still ramping."""
    cfg, raw = load(CUTTING, "run.duration_s=12", SOFT)
    job = Job(cfg, raw, None)
    job.run_virtual()
    setpoint = cfg.setpoint.value
    rows = [r for r in job.rows if r.mode == "AUTO" and r.reference < setpoint - 1e-9]
    assert rows, "the preset has no soft entry"
    return cfg, rows


def test_tool_breakage_during_the_soft_entry_once_engaged_gives_feed_hold():
    # Breakage detection does not wait for the end of the soft entry: a drop of breakage_drop_pct
    # within one period from an engaged force is a breakage. The force decays over about two
    # periods, so the period after the first drop must still be engaged: well over the level.
    cfg, rows = _soft_entry_rows()
    engaged = [r for r in rows if r.output >= 3.0 * cfg.safety.engaged_force_n]
    assert engaged, "the soft entry never passes the engaged force"
    at_s = engaged[0].t_s + 0.01
    job, writes = spied_job(faults(f"{{kind: breakage, at_s: {at_s}, value: 0.05}}"), "run.duration_s=12", SOFT)
    s = job.run_virtual()
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "tool_breakage"
    assert writes[-1][1] == 0.0
    hold = next(r for r in job.rows if r.mode == "HOLD")
    assert hold.reference < cfg.setpoint.value  # still inside the soft entry


def test_tool_breakage_before_the_tool_is_engaged_is_an_air_cut_at_idle_feed():
    # Below safety.engaged_force_n a force drop cannot be told from leaving the work piece: the
    # loop goes to the air-cut mode (controller frozen, idle feed), never to a faster feed, and
    # the hard force limit still guards every sample.
    cfg, rows = _soft_entry_rows()
    low = [r for r in rows if 2 * cfg.safety.air_cut_force_n <= r.output < cfg.safety.engaged_force_n]
    assert low, "the soft entry starts above the engaged force"
    at_s = low[0].t_s + 0.01
    job, _ = spied_job(faults(f"{{kind: breakage, at_s: {at_s}, value: 0.05}}"), "run.duration_s=12", SOFT)
    s = job.run_virtual()
    assert s["tool_breakage_events"] == 0 and s["final_state"] == "FINALIZED"
    after = [r for r in job.rows if r.t_s > at_s + 2 * job.control_period_s]
    idle_v = cfg.safety.idle_feed_mm_min / cfg.actuator.feed_per_volt_mm_min
    assert all(r.mode == "AIRCUT" for r in after)
    assert max(r.u for r in after) <= idle_v + 1e-9
