"""Baselines on the simulated cutting bench, so a user sees why ARSC.

- the constant conservative feed: the feed a programmer sets for the worst-case depth at
  the same force limit;
- a fixed-gain PI on the force, tuned at one depth (the profile's mean depth) by a grid
  search for the smallest closed-loop spectral radius on the true frozen-time model, with
  the same one-period computational delay as ARSC;
- the frozen-time oracle (the robust servo with the true model at each instant).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from arsc_rt.sim.truth import conservative_feed_mm_min, cutting_theta


def pi_closed_loop(theta: np.ndarray, kp: float, ki: float) -> np.ndarray:
    """Closed-loop matrix of the n = 1 cutting model under a velocity-form PI on the force.

    State ``[f, v, ua, u, e_prev]``: ``ua`` is the input applied during this period (the
    PI's previous output, one period of computational delay), ``u`` the PI output.
    ``f(t+1) = θ_f·[f, v, ua]``, ``v(t+1) = θ_v·[f, v, ua]``, and with ``e = −f`` (the
    set point does not change the poles) ``u⁺ = u + kp (e − e_prev) + ki e``.
    """
    tf, tv = theta[0], theta[1]
    A = np.zeros((5, 5))
    A[0, :3] = tf
    A[1, :3] = tv
    A[2, 3] = 1.0
    # u+ = u + kp(-f - e_prev) + ki(-f)
    A[3, 0] = -(kp + ki)
    A[3, 3] = 1.0
    A[3, 4] = -kp
    A[4, 0] = -1.0
    return A


def tune_pi(
    theta: np.ndarray,
    *,
    kp_range: tuple[float, float] = (-1.0, 3.0),
    ki_range: tuple[float, float] = (0.01, 2.0),
    n: int = 81,
) -> tuple[float, float, float]:
    """Grid search for (kp, ki) with the smallest spectral radius; returns (kp, ki, radius)."""
    best = (0.0, 0.0, np.inf)
    for kp in np.linspace(*kp_range, n):
        for ki in np.linspace(*ki_range, n):
            rho = float(max(abs(np.linalg.eigvals(pi_closed_loop(theta, kp, ki)))))
            if rho < best[2]:
                best = (float(kp), float(ki), rho)
    return best


def cutting_baselines(
    sim: Mapping[str, Any],
    *,
    period_s: float,
    setpoint_n: float,
    force_scale_n: float,
    feed_scale_mm_min: float,
    u_scale_v: float,
) -> dict[str, float]:
    """Parameters of the baselines for this job (documented in the compare table)."""
    depths = [float(p[1]) for p in sim["depth_profile"]]
    tuning_depth = 0.5 * (min(depths) + max(depths))  # the middle of the depth range
    theta = cutting_theta(
        sim,
        period_s=period_s,
        depth_mm=tuning_depth,
        force_scale_n=force_scale_n,
        feed_scale_mm_min=feed_scale_mm_min,
        u_scale_v=u_scale_v,
    )
    kp, ki, rho = tune_pi(theta)
    return {
        "feed_mm_min": conservative_feed_mm_min(sim, setpoint_n),
        "feed_kp": 0.3,
        "feed_ki": 0.5,
        "pi_kp": kp,
        "pi_ki": ki,
        "pi_rho": rho,
        "pi_tuning_depth_mm": tuning_depth,
    }
