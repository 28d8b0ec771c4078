"""The automatic robust design's checks on a learned model (the commissioned cutting preset)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from arsc_rt.config import load_job
from tests.conftest import CUTTING


def _case(case: int):
    from arsc_rt.design import design_spec

    cfg, _ = load_job(CUTTING, [f"control.pole_case={case}"])
    s = cfg.control.structure
    fixed = (s.G0[0][1], s.G0[1][1], s.G1[0][1], s.G2[0][0], s.Ke[0][0], s.Ke[0][1])
    return design_spec(cfg), tuple(float(v) for v in fixed)


@pytest.fixture(scope="module")
def spec_and_fixed():
    return _case(1)


def test_every_row_moves_with_the_process_gain(spec_and_fixed):
    """The design's model family moves the feed row too, as the learned plant family does."""
    spec, _ = spec_and_fixed
    assert spec.row_directions()[1] is not None
    np.testing.assert_allclose(spec.theta_at(1.0), spec.plant_at(1.0), atol=1e-5)
    np.testing.assert_allclose(spec.theta_at(0.0), spec.plant_at(0.0), atol=1e-5)


def test_a_depth_step_is_judged_against_the_same_design_with_the_exact_model(spec_and_fixed, monkeypatch):
    """The force of a 2× step arrives before any feed change: its peak is the plant's, not the design's.

    With a hard limit just above the design's simulated step peak, the design still passes: the same
    design with the exact model (gains placed for the plant of every period) overshoots nearly as far.
    A yardstick that grants no excess over that run refuses it, with the reason; so does the absolute
    bar alone (the design's first form of the check: the exact-model run is only the yardstick of the
    looser second form, beyond the absolute bar).
    """
    from arsc_rt.control import tuning
    from arsc_rt.control.tuning import _evaluate

    spec, fixed = spec_and_fixed
    ok = _evaluate(spec, fixed, spec.poles)
    assert ok.feasible, ok.reason
    assert math.isfinite(ok.step_radius) and ok.step_radius > 0.0
    peak = ok.sim["step_peak"]
    assert 1.0 < peak * spec.y_ref < 0.9 * spec.y_limit
    assert "1o" not in ok.per_scenario  # under the absolute bar: no exact-model run needed
    strict = replace(spec, y_limit=peak * spec.y_ref / 0.95)
    refused = _evaluate(strict, fixed, spec.poles)
    assert not refused.feasible and "2× depth step" in refused.reason and "1o" not in refused.per_scenario
    tight = replace(strict, exact_yardstick=True)
    judged = _evaluate(tight, fixed, spec.poles)
    assert judged.feasible, judged.reason
    exact = judged.sim["oracle_step_peak"]
    # The step's peak is the plant's: the exact model's run overshoots about as far.
    assert 1.0 < exact and peak <= 1.0 + tuning.STEP_PEAK_EXCESS * (exact - 1.0)
    monkeypatch.setattr(tuning, "STEP_PEAK_EXCESS", 0.5 * (peak - 1.0) / (exact - 1.0))
    bad = _evaluate(tight, fixed, spec.poles)
    assert not bad.feasible and "2× depth step" in bad.reason and "exact model" in bad.reason
    # Without the step-peak check it would pass: the refusal is the step transient alone.
    assert _evaluate(replace(tight, check_step_peak=False), fixed, spec.poles).feasible


def test_the_looser_forms_re_judge_the_strict_form_s_simulations(spec_and_fixed, monkeypatch):
    """The forms of the checks differ in judging only: a looser form simulates nothing anew.

    The same candidate judged in every form with the design's shared memo gets exactly the verdict
    and figures it gets computed from scratch, and only the strict form ran the simulations.
    """
    from arsc_rt.control import tuning

    spec, fixed = spec_and_fixed
    real = tuning.simulate_design
    calls: list[bool] = []

    def counted(*args, **kwargs):
        calls.append(bool(kwargs.get("oracle", False)))
        return real(*args, **kwargs)

    monkeypatch.setattr(tuning, "simulate_design", counted)
    memo = tuning._Memo()
    first = tuning._evaluate(spec, fixed, spec.poles, memo=memo)
    assert first.feasible and len(calls) == 6  # the six scenarios
    forms = (
        replace(spec, exact_yardstick=True),
        replace(spec, count_reach_touches=False),
        replace(spec, count_reach_touches=False, exact_yardstick=True),
    )
    for form in forms:
        before = len(calls)
        shared = tuning._evaluate(form, fixed, spec.poles, memo=memo)
        assert len(calls) == before  # everything came from the memo
        fresh = tuning._evaluate(form, fixed, spec.poles)
        assert len(calls) == before + 6
        assert (shared.feasible, shared.reason, shared.cost) == (fresh.feasible, fresh.reason, fresh.cost)
        assert shared.sim == fresh.sim and shared.per_scenario == fresh.per_scenario
    # Under a hard limit the step's peak passes, the looser form needs the exact-model yardstick:
    # it runs that one simulation, once, and the last form shares it too.
    tight = replace(spec, y_limit=first.sim["step_peak"] * spec.y_ref / 0.95)
    memo = tuning._Memo()
    before = len(calls)
    assert not tuning._evaluate(tight, fixed, spec.poles, memo=memo).feasible
    assert calls[before:] == [False] * 6
    tuning._evaluate(replace(tight, exact_yardstick=True), fixed, spec.poles, memo=memo)
    assert calls[before + 6 :] == [True]
    tuning._evaluate(replace(tight, exact_yardstick=True, count_reach_touches=False), fixed, spec.poles, memo=memo)
    assert len(calls) == before + 7


def test_saturation_in_a_depth_step_is_judged_against_the_exact_model_s(monkeypatch):
    """The 2× step's saturated share counts beyond the same design's with the exact model (same noise)."""
    from arsc_rt.control import tuning
    from arsc_rt.control.tuning import _evaluate, _scenarios, online_policy, simulate_design

    def step_runs(case: int, **changes):
        spec, fixed = _case(case)
        spec = replace(spec, exact_yardstick=True, **changes)
        ok = _evaluate(spec, fixed, spec.poles)
        online = replace(spec, policy=online_policy(spec, ok))
        exact = simulate_design(
            online, ok, _scenarios(spec)[1], entry_ramp_s=4.0, noise_seed=spec.seed + 17, oracle=True
        )
        return spec, fixed, ok, exact

    # Pole case 3 saturates in the step, and no more than the exact model does: a bound below its
    # own share passes it in the yardstick's form, and refuses it in the absolute form.
    spec, fixed, ok, exact = step_runs(3)
    sat = ok.sim["step_sat"]
    assert ok.feasible and 0.0 < sat <= exact["sat"] and ok.sim["swing"] == 0.0 and ok.sim["latched"] == 0.0
    monkeypatch.setattr(tuning, "STEP_SAT_BOUND", 0.5 * sat)
    excused = _evaluate(spec, fixed, spec.poles)
    assert excused.feasible, excused.reason
    assert excused.sim["oracle_step_sat"] == exact["sat"]
    absolute = _evaluate(replace(spec, exact_yardstick=False), fixed, spec.poles)
    assert not absolute.feasible and "2× depth step" in absolute.reason
    # Pole case 2 with its gains a period late (timing.gain_wait_s: 0) saturates more than the exact
    # model: the excess counts, and a bound below it refuses the design, saying both shares.
    monkeypatch.setattr(tuning, "STEP_SAT_BOUND", 0.15)
    spec, fixed, ok, exact = step_runs(2, gains_same_period=False)
    excess = ok.sim["step_sat"] - exact["sat"]
    assert ok.feasible and excess > 0.0
    monkeypatch.setattr(tuning, "STEP_SAT_BOUND", 1.5 * excess)
    assert _evaluate(spec, fixed, spec.poles).feasible
    monkeypatch.setattr(tuning, "STEP_SAT_BOUND", 0.5 * excess)
    bad = _evaluate(spec, fixed, spec.poles)
    assert not bad.feasible and "2× depth step" in bad.reason
    assert f"{exact['sat']:.0%} with the exact model" in bad.reason


def test_noise_at_the_drive_s_reach_is_not_a_limit_cycle_but_a_swing_is():
    """At a held range end: touches of the top count not; a run that also reaches the floor counts whole."""
    from arsc_rt.control.tuning import _end_cycle_sat

    assert _end_cycle_sat({"sat": 0.05, "floor": 0.0, "top": 0.05, "latched": 0.0}) == 0.0
    assert _end_cycle_sat({"sat": 0.1, "floor": 0.04, "top": 0.06, "latched": 0.0}) == 0.1


def test_a_latch_is_a_run_of_wrong_way_periods_longer_than_the_loop_settles():
    from arsc_rt.control.tuning import _held, _settling_periods

    assert _settling_periods([0j, 0.315 + 0j]) == 4  # 0.315**4 < 0.02 < 0.315**3
    assert _settling_periods([0.5 * np.exp(1j), 0.5 * np.exp(-1j)]) == 6
    flags = np.array([1, 1, 1, 0, 1, 1, 1, 1, 1, 0, 1], dtype=bool)
    np.testing.assert_array_equal(_held(flags, 4), [0, 0, 0, 0, 1, 1, 1, 1, 1, 0, 0])
    assert not _held(flags, 5).any()
    assert _held(np.ones(7, dtype=bool), 4).all()


def test_a_design_latched_at_the_drive_s_top_at_a_range_end_is_refused():
    """A fast case-3 design whose loop sits at the upper limit with the force above the set point.

    The job scenario looks fine; the held soft end of the range shows the latch.
    """
    from arsc_rt.control.tuning import _evaluate, pad_poles
    from arsc_rt.design import design_spec

    cfg, _ = load_job(CUTTING, ["control.pole_case=3"])
    spec = design_spec(cfg)
    p = 0.2 * np.exp(1j * np.radians(68.8))
    poles = tuple(pad_poles([p, p.conjugate()] * 3, len(spec.poles)))
    c = _evaluate(spec, (-1.49079, -0.67064, 2.116356, 1.840311, 2.915413, 1.066299), poles)
    assert not c.feasible and "latched" in c.reason and "soft end" in c.reason
    end = c.per_scenario["3"]
    assert end["latched"] > 0.1 and end["floor"] == 0.0
    assert c.per_scenario["0"]["sat"] == 0.0


def test_a_design_whose_own_job_reaches_the_hard_limit_is_refused(spec_and_fixed):
    """The job scenario itself (soft entry, the depth ramp) must stay under 95 % of the hard limit; not relaxed."""
    from arsc_rt.control.tuning import _evaluate

    spec, fixed = spec_and_fixed
    ok = _evaluate(spec, fixed, spec.poles)
    peak = ok.sim["entry_peak"]
    tight = replace(spec, y_limit=peak * spec.y_ref / 0.97, check_step_peak=False)
    bad = _evaluate(tight, fixed, spec.poles)
    assert not bad.feasible and "simulated job reaches" in bad.reason
    assert _evaluate(replace(spec, y_limit=peak * spec.y_ref / 0.93, check_step_peak=False), fixed, spec.poles).feasible


def test_a_range_end_out_of_reach_keeps_the_job_s_set_point_without_near_reach(spec_and_fixed):
    """The softest corner of the range: the drive cannot give the set point there (the learned model's reach).

    By default the scenario regulates at 85 % of the reach (a small error). Without: the job's own set point
    stands, the drive sits at its upper limit, out of reach (the error is the missing force) and not saturated.
    """
    from arsc_rt.control.tuning import _evaluate, _steady_output

    spec, fixed = spec_and_fixed
    reg = spec.structure.regulated[0]
    reach = float(_steady_output(spec, spec.plant_at(spec.lam_range[0]), spec.u_max)[reg]) / spec.y_ref
    assert reach < 0.95  # the corner is out of reach on this job
    strict = _evaluate(spec, fixed, spec.poles)
    relaxed = _evaluate(replace(spec, ends_near_reach=False), fixed, spec.poles)
    assert strict.per_scenario["3"]["rms"] < 0.5 * (1.0 - reach)
    assert relaxed.per_scenario["3"]["rms"] == pytest.approx(1.0 - reach, rel=0.2)
    assert relaxed.per_scenario["3"]["sat"] == 0.0
    # The other scenarios are the same runs.
    for k in ("0", "1", "4"):
        assert relaxed.per_scenario[k] == strict.per_scenario[k]


def test_a_design_that_swings_between_the_limits_after_a_depth_step_is_refused(spec_and_fixed):
    """A fast case-1 design: after the depth steps back down the drive bangs 0 V / full scale, even with
    the exact model, so no comparison with that run can excuse it; the job scenario alone looks fine."""
    from arsc_rt.control.tuning import _evaluate, _scenarios, pad_poles, simulate_design

    spec, _ = spec_and_fixed
    poles = tuple(pad_poles([0.21] * 6, len(spec.poles)))
    fixed = (0.064274, -0.614615, 0.987918, 1.106732, 0.67802, 2.503786)
    c = _evaluate(spec, fixed, poles)
    assert not c.feasible and "swings from one limit to the other" in c.reason
    assert c.per_scenario["1"]["swing"] > 0.02  # after the 2× depth step
    assert c.per_scenario["0"]["swing"] == 0.0 and c.per_scenario["0"]["sat"] <= 0.05
    exact = simulate_design(spec, c, _scenarios(spec)[1], entry_ramp_s=4.0, noise_seed=spec.seed + 17, oracle=True)
    assert exact["swing"] > 0.02


def test_the_simulation_checks_run_on_the_given_plant_structure(spec_and_fixed):
    """The design model embedded in a bigger structure (zero second lag) is the same plant: the same runs."""
    from arsc_rt.control import ModelStructure
    from arsc_rt.control.tuning import _evaluate

    spec, fixed = spec_and_fixed
    st = spec.structure
    big = ModelStructure(
        n_outputs=st.n_outputs,
        n_inputs=st.n_inputs,
        n=st.n + 1,
        m=st.m,
        d=st.d,
        comp_delay=st.comp_delay,
        regulated=st.regulated,
    )
    a = st.n_outputs

    def embed(th):
        return np.hstack([th[:, : a * st.n], np.zeros((a, a)), th[:, a * st.n :]])

    sim = replace(spec, sim_structure=big, sim_thetas=(embed(spec.plant_at(0.0)), embed(spec.plant_at(1.0))))
    assert sim.sim_plant() is big and spec.sim_plant() is st
    np.testing.assert_allclose(sim.sim_at(0.5), embed(spec.plant_at(0.5)))
    same, base = _evaluate(sim, fixed, spec.poles), _evaluate(spec, fixed, spec.poles)
    for k in ("0", "1", "2", "3", "4"):
        for key, v in base.per_scenario[k].items():
            assert same.per_scenario[k][key] == pytest.approx(v, rel=1e-6, abs=1e-9), (k, key)
    # A plant with more lag than the design model is another plant: the simulated runs differ.
    slow = embed(spec.plant_at(0.0)), embed(spec.plant_at(1.0))
    for th in slow:
        th[:, a : 2 * a] = 0.1 * th[:, :a]
    other = _evaluate(replace(spec, sim_structure=big, sim_thetas=slow), fixed, spec.poles)
    assert other.per_scenario["0"]["rms"] != pytest.approx(base.per_scenario["0"]["rms"], rel=1e-3)


def test_the_simulation_plant_is_the_best_hold_out_fit_only_for_a_worse_fitting_structure():
    """The hold-out choice fits within the tolerance of the best: its own family serves. A fallback does not."""
    from types import SimpleNamespace

    from arsc_rt.control import ModelStructure
    from arsc_rt.design import HOLDOUT_TOLERANCE, simulation_model

    rng = np.random.default_rng(4)
    cuts = [
        SimpleNamespace(depth_mm=d, y=rng.standard_normal((120, 2)), u=rng.standard_normal((120, 1)))
        for d in (0.2, 1.0)
    ]
    st = ModelStructure(n_outputs=2, n_inputs=1, n=1, m=1, d=1, comp_delay=1, regulated=(0,))
    val = {(1, 1, 1): 0.10, (2, 1, 1): 0.10 / (1.0 + HOLDOUT_TOLERANCE) + 1e-6, (2, 0, 1): 0.3}
    assert simulation_model(SimpleNamespace(structure=st, validation=val, cuts=cuts)) is None
    fallback = ModelStructure(n_outputs=2, n_inputs=1, n=2, m=0, d=1, comp_delay=1, regulated=(0,))
    sm = simulation_model(SimpleNamespace(structure=fallback, validation=val, cuts=cuts))
    assert (sm["n"], sm["m"], sm["d"]) == (2, 1, 1)
    assert np.shape(sm["thetas"]) == (2, 2, 6)
    assert simulation_model(SimpleNamespace(structure=fallback, validation=val, cuts=cuts[:1])) is None


def test_a_simulation_model_that_does_not_fit_its_structure_is_a_config_error():
    from arsc_rt.design import design_spec
    from arsc_rt.errors import ConfigError

    block = '{"n": 2, "m": 1, "d": 1, "thetas": [[[0.1, 0.2, 0.3, 0.4]], [[0.1, 0.2, 0.3, 0.4]]]}'
    bad, _ = load_job(CUTTING, ["control.pole_case=1", f"commission.simulation_model={block}"])
    with pytest.raises(ConfigError, match="commission.simulation_model.thetas"):
        design_spec(bad)


def test_the_online_condition_bound_is_a_few_times_the_design_s_largest(spec_and_fixed):
    """The design bounds the on-line solves' condition at CONDITION_MARGIN × the largest over the declared
    range (never looser than the job's own bound), and its simulation runs with that bound."""
    from arsc_rt.control import tuning
    from arsc_rt.control.tuning import _evaluate, online_policy

    spec, fixed = spec_and_fixed
    c = _evaluate(spec, fixed, spec.poles, simulate=False)
    assert c.reason == "ok" and 1.0 < c.max_condition < spec.policy.max_condition
    bounded = online_policy(spec, c).max_condition
    assert bounded == pytest.approx(tuning.CONDITION_MARGIN * c.max_condition, rel=5e-3)  # 3 digits
    loose = replace(c, max_condition=spec.policy.max_condition)
    assert online_policy(spec, loose).max_condition == spec.policy.max_condition
    failed = replace(c, max_condition=math.inf)  # a candidate whose placements failed
    assert online_policy(spec, failed) is spec.policy


def test_the_seeds_fixed_gains_are_simulated_whatever_their_linear_rank(spec_and_fixed, monkeypatch):
    """The linear checks only rank the candidates; the seeds' structure (000 eq. 32) is always one of
    those simulated, so that a search never misses it where it meets every check."""
    from arsc_rt.control import tuning

    spec, fixed = spec_and_fixed
    # The preset's own fixed entries stand in for the seeds' (which miss the linear checks here).
    monkeypatch.setattr(tuning, "SEEDS_FIXED", fixed)
    real = tuning._evaluate
    simulated: list[tuple[float, ...]] = []

    def spy(spec_, fixed, poles, *, simulate=True, **kw):
        if simulate:
            simulated.append(tuple(float(v) for v in fixed))
        return real(spec_, fixed, poles, simulate=simulate, **kw)

    monkeypatch.setattr(tuning, "_evaluate", spy)
    seeds = tuple(float(v) for v in fixed)
    assert real(spec, seeds, spec.poles, simulate=False).reason == "ok"
    tuning._search(spec, spec.poles, n_random=20, n_sim=1)
    # A random start ranks first by the linear checks and is simulated; the seeds come after it.
    assert simulated[0] != seeds and simulated[1] == seeds
