"""The savings and wear history: SQLite in the record folder (``history.sqlite``).

The record folder is the folder that holds the run directories (``record.dir``). At the end
of every job with a ``shop:`` section, one transaction appends one row to ``jobs`` and one
row per tool of the job to ``tool_runs``: a job appears with all its tools or not at all, and
a process killed at any moment (SIGKILL included) leaves the database consistent (SQLite's
rollback journal, ``synchronous=FULL``).

``arsc-rt history`` prints the rows as a table and ``--plot`` draws the wear trend per tool
(the cutting coefficient estimated per job, with its spread, and the wear limits) as a PNG.
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from arsc_rt.errors import RuntimeFault

DB_NAME = "history.sqlite"

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    finished_utc TEXT NOT NULL,
    run_dir TEXT NOT NULL,
    job TEXT NOT NULL,
    final_state TEXT,
    finished_reason TEXT,
    machining_time_s REAL
);
CREATE TABLE IF NOT EXISTS tool_runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id INTEGER NOT NULL REFERENCES jobs(id),
    tool INTEGER NOT NULL,
    machining_time_s REAL,
    control_time_s REAL,
    cut_length_mm REAL,
    conservative_feed_mm_min REAL,
    time_saved_s REAL,
    force_peak_n REAL,
    force_mean_n REAL,
    feed_min_mm_min REAL,
    alarms INTEGER NOT NULL DEFAULT 0,
    feed_holds INTEGER NOT NULL DEFAULT 0,
    feed_hold_stops INTEGER NOT NULL DEFAULT 0,
    coefficient REAL,
    coefficient_std REAL,
    coefficient_samples INTEGER NOT NULL DEFAULT 0,
    reference_coefficient REAL,
    wear_fraction REAL,
    wear_events TEXT NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS tool_runs_tool ON tool_runs(tool, job_id);
"""

TOOL_COLUMNS = (
    "tool",
    "machining_time_s",
    "control_time_s",
    "cut_length_mm",
    "conservative_feed_mm_min",
    "time_saved_s",
    "force_peak_n",
    "force_mean_n",
    "feed_min_mm_min",
    "alarms",
    "feed_holds",
    "feed_hold_stops",
    "coefficient",
    "coefficient_std",
    "coefficient_samples",
    "reference_coefficient",
    "wear_fraction",
    "wear_events",
)


class HistoryError(RuntimeFault):
    """The history database cannot be read or written."""


def _num(value: Any) -> Any:
    """SQLite has no NaN: a missing figure is NULL."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class History:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @staticmethod
    def path_for(run_dir: Path | None) -> Path | None:
        """The database of the record folder that holds ``run_dir``."""
        return None if run_dir is None else Path(run_dir).parent / DB_NAME

    def _connect(self, *, create: bool) -> sqlite3.Connection:
        if not create and not self.path.exists():
            raise HistoryError(f"{self.path}: no history database (no job with a shop: section has finished here)")
        try:
            conn = sqlite3.connect(self.path, timeout=10.0, isolation_level=None)
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            if create:
                conn.executescript(SCHEMA)
            return conn
        except sqlite3.Error as err:
            raise HistoryError(f"{self.path}: {err}") from None

    def append(self, run_dir: Path, job_summary: Mapping[str, Any], shop: Mapping[str, Any]) -> int:
        """One job and its tools, in one transaction; returns the job's id."""
        conn = self._connect(create=True)
        try:
            conn.execute("BEGIN IMMEDIATE")
            cur = conn.execute(
                "INSERT INTO jobs (finished_utc, run_dir, job, final_state, finished_reason, machining_time_s) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (
                    time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    str(run_dir),
                    str(job_summary.get("job")),
                    job_summary.get("final_state"),
                    job_summary.get("finished_reason"),
                    _num(job_summary.get("machining_time_s")),
                ),
            )
            job_id = int(cur.lastrowid or 0)
            for t in shop["tools"]:
                r = t["reactions"]
                values = (
                    t["tool"],
                    t["machining_time_s"],
                    t["control_time_s"],
                    t["cut_length_mm"],
                    t["conservative_feed_mm_min"],
                    t["time_saved_s"],
                    t["force_peak_n"],
                    t["force_mean_n"],
                    t["feed_min_mm_min"],
                    r.get("alarm", 0),
                    r.get("feed_hold", 0),
                    r.get("feed_hold_stop", 0),
                    t["coefficient"],
                    t["coefficient_std"],
                    t["coefficient_samples"],
                    t["reference_coefficient"],
                    t["wear_fraction"],
                    ",".join(t["wear_events"]),
                )
                conn.execute(
                    f"INSERT INTO tool_runs (job_id, {', '.join(TOOL_COLUMNS)}) "
                    f"VALUES (?, {', '.join('?' * len(TOOL_COLUMNS))})",
                    (job_id, *(_num(v) for v in values)),
                )
            conn.execute("COMMIT")
            return job_id
        except sqlite3.Error as err:
            try:
                conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass
            raise HistoryError(f"{self.path}: {err}") from None
        finally:
            conn.close()

    def rows(self, tool: int | None = None) -> list[dict[str, Any]]:
        """Every tool run, oldest first, with its job's name, state and run directory."""
        conn = self._connect(create=False)
        try:
            conn.row_factory = sqlite3.Row
            where, args = ("WHERE t.tool = ?", (tool,)) if tool is not None else ("", ())
            cur = conn.execute(
                "SELECT j.id AS job_id, j.finished_utc, j.job, j.run_dir, j.final_state, j.finished_reason, t.* "
                f"FROM tool_runs t JOIN jobs j ON j.id = t.job_id {where} ORDER BY j.id, t.id",
                args,
            )
            return [dict(r) for r in cur.fetchall()]
        except sqlite3.Error as err:
            raise HistoryError(f"{self.path}: {err}") from None
        finally:
            conn.close()

    def reference_coefficients(self) -> dict[int, float]:
        """Per tool, the wear estimate of its first job that has one (the fresh tool's teach-in)."""
        try:
            rows = self.rows()
        except HistoryError:
            return {}
        out: dict[int, float] = {}
        for r in rows:
            if r["tool"] not in out and r["coefficient"] is not None and r["coefficient_samples"]:
                out[r["tool"]] = float(r["coefficient"])
        return out


def _cell(value: Any, fmt: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return format(value, fmt)
    return str(value)


TABLE = (
    ("job_id", "job", "d"),
    ("job", "name", "s"),
    ("tool", "tool", "d"),
    ("machining_time_s", "time s", ".1f"),
    ("control_time_s", "ctrl s", ".1f"),
    ("time_saved_s", "saved s", ".1f"),
    ("force_peak_n", "Fmax N", ".1f"),
    ("force_mean_n", "Fmean N", ".1f"),
    ("feed_min_mm_min", "fmin mm/min", ".0f"),
    ("alarms", "alarm", "d"),
    ("feed_holds", "hold", "d"),
    ("feed_hold_stops", "stop", "d"),
    ("coefficient", "Kc", ".4f"),
    ("coefficient_std", "Kc sd", ".4f"),
    ("wear_fraction", "wear", ".3f"),
    ("wear_events", "events", "s"),
    ("final_state", "state", "s"),
)


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The history as a fixed-width text table, one line per job and tool."""
    head = [h for _, h, _ in TABLE]
    body = [[_cell(r.get(k), f) or "-" for k, _, f in TABLE] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths)) for b in body]
    return "\n".join(lines)


def plot(
    rows: Sequence[Mapping[str, Any]], path: str | Path, limits: Mapping[int, tuple[float, float]] | None = None
) -> Path:
    """The wear trend per tool: the estimated cutting coefficient per job (±1 sd), and the wear limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    tools = sorted({int(r["tool"]) for r in rows})
    for tool in tools:
        mine = [r for r in rows if r["tool"] == tool and r["coefficient"] is not None]
        if not mine:
            continue
        x = list(range(1, len(mine) + 1))
        y = [r["coefficient"] for r in mine]
        sd = [r["coefficient_std"] or 0.0 for r in mine]
        line = ax.errorbar(x, y, yerr=sd, marker="o", capsize=3, label=f"tool {tool}")
        ref = next((r["reference_coefficient"] for r in mine if r["reference_coefficient"]), None)
        if ref and limits and tool in limits:
            warn, lim = limits[tool]
            color = line[0].get_color()
            ax.axhline(ref * warn, color=color, ls=":", lw=1, label=f"tool {tool} wear warning")
            ax.axhline(ref * lim, color=color, ls="--", lw=1, label=f"tool {tool} wear limit")
    ax.set_xlabel("job of the tool")
    ax.set_ylabel("cutting coefficient estimate, N/(mm·mm/min)")
    ax.set_title("Process-gain trend per tool")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def limits_from_table(path: str | Path) -> dict[int, tuple[float, float]]:
    from arsc_rt.config.tools import load_table

    table = load_table(path)
    return {n: (e.wear.warning, e.wear.limit) for n, e in table.tools.items()}


def dumps(rows: Sequence[Mapping[str, Any]]) -> str:
    return json.dumps(list(rows), indent=2)
