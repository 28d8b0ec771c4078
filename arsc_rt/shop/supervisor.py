"""The per-period shop-floor supervision of a job: tools, overload reactions, wear, savings.

The input task calls :meth:`ShopSupervisor.period` at the start of every control period that
is not a fault (tool changes, the machine's operation; ``True`` = the feed is held by an
overload reaction) and
:meth:`ShopSupervisor.command` with the command it is about to post (the overload reaction,
the wear estimate and the savings figures; it returns the command to post).

**Tool changes.** The job's ``shop.tool`` is in the spindle at the start; ``shop.tool_changes``
change it at points of the path (the position is the integral of the measured feed), and a
backend that reports the tool (``Operation.tool``, e.g. LinuxCNC's ``iocontrol.0.tool-number``)
changes it through the input task's ``tool_change_hooks`` (:meth:`backend_tool`). From the change on, the new tool's
set point, feed limits (floor, maximum), idle feed and soft entry apply. A new tool with a
learned model (``learned_model``) re-seeds the law with it: the estimator starts again at the
tool's θ0 with its directions and estimator settings and the initial covariance, the gains are
designed for that θ0, and the law re-enters bumpless (as after an air cut); gain solves of the
old model still under way are dropped. A tool without one keeps the running model.

**Teach-in.** A tool whose set point is learned (``learned_setpoint``) and that the job names in
``shop.teach_in`` cuts with the control off at its programmed feed (the input task's PAUSED
mode, :attr:`teach_in_v`); its reference force is recorded over the engaged periods and stored
when the tool leaves the spindle or the job ends in order (:mod:`arsc_rt.shop.teachin`). The
jobs after it run that tool at ``factor`` × the reference.

**Graded overload reactions.** The force above the set point by the tool's ``margin_pct`` for
longer than its ``time_s``, while the command already sits on the feed floor (the law wants
less feed than the floor allows), fires the tool's reaction, once per overload: the next one
can fire only after the force has been back under the set point for ``time_s``.

- ``alarm``: an event; the control goes on at the floor.
- ``feed_hold``: an event and feed hold from the next period on, held (the law paused, as in
  an air cut) until the operator resumes (:meth:`resume`; a backend reporting the machine's
  operation resumes on its re-enable), as a CNC feed hold. The job is not ended.
- ``feed_hold_stop``: an event, feed hold and the job ends in order (``FINALIZED`` with
  ``finished_reason: overload_stop``): the machine is sound, the cut is not, so it is not a
  ``FAULT``.

The hard force limit stays the last line, in the sampler, on every sample.

**Wear.** The process gain is the force per feed of the estimator's model: for the regulated
force row of θ, the sum of its feed coefficients over one minus the sum of its own
autoregressive ones (the steady-state gain), in N per mm/min; divided by the declared depth
of cut (``shop.engagement_mm``) it is the cutting coefficient, N/(mm · mm/min), which rises as
the tool wears. Over the closed-loop periods at the set point after ``run.settle_s`` its
median, spread and count go to the history (the median: a local hard spot, whose depth the
job does not declare, raises the process gain too, and must not look like wear); the ratio of
the running median to the tool's reference (the fresh tool's) is the wear fraction, and
``wear_warning`` / ``wear_limit`` fire (once per job each) when it reaches the tool's limits,
judged once the tool has ``min_periods`` estimates in the job.

Each reaction and each wear event is one structured log event and one row of ``events.csv``
in the run record (written and synced at once).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import structlog

from arsc_rt.config.tools import ShopSection, ToolEntry
from arsc_rt.errors import ConfigError
from arsc_rt.shop.teachin import TeachIn, store_reference

if TYPE_CHECKING:
    from arsc_rt.config.schema import JobConfig
    from arsc_rt.runtime.estimator import InputTask
    from arsc_rt.runtime.supervisor import PeriodGuard

log = structlog.get_logger("arsc_rt.shop")

CLOSED_LOOP = ("AUTO", "FALLBACK")
EVENT_COLUMNS = ["t_s", "step", "event", "tool", "fields"]


@dataclass
class ToolStats:
    """The savings and wear figures of one tool within one job."""

    tool: int
    t_first_s: float
    t_last_s: float = 0.0
    periods: int = 0
    control_periods: int = 0
    cut_mm: float = 0.0
    force_sum: float = 0.0
    force_peak_n: float = math.nan
    feed_min_mm_min: float = math.nan
    reactions: dict[str, int] = field(default_factory=dict)
    wear_samples: list[float] = field(default_factory=list)

    def add_force(self, force: float) -> None:
        self.force_sum += force
        self.force_peak_n = force if not self.force_peak_n >= force else self.force_peak_n

    def add_feed(self, feed: float) -> None:
        self.feed_min_mm_min = feed if not self.feed_min_mm_min <= feed else self.feed_min_mm_min


def depth_fn(engagement: float | list[tuple[float, float]] | None) -> Callable[[float], float] | None:
    """The declared depth of cut along the path (piecewise linear, zero outside a profile)."""
    if engagement is None:
        return None
    if isinstance(engagement, (int, float)):
        value = float(engagement)
        return lambda x: value
    xs = [float(p[0]) for p in engagement]
    ds = [float(p[1]) for p in engagement]
    if len(xs) == 1:
        return lambda x: ds[0] if x >= xs[0] else 0.0
    return lambda x: float(np.interp(x, xs, ds)) if xs[0] <= x <= xs[-1] else 0.0


class ProcessGain:
    """Force per feed of the regulated output's row of θ (the model's steady-state gain), in N/(mm/min)."""

    def __init__(self, cfg: "JobConfig") -> None:
        outs = cfg.measurement.outputs
        self.alpha = len(outs)
        self.n = cfg.model.n
        self.n_params = self.n * self.alpha + (cfg.model.m + 1) * cfg.model.inputs
        self.force = cfg.model.regulated[0]
        feeds = [i for i, o in enumerate(outs) if o.kind == "feed"]
        self.feed = feeds[0] if feeds else None
        self.scale = (outs[self.force].scale / outs[self.feed].scale) if self.feed is not None else math.nan

    @property
    def available(self) -> bool:
        return self.feed is not None

    def __call__(self, theta: list[float]) -> float:
        if self.feed is None or len(theta) < (self.force + 1) * self.n_params:
            return math.nan
        row = theta[self.force * self.n_params : (self.force + 1) * self.n_params]
        own = sum(row[k * self.alpha + self.force] for k in range(self.n))
        cross = sum(row[k * self.alpha + self.feed] for k in range(self.n))
        if not own < 1.0:
            return math.nan
        return cross / (1.0 - own) * self.scale


class ShopSupervisor:
    def __init__(
        self,
        cfg: "JobConfig",
        *,
        estimator: "InputTask",
        guard: "PeriodGuard",
        theta: Callable[[], list[float]],
        job_reference: Callable[[float], float],
        out_dir: Path | None,
        reference_coefficients: dict[int, float] | None = None,
        law: Any = None,
    ) -> None:
        shop = cfg.shop
        assert shop is not None
        self.cfg = cfg
        self.section: ShopSection = shop
        self.estimator = estimator
        self.guard = guard
        self.theta = theta
        self.job_reference = job_reference
        self.period_s = estimator.period_s
        self.safe_v = estimator.safe_v
        self.out_dir = out_dir
        self.gain = ProcessGain(cfg)
        self.depth = depth_fn(shop.engagement_mm)
        self.settle_s = cfg.run.settle_s
        self.history_refs = dict(reference_coefficients or {})
        self.law = law
        #: The teach-in of the tool in the spindle (None: not a teach-in) and those finished.
        self.teach: TeachIn | None = None
        self.teach_in_results: dict[int, dict[str, Any]] = {}
        self._job_failed = False
        self.tool: int = shop.tool
        self.entry: ToolEntry = shop.entry(shop.tool)
        self._changes = list(shop.tool_changes)
        self.x_mm = 0.0
        self.holding = False
        self.stop_reason: str | None = None
        self.events: list[dict[str, Any]] = []
        self.reaction_counts: dict[str, int] = {"alarm": 0, "feed_hold": 0, "feed_hold_stop": 0}
        self.stats: list[ToolStats] = []
        self._over_since: float | None = None
        self._under_since: float | None = None
        self._armed = True
        self._closed_since: float | None = None
        self._wear_median = math.nan
        self._wear_fired: set[str] = set()
        self._events_fh: Any = None
        self.history_path: Path | None = None
        self._pending_tool: int | None = None
        self._op_enabled: bool | None = None
        self._op_setpoint: float | None = None
        self._finished: dict[str, Any] | None = None
        #: The newest estimates (for the metrics): process gain N/(mm/min), cutting coefficient
        #: N/(mm·mm/min), and its ratio to the tool's reference.
        self.process_gain = math.nan
        self.coefficient = math.nan
        self.wear_fraction = math.nan
        self._apply(0.0, first=True)

    @classmethod
    def for_job(cls, job: Any) -> "ShopSupervisor":
        """The supervision of a :class:`arsc_rt.runtime.engine.Job` whose config has a ``shop:`` section.

        The tools without a configured reference coefficient take their teach-in from the
        history database of the record folder (the first job of the tool with a wear estimate).
        """
        from arsc_rt.runtime import build
        from arsc_rt.shop.history import History

        cfg = job.cfg
        refs: dict[int, float] = {}
        db = History.path_for(job.out_dir)
        if db is not None and db.exists():
            refs = History(db).reference_coefficients()
        shop = cls(
            cfg,
            estimator=job.estimator,
            guard=job.period_guard,
            theta=job.law.theta,
            job_reference=build.reference_fn(cfg),
            out_dir=job.out_dir,
            reference_coefficients=refs,
            law=job.law,
        )
        shop.history_path = db if cfg.shop is not None and cfg.shop.history else None
        job.estimator.shop = shop
        job.estimator.tool_change_hooks.append(shop.backend_tool)
        return shop

    # -- tools ---------------------------------------------------------------------------
    def on_tool_change(self, tool: int, t_s: float) -> None:
        """The tool in the spindle changed (the job's schedule or the backend's report)."""
        if tool == self.tool:
            return
        if tool not in self.section.table.tools:
            self._event(
                "unknown_tool",
                t_s,
                -1,
                level="error",
                reported=tool,
                note="the tool is not in the tool table; the previous tool's values stay in force",
            )
            return
        self._end_teach_in(t_s)
        old, self.tool = self.tool, tool
        self.entry = self.section.entry(tool)
        self._event("tool_change", t_s, -1, old=old, new=tool, x_mm=round(self.x_mm, 3))
        self._apply(t_s, first=False)

    def _apply(self, t_s: float, *, first: bool) -> None:
        e, cfg, est, g = self.entry, self.cfg, self.estimator, self.guard
        learned = self.section.learned_setpoint_n(self.tool)
        teaching = e.learned_setpoint is not None and self.tool in self.section.teach_in
        if e.setpoint_n is not None or (learned is not None and not teaching):
            sp = float(e.setpoint_n if e.setpoint_n is not None else learned)  # type: ignore[arg-type]
            est.reference = lambda t: sp
        elif not first:
            est.reference = self.job_reference
        if e.learned_setpoint is not None and learned is None and not teaching:
            # (a tool the machine reports outside the job's schedule: the job's were checked at load)
            self._event(
                "no_learned_reference",
                t_s,
                -1,
                level="error",
                note="the tool's set point is learned but has no reference yet; the job's set point applies",
            )
        g.feed_min_mm_min = e.feed_min_mm_min if e.feed_min_mm_min is not None else cfg.limits.feed_min_mm_min
        g.feed_max_mm_min = e.feed_max_mm_min if e.feed_max_mm_min is not None else cfg.limits.feed_max_mm_min
        g.feed_ceiling_v = min(g.u_max_v, g.feed_max_mm_min / g.feed_per_volt_mm_min)
        idle = e.idle_feed_mm_min if e.idle_feed_mm_min is not None else cfg.safety.idle_feed_mm_min
        est.idle_v = g.idle_command_v(idle)
        est.entry_ramp_s = e.entry_ramp_s if e.entry_ramp_s is not None else cfg.setpoint.entry_ramp_s
        self._over_since, self._under_since, self._armed = None, None, True
        self._wear_median = math.nan
        self._wear_fired = set()
        self.stats.append(ToolStats(self.tool, t_first_s=t_s, t_last_s=t_s))
        if teaching:
            assert e.learned_setpoint is not None and e.programmed_feed_mm_min is not None
            self.teach = TeachIn(
                self.tool,
                feed_mm_min=e.programmed_feed_mm_min,
                skip_s=e.learned_setpoint.skip_s,
                engaged_n=max(g.air_cut_force_n, 0.0),
            )
            self._event("teach_in_start", t_s, -1, feed_mm_min=e.programmed_feed_mm_min)
        if not first:
            self._apply_model(t_s)

    def _apply_model(self, t_s: float) -> None:
        """The new tool's learned model takes over (see the module); a tool without one keeps the running model."""
        from arsc_rt.runtime.supervisor import Mode

        tool_cfg = self.section.tool_model(self.tool)
        refused = self.section._tool_model_errors.get(self.tool)
        if refused is not None:
            self._event("tool_model_refused", t_s, -1, level="error", reason=refused, note="the running model stays")
        if tool_cfg is None or self.law is None:
            return
        m, e = tool_cfg.model, tool_cfg.estimator
        theta0 = np.array(m.theta0, dtype=float)
        accepted, reason = self.law.reseed(
            theta0,
            adapt_mask=None if m.adapt is None else np.array(m.adapt, dtype=bool),
            adapt_directions=m.directions,
            dead_zone=e.dead_zone,
            k0=e.k0,
            reset_period=e.reset_period,
            forgetting=e.forgetting,
        )
        step = int(round(t_s / self.period_s))
        self.estimator.reseed_step = step
        if self.estimator.mode.value in CLOSED_LOOP:
            self.estimator.mode = Mode.AIRCUT  # the next cutting period re-enters bumpless
        self._event(
            "tool_model",
            t_s,
            step,
            level="info" if accepted else "warning",
            design_accepted=accepted,
            design=reason,
            theta0=[round(float(v), 6) for v in theta0.ravel()],
            gains=[round(float(v), 6) for v in self.law.gains()],
        )

    @property
    def teach_in_v(self) -> float | None:
        """The command of a teach-in period (the programmed feed, volts), or None: not a teach-in."""
        if self.teach is None or self.holding:
            return None
        return self.guard.idle_command_v(self.teach.feed_mm_min)

    def _end_teach_in(self, t_s: float) -> None:
        """The teach-in tool leaves the spindle (or the job ends): store its reference."""
        teach, self.teach = self.teach, None
        if teach is None:
            return
        if self._job_failed or not teach.forces:
            why = "the job did not end in order" if self._job_failed else "no engaged period in the cut"
            self._event("teach_in_failed", t_s, -1, level="error", reason=why, periods=len(teach.forces))
            self.teach_in_results[teach.tool] = {"stored": False, "reason": why}
            return
        rec = teach.record(self.cfg.job.name, self.out_dir)
        store = self.section._learned_path
        stored = False
        if store is None:
            log.error("teach_in_store_failed", tool=teach.tool, error="the tool table was not loaded")
        else:
            try:
                store_reference(store, teach.tool, rec)
                stored = True
            except (OSError, ConfigError) as err:
                log.error("teach_in_store_failed", tool=teach.tool, error=str(err))
        self.teach_in_results[teach.tool] = {**rec, "stored": stored, "store": store}
        self._event(
            "teach_in",
            t_s,
            -1,
            reference_n=rec["reference_n"],
            periods=rec["periods"],
            stored=stored,
        )

    def reference_coefficient(self, tool: int | None = None) -> float | None:
        tool = self.tool if tool is None else tool
        ref = self.section.entry(tool).wear.reference_coefficient
        return ref if ref is not None else self.history_refs.get(tool)

    # -- the input task's hooks ----------------------------------------------------------
    def backend_tool(self, tool: int | None) -> None:
        """The backend reported a tool change (the input task's ``tool_change_hooks``); applied next period."""
        if tool is not None:
            self._pending_tool = tool

    def period(self, t_s: float, y_phys: list[float], op: Any = None) -> bool:
        """Start of a control period: advance the position, make a tool change; True = hold the feed.

        ``op`` is the machine's :class:`hal.base.Operation` of this period, if the backend
        reports one: its re-enable after a disable is the operator's resume of a feed hold.
        """
        if self._pending_tool is not None:
            tool, self._pending_tool = self._pending_tool, None
            self.on_tool_change(tool, t_s)
        self._op_setpoint = op.setpoint if op is not None else None
        if op is not None:
            if self.holding and op.enabled and self._op_enabled is False:
                self.resume(t_s)
            self._op_enabled = bool(op.enabled)
        feed_i = self.gain.feed if self.gain.feed is not None else self.estimator.feed
        if feed_i is not None:
            feed = y_phys[feed_i]
            if feed == feed and feed > 0:
                self.x_mm += feed * self.period_s / 60.0
        while self._changes and self.x_mm >= self._changes[0].x_mm:
            self.on_tool_change(self._changes.pop(0).tool, t_s)
        if self.holding:
            self.stats[-1].t_last_s = t_s + self.period_s  # the tool is in the spindle while held
            if self.guard.force_output is not None:
                # The force decays under the hold: that is not a breakage on resuming.
                self.guard.last_force_n = y_phys[self.guard.force_output]
        return self.holding

    def resume(self, t_s: float) -> None:
        """The operator resumes after a feed hold: the law re-enters bumpless (soft entry)."""
        if self.holding and self.stop_reason is None:
            self.holding = False
            self._event("feed_hold_released", t_s, -1)
            from arsc_rt.runtime.supervisor import Mode

            self.estimator.mode = Mode.AIRCUT  # the next cutting period enters closed loop anew

    def command(self, t_s: float, step: int, mode: str, y_phys: list[float], r_phys: float, u_cmd: float) -> float:
        """The command about to be posted: check the overload, track wear and savings; return the command."""
        st = self.stats[-1]
        st.periods += 1
        st.t_last_s = t_s + self.period_s
        force = y_phys[self.gain.force] if self.gain.force < len(y_phys) else math.nan
        feed_i = self.gain.feed if self.gain.feed is not None else self.estimator.feed
        feed = y_phys[feed_i] if feed_i is not None else math.nan
        if self.teach is not None and mode == "PAUSED":
            self.teach.add(t_s, force, feed)
        if mode not in CLOSED_LOOP or force != force:
            self._closed_since = None
            self._over_since = None
            return u_cmd
        if self._closed_since is None:
            self._closed_since = t_s
        st.control_periods += 1
        st.add_force(force)
        if feed == feed:
            st.cut_mm += max(feed, 0.0) * self.period_s / 60.0
        # The set point in force: the program's (the machine's operation) while it gives one.
        sp = float(self._op_setpoint) if self._op_setpoint is not None else float(self.estimator.reference(t_s))
        at_setpoint = abs(r_phys - sp) <= 1e-9 * max(1.0, abs(sp))
        if at_setpoint and feed == feed:
            st.add_feed(feed)
        u_out = self._overload(t_s, step, force, sp, u_cmd, st)
        if at_setpoint and t_s >= self._closed_since + self.settle_s:
            self._wear(t_s, step, st)
        return u_out

    # -- overload ------------------------------------------------------------------------
    def _overload(self, t_s: float, step: int, force: float, sp: float, u_cmd: float, st: ToolStats) -> float:
        spec = self.entry.overload
        floor_v = self.guard.feed_min_mm_min / self.guard.feed_per_volt_mm_min
        at_floor = self.guard.feed_min_mm_min > 0 and u_cmd <= floor_v * (1 + 1e-9) + 1e-12
        over = force > sp * (1.0 + spec.margin_pct / 100.0)
        # Re-armed once the force has been back under the set point for the reaction's time (a
        # single noisy period under it, the loop still working through the same overload, is not
        # the end of that overload).
        if force < sp:
            if self._under_since is None:
                self._under_since = t_s
            if t_s - self._under_since + self.period_s >= spec.time_s - 1e-9:
                self._armed = True
        else:
            self._under_since = None
        if not (over and at_floor and self._armed):
            self._over_since = None
            return u_cmd
        if self._over_since is None:
            self._over_since = t_s
        if t_s - self._over_since + self.period_s < spec.time_s - 1e-9:
            return u_cmd
        self._armed, self._over_since = False, None
        kind = spec.reaction
        self.reaction_counts[kind] += 1
        st.reactions[kind] = st.reactions.get(kind, 0) + 1
        self._event(
            "overload_reaction",
            t_s,
            step,
            level="warning",
            reaction=kind,
            force_n=round(force, 3),
            setpoint_n=round(sp, 3),
            margin_pct=spec.margin_pct,
            time_s=spec.time_s,
            feed_min_mm_min=self.guard.feed_min_mm_min,
        )
        if kind == "alarm":
            return u_cmd
        self.holding = True
        if kind == "feed_hold_stop":
            self.stop_reason = "overload_stop"
        return self.safe_v

    # -- wear --------------------------------------------------------------------------
    def _wear(self, t_s: float, step: int, st: ToolStats) -> None:
        if self.depth is None or not self.gain.available:
            return
        depth = self.depth(self.x_mm)
        if not depth > 0:
            return
        g = self.gain(self.theta())
        if not math.isfinite(g):
            return
        self.process_gain = g
        kc = g / depth
        self.coefficient = kc
        st.wear_samples.append(kc)
        if len(st.wear_samples) < self.entry.wear.min_periods:
            return
        # The median of this tool's periods so far: wear is slow, and a local hard spot (which
        # also raises the process gain, the depth being hidden) must not look like it.
        self._wear_median = float(np.median(st.wear_samples))
        ref = self.reference_coefficient()
        if ref is None:
            return
        self.wear_fraction = self._wear_median / ref
        spec = self.entry.wear
        for name, bound in (("wear_warning", spec.warning), ("wear_limit", spec.limit)):
            if self.wear_fraction >= bound and name not in self._wear_fired:
                self._wear_fired.add(name)
                self._event(
                    name,
                    t_s,
                    step,
                    level="warning" if name == "wear_warning" else "error",
                    wear_fraction=round(self.wear_fraction, 4),
                    bound=bound,
                    coefficient=round(self._wear_median, 6),
                    reference_coefficient=ref,
                )

    # -- events and figures --------------------------------------------------------------
    def _event(self, name: str, t_s: float, step: int, level: str = "info", **fields: Any) -> None:
        event = {"t_s": round(t_s, 4), "step": step, "event": name, "tool": self.tool, **fields}
        self.events.append(event)
        getattr(log, level)(name, **{k: v for k, v in event.items() if k != "event"})
        if self.out_dir is None:
            return
        try:
            if self._events_fh is None:
                path = self.out_dir / "events.csv"
                self._events_fh = open(path, "w", encoding="utf-8", newline="")
                csv.writer(self._events_fh).writerow(EVENT_COLUMNS)
            extra = {k: v for k, v in event.items() if k not in EVENT_COLUMNS}
            csv.writer(self._events_fh).writerow([event["t_s"], step, name, self.tool, json.dumps(extra)])
            self._events_fh.flush()
            os.fsync(self._events_fh.fileno())
        except OSError as err:
            log.error("events_write_failed", error=str(err))

    def close(self) -> None:
        if self._events_fh is not None:
            try:
                self._events_fh.close()
            except OSError:
                pass
            self._events_fh = None

    def tool_figures(self) -> list[dict[str, Any]]:
        """Per tool of the job (merged over its spells in the spindle): savings and wear figures."""
        merged: dict[int, list[ToolStats]] = {}
        for st in self.stats:
            merged.setdefault(st.tool, []).append(st)
        out = []
        for tool, spells in merged.items():
            entry = self.section.entry(tool)
            control_s = sum(s.control_periods for s in spells) * self.period_s
            cut_mm = sum(s.cut_mm for s in spells)
            n_force = sum(s.control_periods for s in spells)
            peaks = [s.force_peak_n for s in spells if s.force_peak_n == s.force_peak_n]
            feeds = [s.feed_min_mm_min for s in spells if s.feed_min_mm_min == s.feed_min_mm_min]
            feed_min = min(feeds) if feeds else math.nan
            conservative = entry.programmed_feed_mm_min if entry.programmed_feed_mm_min is not None else feed_min
            saved = (
                (cut_mm / conservative * 60.0 - control_s)
                if conservative and conservative == conservative
                else math.nan
            )
            reactions: dict[str, int] = {}
            for s in spells:
                for k, v in s.reactions.items():
                    reactions[k] = reactions.get(k, 0) + v
            wear = [w for s in spells for w in s.wear_samples]
            kc = float(np.median(wear)) if wear else math.nan
            # A robust spread (the interquartile range of a normal distribution is 1.349 sd).
            kc_std = float(np.subtract(*np.percentile(wear, [75, 25])) / 1.349) if len(wear) > 3 else math.nan
            ref = self.reference_coefficient(tool)
            out.append(
                {
                    "tool": tool,
                    "machining_time_s": sum(s.t_last_s - s.t_first_s for s in spells),
                    "control_time_s": control_s,
                    "cut_length_mm": cut_mm,
                    "conservative_feed_mm_min": conservative,
                    "time_saved_s": saved,
                    "force_peak_n": max(peaks) if peaks else math.nan,
                    "force_mean_n": (sum(s.force_sum for s in spells) / n_force) if n_force else math.nan,
                    "feed_min_mm_min": feed_min,
                    "reactions": reactions,
                    "coefficient": kc,
                    "coefficient_std": kc_std,
                    "coefficient_samples": len(wear),
                    "reference_coefficient": ref,
                    "wear_fraction": (kc / ref) if ref and kc == kc else math.nan,
                    "wear_events": sorted(
                        {e["event"] for e in self.events if e["tool"] == tool and e["event"].startswith("wear_")}
                    ),
                }
            )
        return out

    def summary(self) -> dict[str, Any]:
        return {
            "tool": self.tool,
            "tools_file": self.section._table_path,
            "reactions": dict(self.reaction_counts),
            "stop_reason": self.stop_reason,
            "holding": self.holding,
            "process_gain": self.process_gain,
            "coefficient": self.coefficient,
            "wear_fraction": self.wear_fraction,
            "tools": self.tool_figures(),
            "teach_in": {str(k): v for k, v in self.teach_in_results.items()},
            "learned_setpoints": {
                str(t): self.section.learned_setpoint_n(t)
                for t in self.section.tools()
                if self.section.learned_setpoint_n(t) is not None
            },
            "events": list(self.events),
        }

    def finish(self, job_summary: dict[str, Any]) -> dict[str, Any]:
        """At the end of the job: the shop part of summary.json, appended once to the history."""
        if self._finished is not None:
            return self._finished
        self._job_failed = job_summary.get("final_state") == "FAULT" or bool(job_summary.get("fault"))
        self._end_teach_in(self.stats[-1].t_last_s if self.stats else 0.0)
        self.close()
        out = self.summary()
        if self.history_path is not None and self.out_dir is not None:
            from arsc_rt.shop.history import History, HistoryError

            try:
                out["history_job_id"] = History(self.history_path).append(self.out_dir, job_summary, out)
            except HistoryError as err:
                log.error("history_write_failed", error=str(err))
                out["history_job_id"] = None
        self._finished = out
        return out
