"""The exact control-rate model of the bench and its measurement chain (the oracle's model)."""

from __future__ import annotations

import numpy as np
import pytest

from arsc_rt.runtime.engine import sampler_checks
from arsc_rt.sim.cutting import CuttingBench
from arsc_rt.sim.truth import lifted_model, lifted_theta
from tests.conftest import CUTTING, load


def _bench(depth: float):
    cfg, _ = load(CUTTING)
    sim = cfg.backend.sim.model_dump()
    sim["noise_pct"] = 0.0
    sim["depth_profile"] = [[0.0, depth], [1.0e5, depth]]
    job = cfg.job.model_dump()
    job["path_length_mm"] = 1.0e5
    return cfg, sim, job


@pytest.mark.parametrize("window", ["control_period", "tooth"])
@pytest.mark.parametrize("depth", [0.2, 0.7])
def test_lifted_model_is_exact_for_the_bench_and_the_chain(depth, window):
    cfg, sim, job = _bench(depth)
    cfg = cfg.model_copy(update={"measurement": cfg.measurement.model_copy(update={"window": window})})
    spc, dt = cfg.samples_per_control(), 1.0 / cfg.timing.sample_rate_hz
    bench = CuttingBench(sim, job, sample_period_s=dt, noise_ref_n=150.0)
    _, chain = sampler_checks(cfg, ("force_n", "position_mm"))
    A, B, C, D = lifted_model(sim, job, sample_period_s=dt, samples_per_control=spc, depth_mm=depth, window=window)
    theta = lifted_theta(
        sim,
        job,
        sample_period_s=dt,
        samples_per_control=spc,
        depth_mm=depth,
        force_scale_n=150.0,
        feed_scale_mm_min=900.0,
        u_scale_v=2.0,
        window=window,
    )
    rng = np.random.default_rng(3)
    s = np.zeros(2)
    ys, us = [], []
    for j in range(30):
        V = float(rng.uniform(2.0, 6.0))  # the drive keeps moving forwards (v > 0)
        for _ in range(spc):
            _, f, x = bench.step(V)
            chain.push((f, x))
        y = np.array(chain.take())
        if j:  # (the very first feed slope starts at the first sample, not at x = 0)
            np.testing.assert_allclose(y, C @ s + D * V, rtol=1e-9, atol=1e-9)
        s = A @ s + B * V
        np.testing.assert_allclose(s, [bench.force_n, bench.feed_mm_min], rtol=1e-9, atol=1e-9)
        ys.append(y / [150.0, 900.0])
        us.append(V / 2.0)
    # The same data in the n = 1, m = 1 ARMA form: y(t) = -A1 y(t-1) + B0 ua(t-1) + B1 ua(t-2).
    for t in range(3, len(ys)):
        phi = np.concatenate([ys[t - 1], [us[t], us[t - 1]]])
        np.testing.assert_allclose(theta @ phi, ys[t], rtol=1e-9, atol=1e-9)


def test_lifted_model_refuses_a_window_with_memory():
    cfg, sim, job = _bench(0.5)
    with pytest.raises(ValueError, match="not memoryless"):
        lifted_model(sim, job, sample_period_s=0.0025, samples_per_control=60, depth_mm=0.5, window="revolution")


def test_the_robot_preset_direction_is_the_arm_extension_line():
    import math

    from arsc_rt.sim.robot import RobotArm
    from tests.conftest import ROBOT

    cfg, _ = load(ROBOT)
    sim = cfg.backend.sim.model_dump()
    arm = RobotArm(
        sim,
        sample_period_s=1 / 400,
        plant_period_s=cfg.control.period_s,
        amplitude_rad=cfg.setpoint.amplitude,
        frequency_hz=cfg.setpoint.frequency_hz,
    )

    def theta(t: float) -> np.ndarray:
        a1, a2, _, b1 = arm.coefficients(t, sim["robot"]["wa"])
        return np.array([-a1, -a2, b1 * cfg.actuator.scale_v])

    quarter = 1.0 / (4.0 * cfg.setpoint.frequency_hz)  # θr = amplitude = π/4: cos 2θr = 0
    assert math.isclose(cfg.setpoint.amplitude, math.pi / 4, rel_tol=1e-9)
    assert cfg.model.directions is not None
    np.testing.assert_allclose(cfg.model.directions[0][0], theta(quarter) - theta(0.0), atol=1e-6)
