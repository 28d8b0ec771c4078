"""``arsc-rt compare``: ARSC against the baselines on the same simulated bench.

Every row carries ``notes``: why any of its figures is NaN (the run's summary notes, and why
``time_saved_pct`` has no value). The table prints a NaN as ``—`` and the notes under it.
"""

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
        sim.model_dump(),
        period_s=cfg.control.period_s,
        setpoint_n=cfg.setpoint.value,
        force_scale_n=outs[0].scale,
        feed_scale_mm_min=outs[1].scale,
        u_scale_v=cfg.actuator.scale_v,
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
    # The design writes its own on-line condition bound; the preset's belongs to its own design.
    raw["control"]["acceptance"].pop("max_condition", None)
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
        rows.append(
            {
                "controller": law,
                "label": LABELS.get(law, law),
                "error_max_pct": s["error_max_pct"],
                "error_rms_pct": s["error_rms_pct"],
                "entry_peak_pct": s["entry_peak_pct"],
                "saturated_fraction": s["saturated_fraction"],
                # The robot arm has no machining time: its rows show the run time.
                "machining_time_s": s.get("machining_time_s", math.nan),
                "run_time_s": s["run_time_s"],
                "peak_output": s["peak_output"],
                "final_state": s["final_state"],
                "finished_reason": s["finished_reason"],
                "gain_updates_rejected": s["gain_updates_rejected"],
                "fault": (s.get("fault") or {}).get("reason"),
                "notes": list(s.get("notes", [])),
            }
        )
    base = next((r["machining_time_s"] for r in rows if r["controller"] == "constant_feed"), None)
    for r in rows:
        # Only a job that finished its path has a machining time to compare.
        done = r["finished_reason"] == "path_finished"
        r["time_saved_pct"] = (1 - r["machining_time_s"] / base) * 100 if base and done else math.nan
        if math.isnan(r["time_saved_pct"]):
            r["notes"].append(_why_no_saving(r, base))
    return rows, params


def _why_no_saving(row: dict[str, Any], base: float | None) -> str:
    if math.isnan(row["machining_time_s"]):
        return "time_saved_pct: not a machining job (no cutting force): nothing to save"
    if not base:
        return "time_saved_pct: no constant-feed row to compare with"
    if row["fault"]:
        return f"time_saved_pct: the run stopped at {row['run_time_s']:.1f} s in FAULT ({row['fault']}), before the end of the path"
    return f"time_saved_pct: the run ended ({row['finished_reason']}) before the end of the path"


#: The figures the table shows; a note (``"KEY[, KEY…]: why"``) about any of them is printed under it.
TABLE_KEYS = frozenset(
    {
        "error_max_pct",
        "error_rms_pct",
        "entry_peak_pct",
        "saturated_fraction",
        "peak_output",
        "time_saved_pct",
        "machining_time_s",
    }
)


def _cell(value: float, width: int, digits: int) -> str:
    """A number, or ``—`` for NaN (its reason is in the notes under the table)."""
    return f"{'—':>{width}}" if math.isnan(value) else f"{value:>{width}.{digits}f}"


def format_table(cfg: JobConfig, rows: list[dict[str, Any]], params: dict[str, float]) -> str:
    case = cfg.control.pole_case if cfg.control.poles is None else "custom"
    unit = "N" if cfg.setpoint.kind == "constant" else ""
    machining = any(not math.isnan(r["machining_time_s"]) for r in rows)
    time_key, time_head = ("machining_time_s", "time s") if machining else ("run_time_s", "run s")
    out = [
        f"{cfg.job.name}, pole case {case}, noise {cfg.backend.sim.noise_pct if cfg.backend.sim else 0} %",
        f"{'controller':<28} {'err max %':>9} {'err rms %':>9} {time_head:>8} {'saved %':>8} {'peak ' + unit:>8}"
        f" {'entry %':>8} {'sat %':>6}  state",
    ]
    for r in rows:
        state = f"{r['final_state']} ({r['fault']})" if r["fault"] else r["final_state"]
        out.append(
            f"{r['label']:<28} {_cell(r['error_max_pct'], 9, 2)} {_cell(r['error_rms_pct'], 9, 2)}"
            f" {_cell(r[time_key], 8, 2)} {_cell(r['time_saved_pct'], 8, 1)} {_cell(r['peak_output'], 8, 1)}"
            f" {_cell(r['entry_peak_pct'], 8, 1)} {_cell(r['saturated_fraction'] * 100, 6, 1)}  {state}"
        )
    if "feed_mm_min" in params:
        out.append(
            f"(constant feed {params['feed_mm_min']:.0f} mm/min for the deepest cut; PI kp={params['pi_kp']:.3g},"
            f" ki={params['pi_ki']:.3g} tuned at {params['pi_tuning_depth_mm']:.2f} mm)"
        )
    # Only the notes of the columns shown; a note every row shares is printed once.
    shown = [(r["label"], n) for r in rows for n in r["notes"] if TABLE_KEYS & set(n.split(":", 1)[0].split(", "))]
    if shown:
        out.append("notes (— in the table):")
        for note in dict.fromkeys(n for _, n in shown):
            labels = [label for label, n in shown if n == note]
            who = "every row" if len(labels) == len(rows) > 1 else ", ".join(labels)
            out.append(f"  {who}: {note}")
    return "\n".join(out)
