"""The simulated end-milling bench: servo feed drive, cutting process, dynamometer, encoder.

Continuous-time versions of the seeds' plant (000 eq. 27–28), in physical units:

- feed drive:  ``Tv dv/dt + v = Kv (V − Kr F)``: the motor voltage minus the cutting-force
  reaction drives the feed ``v`` (mm/min);
- cutting:     ``Tf dF/dt + F = Kc δ(x) v``: the peak force follows depth × feed;
- tool wear:   ``Kc = Kc0 (1 + w L)``: the cutting coefficient rises with the length ``L`` the
  tool has cut (path travelled with a depth of cut > 0, from ``initial_cut_length_mm``);
  ``w`` is ``wear_per_m`` per metre. :attr:`CuttingBench.cut_length_mm` is the tool's state
  at the end of a job, to start the next job with the same tool from;
- encoder:     ``dx/dt = v / 60`` (mm/s);
- dynamometer: the tooth-passing shape of an end mill whose per-revolution (per-tooth mean)
  peak is the process force ``F``, with optional runout and seeded Gaussian noise.

Each :meth:`CuttingBench.step` advances one sample period with the command held (zero-order
hold, exact exponential discretization of both first-order lags), then samples. The plant
is deterministic for a given seed; the drive does not reverse under feed hold (v ≥ 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from arsc_rt.sim.faults import FaultSchedule

_NOISE_BLOCK = 4096


class DepthProfile:
    """Piecewise-linear depth of cut along the path; zero outside the listed points."""

    def __init__(self, points: Sequence[Sequence[float]]) -> None:
        self.x_mm = [float(p[0]) for p in points]
        self.depth_mm = [float(p[1]) for p in points]
        self._seg = 0

    def __call__(self, x_mm: float) -> float:
        xs, ds = self.x_mm, self.depth_mm
        if len(xs) == 1:
            return ds[0] if x_mm >= xs[0] else 0.0
        if x_mm < xs[0] or x_mm > xs[-1]:
            return 0.0
        i = self._seg
        # The path is traversed forwards, so the segment index only moves by small steps.
        while i < len(xs) - 2 and x_mm > xs[i + 1]:
            i += 1
        while i > 0 and x_mm < xs[i]:
            i -= 1
        self._seg = i
        x0, x1 = xs[i], xs[i + 1]
        w = (x_mm - x0) / (x1 - x0)
        return ds[i] + w * (ds[i + 1] - ds[i])

    def max_depth_mm(self) -> float:
        return max(self.depth_mm)


class NoiseStream:
    """Seeded standard-normal numbers, drawn from numpy in blocks for speed."""

    def __init__(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            self._i = 0
        z = self._buf[self._i]
        self._i += 1
        return z


class CuttingBench:
    """Deterministic simulation of the feed drive, the cut and the sensors.

    Parameters
    ----------
    sim:
        The ``backend.sim`` section (see the reference config).
    job:
        The ``job`` section (flutes, spindle rpm, path length).
    sample_period_s:
        The sampling period; one :meth:`step` advances this much.
    noise_ref_n:
        Force that ``noise_pct`` refers to (the set point).
    """

    channels = ("force_n", "position_mm")

    def __init__(
        self,
        sim: Mapping[str, Any],
        job: Mapping[str, Any],
        *,
        sample_period_s: float,
        noise_ref_n: float,
    ) -> None:
        self.dt_s = float(sample_period_s)
        servo, cut = sim["servo"], sim["cutting"]
        self.servo_tau_s = float(servo["time_constant_s"])
        self.servo_gain = float(servo["gain"])
        self.force_reaction_v_per_n = float(servo["force_reaction_v_per_n"])
        self.cut_tau_s = float(cut["time_constant_s"])
        self.cut_coefficient0 = float(cut["coefficient"])
        self.wear_per_mm = float(cut.get("wear_per_m", 0.0)) / 1000.0
        self.initial_cut_length_mm = float(cut.get("initial_cut_length_mm", 0.0))
        self._a_v = math.exp(-self.dt_s / self.servo_tau_s)
        self._a_f = math.exp(-self.dt_s / self.cut_tau_s)
        self.depth = DepthProfile(sim["depth_profile"])
        self.flutes = int(job["flutes"])
        self.tooth_hz = float(job["spindle_rpm"]) / 60.0 * self.flutes
        self.engagement = float(sim.get("engagement", 0.5))
        runout = float(sim.get("runout_pct", 0.0)) / 100.0
        self._tooth_gain = [1.0 + runout * math.cos(2 * math.pi * k / self.flutes) for k in range(self.flutes)]
        self.noise_sigma_n = float(sim.get("noise_pct", 0.0)) / 100.0 * float(noise_ref_n)
        self._noise = NoiseStream(int(sim.get("seed", 0)))
        self.faults = FaultSchedule(sim.get("faults", ()))
        self.path_length_mm = float(job["path_length_mm"])
        self.reset()

    def reset(self) -> None:
        self.t_s = 0.0
        self.k = 0
        self.feed_mm_min = 0.0
        self.force_n = 0.0
        self.position_mm = 0.0
        self.depth_mm = self.depth(0.0)
        self._factor = 1.0
        self.cut_length_mm = self.initial_cut_length_mm
        self.cut_coefficient = self.coefficient_at(self.cut_length_mm)

    def coefficient_at(self, cut_length_mm: float) -> float:
        """The cutting coefficient of the tool after ``cut_length_mm`` of cut (the wear model)."""
        return self.cut_coefficient0 * (1.0 + self.wear_per_mm * cut_length_mm)

    def step(self, command_v: float) -> tuple[float, float, float]:
        """Advance one sample period under ``command_v``; return (t_s, force_n, position_mm)."""
        a_v, a_f = self._a_v, self._a_f
        F = self.force_n
        v = a_v * self.feed_mm_min + (1.0 - a_v) * self.servo_gain * (command_v - self.force_reaction_v_per_n * F)
        if v < 0.0:
            v = 0.0
        x = self.position_mm + v * self.dt_s / 60.0
        depth = self.depth(x)
        if depth > 0.0 and self.wear_per_mm > 0.0:
            self.cut_length_mm += x - self.position_mm
            self.cut_coefficient = self.coefficient_at(self.cut_length_mm)
        factor = self.faults.coefficient_factor(self.t_s)
        if factor != self._factor:
            # A broken tooth stops cutting at once: the force drops within the sample.
            F *= factor / self._factor
            self._factor = factor
        F = a_f * F + (1.0 - a_f) * self.cut_coefficient * factor * depth * v
        self.k += 1
        t = self.k * self.dt_s
        self.t_s, self.feed_mm_min, self.position_mm, self.force_n, self.depth_mm = t, v, x, F, depth

        teeth = t * self.tooth_hz
        tooth = int(teeth)
        psi = teeth - tooth
        eng = self.engagement
        shape = math.sin(math.pi * psi / eng) if psi < eng else 0.0
        force_sig = F * shape * self._tooth_gain[tooth % self.flutes]
        if self.noise_sigma_n:
            force_sig += self.noise_sigma_n * self._noise.next()
        return self.faults.apply(t, force_sig, x)

    def finished(self) -> bool:
        return self.position_mm >= self.path_length_mm
