"""The automatic robust design's checks on a learned model (the commissioned cutting preset)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from arsc_rt.config import load_job
from tests.conftest import CUTTING


@pytest.fixture(scope="module")
def spec_and_fixed():
    from arsc_rt.design import design_spec

    cfg, _ = load_job(CUTTING, ["control.pole_case=1"])
    s = cfg.control.structure
    fixed = (s.G0[0][1], s.G0[1][1], s.G1[0][1], s.G2[0][0], s.Ke[0][0], s.Ke[0][1])
    return design_spec(cfg), tuple(float(v) for v in fixed)


def test_every_row_moves_with_the_process_gain(spec_and_fixed):
    """The design's model family moves the feed row too, as the learned plant family does."""
    spec, _ = spec_and_fixed
    assert spec.row_directions()[1] is not None
    np.testing.assert_allclose(spec.theta_at(1.0), spec.plant_at(1.0), atol=1e-5)
    np.testing.assert_allclose(spec.theta_at(0.0), spec.plant_at(0.0), atol=1e-5)


def test_a_design_whose_depth_step_reaches_the_hard_limit_is_refused(spec_and_fixed):
    from arsc_rt.control.tuning import _evaluate

    spec, fixed = spec_and_fixed
    ok = _evaluate(spec, fixed, spec.poles)
    assert ok.feasible, ok.reason
    assert math.isfinite(ok.step_radius) and ok.step_radius > 0.0
    peak = ok.sim["step_peak"]
    assert 1.0 < peak * spec.y_ref < 0.9 * spec.y_limit
    # The same design with a hard limit just above its simulated 2x-step transient: refused, with the reason.
    tight = replace(spec, y_limit=peak * spec.y_ref / 0.95)
    bad = _evaluate(tight, fixed, spec.poles)
    assert not bad.feasible and "2× depth step" in bad.reason and "hard limit" in bad.reason
    # Without that check it would pass: the refusal is the step transient alone.
    assert _evaluate(replace(tight, check_step_peak=False), fixed, spec.poles).feasible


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


def test_a_range_end_out_of_reach_keeps_the_job_s_set_point_when_relaxed(spec_and_fixed):
    """The softest corner of the range: the drive cannot give the set point there (the learned model's reach).

    Strict: the scenario regulates at 85 % of the reach (a small error). Relaxed: the job's own set point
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
