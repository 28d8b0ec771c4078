"""The seeds' offline preparation: assumption checks, initial gains, closed-loop poles."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from arsc_rt.config.schema import JobConfig
from arsc_rt.control import ClosedLoop, InternalModel, assumption_report, desired_coefficients, place_poles_theta
from arsc_rt.runtime import build

if TYPE_CHECKING:
    from arsc_rt.control.tuning import DesignSpec


def _c(z: complex) -> list[float]:
    return [round(float(np.real(z)), 10), round(float(np.imag(z)), 10)]


def design(cfg: JobConfig) -> dict[str, Any]:
    """Check the five assumptions at θ0 and place the configured poles; a JSON-ready report."""
    structure = build.model_structure(cfg)
    im = build.internal_model(cfg)
    cl = ClosedLoop(structure, im, build.gain_structure(cfg))
    theta = np.array(cfg.model.theta0, dtype=float)
    report = assumption_report(structure, theta, im, cl)
    poles = cfg.control.pole_list()
    desired = desired_coefficients(poles)
    warm = [cfg.control.initial_gains.get(n, 0.0) for n in cl.free_names]
    result = place_poles_theta(cl, theta, desired, warm)
    policy = build.policy(cfg)
    verdict = policy.judge(result)
    if verdict.accepted and policy.checks_loop:
        # The same loop checks as the on-line acceptance: a stable compensator, a robust margin.
        verdict = policy.judge_loop(cl, theta, result.gains)
    closed = np.linalg.eigvals(cl.assemble_theta(theta, result.gains))
    return {
        "job": cfg.job.name,
        "M": cl.M,
        "free_gains": dict(zip(result.names, (float(g) for g in result.gains))),
        "desired_poles": [_c(p) for p in poles],
        "desired_coefficients": [float(v) for v in result.desired],
        "achieved_coefficients": [float(v) for v in result.achieved],
        "residual": float(result.residual),
        "condition": float(result.condition),
        "rank": int(result.rank),
        "expected_rank": int(result.expected_rank),
        "fixed_modes_at_origin": int(result.fixed_modes),
        "iterations": int(result.iterations),
        "spectral_radius": float(result.spectral_radius),
        "closed_loop_poles": [_c(z) for z in sorted(closed, key=lambda z: (abs(z), np.angle(z)))],
        "verdict": {"accepted": bool(verdict.accepted), "reason": str(verdict.reason)},
        "assumptions": {
            "ok": report.ok,
            "problems": list(report.problems),
            # What departs from the textbook assumptions only through intended fixed modes (z = 0).
            "notes": list(report.notes),
            "plant_spectral_radius": float(report.spectral_radius),
            "jury_stable": bool(report.jury_stable),
            "controllability_rank": int(report.controllability_rank),
            "observability_rank": int(report.observability_rank),
            "expected_rank": int(report.expected_rank),
            "theta0_nonzero": bool(report.theta0_nonzero),
            "measured_ge_regulated": bool(report.measured_ge_regulated),
            "transmission_zeros": None
            if report.transmission_zeros is None
            else [_c(z) for z in report.transmission_zeros],
        },
    }


def format_design(rep: dict[str, Any]) -> str:
    lines = [f"design of {rep['job']}: M = {rep['M']}"]
    a = rep["assumptions"]
    lines.append(f"  assumptions: {'ok' if a['ok'] else 'PROBLEMS'}")
    for p in a["problems"]:
        lines.append(f"    - {p}")
    for n in a["notes"]:
        lines.append(f"    - {n}")
    lines.append(
        f"  plant spectral radius {a['plant_spectral_radius']:.4g} (Jury {'stable' if a['jury_stable'] else 'unstable'}),"
        f" ctrb rank {a['controllability_rank']}/{a['expected_rank']}, obsv rank {a['observability_rank']}/{a['expected_rank']}"
    )
    lines.append("  gains: " + ", ".join(f"{k} = {v:.6g}" for k, v in rep["free_gains"].items()))
    lines.append(
        f"  residual {rep['residual']:.3g}, condition {rep['condition']:.3g}, rank {rep['rank']}/{rep['expected_rank']},"
        f" fixed modes at 0: {rep['fixed_modes_at_origin']}, iterations {rep['iterations']}"
    )
    lines.append(
        "  closed-loop poles: "
        + ", ".join(f"{re:+.4f}{im:+.4f}j" if abs(im) > 1e-12 else f"{re:+.4f}" for re, im in rep["closed_loop_poles"])
    )
    v = rep["verdict"]
    lines.append(f"  verdict: {'ACCEPTED' if v['accepted'] else 'REJECTED'} ({v['reason']})")
    return "\n".join(lines)


# ------------------------------------------------------------------ automatic robust design
def _lam_range(cfg: JobConfig) -> tuple[float, float]:
    """The declared process-gain range as weights λ on the model's adaptation direction.

    With learning cuts at two depths d1 (the job's start) and d2, λ = 0 is d1 and λ = 1 is d2,
    and a depth d of a material ``f`` times harder or softer is λ = (d·f − d1)/(d2 − d1). From
    one cut (the process-gain direction) λ is the relative change of the process gain.
    """
    com = cfg.commission
    f = com.material_factor
    depths = com.depths_mm or []
    rng = com.depth_range_mm or ([min(depths), max(depths)] if depths else None)
    if len(depths) >= 2:
        d1 = depths[0]
        d2 = max(depths, key=lambda d: abs(d - d1))
        lo, hi = (min(rng[0] / f, rng[1] * f), max(rng[0] / f, rng[1] * f))
        a, b = (lo - d1) / (d2 - d1), (hi - d1) / (d2 - d1)
        return (min(a, b), max(a, b))
    ratio = (rng[1] / rng[0]) if rng else 1.0
    return (1.0 / f - 1.0, ratio * f - 1.0)


def _plant_thetas(cfg: JobConfig) -> tuple[np.ndarray, np.ndarray] | None:
    lt = cfg.commission.learned_thetas
    if not lt or len(lt) < 2:
        return None
    a, b = np.array(lt[0], dtype=float), np.array(lt[1], dtype=float)
    if a.shape != np.shape(cfg.model.theta0) or b.shape != a.shape:
        return None
    return a, b


def _forgetting(cfg: JobConfig, a: int) -> tuple[float, ...]:
    f = cfg.estimator.forgetting
    return tuple(float(v) for v in f) if isinstance(f, list) else (float(f),) * a


def _lam_double(cfg: JobConfig) -> float:
    depths = cfg.commission.depths_mm or []
    if len(depths) >= 2:
        d1 = depths[0]
        d2 = max(depths, key=lambda d: abs(d - d1))
        return d1 / (d2 - d1)
    return 1.0


def _simulation_model(cfg: JobConfig) -> tuple[Any, tuple[np.ndarray, np.ndarray]] | None:
    """``commission.simulation_model`` as (structure, (θ at λ = 0, θ at λ = 1)), checked."""
    from arsc_rt.errors import ConfigError

    sm = cfg.commission.simulation_model
    if sm is None:
        return None
    st = dataclasses.replace(build.model_structure(cfg), n=sm.n, m=sm.m, d=sm.d)
    thetas = tuple(np.array(t, dtype=float) for t in sm.thetas)
    want = (st.n_outputs, st.n_params)
    for t in thetas:
        if t.shape != want:
            raise ConfigError(
                f"commission.simulation_model.thetas: got a {t.shape[0]}×{t.shape[-1]} model; expected "
                f"{want[0]}×{want[1]} for n={sm.n}, m={sm.m}, d={sm.d}"
            )
    return st, (thetas[0], thetas[1])


def design_spec(cfg: JobConfig, poles: list[complex] | None = None) -> "DesignSpec":
    from arsc_rt.control.tuning import DesignSpec, pad_poles

    structure = build.model_structure(cfg)
    im = build.internal_model(cfg)
    reg = structure.regulated[0]
    dirs = cfg.model.directions
    theta0 = np.array(cfg.model.theta0, dtype=float)
    if dirs is not None and dirs[reg]:
        direction = np.array(dirs[reg][0], dtype=float)
    else:
        from arsc_rt.control import process_gain_mask

        direction = np.where(process_gain_mask(structure, reg), theta0[reg], 0.0)
    others = tuple(
        None if (dirs is None or i == reg or not dirs[i]) else np.array(dirs[i][0], dtype=float)
        for i in range(structure.n_outputs)
    )
    outs = cfg.measurement.outputs
    y_scale = outs[reg].scale
    sp = cfg.setpoint.value
    act = cfg.actuator
    v_entry = cfg.safety.idle_feed_mm_min / act.feed_per_volt_mm_min if act.feed_per_volt_mm_min > 0 else act.min_v
    noise_n = cfg.commission.noise_n if cfg.commission.noise_n is not None else 0.01 * abs(sp)
    tmp = ClosedLoop(structure, im, _template_structure())
    lo, hi = build.u_limits_nd(cfg)
    sim = _simulation_model(cfg)
    return DesignSpec(
        structure=structure,
        internal_model=im,
        theta0=theta0,
        direction=direction,
        lam_range=_lam_range(cfg),
        poles=tuple(pad_poles(poles if poles is not None else cfg.control.pole_list(), tmp.M)),
        u_min=lo,
        u_max=hi,
        y_ref=sp / y_scale,
        u_entry=min(max(v_entry, act.min_v), act.max_v) / act.scale_v,
        noise_sd=noise_n / y_scale,
        period_s=cfg.control.period_s,
        parameter_uncertainty=cfg.commission.parameter_uncertainty,
        max_compensator_radius=min(cfg.control.acceptance.max_compensator_radius, 0.95),
        plant_thetas=_plant_thetas(cfg),
        other_directions=others,
        y_limit=cfg.safety.hard_force_limit_n / y_scale,
        policy=build.policy(cfg),
        lam_double=_lam_double(cfg),
        forgetting=_forgetting(cfg, structure.n_outputs),
        k0=cfg.estimator.k0,
        reset_period=cfg.estimator.reset_period,
        sim_structure=None if sim is None else sim[0],
        sim_thetas=None if sim is None else sim[1],
        gains_same_period=build.gain_wait_s(cfg) > 0.0,
        y_takeover=cfg.safety.air_cut_force_n / y_scale,
    )


#: The learning's tolerance on the hold-out error (``select_structure``): a structure within it of
#: the best fits as faithfully.
HOLDOUT_TOLERANCE = 0.05


def simulation_model(learned: Any) -> dict[str, Any] | None:
    """The most faithful model of the learning cuts, for the design's simulation checks.

    The hold-out choice is the smallest structure within :data:`HOLDOUT_TOLERANCE` of the best
    hold-out error: its fits are as faithful as the best one's, and the design's own plant family
    (``learned_thetas``) serves. A fallback structure (``tune``, where the hold-out choice has no
    design) fits worse; then the simulation plant is the structure with the best hold-out error,
    fitted on the same cuts (the first and the deepest depth, like the design's plant family), so
    that the checks see the dynamics the design model leaves out. The ``commission.simulation_model``
    block; None when the design structure is within the tolerance, or with a single cut.
    """
    from arsc_rt.control import fit_records

    st = learned.structure
    own = learned.validation.get((st.n, st.m, st.d)) if learned.validation else None
    if len(learned.cuts) < 2 or own is None:
        return None
    best = min(learned.validation, key=lambda k: learned.validation[k])
    if own <= (1.0 + HOLDOUT_TOLERANCE) * learned.validation[best]:
        return None
    sim = dataclasses.replace(st, n=best[0], m=best[1], d=best[2])
    depths = [c.depth_mm for c in learned.cuts]
    deep = max(range(len(depths)), key=lambda i: abs(depths[i] - depths[0]))
    thetas = [fit_records(sim, [(learned.cuts[i].y, learned.cuts[i].u)]).theta for i in (0, deep)]
    return {
        "n": best[0],
        "m": best[1],
        "d": best[2],
        "thetas": [[[float(f"{v:.6g}") for v in row] for row in th] for th in thetas],
    }


def _template_structure():
    from arsc_rt.control import GainStructure
    from arsc_rt.control.tuning import SEEDS_FIXED, gain_structure_for

    g = gain_structure_for(SEEDS_FIXED)
    return GainStructure(g["G0"], g["G1"], g["G2"], g["Ky"], g["Ke"], g["Kn"])


def _pole_specs(poles: tuple[complex, ...]) -> list[dict[str, Any]]:
    """Poles in the config's form: real ones and conjugate pairs (r∠±deg), repeats merged."""
    out: list[dict[str, Any]] = []
    for p in poles:
        if p.imag < -1e-12:
            continue
        r, deg = round(abs(p), 6), round(float(np.degrees(np.angle(p))), 4) if abs(p.imag) > 1e-12 else 0.0
        spec: dict[str, Any] = {"r": r} if deg == 0.0 else {"r": r, "deg": deg}
        if out and {k: v for k, v in out[-1].items() if k != "times"} == spec:
            out[-1]["times"] = out[-1].get("times", 1) + 1
        else:
            out.append(spec)
    return out


def auto_design(cfg: JobConfig, poles: list[complex] | None = None, *, wider: bool = True) -> dict[str, Any]:
    """The automatic robust design for the job's pole case; a JSON/YAML-ready report.

    ``report["config"]`` holds the settings to write into the job: the gain structure with
    its fixed entries, the poles (padded with the fixed modes at z = 0) and the soft entry.
    ``wider=False`` skips the wider second search where the first finds nothing.
    """
    from arsc_rt.control.tuning import (
        FIXED_NAMES,
        WIDER_SEARCH,
        gain_structure_for,
        online_policy,
        robust_design,
    )

    spec = design_spec(cfg, poles)
    res = robust_design(spec, wider=WIDER_SEARCH if wider else None)
    best = res.best

    def cand(c: Any) -> dict[str, Any]:
        return {
            "fixed": dict(zip(FIXED_NAMES, (round(v, 6) for v in c.fixed))),
            "feasible": bool(c.feasible),
            "reason": c.reason,
            "compensator_radius": round(float(c.compensator_radius), 6),
            "robust_radius": round(float(c.robust_radius), 6),
            "other_parameters_radius": round(float(c.other_radius), 6),
            # None where the candidate failed an earlier check (JSON has no infinity).
            "depth_step_radius": round(float(c.step_radius), 6) if np.isfinite(c.step_radius) else None,
            "max_abs_gain": round(float(c.max_gain), 6),
            "max_condition": float(f"{c.max_condition:.4g}") if np.isfinite(c.max_condition) else None,
            "simulated": {k: round(float(v), 6) for k, v in c.sim.items()},
            "entry_ramp_s": c.entry_ramp_s,
        }

    config = {
        "control.structure": gain_structure_for([round(v, 6) for v in best.fixed]),
        "poles": _pole_specs(best.poles),
        "setpoint.entry_ramp_s": float(best.entry_ramp_s),
        # The on-line bound on a solve's condition: beyond what the design saw over the range.
        "control.acceptance.max_condition": float(online_policy(spec, best).max_condition),
    }
    return {
        "job": cfg.job.name,
        "accepted": bool(res.feasible),
        "reason": "ok" if res.feasible else best.reason,
        "lambda_range": [round(v, 6) for v in spec.lam_range],
        "requested_poles": [_c(p) for p in res.requested_poles],
        "designed_poles": [_c(p) for p in best.poles],
        "pole_scale": res.pole_scale,
        "angle_scale": res.angle_scale,
        "design": cand(best),
        "seeds_fixed_gains": cand(res.seeds),
        "candidates_evaluated": res.evaluated,
        "notes": res.notes,
        "config": config,
    }


def format_auto(rep: dict[str, Any]) -> str:
    d = rep["design"]
    lines = [
        f"automatic robust design of {rep['job']}: {'ACCEPTED' if rep['accepted'] else 'REFUSED'}"
        + ("" if rep["accepted"] else f" ({rep['reason']})"),
        f"  process-gain range λ ∈ [{rep['lambda_range'][0]:.3g}, {rep['lambda_range'][1]:.3g}] along the "
        f"adaptation direction; {rep['candidates_evaluated']} candidates evaluated",
        "  fixed entries: " + ", ".join(f"{k} = {v:.4g}" for k, v in d["fixed"].items()),
        f"  compensator radius {d['compensator_radius']:.3g}, closed-loop radius at ±gain error "
        f"{d['robust_radius']:.3g}, at ±error on every parameter {d['other_parameters_radius']:.3g}, "
        f"max |gain| {d['max_abs_gain']:.3g}",
        "  simulated on the learned model: "
        + ", ".join(f"{k} {v:.3g}" for k, v in d["simulated"].items())
        + f", soft entry {d['entry_ramp_s']:g} s",
    ]
    s = rep["seeds_fixed_gains"]
    lines.append(
        f"  the seeds' fixed gains (000 eq. 32): {'feasible' if s['feasible'] else 'infeasible: ' + s['reason']}"
    )
    for n in rep["notes"]:
        lines.append(f"  note: {n}")
    return "\n".join(lines)


def merge_learned(
    raw: dict[str, Any], model: dict[str, Any], noise_n: float | None, learned_thetas: list[Any] | None = None
) -> dict[str, Any]:
    """The job mapping with a learned ``model:`` block, its pole cases padded to the new order.

    The poles of every case keep their non-zero values; poles at z = 0 fill up to the closed-loop
    order of the learned structure (its fixed modes). A case's own settings (``set``) that
    belonged to the previous model or design are dropped: the design makes them anew.
    """
    import copy

    from arsc_rt.config.schema import PoleSpec
    from arsc_rt.control import ModelStructure
    from arsc_rt.control.tuning import pad_poles

    out = copy.deepcopy(raw)
    out["model"] = {**(out.get("model") or {}), **model}
    if noise_n is not None:
        out.setdefault("commission", {})
        out["commission"] = {**(out["commission"] or {}), "noise_n": float(f"{noise_n:.6g}")}
    if learned_thetas is not None:
        out.setdefault("commission", {})
        out["commission"] = {**(out["commission"] or {}), "learned_thetas": learned_thetas}
    st = ModelStructure(
        n_outputs=len(out["measurement"]["outputs"]),
        n_inputs=model.get("inputs", 1),
        n=model["n"],
        m=model["m"],
        d=model["d"],
        comp_delay=model.get("computational_delay", 1),
        regulated=tuple(model.get("regulated", [0])),
    )
    M = ClosedLoop(st, InternalModel.constant(), _template_structure()).M
    control = out["control"]
    control["structure"] = {k: v for k, v in _template_config().items()}
    cases = control.get("pole_cases") or {}
    for key, entry in list(cases.items()):
        specs = entry["poles"] if isinstance(entry, dict) else entry
        poles: list[complex] = []
        for s in specs:
            poles.extend(PoleSpec.model_validate(s).expand())
        cases[key] = _pole_specs(tuple(pad_poles(poles, M)))
    if control.get("poles") is not None:
        poles = []
        for s in control["poles"]:
            poles.extend(PoleSpec.model_validate(s).expand())
        control["poles"] = _pole_specs(tuple(pad_poles(poles, M)))
    return out


def _template_config() -> dict[str, Any]:
    from arsc_rt.control.tuning import SEEDS_FIXED, gain_structure_for

    return gain_structure_for(SEEDS_FIXED)


def _commission(
    raw: dict[str, Any], learned: Any, cfg: JobConfig, cases: list[int] | None, *, wider: bool = True
) -> tuple[dict[str, Any], dict[Any, Any]]:
    """The job commissioned from one learning result: the merged model, one design per pole case."""
    from arsc_rt.config import validate

    reg = learned.structure.regulated[0]
    noise_n = float(learned.fits[0].rms_error[reg] * cfg.measurement.outputs[reg].scale)
    out = merge_learned(raw, learned.model_block(cfg), noise_n, learned.commission_block()["learned_thetas"])
    out["estimator"] = {**(out.get("estimator") or {}), **learned.estimator}
    com = dict(out.get("commission") or {})
    com.pop("simulation_model", None)
    sim = simulation_model(learned)
    if sim is not None:
        com["simulation_model"] = sim
    out["commission"] = com
    control = out["control"]
    designs: dict[Any, Any] = {}
    todo = sorted(control.get("pole_cases") or {}) or [None]
    for case in todo:
        if cases and case not in cases:
            continue
        trial = dict(out, control=dict(control, pole_case=case)) if case is not None else out
        rep = auto_design(validate(trial), wider=wider)
        designs[case] = rep
        conf = rep["config"]
        settings = {f"control.structure.{k}": v for k, v in conf["control.structure"].items()}
        settings["setpoint.entry_ramp_s"] = conf["setpoint.entry_ramp_s"]
        settings["control.acceptance.max_condition"] = conf["control.acceptance.max_condition"]
        if case is not None:
            control["pole_cases"][case] = {"poles": conf["poles"], "set": settings}
        else:
            control["poles"] = conf["poles"]
            control.setdefault("acceptance", {})["max_condition"] = conf["control.acceptance.max_condition"]
    first = control.get("pole_case") if control.get("poles") is None else None
    base = designs.get(first) or next(iter(designs.values()))
    control["structure"] = base["config"]["control.structure"]
    out.setdefault("setpoint", {})["entry_ramp_s"] = base["config"]["setpoint.entry_ramp_s"]
    return out, designs


#: Structures tried, by hold-out error, when the chosen one has no robust design for some case.
STRUCTURE_FALLBACKS = 2


def tune(raw: dict[str, Any], *, cases: list[int] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Learning cut(s), then the automatic robust design of every pole case: the commissioned job.

    The structure (n, m, d) is the learning's choice by hold-out error. Where it has no design
    that passes for some case, even with the wider search, the next structures by hold-out error
    are tried with the first search only (at most :data:`STRUCTURE_FALLBACKS`), and the first whose
    designs meet every check
    is kept, said so in the learning report. Returns the new job mapping and a report (the learning report
    and one design per case).
    """
    from arsc_rt.config import validate
    from arsc_rt.runtime.learn import run_learning

    cfg = validate(raw)
    learned = run_learning(cfg)
    out, designs = _commission(raw, learned, cfg, cases)
    if not all(d["accepted"] for d in designs.values()):
        chosen = (learned.structure.n, learned.structure.m, learned.structure.d)
        refused = next(d["reason"] for d in designs.values() if not d["accepted"])
        others = sorted((k for k in learned.validation if k != chosen), key=lambda k: learned.validation[k])
        for alt in others[:STRUCTURE_FALLBACKS]:
            trial = run_learning(cfg, candidates=(alt,))
            trial.validation = learned.validation  # every structure's hold-out error, as learned
            # Without the wider search: a structure that fits worse gets only the first search
            # (searching it harder finds designs that meet the checks on a poorer model only).
            alt_out, alt_designs = _commission(raw, trial, cfg, cases, wider=False)
            # Another structure (a worse hold-out error) is taken only with designs that meet every check.
            if all(d["accepted"] for d in alt_designs.values()):
                trial.choice_reason = (
                    f"n={alt[0]}, m={alt[1]}, d={alt[2]}, next by hold-out error "
                    f"({learned.validation[alt]:.4g}): the hold-out choice had no robust design "
                    f"({learned.choice_reason}; {refused})"
                )
                learned, out, designs = trial, alt_out, alt_designs
                break
    return out, {"learning": learned.report(), "designs": designs}
