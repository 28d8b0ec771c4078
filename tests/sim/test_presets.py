"""The seeds' experiments on the simulated bench: force regulation and robot tracking."""

from __future__ import annotations

import math

import pytest

from arsc_rt.runtime.engine import Job
from tests.conftest import CUTTING, ROBOT, SEEDS, load


def simulate(path, *overrides, law="arsc", out=None):
    cfg, raw = load(path, *overrides)
    return Job(cfg, raw, out, law=law).run_virtual()


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_seed_cutting_scenario_meets_the_seed_claim(case):
    s = simulate(CUTTING, f"control.pole_case={case}")
    assert s["final_state"] == "FINALIZED" and s["finished_reason"] == "path_finished"
    assert s["backend"] == "sim" and s["all_finite"]
    # The seed's claim (≤ 10 % after the first 10 s of closed loop) and the rms bar.
    assert s["error_max_pct"] <= 10.0, s["error_max_pct"]
    assert s["error_rms_pct"] <= 3.0, s["error_rms_pct"]
    # No gain blow-up: every accepted gain set is bounded by the policy; none rejected here.
    assert s["max_abs_gain"] < 100.0
    assert s["gain_updates_rejected"] == 0
    assert s["gain_updates_accepted"] > 300


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_case3_meets_the_claim_with_other_noise_seeds(seed):
    """CASE 3 (0 and 0.2∠±68.8° ×3) is the fragile one: it is also checked on other noise."""
    s = simulate(CUTTING, "control.pole_case=3", f"sim.seed={seed}")
    assert s["final_state"] == "FINALIZED"
    assert s["error_max_pct"] <= 10.0, s["error_max_pct"]
    assert s["error_rms_pct"] <= 3.0, s["error_rms_pct"]


def test_case3_with_the_seeds_fixed_gains_is_refused_but_safe():
    """CASE 3 with the seeds' structure (eq. 32 fixed gains, n = 1, m = 0): refused, and safe.

    Its compensator is itself unstable (γ01 ≈ −1.6 at these poles), which a saturated drive
    turns into a limit cycle; the acceptance policy refuses every such gain set, so the job
    runs on the fallback law instead, with finite signals and u within 0..10 V.
    """
    src = CUTTING.parent / "sources" / "end_milling_al2024.yaml"
    truth_free = [
        "model.theta0=[[0.47, 0.16, 0.0], [-0.45, 0.55, 0.45]]",  # roughly the seeds' eq. 29 plant
        "control.pole_case=3",
    ]
    cfg, raw = load(src, *truth_free)
    job = Job(cfg, raw, None)
    s = job.run_virtual()
    assert s["all_finite"]
    assert 0.0 <= s["u_min_v"] and s["u_max_v"] <= 10.0
    assert "compensator unstable" in s["initial_design"]
    assert s["final_state"] == "FINALIZED"


def test_machining_time_is_35_pct_shorter_than_the_conservative_feed():
    from arsc_rt.compare import baseline_parameters

    cfg, _ = load(CUTTING)
    params = baseline_parameters(cfg)
    arsc = Job(cfg, None, None, law="arsc").run_virtual()
    const = Job(cfg, None, None, law="constant_feed", baseline=params).run_virtual()
    saved = 1 - arsc["machining_time_s"] / const["machining_time_s"]
    assert const["final_state"] == "FINALIZED"
    # The conservative feed keeps the force at or below the set point (+ noise) everywhere.
    assert const["peak_output"] <= 150.0 * 1.05
    assert saved >= 0.35, saved


def test_steps_csv_is_byte_identical_for_the_same_seed(tmp_path):
    simulate(CUTTING, "run.duration_s=15", out=tmp_path / "a")
    simulate(CUTTING, "run.duration_s=15", out=tmp_path / "b")
    simulate(CUTTING, "run.duration_s=15", "backend.sim.seed=2", out=tmp_path / "c")
    a = (tmp_path / "a" / "steps.csv").read_bytes()
    assert a == (tmp_path / "b" / "steps.csv").read_bytes()
    assert a != (tmp_path / "c" / "steps.csv").read_bytes()


def test_steps_csv_has_the_documented_columns(tmp_path):
    from arsc_rt.service.record import read_steps

    simulate(CUTTING, "run.duration_s=3", out=tmp_path)
    header, rows = read_steps(tmp_path / "steps.csv")
    for col in ("t_s", "reference", "output", "feed_mm_min", "u", "depth_mm", "gain_k", "theta0_mA1_0_1"):
        assert col in header
    assert len(rows) == 20 and all(math.isfinite(r["u"]) for r in rows)


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_robot_cases_stay_bounded(case):
    cfg, _ = load(ROBOT, f"control.pole_case={case}")
    s = Job(cfg).run_virtual()
    assert s["all_finite"] and s["final_state"] == "FINALIZED"
    assert cfg.actuator.min_v <= s["u_min_v"] and s["u_max_v"] <= cfg.actuator.max_v


def test_robot_case1_tracks_the_sinusoid():
    s = simulate(ROBOT, "control.pole_case=1")
    assert s["error_rms_pct"] <= 5.0, s["error_rms_pct"]


def test_robot_case3_tracks_with_adaptation():
    """001's robustness showcase: CASE 3 with the estimator on (issue: rms ≤ 5 % after 12 s)."""
    cfg, raw = load(ROBOT, "control.pole_case=3")
    job = Job(cfg, raw, None)
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED" and s["all_finite"]
    assert s["error_rms_pct"] <= 5.0, s["error_rms_pct"]
    assert s["error_max_pct"] <= 10.0, s["error_max_pct"]
    # It really adapts: the estimate leaves θ0 and follows the arm (input gain 0.245…0.484).
    moved = max(abs(a - b) for a, b in zip(job.law.theta(), cfg.model.theta0[0]))
    assert moved > 0.01, moved
    assert s["gain_updates_accepted"] > 600
    # A longer run does not drift away either.
    longer = simulate(ROBOT, "control.pole_case=3", "run.duration_s=120")
    assert longer["error_rms_pct"] <= 5.0, longer["error_rms_pct"]


def test_seeds_faithful_mode_finishes_safely():
    """Every parameter adapted (ARV(2)), the seeds' poles: poor, and reported as such."""
    runs = {case: simulate(SEEDS, f"control.pole_case={case}") for case in (1, 2)}
    for s in runs.values():
        assert s["all_finite"]
        # Either the path was finished or the hard force limit stopped it in feed hold.
        if s["final_state"] == "FAULT":
            assert s["fault"]["reason"] == "hard_force_limit"
            assert s["last_command_v"] == s["safe_command_v"]
    case2 = runs[2]
    # 000 CASE 2 is singular at the eq. 29 estimates: the initial design is refused.
    assert "singular" in case2["initial_design"] or "rank" in case2["initial_design"]


def test_compare_table_lists_every_controller():
    from arsc_rt.compare import compare, format_table

    cfg, _ = load(CUTTING, "run.duration_s=20")
    rows, params = compare(cfg)
    assert [r["controller"] for r in rows] == ["constant_feed", "pi", "fixed_servo", "arsc", "arsc_learned", "oracle"]
    assert "ARSC, commissioned by learn" in format_table(cfg, rows, params)
    text = format_table(cfg, rows, params)
    assert "frozen-time oracle" in text and "err max %" in text
    oracle = rows[-1]
    assert oracle["error_max_pct"] < 5.0
