"""The learning cut: commissioning a job from measurements alone (the seeds' test-and-learning stage).

A learning cut drives the configured backend open loop through the same sampler and
measurement chain as the closed loop:

1. **probe** — from a low drive voltage the command rises slowly until the force reaches
   half the set point (or the drive its entry feed); a short hold then measures the force per
   volt of this cut;
2. **excitation** — a bounded multilevel PRBS around the voltage that gives the set-point
   force, its amplitude chosen from the probe so that the force stays under
   ``commission.force_fraction`` × the hard force limit (and, on line, shrunk at once if a
   measured force comes close to it).

With ``commission.depths_mm`` the cut is run once per depth (on the simulated bench each is a
constant-depth cut; on a machine the operator sets each one up); without it, one cut runs on
the job's own path. The records are fitted by batch least squares in the ARMA structure the
design will use, with n, m, d chosen by hold-out validation error
(:func:`arsc_rt.control.select_structure`). The report gives R², residual whiteness and the
standard errors of the parameters.

The adaptation direction of the force row (which parameters move when the depth or the
material changes) is the difference of the models fitted at the first and last depth; from a
single cut it is the process-gain direction (every force-row parameter that multiplies the
feed or the drive input, scaled together).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from arsc_rt.config.schema import JobConfig
from arsc_rt.control import FitResult, ModelStructure, fit_records, process_gain_mask, select_structure
from arsc_rt.control.model import Regressor
from arsc_rt.runtime import build, scheduling
from arsc_rt.runtime.engine import Job

#: Candidate (n, m, d) structures the learning stage chooses from.
CANDIDATES: tuple[tuple[int, int, int], ...] = ((1, 0, 1), (1, 1, 1), (2, 0, 1), (2, 1, 1), (1, 0, 2))


class LearningError(RuntimeError):
    """A learning cut could not be completed (a fault, or a record too short to fit)."""


@dataclass
class CutRecord:
    """One learning cut: the per-period record and what the excitation did."""

    depth_mm: float | None
    y: np.ndarray
    u: np.ndarray
    center_v: float
    amplitude_v: float
    peak_force_n: float
    shrinks: int = 0


@dataclass
class LearnResult:
    structure: ModelStructure
    choice_reason: str
    validation: dict[tuple[int, int, int], float]
    theta0: np.ndarray
    directions: list[Any]
    fits: list[FitResult]
    cuts: list[CutRecord]
    direction_source: str
    notes: list[str] = field(default_factory=list)
    force_scale: float = 1.0
    #: Estimator settings derived from the learning cuts (``estimator:`` keys), see
    #: :func:`estimator_settings`.
    estimator: dict[str, Any] = field(default_factory=dict)

    # Kept for callers of the former single-record interface.
    @property
    def fit(self) -> FitResult:
        return self.fits[0]

    @property
    def y(self) -> np.ndarray:
        return self.cuts[0].y

    @property
    def u(self) -> np.ndarray:
        return self.cuts[0].u

    @property
    def steps(self) -> int:
        return sum(len(c.y) for c in self.cuts)

    def model_block(self, cfg: JobConfig) -> dict[str, Any]:
        """The ``model:`` section a job file can take as it is."""
        st = self.structure
        return {
            "n": st.n,
            "m": st.m,
            "d": st.d,
            "computational_delay": st.comp_delay,
            "inputs": st.n_inputs,
            "regulated": list(st.regulated),
            "theta0": [[_r(v) for v in row] for row in self.theta0],
            "adapt": None,
            "known": None,
            "directions": [None if d is None else [[_r(v) for v in row] for row in d] for d in self.directions],
        }

    def commission_block(self) -> dict[str, Any]:
        """What the design takes from the learning besides the model: noise level, per-cut fits."""
        reg = self.structure.regulated[0]
        out: dict[str, Any] = {"noise_n": _r(self.fits[0].rms_error[reg] * self.force_scale)}
        if len(self.fits) >= 2:
            depths = [c.depth_mm for c in self.cuts]
            deep = max(range(len(depths)), key=lambda i: abs(depths[i] - depths[0]))
            out["learned_thetas"] = [[[_r(v) for v in row] for row in self.fits[i].theta] for i in (0, deep)]
        else:
            out["learned_thetas"] = None
        return out

    def report(self) -> dict[str, Any]:
        """Fit quality and the reasons behind each choice, JSON/YAML-ready."""
        cuts = []
        for cut, fit in zip(self.cuts, self.fits, strict=True):
            cuts.append(
                {
                    "depth_mm": cut.depth_mm,
                    "periods": int(len(cut.y)),
                    "excitation_center_v": _r(cut.center_v),
                    "excitation_amplitude_v": _r(cut.amplitude_v),
                    "peak_force_n": _r(cut.peak_force_n),
                    "amplitude_reductions": cut.shrinks,
                    "r2": [_r(v) for v in fit.r2],
                    "rms_error": [_r(v) for v in fit.rms_error],
                    "residual_whiteness": [_r(v) for v in fit.whiteness],
                    "whiteness_bound_5pct": _r(1.96 / np.sqrt(max(fit.n_samples, 1))),
                    "theta": [[_r(v) for v in row] for row in fit.theta],
                    "std_errors": [[_r(v) for v in row] for row in fit.std_errors],
                    "condition": _r(fit.condition),
                }
            )
        return {
            "structure": {
                "n": self.structure.n,
                "m": self.structure.m,
                "d": self.structure.d,
                "why": self.choice_reason,
                "holdout_error": {f"n={k[0]},m={k[1]},d={k[2]}": _r(v) for k, v in self.validation.items()},
            },
            "direction": self.direction_source,
            "cuts": cuts,
            "notes": list(self.notes),
        }

    def snippet(self, cfg: JobConfig) -> dict[str, Any]:
        """A job fragment: the ``model:`` block, the estimator settings and what the design needs."""
        out: dict[str, Any] = {"model": self.model_block(cfg)}
        if self.estimator:
            out["estimator"] = dict(self.estimator)
        out["commission"] = self.commission_block()
        return out


def _r(v: float) -> float:
    v = float(v)
    return float(f"{v:.6g}") if np.isfinite(v) else v


def _cut_config(cfg: JobConfig, depth_mm: float | None) -> JobConfig:
    """The job as run for one learning cut (a constant depth on the simulated bench)."""
    b = cfg.backend
    if depth_mm is None or b.sim is None or b.name != "sim":
        return cfg
    # A test piece long enough for the whole cut at the fastest excitation feed.
    length = max(cfg.job.path_length_mm, 1.0e5)
    sim = b.sim.model_copy(
        update={"depth_profile": [(0.0, float(depth_mm)), (float(length), float(depth_mm))], "faults": []}
    )
    job = cfg.job.model_copy(update={"path_length_mm": length})
    return cfg.model_copy(update={"backend": b.model_copy(update={"sim": sim}), "job": job})


def learning_depths(cfg: JobConfig) -> list[float | None]:
    """The depths of the learning cuts: ``commission.depths_mm``, else one cut on the job's path."""
    depths = cfg.commission.depths_mm
    return [None] if not depths else [float(d) for d in depths]


def run_cut(cfg: JobConfig, depth_mm: float | None, *, steps: int, seed: int) -> CutRecord:
    """Run one learning cut (probe, then bounded PRBS) and return its per-period record."""
    ccfg = _cut_config(cfg, depth_mm)
    job = Job(ccfg, None, None, law="pi")
    act, safety = ccfg.actuator, ccfg.safety
    reg = ccfg.model.regulated[0]
    scales = np.array([o.scale for o in ccfg.measurement.outputs])
    sp = abs(ccfg.setpoint.value) or scales[reg]
    f_cap = ccfg.commission.force_fraction * safety.hard_force_limit_n
    f_goal = min(sp, 0.8 * f_cap)
    v_lo, v_hi = max(act.min_v, 0.0), act.max_v
    if act.feed_per_volt_mm_min > 0:
        v_hi = min(v_hi, ccfg.limits.feed_max_mm_min / act.feed_per_volt_mm_min)
    v_entry = (
        min(max(safety.idle_feed_mm_min / act.feed_per_volt_mm_min, v_lo), v_hi)
        if act.feed_per_volt_mm_min > 0
        else 0.5 * (v_lo + v_hi)
    )
    rng = np.random.default_rng(seed)
    y_rec: list[np.ndarray] = []
    u_rec: list[float] = []
    phase, v = "ramp", v_lo + 0.05 * (v_hi - v_lo)
    ramp_step = 0.02 * (v_hi - v_lo)
    hold_left, hold_f = 6, []
    center = amp = 0.0
    level_left = 0
    shrinks = 0
    peak = 0.0
    k = 0
    # A real backend is paced by the machine (LinuxCNC's heartbeat times out after 25 ms): as for a
    # run, set-up's heap leaves the collector's walk first. The simulated bench needs no pacing.
    frozen = ccfg.backend.name != "sim" and ccfg.timing.realtime.gc_freeze and scheduling.freeze_heap()[0]
    job.configure()
    job.activate()
    try:
        while k < steps:
            b = job.sampler.tick()
            if b is None:
                continue
            if b.fault is not None:
                raise LearningError(f"learning cut stopped by a fault: {b.fault}")
            y = np.asarray(b.outputs, dtype=float)
            f = float(y[reg])
            peak = max(peak, f) if np.isfinite(f) else peak
            y_rec.append(y / scales)
            u_rec.append(b.command_v[0] / act.scale_v)
            if phase == "ramp":
                if f >= 0.5 * f_goal or v >= v_hi or (v >= v_entry and f >= 0.25 * f_goal):
                    phase = "hold"
                else:
                    v = min(v + ramp_step, v_hi)
            elif phase == "hold":
                hold_f.append(f)
                hold_left -= 1
                if hold_left <= 0:
                    f_mean = float(np.mean(hold_f[-3:]))
                    per_volt = f_mean / v if v > 0 and f_mean > 0 else 0.0
                    if per_volt > 0:
                        center = min(max(f_goal / per_volt, v_lo), v_hi)
                        room = max(f_cap / per_volt - center, 0.0)
                        amp = min(0.5 * center, room / 1.5, center - v_lo)
                    else:  # no force yet (e.g. an air cut): excite around the entry feed
                        center, amp = v, 0.5 * v
                    center = min(center, v_hi - amp)
                    phase = "prbs"
            if phase == "prbs":
                if f > f_cap:
                    # Too close to the hard limit: shrink the excitation around a lower centre.
                    center, amp, shrinks = center * 0.7, amp * 0.7, shrinks + 1
                    level_left = 0
                if level_left <= 0:
                    v = center + amp * float(rng.choice([-1.0, -1.0 / 3.0, 1.0 / 3.0, 1.0]))
                    level_left = int(rng.integers(1, 5))
                level_left -= 1
            job.slot.post(b.index + 1, (float(min(max(v, v_lo), v_hi)),))
            k += 1
            if job.done() is not None:
                break
    finally:
        job.shutdown("learning_done")
        if frozen:
            scheduling.thaw_heap()
    # Drop the start-up periods before the first command acted.
    y_arr, u_arr = np.asarray(y_rec[2:]), np.asarray(u_rec[2:]).reshape(-1, 1)
    if len(y_arr) < 30:
        raise LearningError(f"learning cut recorded only {len(y_arr)} periods; expected at least 30")
    return CutRecord(depth_mm, y_arr, u_arr, center, amp, peak, shrinks)


def process_gain_direction(structure: ModelStructure, theta_row: np.ndarray, output: int) -> np.ndarray:
    """Every parameter of ``output``'s row except its own autoregressive ones, scaled together."""
    return np.where(process_gain_mask(structure, output), np.asarray(theta_row, dtype=float), 0.0)


#: How far round-off may grow, relative to the estimate, between two covariance resets.
_ROUNDOFF_GROWTH = 1.0e6
#: Forgetting factor of the regulated (force) row when it adapts along a learned direction: one
#: weight is well determined by a few periods of closed-loop data, so the memory can be short
#: (1/(1 − λ), about three control periods) and the estimate follows a depth ramp or step
#: closely. (At 0.8 it lagged a fast depth ramp: on the family bench's 0.1 → 2 → 0.1 mm member,
#: whose depth falls fastest at the end as the feed rises, rms 2.07–2.09× the oracle's at seeds 2
#: and 5, against 0.84–1.06× at 0.7.)
LINE_FORGETTING = 0.7
#: Forgetting factor of the other rows adapted along a learned direction (the feed row). The feed
#: moves with the depth only through the load on the drive, and its measurement, a position slope
#: over the window, is the one a lost or rejected sample moves most: a short memory there turns
#: such glitches into gain jitter (over the CAN link with 2 % of the frames bad, rms 3.3–5.4 % with
#: the feed row at 0.7, 1.6–1.9 % at 0.9).
OTHER_LINE_FORGETTING = 0.9


def estimator_settings(
    structure: ModelStructure,
    records: list[tuple[np.ndarray, np.ndarray]],
    directions: list[Any],
    forgetting: float | list[float],
) -> dict[str, Any]:
    """``estimator:`` settings for adaptation along learned directions.

    The regulated row, with a learned direction, forgets with :data:`LINE_FORGETTING`, the other
    rows with one with :data:`OTHER_LINE_FORGETTING`; rows without keep ``forgetting`` (as
    configured). With forgetting λ < 1 the covariance along a direction
    settles at about ``(1 − λ)/(d̂ᵀφ)²``, with φ the regressor at the operating point; every
    other direction of the covariance is zero in exact arithmetic, but its round-off grows by
    1/λ per period and would, after a few hundred periods, let the estimate leave the learned
    line (the force and feed of a closed loop are nearly proportional: nothing in the data
    holds it). So the covariance is reset every ``reset_period`` periods, before round-off has
    grown by more than :data:`_ROUNDOFF_GROWTH`, and the reset value ``1/k0`` along the
    regulated row's direction is the settled one measured on the learning cuts (a reset then
    changes nothing else).
    """
    given = (
        [float(v) for v in forgetting] if isinstance(forgetting, list) else [float(forgetting)] * structure.n_outputs
    )
    reg = structure.regulated[0]
    if directions[reg] is None:
        return {}
    lams = [
        given[i] if directions[i] is None else LINE_FORGETTING if i == reg else OTHER_LINE_FORGETTING
        for i in range(structure.n_outputs)
    ]
    d = np.asarray(directions[reg][0], dtype=float)
    d = d / np.linalg.norm(d)
    proj = []
    for y, u in records:
        regr = Regressor(structure)
        for t in range(len(y)):
            if regr.ready:
                proj.append(float(d @ regr.phi()))
            regr.push(y[t], u[t])
    s = float(np.mean(np.square(proj))) if proj else 1.0
    lam = min(lams)
    out: dict[str, Any] = {"forgetting": lams}
    if lam < 1.0:
        out["k0"] = _r(s / (1.0 - lams[reg]))
        out["reset_period"] = int(math.log(_ROUNDOFF_GROWTH) / -math.log(lam))
    return out


def run_learning(
    cfg: JobConfig,
    *,
    steps: int | None = None,
    seed: int | None = None,
    candidates: tuple[tuple[int, int, int], ...] = CANDIDATES,
) -> LearnResult:
    """Run the learning cut(s) of ``cfg`` and fit the model the design will use."""
    steps = int(steps or cfg.commission.steps)
    seed = int(cfg.commission.seed if seed is None else seed)
    cuts = [run_cut(cfg, d, steps=steps, seed=seed + 101 * i) for i, d in enumerate(learning_depths(cfg))]
    base = build.model_structure(cfg)
    records = [(c.y, c.u) for c in cuts]
    choice = select_structure(base, records, candidates)
    st = dataclasses.replace(base, n=choice.n, m=choice.m, d=choice.d)
    fits = [fit_records(st, [r]) for r in records]
    reg = base.regulated[0]
    theta0 = fits[0].theta.copy()
    notes: list[str] = []
    directions: list[Any] = [None] * st.n_outputs
    if len(cuts) >= 2:
        deep = int(np.argmax([c.depth_mm for c in cuts]))
        shallow = 0 if deep != 0 else int(np.argmin([c.depth_mm for c in cuts]))
        # Every row moves with the depth (the force reacts on the feed drive, and the window-averaged
        # feed row carries the force's dynamics): each row adapts along its own θ(deep) − θ(shallow),
        # normalized so that weight 1 moves the model from the first depth to the deepest one. A row
        # left free would drift in closed loop, where force and feed are nearly proportional.
        sign = -1.0 if deep == 0 else 1.0
        for i in range(st.n_outputs):
            d_i = sign * (fits[deep].theta[i] - fits[shallow].theta[i])
            if np.any(d_i != 0.0):
                directions[i] = [d_i.tolist()]
        source = (
            f"every row: θ({cuts[deep].depth_mm:g} mm) − θ({cuts[shallow].depth_mm:g} mm), fitted from the "
            f"two learning cuts"
        )
    else:
        direction = process_gain_direction(st, theta0[reg], reg)
        directions[reg] = [direction.tolist()]
        source = (
            "force row: the process-gain direction (every force-row parameter multiplying the feed or the "
            "drive input, scaled together), from a single learning cut"
        )
    for cut, fit in zip(cuts, fits, strict=True):
        white_bound = 1.96 / np.sqrt(max(fit.n_samples, 1))
        if fit.whiteness[reg] > 2 * white_bound:
            notes.append(
                f"cut at {cut.depth_mm} mm: force residual not white ({fit.whiteness[reg]:.3g} > "
                f"{2 * white_bound:.3g}); unmodelled dynamics or a time-varying cut"
            )
        if fit.r2[reg] < 0.9:
            notes.append(f"cut at {cut.depth_mm} mm: force R² {fit.r2[reg]:.3f} < 0.9; the fit explains little")
    return LearnResult(
        st,
        choice.reason,
        choice.validation,
        theta0,
        directions,
        fits,
        cuts,
        source,
        notes,
        force_scale=float(cfg.measurement.outputs[reg].scale),
        estimator=estimator_settings(st, records, directions, cfg.estimator.forgetting),
    )


def write_snippet(result: LearnResult, cfg: JobConfig, path: str | Path | None) -> str:
    """The fragment as YAML, the fit report above it as comments; written atomically to ``path``."""
    report = yaml.safe_dump(
        {"fit_quality": result.report()}, sort_keys=False, default_flow_style=None, allow_unicode=True, width=110
    )
    head = "".join(f"# {line}\n" for line in report.splitlines())
    text = head + yaml.safe_dump(result.snippet(cfg), sort_keys=False, default_flow_style=None, allow_unicode=True)
    if path is not None:
        tmp = Path(f"{path}.tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    return text
