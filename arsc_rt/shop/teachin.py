"""The learned (teach-in) reference per tool: the statistic of the teach-in cut and its store.

A tool whose entry has ``learned_setpoint`` runs with the set point ``factor`` × its learned
reference. The reference is recorded in a teach-in job (the tool named in ``shop.teach_in``):
while the tool is in the spindle the control is off and the feed is the tool's
``programmed_feed_mm_min`` (the constant feed the program would run), and each period's
regulated force (the per-revolution peak force) is taken while the tool is engaged (at least
``safety.air_cut_force_n``), except in the first ``skip_s`` of each engagement (the force's
entry transient). The reference is the median of these periods' forces: the peak-force level
of the engaged cut, which a local hard spot or the noise does not move.

The references live in one JSON file next to the tool table (``table.yaml`` →
``table.learned.json``), keyed by tool number. It is rewritten whole, through a temporary file
that is synced and renamed over the old one (then the folder synced): a process killed at any
moment (SIGKILL) leaves the old file or the new one, never a half-written one. The file is read
when a job is loaded: a reference taught later applies from the next job on.
"""

from __future__ import annotations

import json
import math
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from arsc_rt.errors import ConfigError
from arsc_rt.service.record import write_json_atomic

#: The statistic of the teach-in cut, as named in the store.
STATISTIC = "median of the per-period peak force over the engaged periods"


def learned_path(table_path: str | Path) -> Path:
    """The store of the learned references of a tool table: ``<table stem>.learned.json`` beside it."""
    p = Path(table_path)
    return p.with_name(p.stem + ".learned.json")


def load_learned(path: str | Path) -> dict[int, dict[str, Any]]:
    """The stored references (tool → record); {} when there is no file yet. ConfigError if unreadable."""
    p = Path(path)
    if not p.exists():
        return {}
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        tools = data["tools"]
        out = {int(k): dict(v) for k, v in tools.items()}
        for tool, rec in out.items():
            ref = float(rec["reference_n"])
            if not (math.isfinite(ref) and ref > 0):
                raise ValueError(f"tool {tool}: reference_n {ref} is not a positive number")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise ConfigError(
            f"{p}: got an unreadable store of learned references ({err}); expected the JSON "
            f"file arsc-rt writes after a teach-in (remove it to teach the tools again)"
        ) from None
    return out


def store_reference(path: str | Path, tool: int, record: dict[str, Any]) -> None:
    """Store (or replace) one tool's reference, the file rewritten atomically (see the module)."""
    p = Path(path)
    current = load_learned(p)
    current[int(tool)] = dict(record)
    write_json_atomic(p, {"tools": {str(k): current[k] for k in sorted(current)}})


class TeachIn:
    """The teach-in statistic of one tool's cut (fed one period at a time)."""

    def __init__(self, tool: int, *, feed_mm_min: float, skip_s: float, engaged_n: float) -> None:
        self.tool = tool
        self.feed_mm_min = float(feed_mm_min)
        self.skip_s = float(skip_s)
        self.engaged_n = float(engaged_n)
        self.forces: list[float] = []
        self.feeds: list[float] = []
        self._engaged_since: float | None = None

    def add(self, t_s: float, force: float, feed: float = math.nan) -> None:
        """One teach-in period: its regulated force (N) and measured feed (mm/min)."""
        if not (force == force and force >= self.engaged_n and force > 0):
            self._engaged_since = None
            return
        if self._engaged_since is None:
            self._engaged_since = t_s
        if t_s - self._engaged_since >= self.skip_s - 1e-9:
            self.forces.append(float(force))
            if feed == feed:
                self.feeds.append(float(feed))

    @property
    def reference_n(self) -> float:
        return float(np.median(self.forces)) if self.forces else math.nan

    def record(self, job: str, run_dir: Path | None) -> dict[str, Any]:
        """What the store keeps for the tool."""
        f = np.asarray(self.forces, dtype=float)
        return {
            "reference_n": round(self.reference_n, 6),
            "statistic": STATISTIC,
            "periods": int(f.size),
            "force_p05_n": round(float(np.percentile(f, 5)), 6),
            "force_p95_n": round(float(np.percentile(f, 95)), 6),
            "feed_mm_min": self.feed_mm_min,
            "feed_measured_mm_min": round(float(np.median(self.feeds)), 3) if self.feeds else None,
            "skip_s": self.skip_s,
            "job": job,
            "run_dir": str(run_dir) if run_dir is not None else None,
            "taught_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        }


def format_learned(table_path: str | Path, factors: dict[int, float]) -> str:
    """The learned references of a tool table, one line per tool (for ``arsc-rt history --tools``)."""
    store = learned_path(table_path)
    learned = load_learned(store)
    lines = [f"learned set points ({store}):"]
    for tool in sorted(factors):
        rec = learned.get(tool)
        if rec is None:
            lines.append(f"  tool {tool}: no learned reference yet (a job with shop.teach_in: [{tool}] records it)")
            continue
        ref = float(rec["reference_n"])
        lines.append(
            f"  tool {tool}: reference {ref:.2f} N x {factors[tool]:g} = set point {ref * factors[tool]:.2f} N "
            f"({rec.get('periods')} periods at {rec.get('feed_mm_min')} mm/min, job {rec.get('job')}, "
            f"{rec.get('taught_utc')})"
        )
    return "\n".join(lines)
