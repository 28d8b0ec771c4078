"""The shop supervision in a real-time run (`arsc-rt run`, sampler process): a stopping reaction."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from tests.shop.helpers import tool_table, write_job

#: The hidden hard spot early on the path, so that the real-time run stays short.
EARLY_HARD_SPOT = [[0.0, 0.5], [60.0, 0.5], [90.0, 4.0], [100.0, 4.0], [110.0, 0.5], [400.0, 0.5]]


def test_feed_hold_stop_ends_a_real_time_run_in_order_and_lands_in_the_history(tmp_path: Path, cli) -> None:
    table = tool_table(**{"1": {"overload": {"reaction": "feed_hold_stop"}}})
    path = write_job(
        tmp_path,
        table,
        job={"name": "rt", "path_length_mm": 400.0},
        shop={"tool_changes": []},
        timing={"sampler": "process", "realtime": {"sched_fifo": False}},
        backend={"name": "sim", "sim": {"depth_profile": EARLY_HARD_SPOT, "seed": 2}},
    )
    out = tmp_path / "runs" / "rt"
    proc = cli("run", str(path), "--out", str(out), "--duration-s", "40", "--log", "json")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["finished_reason"] == "overload_stop" and summary["final_state"] == "FINALIZED"
    assert summary["shop"]["reactions"]["feed_hold_stop"] == 1
    logged = [json.loads(line) for line in proc.stderr.splitlines() if line.startswith("{")]
    assert len([e for e in logged if e.get("event") == "overload_reaction"]) == 1
    assert summary["last_command_v"] == [0.0]
    with sqlite3.connect(tmp_path / "runs" / "history.sqlite") as db:
        assert db.execute("SELECT tool, feed_hold_stops FROM tool_runs").fetchall() == [(1, 1)]
