"""The savings history: one row per job and tool, `arsc-rt history`, and SIGKILL safety."""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from arsc_rt.shop.history import History
from tests.shop.helpers import run, write_job

ROOT = Path(__file__).resolve().parents[2]
SHORT = {"name": "sim", "sim": {"depth_profile": [[0.0, 0.5], [400.0, 0.5]], "seed": 1}}


def consistent(db: Path, tools_per_job: int) -> tuple[int, int]:
    """integrity_check ok, no orphan tool rows, every job with all its tools; returns (jobs, tool rows)."""
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        jobs = conn.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]
        rows = conn.execute("SELECT COUNT(*) FROM tool_runs").fetchone()[0]
        orphans = conn.execute("SELECT COUNT(*) FROM tool_runs WHERE job_id NOT IN (SELECT id FROM jobs)").fetchone()[0]
        per_job = conn.execute(
            "SELECT j.id, COUNT(t.id) FROM jobs j LEFT JOIN tool_runs t ON t.job_id = j.id GROUP BY j.id"
        ).fetchall()
    assert orphans == 0
    assert all(n == tools_per_job for _, n in per_job), per_job
    assert rows == tools_per_job * jobs
    return jobs, rows


def test_a_series_of_jobs_gives_one_row_per_job_and_tool_and_the_cli_prints_and_plots(tmp_path: Path, cli) -> None:
    path = write_job(
        tmp_path,
        job={"name": "series", "path_length_mm": 400.0},
        shop={"tool_changes": [{"x_mm": 200.0, "tool": 2}]},
        backend=SHORT,
    )
    summaries = [run(path, f"backend.sim.seed={i + 1}", name=f"run{i}")[1] for i in range(3)]
    for s in summaries:
        assert [t["tool"] for t in s["shop"]["tools"]] == [1, 2]
        on_disk = json.loads((tmp_path / "runs" / f"run{summaries.index(s)}" / "summary.json").read_text())
        tool1 = on_disk["shop"]["tools"][0]
        for key in (
            "machining_time_s",
            "control_time_s",
            "time_saved_s",
            "force_peak_n",
            "force_mean_n",
            "feed_min_mm_min",
            "reactions",
            "coefficient",
            "wear_fraction",
        ):
            assert key in tool1
        assert tool1["control_time_s"] > 0 and tool1["force_peak_n"] >= tool1["force_mean_n"] > 0
    folder = tmp_path / "runs"
    assert consistent(folder / "history.sqlite", 2) == (3, 6)
    rows = History(folder / "history.sqlite").rows()
    assert [(r["job_id"], r["tool"]) for r in rows] == [(1, 1), (1, 2), (2, 1), (2, 2), (3, 1), (3, 2)]
    proc = cli("history", str(folder))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1 + 6 and "tool" in lines[0] and "saved s" in lines[0]
    assert all("series" in line for line in lines[1:])
    png = tmp_path / "trend.png"
    proc = cli("history", str(folder), "--tool", "2", "--plot", str(png), "--tools", str(tmp_path / "tools.yaml"))
    assert proc.returncode == 0, proc.stderr
    assert len(proc.stdout.strip().splitlines()) == 1 + 3 + 1
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    as_json = cli("history", str(folder / "history.sqlite"), "--json")
    assert as_json.returncode == 0 and len(json.loads(as_json.stdout)) == 6
    missing = cli("history", str(tmp_path / "nothing"))
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1


JOB_LOOP = """
import sys
sys.path.insert(0, {root!r})
from arsc_rt.config import load_job
from arsc_rt.runtime.engine import Job
i = 0
while True:
    # From job 3 on, the path is ten times longer, so that the kill always lands inside job 3
    # however fast the machine runs it.
    sets = [f"backend.sim.seed={{i + 1}}"] + (["job.path_length_mm=4000.0"] if i >= 3 else [])
    cfg, raw = load_job({path!r}, sets)
    job = Job(cfg, raw, {runs!r} + f"/run{{i}}")
    print("start", i, flush=True)
    job.run_virtual()
    i += 1
"""


@pytest.mark.parametrize("fraction", [0.2, 0.7])
def test_sigkill_during_a_job_leaves_the_database_consistent(tmp_path: Path, fraction: float) -> None:
    path = write_job(
        tmp_path,
        job={"name": "killed", "path_length_mm": 400.0},
        shop={"tool_changes": [{"x_mm": 200.0, "tool": 2}]},
        backend=SHORT,
    )
    runs = tmp_path / "runs"
    db = runs / "history.sqlite"
    script = JOB_LOOP.format(root=str(ROOT), path=str(path), runs=str(runs))
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        assert proc.stdout is not None
        starts: list[float] = []
        while len(starts) < 4:  # jobs 0..2 run whole; job 3 has started
            line = proc.stdout.readline()
            assert line, "the job loop ended"
            if line.startswith("start "):  # (the other lines are the jobs' logs)
                starts.append(time.monotonic())
        # Into job 3, by a fraction of the duration of job 2.
        time.sleep(fraction * (starts[3] - starts[2]))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    jobs, _ = consistent(db, 2)
    assert jobs == 3
    # The killed job's run folder exists but is not in the history (no summary, no row).
    finished = {r["run_dir"] for r in History(db).rows()}
    unfinished = [p for p in runs.iterdir() if p.is_dir() and str(p) not in finished]
    assert unfinished and all(not (p / "summary.json").exists() for p in unfinished)


APPEND_LOOP = """
import sys
sys.path.insert(0, {root!r})
from pathlib import Path
from arsc_rt.shop.history import History
tool = {{"machining_time_s": 1.0, "control_time_s": 1.0, "cut_length_mm": 1.0, "conservative_feed_mm_min": 1.0,
        "time_saved_s": 0.5, "force_peak_n": 150.0, "force_mean_n": 140.0, "feed_min_mm_min": 600.0,
        "reactions": {{"alarm": 1}}, "coefficient": 0.25, "coefficient_std": 0.01, "coefficient_samples": 100,
        "reference_coefficient": 0.25, "wear_fraction": 1.0, "wear_events": []}}
h = History({db!r})
i = 0
while True:
    h.append(Path("run"), {{"job": "j", "final_state": "FINALIZED", "machining_time_s": 1.0}},
             {{"tools": [dict(tool, tool=k) for k in range(40)]}})
    i += 1
"""


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_sigkill_during_appends_leaves_whole_jobs_only(tmp_path: Path, seed: int) -> None:
    db = tmp_path / "history.sqlite"
    proc = subprocess.Popen(
        [sys.executable, "-c", APPEND_LOOP.format(root=str(ROOT), db=str(db))],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60.0
        while not (db.exists() and db.stat().st_size > 0) and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3 + random.Random(seed).random() * 0.7)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    jobs, rows = consistent(db, 40)
    assert jobs >= 1 and rows == 40 * jobs
