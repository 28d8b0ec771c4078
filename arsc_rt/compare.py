"""``arsc-rt compare``: ARSC against the baselines on the same simulated bench."""

from __future__ import annotations

import math
from typing import Any

from arsc_rt.config.schema import JobConfig
from arsc_rt.runtime.engine import Job

LABELS = {
    "constant_feed": "constant conservative feed",
    "pi": "fixed-gain PI",
    "fixed_servo": "robust servo, gains at θ0",
    "arsc": "ARSC (adaptive)",
    "arsc_learned": "ARSC, commissioned by learn",
    "oracle": "frozen-time oracle",
}


def baseline_parameters(cfg: JobConfig) -> dict[str, float]:
    from arsc_rt.sim.baselines import cutting_baselines

    sim = cfg.backend.sim
    if sim is None or sim.plant != "cutting":
        return {"pi_kp": cfg.safety.fallback_kp, "pi_ki": cfg.safety.fallback_ki}
    outs = cfg.measurement.outputs
    return cutting_baselines(
        sim.model_dump(), period_s=cfg.control.period_s, setpoint_n=cfg.setpoint.value,
        force_scale_n=outs[0].scale, feed_scale_mm_min=outs[1].scale, u_scale_v=cfg.actuator.scale_v,
    )


def laws_for(cfg: JobConfig) -> list[str]:
    sim = cfg.backend.sim
    if cfg.backend.name == "sim" and sim is not None and sim.plant == "cutting":
        return ["constant_feed", "pi", "fixed_servo", "arsc", "arsc_learned", "oracle"]
    return ["fixed_servo", "arsc"]


def commissioned(cfg: JobConfig) -> JobConfig:
    """The job as ``arsc-rt tune`` commissions it on this bench: learning cuts, then the design.

    Nothing of the preset's model or gains is used: only the job, its poles and its
    ``commission`` section.
    """
    from arsc_rt.config import validate
    from arsc_rt.config.loader import apply_case_settings
    from arsc_rt.design import tune

    raw = cfg.model_dump(mode="json")
    case = cfg.control.pole_case if cfg.control.poles is None else None
    if case is not None:
        # Only the selected case's poles; its design settings are made anew.
        cases = raw["control"]["pole_cases"]
        entry = cases[case] if case in cases else cases[str(case)]
        raw["control"]["pole_cases"] = {case: entry["poles"] if isinstance(entry, dict) else entry}
    new, _ = tune(raw, cases=[case] if case is not None else None)
    return validate(apply_case_settings(new))


def compare(cfg: JobConfig, laws: list[str] | None = None) -> tuple[list[dict[str, Any]], dict[str, float]]:
    params = baseline_parameters(cfg)
    rows: list[dict[str, Any]] = []
    for law in laws or laws_for(cfg):
        if law == "arsc_learned":
            s = Job(commissioned(cfg), None, None, law="arsc").run_virtual()
        else:
            s = Job(cfg, None, None, law=law, baseline=params).run_virtual()
        rows.append({
            "controller": law,
            "label": LABELS.get(law, law),
            "error_max_pct": s["error_max_pct"],
            "error_rms_pct": s["error_rms_pct"],
            "entry_peak_pct": s["entry_peak_pct"],
            "saturated_fraction": s["saturated_fraction"],
            "machining_time_s": s["machining_time_s"],
            "peak_output": s["peak_output"],
            "final_state": s["final_state"],
            "finished_reason": s["finished_reason"],
            "gain_updates_rejected": s["gain_updates_rejected"],
        })
    base = next((r["machining_time_s"] for r in rows if r["controller"] == "constant_feed"), None)
    for r in rows:
        # Only a job that finished its path has a machining time to compare.
        done = r["finished_reason"] == "path_finished"
        r["time_saved_pct"] = (1 - r["machining_time_s"] / base) * 100 if base and done else math.nan
    return rows, params


def format_table(cfg: JobConfig, rows: list[dict[str, Any]], params: dict[str, float]) -> str:
    case = cfg.control.pole_case if cfg.control.poles is None else "custom"
    unit = "N" if cfg.setpoint.kind == "constant" else ""
    out = [f"{cfg.job.name}, pole case {case}, noise {cfg.backend.sim.noise_pct if cfg.backend.sim else 0} %",
           f"{'controller':<28} {'err max %':>9} {'err rms %':>9} {'time s':>8} {'saved %':>8} {'peak ' + unit:>8}"
           f" {'entry %':>8} {'sat %':>6}  state"]
    for r in rows:
        out.append(
            f"{r['label']:<28} {r['error_max_pct']:>9.2f} {r['error_rms_pct']:>9.2f} {r['machining_time_s']:>8.2f}"
            f" {r['time_saved_pct']:>8.1f} {r['peak_output']:>8.1f} {r['entry_peak_pct']:>8.1f}"
            f" {r['saturated_fraction'] * 100:>6.1f}  {r['final_state']}"
        )
    if "feed_mm_min" in params:
        out.append(f"(constant feed {params['feed_mm_min']:.0f} mm/min for the deepest cut; PI kp={params['pi_kp']:.3g},"
                   f" ki={params['pi_ki']:.3g} tuned at {params['pi_tuning_depth_mm']:.2f} mm)")
    return "\n".join(out)
