"""The simulated cutting plant's true frozen-time model, for the oracle and the baselines.

The seeds' discrete plant (000 eq. 27–28, docs/arsc.md §8) at control period T and depth δ,
in the nondimensional units of the job (outputs over their scales, input over scale_v)::

    f(t) = a_f f(t−1) + g(δ) v(t−1)                     g = (1 − a_f) Kc δ v_s / F_s
    v(t) = a_v v(t−1) + b (u(t−1) − r f(t−1))           b = (1 − a_v) Kv u_s / v_s, r = Kr F_s / u_s

Returned as θ rows ``[-A1[i,0], -A1[i,1], B0[i]]`` of the n = 1 structure.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def cutting_theta(
    sim: Mapping[str, Any],
    *,
    period_s: float,
    depth_mm: float,
    force_scale_n: float,
    feed_scale_mm_min: float,
    u_scale_v: float,
) -> np.ndarray:
    servo, cut = sim["servo"], sim["cutting"]
    a_f = math.exp(-period_s / float(cut["time_constant_s"]))
    a_v = math.exp(-period_s / float(servo["time_constant_s"]))
    g = (1 - a_f) * float(cut["coefficient"]) * depth_mm * feed_scale_mm_min / force_scale_n
    b = (1 - a_v) * float(servo["gain"]) * u_scale_v / feed_scale_mm_min
    r = float(servo["force_reaction_v_per_n"]) * force_scale_n / u_scale_v
    return np.array([[a_f, g, 0.0], [-b * r, a_v, b]])


def conservative_feed_mm_min(sim: Mapping[str, Any], force_n: float) -> float:
    """The constant feed a programmer sets so that the WORST-case depth meets the force limit."""
    deepest = max(float(p[1]) for p in sim["depth_profile"])
    return force_n / (float(sim["cutting"]["coefficient"]) * deepest)


@functools.lru_cache(maxsize=16)
def _peak_samples(tooth_hz: float, engagement: float, spc: int, sample_period_s: float, window: str) -> tuple[int, ...]:
    """Samples (1..spc, within a control window) at which the averaged tooth peaks are read.

    Mirrors :class:`arsc_rt.runtime.measure.MeasurementChain`: a tooth is counted in the
    window in which it completes, its peak is the sample where the tooth shape is largest.
    Cached: the oracle asks for the lifted model at every gain update.
    """
    per_sample = tooth_hz * sample_period_s
    # Take a window far from the start, so that the pattern is the steady one.
    j = 8
    start, end = (j - 1) * spc, j * spc
    tooth_of = {n: int(n * per_sample + 1e-9) for n in range(start - 4 * spc, end + 2)}
    peaks: dict[int, tuple[float, int]] = {}
    for n, tooth in tooth_of.items():
        psi = n * per_sample - int(n * per_sample + 1e-9)
        shape = math.sin(math.pi * psi / engagement) if psi < engagement else 0.0
        if tooth not in peaks or shape > peaks[tooth][0]:
            peaks[tooth] = (shape, n)
    first_sample: dict[int, int] = {}
    for n, tooth in tooth_of.items():
        first_sample.setdefault(tooth, n)
    # Tooth t is counted when the first sample of tooth t + 1 arrives.
    completed = sorted(t for t in peaks if t + 1 in first_sample and start < first_sample[t + 1] <= end)
    if window == "tooth":
        completed = completed[-1:]
    return tuple(peaks[t][1] - start for t in completed)


def lifted_model(
    sim: Mapping[str, Any],
    job: Mapping[str, Any],
    *,
    sample_period_s: float,
    samples_per_control: int,
    depth_mm: float,
    window: str = "control_period",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The bench and the measurement chain seen at the control rate, in physical units.

    With ``s = [F, v]`` the plant state at a control boundary and ``V`` the command held over
    the next window, the window's measurements ``y = [averaged tooth peak force, encoder feed]``
    and the next boundary state are exactly::

        s(t+1) = A s(t) + B V,      y(t+1) = C s(t) + D V

    (noise-free, constant depth, drive not at its v ≥ 0 stop).
    """
    if window not in ("control_period", "tooth"):
        raise ValueError(f"lifted_model: window {window!r} is not memoryless; expected control_period or tooth")
    servo, cut = sim["servo"], sim["cutting"]
    dt = float(sample_period_s)
    av = math.exp(-dt / float(servo["time_constant_s"]))
    af = math.exp(-dt / float(cut["time_constant_s"]))
    kv, kr = float(servo["gain"]), float(servo["force_reaction_v_per_n"])
    kc = float(cut["coefficient"]) * depth_mm
    drive = np.array([[1.0, 0.0], [-(1 - av) * kv * kr, av]])
    drive_b = np.array([0.0, (1 - av) * kv])
    process = np.array([[af, (1 - af) * kc], [0.0, 1.0]])
    a1, b1 = process @ drive, process @ drive_b
    tooth_hz = float(job["spindle_rpm"]) / 60.0 * int(job["flutes"])
    peaks = _peak_samples(tooth_hz, float(sim.get("engagement", 0.5)), int(samples_per_control), dt, window)
    S, Bs = np.eye(2), np.zeros(2)
    c_f, d_f, c_v, d_v = np.zeros(2), 0.0, np.zeros(2), 0.0
    for k in range(1, samples_per_control + 1):
        S, Bs = a1 @ S, a1 @ Bs + b1
        if k in peaks:
            c_f, d_f = c_f + S[0] / len(peaks), d_f + Bs[0] / len(peaks)
        c_v, d_v = c_v + S[1] / samples_per_control, d_v + Bs[1] / samples_per_control
    return S, Bs, np.vstack([c_f, c_v]), np.array([d_f, d_v])


def lifted_theta(
    sim: Mapping[str, Any],
    job: Mapping[str, Any],
    *,
    sample_period_s: float,
    samples_per_control: int,
    depth_mm: float,
    force_scale_n: float,
    feed_scale_mm_min: float,
    u_scale_v: float,
    window: str = "control_period",
) -> np.ndarray:
    """The exact control-rate model of the bench in the n = 1, m = 1, d = 1 structure.

    Eliminating the boundary state from :func:`lifted_model` (C is invertible) gives, in the
    job's nondimensional units::

        y(t) = C A C⁻¹ y(t−1) + D ua(t−1) + (C B − C A C⁻¹ D) ua(t−2)

    where ``ua(t−1)`` is the input applied over the window of ``y(t)``. Rows are
    ``[-A1[i,0], -A1[i,1], B0[i], B1[i]]``.
    """
    A, B, C, D = lifted_model(
        sim,
        job,
        sample_period_s=sample_period_s,
        samples_per_control=samples_per_control,
        depth_mm=depth_mm,
        window=window,
    )
    y_s = np.diag([force_scale_n, feed_scale_mm_min])
    y_inv = np.diag([1.0 / force_scale_n, 1.0 / feed_scale_mm_min])
    A, B = y_inv @ A @ y_s, y_inv @ B * u_scale_v
    C, D = y_inv @ C @ y_s, y_inv @ D * u_scale_v
    a_y = C @ A @ np.linalg.inv(C)
    return np.hstack([a_y, D[:, None], (C @ B - a_y @ D)[:, None]])
