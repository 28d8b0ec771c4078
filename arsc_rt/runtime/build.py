"""Build the runtime's parts from a validated :class:`JobConfig`."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from arsc_rt import backends
from arsc_rt.config.schema import JobConfig
from arsc_rt.control import (
    AcceptancePolicy,
    GainStructure,
    InternalModel,
    ModelStructure,
)
from arsc_rt.runtime.laws import ArscLaw, Law, OracleLaw, PILaw
from arsc_rt.runtime.measure import OutputDef

LAWS = ("arsc", "fixed_servo", "pi", "constant_feed", "oracle")


def backend_section(cfg: JobConfig) -> dict[str, Any]:
    """The section handed to the backend: what the backend takes from its own section and the job."""
    cls = backends.backend_class(cfg.backend.name)
    section = cls.section_for_job(cfg.backend.own_section(), cfg.model_dump(mode="python"))
    section["safe_command_v"] = cfg.safe_command_v  # the feed-stop command, validated inside the limits
    return section


def model_structure(cfg: JobConfig) -> ModelStructure:
    m = cfg.model
    return ModelStructure(
        n_outputs=len(cfg.measurement.outputs),
        n_inputs=m.inputs,
        n=m.n,
        m=m.m,
        d=m.d,
        comp_delay=m.computational_delay,
        regulated=tuple(m.regulated),
    )


def internal_model(cfg: JobConfig) -> InternalModel:
    sp = cfg.setpoint
    if sp.kind == "constant":
        return InternalModel.constant()
    if sp.kind == "sinusoid":
        return InternalModel.sinusoid(2 * math.pi * sp.frequency_hz * cfg.control.period_s)
    return InternalModel.from_polynomial(sp.polynomial)


def gain_structure(cfg: JobConfig) -> GainStructure:
    g = cfg.control.structure
    return GainStructure(g.G0, g.G1, g.G2, g.Ky, g.Ke, g.Kn)


def policy(cfg: JobConfig) -> AcceptancePolicy:
    a = cfg.control.acceptance
    return AcceptancePolicy(
        max_residual=a.max_residual,
        max_condition=a.max_condition,
        max_gain=a.max_gain,
        max_spectral_radius=a.max_spectral_radius,
        max_compensator_radius=a.max_compensator_radius,
        robust_gain_margin=a.robust_gain_margin,
    )


def reference_fn(cfg: JobConfig) -> Callable[[float], float]:
    sp = cfg.setpoint
    if sp.kind == "sinusoid":
        amp, w, off = sp.amplitude, 2 * math.pi * sp.frequency_hz, sp.value
        return lambda t: off + amp * math.sin(w * t)
    value = sp.value
    return lambda t: value


def error_scale(cfg: JobConfig) -> float:
    """What error percentages refer to: the set point, or the amplitude for tracking."""
    sp = cfg.setpoint
    if sp.kind == "sinusoid":
        return abs(sp.amplitude) or 1.0
    return abs(sp.value) or 1.0


def output_defs(cfg: JobConfig, channels: tuple[str, ...]) -> list[OutputDef]:
    return [OutputDef(o.kind, channels.index(o.channel)) for o in cfg.measurement.outputs]


def output_index(cfg: JobConfig, kind: str) -> int | None:
    for i, o in enumerate(cfg.measurement.outputs):
        if o.kind == kind:
            return i
    return None


def feed_max_tolerance(cfg: JobConfig, samples_per_control: int) -> float:
    """The feed governor's tolerance over the maximum feed, as a fraction.

    ``limits.feed_max_tolerance_pct`` if given; else the resolution of the feed slope measured
    over one control period: a position read one sample off its instant at either end of the
    window (a late read, a servo thread of its own) moves the slope by 2 / samples per period.
    """
    pct = cfg.limits.feed_max_tolerance_pct
    if pct is not None:
        return pct / 100.0
    return 2.0 / max(samples_per_control, 1)


def gain_wait_s(cfg: JobConfig) -> float:
    """How long the input task waits for the gains of its own estimate (``timing.gain_wait_s``;
    default: the gain budget, below the estimator's; 0 = the gains act a period later)."""
    t = cfg.timing
    if t.gain_wait_s is not None:
        return float(t.gain_wait_s)
    return min(t.gain_budget_s, 0.5 * t.estimator_budget_s)


def u_limits_nd(cfg: JobConfig) -> tuple[float, float]:
    a = cfg.actuator
    return a.min_v / a.scale_v, a.max_v / a.scale_v


def fallback_pi(cfg: JobConfig) -> PILaw:
    lo, hi = u_limits_nd(cfg)
    return PILaw(cfg.safety.fallback_kp, cfg.safety.fallback_ki, output=cfg.model.regulated[0], u_min=lo, u_max=hi)


def build_law(
    cfg: JobConfig,
    kind: str,
    *,
    true_theta: Callable[[], np.ndarray] | None = None,
    baseline: dict[str, float] | None = None,
) -> Law:
    """Create the law ``kind`` (see :data:`LAWS`) for this job."""
    lo, hi = u_limits_nd(cfg)
    baseline = baseline or {}
    if kind in ("arsc", "fixed_servo"):
        est = cfg.estimator
        kwargs: dict[str, Any] = dict(
            structure=model_structure(cfg),
            internal_model=internal_model(cfg),
            gain_structure=gain_structure(cfg),
            theta0=np.array(cfg.model.theta0, dtype=float),
            poles=cfg.control.pole_list(),
            u_min=lo,
            u_max=hi,
            y_ref=reference_fn(cfg)(0.0) / cfg.measurement.outputs[cfg.model.regulated[0]].scale,
            policy=policy(cfg),
            dead_zone=est.dead_zone,
            k0=est.k0,
            reset_period=est.reset_period,
            forgetting=est.forgetting,
            adapt_mask=None if cfg.model.adapt is None else np.array(cfg.model.adapt, dtype=bool),
            adapt_directions=cfg.model.directions,
        )
        if kind == "fixed_servo":
            # The same robust servo with the gains designed once at θ0: no adaptation.
            kwargs["adapt_mask"] = np.zeros_like(kwargs["theta0"], dtype=bool)
            kwargs["adapt_directions"] = None
        return ArscLaw(
            kwargs,
            fallback=fallback_pi(cfg),
            initial_gains=cfg.control.initial_gains,
            degraded_mode=cfg.safety.degraded,
            degraded_after=cfg.safety.degraded_after,
        )
    if kind == "pi":
        law = PILaw(
            baseline.get("pi_kp", 0.3), baseline.get("pi_ki", 0.3), output=cfg.model.regulated[0], u_min=lo, u_max=hi
        )
        law.name = "pi"
        return law
    if kind == "constant_feed":
        feed = output_index(cfg, "feed")
        if feed is None:
            raise ValueError("constant_feed needs a feed output")
        target = baseline["feed_mm_min"] / cfg.measurement.outputs[feed].scale
        law = PILaw(
            baseline.get("feed_kp", 0.5), baseline.get("feed_ki", 0.5), output=feed, u_min=lo, u_max=hi, target=target
        )
        law.name = "constant_feed"
        return law
    if kind == "oracle":
        if true_theta is None:
            raise ValueError("the oracle needs the simulated plant's true model")
        m = cfg.model
        structure = ModelStructure(
            n_outputs=len(cfg.measurement.outputs),
            n_inputs=m.inputs,
            n=1,
            m=1 if m.m == 1 else 0,
            d=m.d,
            comp_delay=m.computational_delay,
            regulated=tuple(m.regulated),
        )
        return OracleLaw(
            structure,
            internal_model(cfg),
            gain_structure(cfg),
            cfg.control.pole_list(),
            true_theta,
            u_min=lo,
            u_max=hi,
            policy=policy(cfg),
        )
    raise ValueError(f"unknown law {kind!r}; expected one of {LAWS}")
