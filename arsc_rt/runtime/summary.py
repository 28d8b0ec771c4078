"""The run summary: force-regulation quality, machining time, gain updates, timing health."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from arsc_rt.runtime import build

if TYPE_CHECKING:
    from arsc_rt.runtime.engine import Job

CLOSED_LOOP_MODES = ("AUTO", "FALLBACK")

#: Why a figure that needs samples is NaN when the run recorded none of them.
_NO_SAMPLE_NOTES = {
    "peak_output": "no finite regulated output was recorded",
    "u_min_v": "no finite drive command was recorded",
    "u_max_v": "no finite drive command was recorded",
    "feed_mean_mm_min": "no finite feed was recorded",
    "realtime_factor": "no wall time was measured (the run did not start sampling)",
}


def is_machining(job: "Job") -> bool:
    """A cutting job (a force output): only such a job has a machining time."""
    return any(o.kind == "force_peak" for o in job.cfg.measurement.outputs)


def _explain_nans(summary: dict[str, Any], finished_reason: str) -> None:
    """Give every NaN figure of ``summary`` a note, the specific reason where one is known."""
    notes: list[str] = summary["notes"]
    for key, value in list(summary.items()):
        if not (isinstance(value, float) and math.isnan(value)):
            continue
        if any(key in note.split(":", 1)[0].split(", ") for note in notes):
            continue
        notes.append(
            f"{key}: {_NO_SAMPLE_NOTES.get(key, 'not measured in this run')} (the run ended: {finished_reason})"
        )


def error_stats(job: "Job") -> dict[str, Any]:
    """Error max/rms in % of the set point (or amplitude), after ``settle_s`` of closed loop."""
    cfg = job.cfg
    start = job.estimator.closed_loop_start_s
    scale = build.error_scale(cfg)
    if start is None:
        return {"error_max_pct": math.nan, "error_rms_pct": math.nan, "closed_loop_start_s": None, "error_samples": 0}
    t0 = start + cfg.run.settle_s
    rows = job.rows
    if job.finished_reason == "path_finished" and rows:
        # The last period is the one in which the tool left the workpiece: an exit, not regulation.
        rows = rows[:-1]
    errs = [
        (r.output - r.reference) / scale * 100.0
        for r in rows
        if r.t_s >= t0 and r.mode in CLOSED_LOOP_MODES and r.output == r.output
    ]
    if not errs:
        return {"error_max_pct": math.nan, "error_rms_pct": math.nan, "closed_loop_start_s": start, "error_samples": 0}
    e = np.asarray(errs)
    return {
        "error_max_pct": float(np.max(np.abs(e))),
        "error_rms_pct": float(np.sqrt(np.mean(e * e))),
        "error_mean_pct": float(np.mean(e)),
        "closed_loop_start_s": start,
        "error_samples": int(e.size),
    }


def closed_loop_stats(job: "Job") -> dict[str, Any]:
    """Figures over the WHOLE closed loop (entry included), and why any of them is NaN.

    - ``error_max_all_pct`` / ``error_rms_all_pct``: the error from the first closed-loop
      period to the end, in % of the set point (or amplitude);
    - ``entry_peak_n`` / ``entry_peak_pct``: the largest regulated output within ``settle_s``
      of entering closed loop, in its unit and in % of the set point;
    - ``saturated_fraction``: the fraction of closed-loop periods whose command sat at a
      limit of the drive (min_v or max_v);
    - ``notes``: one sentence per NaN figure saying why.
    """
    cfg = job.cfg
    start = job.estimator.closed_loop_start_s
    scale = build.error_scale(cfg)
    notes: list[str] = []
    nan = math.nan
    out: dict[str, Any] = {
        "error_max_all_pct": nan,
        "error_rms_all_pct": nan,
        "entry_peak_n": nan,
        "entry_peak_pct": nan,
        "saturated_fraction": nan,
    }
    if start is None:
        notes.append(f"{', '.join(out)}: no closed-loop period (the run ended before the closed loop started)")
        out["notes"] = notes
        return out
    rows = job.rows
    if job.finished_reason == "path_finished" and rows:
        rows = rows[:-1]
    loop = [r for r in rows if r.t_s >= start and r.mode in CLOSED_LOOP_MODES]
    errs = [(r.output - r.reference) / scale * 100.0 for r in loop if r.output == r.output]
    if errs:
        e = np.asarray(errs)
        out["error_max_all_pct"] = float(np.max(np.abs(e)))
        out["error_rms_all_pct"] = float(np.sqrt(np.mean(e * e)))
    else:
        notes.append("error_max_all_pct, error_rms_all_pct: no closed-loop period with a finite output")
    entry = [r.output for r in loop if r.t_s < start + cfg.run.settle_s and r.output == r.output]
    if entry:
        peak = float(max(entry))
        out["entry_peak_n"] = peak
        sp = abs(cfg.setpoint.value)
        if sp > 0 and cfg.setpoint.kind == "constant":
            out["entry_peak_pct"] = peak / sp * 100.0
        else:
            notes.append("entry_peak_pct: the set point is not a non-zero constant")
    else:
        notes.append("entry_peak_n, entry_peak_pct: no finite output within settle_s of entering closed loop")
    if loop:
        lo, hi = cfg.actuator.min_v, cfg.actuator.max_v
        tol = 1e-9 * max(hi - lo, 1.0)
        sat = sum(1 for r in loop if r.u == r.u and (r.u <= lo + tol or r.u >= hi - tol))
        out["saturated_fraction"] = sat / len(loop)
    else:
        notes.append("saturated_fraction: no closed-loop period")
    t_end = rows[-1].t_s if rows else start
    if t_end < start + cfg.run.settle_s:
        notes.append(
            f"error_max_pct, error_rms_pct: the closed loop lasted {t_end - start:.3g} s, shorter than "
            f"run.settle_s = {cfg.run.settle_s:g} s"
        )
    out["notes"] = notes
    return out


def summarize(job: "Job", extra: Mapping[str, Any]) -> dict[str, Any]:
    cfg = job.cfg
    rows = job.rows
    outputs = [r.output for r in rows if r.output == r.output]
    inputs = [r.u for r in rows if r.u == r.u]
    feeds = [r.feed_mm_min for r in rows if r.feed_mm_min == r.feed_mm_min]
    accepted, rejected = job.law.counts
    gains = job.law.gains()
    summary: dict[str, Any] = {
        "job": cfg.job.name,
        "law": job.law_kind,
        "backend": cfg.backend.name,
        "pole_case": cfg.control.pole_case if cfg.control.poles is None else None,
        **error_stats(job),
        **closed_loop_stats(job),
        # The robot arm (no force output) machines nothing: it has a run time only.
        **({"machining_time_s": job.t_end_s} if is_machining(job) else {}),
        "run_time_s": job.t_end_s,
        "finished_reason": job.finished_reason,
        "final_state": job.lifecycle.state.value,
        "fault": job.fault_fields or None,
        "control_steps": len(rows),
        "gain_updates_accepted": accepted,
        "gain_updates_rejected": rejected,
        "last_gain_reject_reason": job.estimator.last_reject_reason or None,
        "max_abs_gain": float(max((abs(g) for g in gains), default=0.0)),
        "peak_output": float(max(outputs, default=math.nan)),
        "u_min_v": float(min(inputs, default=math.nan)),
        "u_max_v": float(max(inputs, default=math.nan)),
        "feed_mean_mm_min": float(np.mean(feeds)) if feeds else math.nan,
        "all_finite": bool(all(math.isfinite(v) for v in outputs + inputs)),
        "late_commands": job.sampler.late_commands,
        "last_command_v": list(job.backend.last_command) if job.backend.last_command is not None else None,
        "safe_command_v": list(job.backend.safe_command()),
        "nonfinite_samples": job.guard.nonfinite_total,
        "stale_samples": job.guard.stale_total,
        "supervisor_clamps": dict(job.period_guard.clamp_events),
        "tool_breakage_events": job.period_guard.breakage_events,
        "wall_time_s": job.wall_s,
        "realtime_factor": (job.t_end_s / job.wall_s) if job.wall_s > 0 else math.nan,
        "state_history": job.lifecycle.history,
        "backend_stats": job.backend.stats(),
    }
    if math.isnan(summary["error_max_pct"]) and not any(n.startswith("error_max_pct") for n in summary["notes"]):
        summary["notes"].append(
            f"error_max_pct, error_rms_pct: no closed-loop period after settle_s = {cfg.run.settle_s:g} s "
            f"(the run ended: {job.finished_reason})"
        )
    if isinstance(job.law, build.ArscLaw):
        summary["initial_design"] = job.law.initial_design_reason
    summary.update(job.estimator.stats.summary("estimator"))
    if job.gain_task is not None:
        summary.update(job.gain_task.stats.summary("gain"))
        summary["gain_jobs_dropped"] = job.gain_task.dropped_jobs
        # Solves the input task waited for (timing.gain_wait_s): back within the period, or not
        # (those acted from the next period).
        summary["gain_same_period"] = job.gain_task.same_period
        summary["gain_late"] = job.gain_task.late
    summary.update(extra)
    _explain_nans(summary, job.finished_reason)
    return summary
