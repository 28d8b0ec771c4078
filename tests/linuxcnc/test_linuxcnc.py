"""arsc-rt as the HAL component of a real LinuxCNC (linuxcnc-uspace) driving motion.adaptive-feed.

Every test starts the headless test mill of configs/linuxcnc (trivkins XYZ, 1 ms servo
thread) with forcesim.py as its force sensor and the commissioned job
configs/linuxcnc_mill.yaml, runs a G-code program through run_job.py and reads back the
daemon's record and the servo-rate HAL trace (halsampler on trace.hal's sampler). Timing is
measured in HAL servo periods, not in Python. One LinuxCNC per host: run_machine holds a lock.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from tests.linuxcnc.machine import SERVO_PERIOD_S, first_index, program, run_machine

pytestmark = pytest.mark.usefixtures("linuxcnc_ok")

#: The seed job's depth profile (0.2 -> 1.0 -> 0.2 mm), compressed onto a 300 mm pass (the depth
#: changes 3.3 times faster along the path than in the seed job, whose 1000 mm pass takes a
#: minute: bench/bench_linuxcnc.py runs that one against the acceptance bars).
SHORT_PROFILE = "0,0.2 150,1.0 300,0.2"


def rows(run) -> list[dict[str, str]]:
    with open(run.run_dir / "steps.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_a_gcode_job_under_linuxcnc_regulates_the_force_through_adaptive_feed(tmp_path):
    run = run_machine(
        tmp_path,
        program=program("M64 P0", "M52 P1", "G1 X300 F3600", "M63 P0"),
        sim={"DEPTH_PROFILE": SHORT_PROFILE, "SEED": 3},
        job_edits={"run.settle_s": 6.0},
        timeout_s=60,
    )
    assert run.returncode == 0, run.output[-2000:]
    assert run.result["end"] == "idle"
    summary = run.summary()
    assert summary["final_state"] == "FINALIZED", summary.get("fault")
    assert summary["backend"] == "linuxcnc"
    assert len(rows(run)) > 60
    # Force regulation after the soft entry, over the whole (compressed) depth change.
    assert summary["error_samples"] > 40
    print(
        f"compressed seed job: error after settle max {summary['error_max_pct']:.1f} %, "
        f"rms {summary['error_rms_pct']:.2f} %"
    )
    assert summary["error_rms_pct"] <= 5.0, summary
    assert summary["error_max_pct"] <= 20.0, summary
    # M52 P1 was active: on the pass, motion's velocity is adaptive-feed x F (60 mm/s).
    vel, af, x = run.column("vel"), run.column("adaptive_feed"), run.column("x")
    cut = (x > 20) & (x < 280)
    assert cut.sum() > 2000
    assert 0.05 < np.median(af[cut]) < 0.95
    steady = cut & (np.abs(np.gradient(vel)) < 1e-3)
    assert np.allclose(vel[steady], 60.0 * af[steady], rtol=0.02, atol=0.05)
    # The feed follows the depth: slowest at the deepest point.
    deep, shallow = (x > 140) & (x < 160), (x > 20) & (x < 40)
    assert vel[deep].mean() < 0.5 * vel[shallow].mean()


def test_sigkill_of_the_daemon_mid_cut_stops_the_motion_in_hal_within_50_ms(tmp_path):
    run = run_machine(
        tmp_path,
        program=program("M64 P0", "M52 P1", "G1 X300 F3600", "M63 P0"),
        sim={"DEPTH_PROFILE": "0,0.2 300,0.2"},
        kill_daemon_at_x=120.0,
        timeout_s=45,
    )
    assert run.daemon_pid is not None, run.notes
    assert run.result["end"] == "held"  # run_job saw the fallback take the feed
    vel, hb, ok, af = run.column("vel"), run.column("heartbeat"), run.column("watchdog_ok"), run.column("adaptive_feed")
    drop = first_index(np.diff(ok) < 0)
    assert drop is not None, "the watchdog never dropped"
    assert vel[drop] > 10.0  # mid-cut, moving
    last_beat = np.nonzero(np.diff(hb[: drop + 1]) != 0)[0][-1] + 1
    stop = first_index(vel <= 1e-6, drop)
    assert stop is not None
    assert np.all(af[drop + 1 : stop + 1] == 0.0)
    stop_ms = (stop - last_beat) * SERVO_PERIOD_S * 1e3
    (tmp_path / "figures.json").write_text(json.dumps({"stop_ms": stop_ms}))
    print(
        f"SIGKILL: last heartbeat -> velocity 0 in {stop_ms:.0f} ms (watchdog drop after "
        f"{(drop - last_beat) * SERVO_PERIOD_S * 1e3:.0f} ms)"
    )
    assert stop_ms <= 50.0
    # ... and it stays stopped.
    assert np.all(vel[stop:] <= 1e-6)


def longest_constant_run(values: np.ndarray) -> int:
    """The most consecutive samples over which ``values`` did not change."""
    edges = np.nonzero(np.diff(values) != 0)[0]
    bounds = np.concatenate(([-1], edges, [len(values) - 1]))
    return int(np.diff(bounds).max())


def test_a_late_servo_thread_catching_up_does_not_trip_the_fallback(tmp_path):
    # rtapi_app (its servo thread with it) is stopped for 150 ms mid-cut while the daemon beats
    # on; resumed, the thread runs the missed periods back to back. In servo periods the
    # heartbeat then looks stopped for far more than the timeout (a watchdog that counts
    # periods drops), in wall time it never was: the fallback must keep the daemon's feed.
    run = run_machine(
        tmp_path,
        program=program("M64 P0", "M52 P1", "G1 X200 F3600", "M63 P0"),
        sim={"DEPTH_PROFILE": "0,0.2 200,0.2"},
        stall_servo_at_x=100.0,
        stall_s=0.15,
        timeout_s=45,
    )
    assert not run.notes, run.notes
    dt_ms = run.column("dt_ns") * 1e-6
    late = int(np.argmax(dt_ms))
    burst = int(np.argmax(dt_ms[late + 1 :] > 0.5 * SERVO_PERIOD_S * 1e3))
    hb = run.column("heartbeat")
    unchanged = longest_constant_run(hb)
    print(
        f"servo stall: one period of {dt_ms[late]:.0f} ms, then {burst} periods back to back in "
        f"{dt_ms[late + 1 : late + 1 + burst].sum():.1f} ms; heartbeat unchanged for up to {unchanged} "
        f"periods; heartbeat age max {run.column('heartbeat_age').max() * 1e3:.1f} ms"
    )
    assert dt_ms[late] >= 100.0 and burst >= 50  # the stall happened and the thread caught up
    assert unchanged > 30  # 30 periods: a period-counting 30 ms watchdog would have dropped
    ok, active = run.column("watchdog_ok"), run.column("active")
    assert ok[late] == 1.0
    assert not np.any((np.diff(ok) < 0) & (active[:-1] == 1.0)), "the fallback took the feed"
    assert run.summary()["backend_stats"]["watchdog_trips"] == 0
    assert run.result["end"] == "idle"


def test_the_hard_force_limit_zeroes_adaptive_feed_on_the_same_sample(tmp_path):
    run = run_machine(
        tmp_path,
        program=program("M64 P0", "M52 P1", "G1 X300 F3600", "M63 P0"),
        sim={"DEPTH_PROFILE": "0,0.2 300,0.2", "SPIKE_AT_X": 100, "SPIKE_N": 400, "SPIKE_S": 0.05},
        timeout_s=45,
    )
    summary = run.summary()
    assert summary["final_state"] == "FAULT"
    fault = summary["fault"]
    assert fault["reason"] == "hard_force_limit", fault
    assert fault["force_n"] == pytest.approx(400.0)
    # In HAL: adaptive-feed is 0 within one sampling period (2.5 ms) of the force crossing the
    # limit: the daemon writes the hold in the same sample that read the force (the next sample
    # would come 2.5 ms later still).
    force, af = run.column("force"), run.column("adaptive_feed")
    cross = first_index(force > 300.0)
    zero = first_index(af == 0.0, cross)
    assert cross is not None and zero is not None
    assert af[cross - 1] > 0.0
    delay_ms = (zero - cross) * SERVO_PERIOD_S * 1e3
    print(f"hard limit: force > 300 N -> adaptive-feed 0 after {delay_ms:.0f} ms in HAL")
    assert delay_ms <= 2.5 + 2 * SERVO_PERIOD_S * 1e3


def test_m63_m62_switch_control_per_operation_and_m67_sets_the_force_set_point(tmp_path):
    body = (
        "M64 P0",
        "M52 P1",
        "G1 X200 F3600",
        "M63 P0",
        "G1 X270",  # control off: the programmed F
        "M62 P0",
        "M67 E0 Q120",
        "G1 X560",  # control on again, set point 120 N
        "M63 P0",
    )
    # The feed limit is the machine's (100 mm/s), over the programmed F: the feed governor, which
    # may cut a manual command on an over-speed reading, stays out of this test of the switching.
    run = run_machine(
        tmp_path,
        program=program(*body),
        sim={"DEPTH_PROFILE": "0,0.2 1000,0.2"},
        job_edits={"limits.feed_max_mm_min": 6000.0},
        timeout_s=60,
    )
    assert run.returncode == 0, run.output[-2000:]
    summary = run.summary()
    assert summary["final_state"] == "FINALIZED", summary.get("fault")
    assert "feed_max" not in summary["supervisor_clamps"]
    vel, x = run.column("vel"), run.column("x")
    # While disabled the daemon writes adaptive-feed 1: the programmed F3600 = 60 mm/s.
    off = (x > 215) & (x < 255)
    assert np.median(vel[off]) == pytest.approx(60.0, rel=0.01)
    on1, on2 = (x > 100) & (x < 190), (x > 440) & (x < 550)
    assert np.median(vel[on1]) < 55.0 and np.median(vel[on2]) < 55.0
    table = rows(run)
    modes = [r["mode"] for r in table]
    assert "PAUSED" in modes
    first_pause = modes.index("PAUSED")
    resumed = next(i for i in range(first_pause, len(modes)) if modes[i] == "AUTO")
    # The manual command from the period after the pause was seen (the command of the period in
    # flight was computed before it: the one-period computational delay; a late period on a
    # loaded host may add one more).
    paused = table[first_pause:resumed]
    assert len(paused) >= 5
    us = [float(r["u"]) for r in paused]
    assert 1.0 in us[:4], us
    first_manual = us.index(1.0)
    # The last PAUSED row may carry the re-entry command: the program's re-enable can land between
    # the row's mode and its command within one period.
    assert all(u == 1.0 for u in us[first_manual:-1]), us
    before = [r for r in table[:first_pause] if r["mode"] == "AUTO"]
    assert float(before[-1]["reference"]) == pytest.approx(150.0)
    after = [r for r in table[resumed:] if r["mode"] == "AUTO"]
    # Bumpless re-entry: the reference goes from the force at re-entry to the program's 120 N.
    tail_rows = after[len(after) // 2 :]
    assert all(float(r["reference"]) == pytest.approx(120.0) for r in tail_rows)
    # The force follows the program's set point: 120 N on the second operation.
    tail = np.array([float(r["output"]) for r in tail_rows])
    assert len(tail) > 10
    assert abs(tail.mean() - 120.0) < 0.03 * 120.0
    # On the same depth the force is proportional to the feed: the second operation runs at 120/150.
    assert np.median(vel[on2]) / np.median(vel[on1]) == pytest.approx(120.0 / 150.0, rel=0.05)


def test_a_learning_cut_on_linuxcnc_reproduces_the_shipped_model(tmp_path):
    """configs/linuxcnc_mill.yaml's model came from `arsc-rt tune` as the HAL component; a
    shorter learning cut on the same backend (40 periods) finds the same process gain."""
    import yaml

    from tests.linuxcnc.machine import CONFIG_DIR, JOB

    run = run_machine(
        tmp_path,
        job=CONFIG_DIR / "mill_source.yaml",
        mode="learn",
        program=(CONFIG_DIR / "learn.ngc").read_text(),
        sim={"DEPTH_PROFILE": "0,0.2 2000,0.2", "SEED": 5},
        display={"STOP_WHEN_GONE": "arsc"},
        job_edits={"commission.steps": 40},
        timeout_s=60,
    )
    assert run.run_dir.exists(), run.output[-2000:]
    text = run.run_dir.read_text()
    fit = yaml.safe_load("\n".join(line[2:] for line in text.splitlines() if line.startswith("# ")))["fit_quality"]
    learned = yaml.safe_load(text)["model"]
    shipped = yaml.safe_load(JOB.read_text())["model"]
    assert fit["cuts"][0]["r2"][0] > 0.9

    # The steady-state force per unit command, learned now and shipped: y = (I - sum A_i)^-1 sum B_j u.
    def gain(model):
        theta = np.asarray(model["theta0"], dtype=float)
        n_out = theta.shape[0]
        a = sum(theta[:, i * n_out : (i + 1) * n_out] for i in range(model["n"]))
        b = theta[:, model["n"] * n_out :].sum(axis=1)
        return float(np.linalg.solve(np.eye(n_out) - a, b)[0])

    print(
        f"learning cut: force gain {gain(learned):.3f} (shipped {gain(shipped):.3f}), R2 {fit['cuts'][0]['r2'][0]:.4f}"
    )
    assert gain(learned) == pytest.approx(gain(shipped), rel=0.2)
