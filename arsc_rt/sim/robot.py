"""The single-joint robot arm of 001 §5 (eq. 44), as a second simulated plant.

    θ(t) + a1 θ(t−1) + a2 θ(t−2) + a3 cos θ(t−1) = b1 v(t−1)

The coefficients vary with the reference θr(t) = A sin(2π f t) because the arm extends
and retracts (L, l, lc = L0, l0, lc0 + δL cos 2θr). The plant is discrete at its own
period (0.05 s in the paper); between its steps the sampled angle is held, as a 400 Hz
sampler would see a plant that changes only every 50 ms.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from arsc_rt.sim.cutting import NoiseStream
from arsc_rt.sim.faults import FaultSchedule


class RobotArm:
    channels = ("angle_rad",)

    def __init__(
        self,
        sim: Mapping[str, Any],
        *,
        sample_period_s: float,
        plant_period_s: float,
        amplitude_rad: float,
        frequency_hz: float,
    ) -> None:
        p = sim["robot"]
        self.p = dict(p)
        self.dt_s = float(sample_period_s)
        self.T = float(plant_period_s)
        self.samples_per_step = max(1, round(self.T / self.dt_s))
        self.amplitude_rad = float(amplitude_rad)
        self.omega = 2 * math.pi * float(frequency_hz)
        self.noise_sigma = float(sim.get("noise_pct", 0.0)) / 100.0 * max(abs(amplitude_rad), 1e-9)
        self._noise = NoiseStream(int(sim.get("seed", 0)))
        self.faults = FaultSchedule(sim.get("faults", ()))
        self.reset()

    def reset(self) -> None:
        self.k = 0
        self.t_s = 0.0
        self.theta = 0.0
        self.theta_prev = 0.0
        self._v_held = 0.0

    def coefficients(self, t_s: float, wa: float) -> tuple[float, float, float, float]:
        p, T = self.p, self.T
        theta_r = self.amplitude_rad * math.sin(self.omega * t_s)
        c2 = math.cos(2 * theta_r)
        L = p["L0_m"] + p["dL_m"] * c2
        l_m = p["l0_m"] + p["dL_m"] * c2  # the paper's lower-case l
        lc = p["lc0_m"] + p["dL_m"] * c2
        Je = p["M_kg"] * l_m * l_m + p["m_kg"] * L * L + p["Mc_kg"] * lc * lc
        C1 = p["Fv"] / Je
        C2 = (p["m_kg"] * L + p["M_kg"] * l_m - p["Mc_kg"] * lc) / Je
        C3 = p["kt"] / Je
        den = 2 + C1 * T
        a1 = -4 / den + wa * c2
        a2 = (2 - C1 * T) / den
        a3 = 2 * C2 * T * T / den
        b1 = 2 * C3 * T * T / den
        return a1, a2, a3, b1

    def step(self, command_v: float) -> tuple[float, float]:
        """Advance one sample period; the plant itself moves every ``samples_per_step``."""
        if self.k % self.samples_per_step == 0:
            # v(t−1) is the command held over the plant interval that just ended.
            self._v_held_next = command_v
        self.k += 1
        self.t_s = self.k * self.dt_s
        if self.k % self.samples_per_step == 0:
            t_prev = self.t_s - self.T
            # w_a is the paper's perturbation amplitude (0.2 in 001 §5), a constant.
            a1, a2, a3, b1 = self.coefficients(t_prev, self.p["wa"])
            new = -a1 * self.theta - a2 * self.theta_prev - a3 * math.cos(self.theta) + b1 * self._v_held_next
            self.theta_prev, self.theta = self.theta, new
        y = self.theta + (self.noise_sigma * self._noise.next() if self.noise_sigma else 0.0)
        t, y, _ = self.faults.apply(self.t_s, y, 0.0)
        return t, y

    def finished(self) -> bool:
        return False
