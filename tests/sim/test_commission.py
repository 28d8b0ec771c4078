"""Commissioning from measurements alone: learn → automatic design → simulate on the bench.

Nothing here reads the simulator's own model except the last test of the module, which
checks the learned model against it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from arsc_rt.config import load_job, validate
from arsc_rt.config.bounded import load_text
from arsc_rt.config.loader import apply_case_settings
from arsc_rt.runtime.engine import Job
from tests.conftest import CONFIGS, CUTTING

SOURCE = CONFIGS / "sources" / "end_milling_al2024.yaml"


@pytest.fixture(scope="module")
def regenerated():
    """`make presets` in memory: the preset as `arsc-rt tune` produces it from its source now."""
    from arsc_rt.commission import tune_job

    rep, text = tune_job(SOURCE)
    return rep, load_text(text, "the regenerated preset")


def _numbers(data):
    """Every number of a config mapping, in a fixed order (for a tolerant comparison)."""
    if isinstance(data, dict):
        return [v for k in sorted(data, key=str) for v in _numbers(data[k])]
    if isinstance(data, list):
        return [v for item in data for v in _numbers(item)]
    if isinstance(data, bool) or data is None or isinstance(data, str):
        return []
    return [float(data)]


def test_the_preset_is_what_tune_makes_from_its_source(regenerated):
    """Every number of the cutting preset comes from learning cuts + the automatic design."""
    rep, new = regenerated
    shipped = load_text(CUTTING.read_text(), str(CUTTING))  # the job loader's own reading (1.0e8 is a number)
    assert rep["accepted"], rep["text"]
    for section in ("model", "control", "commission", "setpoint"):
        a, b = _numbers(new[section]), _numbers(shipped[section])
        assert len(a) == len(b), section
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9, err_msg=f"{section}: run `make presets`")
    # The structure was chosen from data, with the reason given.
    assert "hold-out" in rep["learning"]["structure"]["why"]
    assert new["model"]["m"] == 1  # the averaged force and feed respond to the voltage held over a window


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_learn_design_simulate_meets_the_seed_claim(regenerated, case):
    """End to end: the regenerated job, each pole case, on the bench with 1 % noise."""
    _, new = regenerated
    cfg = validate(apply_case_settings(dict(new, control=dict(new["control"], pole_case=case))))
    s = Job(cfg, None, None).run_virtual()
    assert s["final_state"] == "FINALIZED" and s["finished_reason"] == "path_finished"
    assert s["error_max_pct"] <= 10.0, s["error_max_pct"]
    assert s["error_rms_pct"] <= 3.0, s["error_rms_pct"]
    assert s["entry_peak_pct"] <= 115.0, s["entry_peak_pct"]
    assert s["saturated_fraction"] <= 0.05, s["saturated_fraction"]
    assert s["gain_updates_rejected"] == 0


@pytest.mark.parametrize("seed", [2, 3])
def test_the_shipped_preset_holds_with_other_noise(seed):
    for case in (1, 3):
        cfg, _ = load_job(CUTTING, [f"control.pole_case={case}", f"sim.seed={seed}"])
        s = Job(cfg).run_virtual()
        assert s["final_state"] == "FINALIZED"
        assert s["error_max_pct"] <= 10.0 and s["error_rms_pct"] <= 3.0, (case, s["error_max_pct"], s["error_rms_pct"])
        assert s["entry_peak_pct"] <= 115.0, (case, s["entry_peak_pct"])


def test_case3_says_why_the_seeds_structure_fails_and_gives_a_feasible_design(regenerated):
    """Eq. 32's fixed gains cannot meet case 3 (said why); other fixed entries, or moved poles, can."""
    rep, new = regenerated
    d = rep["designs"][3]
    assert d["accepted"]
    seeds = d["seeds_fixed_gains"]
    assert not seeds["feasible"] and "compensator" in seeds["reason"]
    assert any("the seeds' fixed gains" in n and "compensator" in n for n in d["notes"])
    moved = (d["pole_scale"], d["angle_scale"]) != (1.0, 1.0)
    assert moved == any("nearest feasible" in n for n in d["notes"])
    assert tuple(d["design"]["fixed"].values()) != (0.5, 0.1, 1.0, 1.0, 1.0, 1.0)
    assert d["design"]["compensator_radius"] < 0.95
    assert d["design"]["robust_radius"] < 1.0


# ----------------------------------------------------------------- the chattering design
CHATTER_PLANT = ["sim.servo.time_constant_s=0.4", "sim.cutting.time_constant_s=0.35"]


@pytest.fixture(scope="module")
def chattering_cfg():
    """The issue's case: the seeds' structure (n = 1, m = 0, eq. 32) with θ0 learned on a slow plant."""
    import json

    from arsc_rt.runtime.learn import run_learning

    cfg, _ = load_job(SOURCE, [*CHATTER_PLANT, "commission.depths_mm=[0.2]"])
    learned = run_learning(cfg, candidates=((1, 0, 1),))
    theta = np.round(learned.theta0, 6).tolist()
    return [*CHATTER_PLANT, f"model.theta0={json.dumps(theta)}"]


def test_design_refuses_the_chattering_design_with_the_reason(chattering_cfg, cli):
    from arsc_rt.design import design

    cfg, _ = load_job(SOURCE, chattering_cfg)
    rep = design(cfg)
    assert rep["free_gains"]["g01"] < -1.0  # the compensator's own pole outside the unit circle
    assert rep["verdict"]["accepted"] is False
    assert "compensator unstable" in rep["verdict"]["reason"]
    proc = cli("design", str(SOURCE), *[a for o in chattering_cfg for a in ("--set", o)])
    assert proc.returncode == 3 and "compensator unstable" in proc.stdout


def test_online_acceptance_rejects_the_chattering_gains_and_keeps_the_loop_calm(chattering_cfg):
    """Accepted (checks off), the loop locks into a 0 V / 10 V cycle; with the checks it never applies them."""
    off, _ = load_job(
        SOURCE,
        [*chattering_cfg, "control.acceptance.max_compensator_radius=100", "control.acceptance.robust_gain_margin=0"],
    )
    bad = Job(off).run_virtual()
    assert bad["saturated_fraction"] > 0.5 and bad["error_rms_pct"] > 20.0
    cfg, _ = load_job(SOURCE, chattering_cfg)
    job = Job(cfg)
    s = job.run_virtual()
    assert "compensator unstable" in s["initial_design"]
    assert s["gain_updates_rejected"] > 0 and "compensator unstable" in s["last_gain_reject_reason"]
    assert s["saturated_fraction"] < 0.05 and s["final_state"] == "FINALIZED"


def test_the_acceptance_policy_keeps_the_last_good_gains():
    """An unstable-compensator gain set offered on line is refused and the gains in use stay."""
    from arsc_rt.control import AcceptancePolicy, compensator_radius
    from arsc_rt.runtime import build

    cfg, _ = load_job(CUTTING)
    law = build.build_law(cfg, "arsc")
    servo = law.servo
    good = servo.gains.copy()
    assert compensator_radius(servo.closed_loop, good) < 1.0
    result = servo.solve(servo.request_gains())
    names = list(result.names)
    bad = np.array(result.gains, dtype=float)
    bad[names.index("g01")] = -1.5
    from dataclasses import replace

    verdict = servo.offer_gains(replace(result, gains=bad))
    assert not verdict.accepted and "compensator unstable" in verdict.reason
    np.testing.assert_array_equal(servo.gains, good)
    assert AcceptancePolicy(robust_gain_margin=0.25).checks_loop


# ----------------------------------------------------------------- a family of plants
#: One member per axis of the family (bench/bench_family.py prints the whole table).
FAMILY = [
    ("servo and cutting time constants 2x", ["sim.servo.time_constant_s=0.5", "sim.cutting.time_constant_s=0.4"]),
    ("spindle 600 rpm, noise 3 %", ["job.spindle_rpm=600", "sim.noise_pct=3"]),
    ("spindle 150 rpm, coefficient 0.5x", ["job.spindle_rpm=150", "sim.cutting.coefficient=0.125"]),
    ("coefficient 3x", ["sim.cutting.coefficient=0.75"]),
    (
        "depth 2x steps 0.4/0.8 mm",
        [
            "sim.depth_profile=[[0,0.4],[300,0.4],[300.5,0.8],[700,0.8],[700.5,0.4],[1000,0.4]]",
            "commission.depths_mm=[0.4,0.8]",
        ],
    ),
]


@pytest.mark.parametrize("seed", [2, 5])
@pytest.mark.parametrize("label,overrides", FAMILY, ids=[f[0] for f in FAMILY])
def test_family_member_commissioned_from_a_fresh_learning_cut(label, overrides, seed):
    from arsc_rt.commission import commission_and_run

    res = commission_and_run(SOURCE, [*overrides, f"sim.seed={seed}"], case=1)
    a, o = res["arsc"], res["oracle"]
    assert a["final_state"] == "FINALIZED", (label, a["fault"])
    assert a["saturated_fraction"] <= 0.05 or o["saturated_fraction"] > 0.05, (label, a["saturated_fraction"])
    assert a["error_rms_pct"] <= 2.0 * o["error_rms_pct"], (label, a["error_rms_pct"], o["error_rms_pct"])
    assert all(math.isfinite(v) for v in (a["error_max_pct"], a["entry_peak_pct"]))


@pytest.mark.parametrize("seed", [1, 5])
def test_the_design_keeps_the_drive_off_its_top_at_the_reach_where_it_can(seed):
    """A soft material (0.5× coefficient): the set point is out of the drive's reach at the soft end of
    the range. Designs exist that keep the drive off its upper limit there, so the touches count and
    the calmer of them runs: not counting them lets a faster loop through, whose real entry
    overshoots by a quarter and more."""
    from arsc_rt.commission import commission_and_run

    res = commission_and_run(SOURCE, ["sim.cutting.coefficient=0.125", f"sim.seed={seed}"], case=1)
    d, a = res["design"], res["arsc"]
    assert d["accepted"], d["reason"]
    assert not any("not counted" in n for n in d["notes"]), d["notes"]
    assert a["final_state"] == "FINALIZED"
    assert a["entry_peak_pct"] <= 115.0, a["entry_peak_pct"]


def test_where_no_design_keeps_the_drive_off_its_top_the_touches_are_not_counted_and_said_so():
    """250 N against a 300 N hard limit: at the soft end of the range the drive's reach is below the set point,
    and every fast enough design touches the top there on noise. The design is accepted, with a note.

    (With the gains a period late, ``timing.gain_wait_s: 0``: in the default timing, the gains of each
    period's own estimate, a design of this member meets the strict form.)"""
    from arsc_rt.commission import commission_and_run

    res = commission_and_run(SOURCE, ["setpoint.value=250", "sim.seed=2", "timing.gain_wait_s=0"], case=1)
    d, a, o = res["design"], res["arsc"], res["oracle"]
    assert d["accepted"], d["reason"]
    assert any("not counted" in n for n in d["notes"]), d["notes"]
    assert a["final_state"] == "FINALIZED"
    assert a["saturated_fraction"] <= 0.05 or o["saturated_fraction"] > 0.05
    assert a["error_rms_pct"] <= 2.0 * o["error_rms_pct"]


def test_where_the_first_search_finds_no_design_the_wider_one_is_run_and_said_so():
    """Pole case 3 of the preset's learned model at its poles, with a first search of the seeds' fixed
    gains alone (no random start, no pole move): their compensator is unstable, so it finds no design in
    any form of the checks. The wider search then runs (here 60 random starts, 5 simulated), finds a
    design, and the design's note says so. Without it the design is refused."""
    from arsc_rt.control import tuning
    from arsc_rt.design import design_spec

    cfg, _ = load_job(CUTTING, ["control.pole_case=3"])
    spec = design_spec(cfg)
    here = ((1.0, 1.0),)
    first_only = tuning.robust_design(spec, n_random=0, n_sim=1, moves=here, wider=None)
    assert not first_only.feasible
    assert not any("wider search" in n for n in first_only.notes)
    res = tuning.robust_design(spec, n_random=0, n_sim=1, moves=here, wider=(60, 5))
    assert res.feasible, res.best.reason
    assert any("found by the wider search (60 random starts, 5 simulated per pole move)" in n for n in res.notes)
    assert res.best.compensator_radius < spec.max_compensator_radius and res.pole_scale == 1.0


MEMBER_200N = [
    "setpoint.value=200",
    "sim.depth_profile=[[0,0.1],[500,1.5],[1000,0.1]]",
    "commission.depths_mm=[0.1,1.5]",
]


def test_the_design_bounds_the_on_line_condition_of_the_gain_map():
    """200 N over 0.1 → 1.5 mm, seed 1: the design writes the on-line solves' condition bound, a few times
    the largest it met over the declared range, and the job runs with it for ARSC and the oracle.

    (The member that needed it: with the gains a period late and forgetting 0.8, this member's design had a
    near-singular point at 1.2 mm, condition 4.2·10⁴, where unbounded solves flipped the gains and banged the
    drive into the hard limit. The design found now has 1.2·10³ at most over the range. A solve past the
    bound is rejected by the policy and the last good gains stay: tests/control/test_tuning.py.)"""
    from arsc_rt.commission import commission_and_run
    from arsc_rt.control import tuning

    res = commission_and_run(SOURCE, [*MEMBER_200N, "sim.seed=1"], case=1)
    d = res["design"]
    bound = d["config"]["control.acceptance.max_condition"]
    assert bound == pytest.approx(tuning.CONDITION_MARGIN * d["design"]["max_condition"], rel=5e-3)  # 3 digits
    assert bound < 1e8  # tighter than the job's own
    for law in ("arsc", "oracle"):
        assert res[law]["final_state"] == "FINALIZED", (law, res[law].get("fault"))


# ----------------------------------------------------------------- learned model vs the truth
def test_the_learned_preset_model_is_the_bench_s_control_rate_model():
    """The one place the simulator's model is read: the learned θ0 and direction against it."""
    from arsc_rt.sim.truth import lifted_theta

    cfg, _ = load_job(CUTTING)
    sim, job = cfg.backend.sim.model_dump(), cfg.job.model_dump()

    def theta(depth: float) -> np.ndarray:
        return lifted_theta(
            sim,
            job,
            sample_period_s=1.0 / cfg.timing.sample_rate_hz,
            samples_per_control=cfg.samples_per_control(),
            depth_mm=depth,
            force_scale_n=cfg.measurement.outputs[0].scale,
            feed_scale_mm_min=cfg.measurement.outputs[1].scale,
            u_scale_v=cfg.actuator.scale_v,
        )

    # Both rows: the model at the starting depth and its move to the deepest one. The feed row moves
    # too (the force reacts on the drive): adapted freely it drifts, held fixed it is wrong at depth.
    for row in (0, 1):
        np.testing.assert_allclose(cfg.model.theta0[row], theta(0.2)[row], atol=0.01)
        np.testing.assert_allclose(cfg.model.directions[row][0], (theta(1.0) - theta(0.2))[row], atol=0.02)


# ----------------------------------------------------------------- adaptation along the learned lines
def test_the_commissioned_estimate_stays_on_the_learned_lines(tmp_path):
    """Every row adapts along its learned direction only, for the whole job (no round-off drift)."""
    import csv

    cfg, _ = load_job(CUTTING)
    assert cfg.estimator.reset_period > 0 and cfg.estimator.k0 > 1.0  # from the learning cuts
    Job(cfg, None, tmp_path).run_virtual()
    rows = list(csv.DictReader((tmp_path / "steps.csv").open()))
    assert len(rows) > 300
    for i in (0, 1):
        names = [k for k in rows[0] if k.startswith(f"theta{i}_")]
        d = np.asarray(cfg.model.directions[i][0], dtype=float)
        d /= np.linalg.norm(d)
        dev = np.array([[float(r[k]) for k in names] for r in rows]) - np.asarray(cfg.model.theta0[i])
        off_line = dev - np.outer(dev @ d, d)
        assert np.abs(off_line).max() < 1e-6, (i, np.abs(off_line).max())
        assert np.ptp(dev @ d) > 0.1  # and it does move along the line as the depth changes


@pytest.mark.parametrize("noise", [0.01, 0.05])
def test_estimator_settings_reset_to_the_settled_covariance(noise):
    """k0 is the settled covariance along the direction; the reset comes before round-off has grown."""
    from arsc_rt.control import ModelStructure, RLSEstimator
    from arsc_rt.runtime.learn import LINE_FORGETTING, OTHER_LINE_FORGETTING, estimator_settings

    st = ModelStructure(n_outputs=2, n_inputs=1, n=1, m=1, d=1, comp_delay=1, regulated=(0,))
    th0 = np.array([[0.44, 0.12, 0.013, 0.025], [-0.28, 0.51, 0.25, 0.19]])
    dirs = [[np.array([-0.11, 0.42, 0.05, 0.095])], [np.array([0.025, -0.15, -0.01, -0.023])]]
    rng = np.random.default_rng(3)
    u = 1.5 + 0.05 * rng.standard_normal((400, 1))
    y = np.zeros((400, 2))
    for t in range(1, 400):
        phi = np.concatenate([y[t - 1], u[t - 1], u[t - 2] if t >= 2 else u[0]])
        y[t] = th0 @ phi + [noise * rng.standard_normal(), 0.0]
    es = estimator_settings(st, [(y, u)], dirs, [0.9, 1.0])
    assert es["forgetting"] == [LINE_FORGETTING, OTHER_LINE_FORGETTING]  # the force row, the feed row
    assert es["reset_period"] == int(np.log(1e6) / -np.log(LINE_FORGETTING))
    est = RLSEstimator(st, th0, forgetting=es["forgetting"], adapt_directions=dirs, k0=1.0)
    for t in range(2, 400):
        est.update(np.concatenate([y[t - 1], u[t - 1], u[t - 2]]), y[t])
    d = dirs[0][0] / np.linalg.norm(dirs[0][0])
    settled = float(d @ est.P_full[0] @ d)
    assert 0.7 < settled * es["k0"] < 1.4, (settled, 1.0 / es["k0"])
    # A row without a learned direction keeps its configured forgetting; no force direction, nothing set.
    assert estimator_settings(st, [(y, u)], [dirs[0], None], [0.9, 1.0])["forgetting"] == [LINE_FORGETTING, 1.0]
    assert estimator_settings(st, [(y, u)], [None, dirs[1]], [0.9, 1.0]) == {}
