"""Graded overload reactions on the bench: a hidden hard spot the feed floor cannot absorb."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from tests.shop.helpers import run, tool_table, write_job

#: A hard spot the job does not declare: the depth rises from 0.5 to 4 mm over 30 mm, holds 10 mm.
#: At the tool's feed floor (1200 mm/min nominal) the force there is about 170 N: above the set
#: point (150 N) by more than the 10 % margin, below the hard limit (300 N).
HARD_SPOT = [[0.0, 0.5], [370.0, 0.5], [400.0, 4.0], [410.0, 4.0], [420.0, 0.5], [1000.0, 0.5]]
PLAIN = [[0.0, 0.5], [1000.0, 0.5]]


def bench_job(tmp: Path, reaction: str, seed: int, profile=HARD_SPOT, **tool: object) -> Path:
    table = tool_table(**{"1": {"overload": {"reaction": reaction}, **tool}})
    return write_job(
        tmp,
        table,
        shop={"tool_changes": []},
        run={"settle_s": 5.0, "duration_s": 90.0},
        backend={"name": "sim", "sim": {"depth_profile": profile, "noise_pct": 1.0, "seed": seed}},
    )


def events_csv(job) -> list[dict[str, str]]:
    path = job.out_dir / "events.csv"
    if not path.exists():
        return []
    with path.open() as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("reaction", ["alarm", "feed_hold", "feed_hold_stop"])
def test_the_hard_spot_fires_the_tools_reaction_exactly_once(tmp_path: Path, reaction: str, seed: int) -> None:
    with capture_logs() as logs:
        job, s = run(bench_job(tmp_path, reaction, seed))
    logged = [e for e in logs if e["event"] == "overload_reaction"]
    assert len(logged) == 1 and logged[0]["reaction"] == reaction and logged[0]["tool"] == 1
    assert s["shop"]["reactions"] == {k: int(k == reaction) for k in ("alarm", "feed_hold", "feed_hold_stop")}
    rows = [r for r in events_csv(job) if r["event"] == "overload_reaction"]
    assert len(rows) == 1 and json.loads(rows[0]["fields"])["reaction"] == reaction
    # It fired in the hard spot, with the force over the margin and the command on the floor.
    fired = logged[0]
    assert fired["force_n"] > 150.0 * 1.10
    floor_v = 1200.0 / 450.0
    at = [r for r in job.rows if abs(r.t_s - fired["t_s"]) < 1e-9][0]
    assert abs(at.u - (floor_v if reaction == "alarm" else 0.0)) < 1e-9
    later = [r for r in job.rows if r.t_s > fired["t_s"]]
    if reaction == "alarm":
        assert s["finished_reason"] == "path_finished" and s["final_state"] == "FINALIZED"
        assert any(r.mode == "AUTO" for r in later)
    elif reaction == "feed_hold":
        # Held until the operator resumes: every later command is the feed hold, the job goes on.
        assert later and all(r.u == 0.0 and r.mode == "HOLD" for r in later)
        assert s["finished_reason"] == "duration" and s["final_state"] == "FINALIZED"
        assert s["shop"]["holding"] is True
        # The held time is the tool's machining time too, not time under control.
        tool = s["shop"]["tools"][0]
        assert tool["machining_time_s"] == pytest.approx(s["machining_time_s"], abs=0.2)
        assert tool["control_time_s"] < fired["t_s"]
    else:
        assert s["finished_reason"] == "overload_stop" and s["final_state"] == "FINALIZED"
        assert len(later) <= 1 and s["last_command_v"] == [0.0]
    assert s["fault"] is None
    # The hard spot raises the process gain for a while: that is not wear.
    assert not [e for e in s["shop"]["events"] if e["event"].startswith("wear_")]


@pytest.mark.parametrize("seed", [1, 2])
def test_no_reaction_without_the_hard_spot_or_when_the_floor_absorbs_it(tmp_path: Path, seed: int) -> None:
    (tmp_path / "a").mkdir()
    _, plain = run(bench_job(tmp_path / "a", "feed_hold_stop", seed, PLAIN))
    assert plain["shop"]["reactions"]["feed_hold_stop"] == 0 and plain["finished_reason"] == "path_finished"
    # A low feed floor lets the law absorb the same hard spot: the force is regulated, no reaction.
    (tmp_path / "b").mkdir()
    _, low = run(bench_job(tmp_path / "b", "feed_hold_stop", seed, feed_min_mm_min=150.0))
    assert sum(low["shop"]["reactions"].values()) == 0 and low["finished_reason"] == "path_finished"


def test_the_hard_limit_still_holds_the_feed_on_the_same_sample(tmp_path: Path) -> None:
    path = bench_job(tmp_path, "feed_hold", 1, PLAIN)
    spike = "backend.sim.faults=[{kind: spike, at_s: 12.0, duration_s: 0.01, value: 400}]"
    job_writes: list[tuple[int, float]] = []
    from arsc_rt.config import load_job
    from arsc_rt.runtime.engine import Job

    cfg, raw = load_job(path, [spike])
    job = Job(cfg, raw, None)
    real = job.backend._write

    def spy(command: tuple[float, ...]) -> None:
        job_writes.append((job.backend.plant.k, command[0]))
        real(command)

    job.backend._write = spy  # type: ignore[method-assign]
    s = job.run_virtual()
    assert s["final_state"] == "FAULT" and s["fault"]["reason"] == "hard_force_limit"
    k = round(12.0 / 0.0025)
    assert s["fault"]["sample"] == k
    assert [(kk, u) for kk, u in job_writes if kk >= k][0] == (k, 0.0)
    assert sum(s["shop"]["reactions"].values()) == 0


def test_an_operator_resume_ends_the_feed_hold(tmp_path: Path) -> None:
    from arsc_rt.config import load_job
    from arsc_rt.runtime.engine import Job

    cfg, raw = load_job(bench_job(tmp_path, "feed_hold", 1), [])
    job = Job(cfg, raw, None)
    state = {"fired": None}

    def progress(t: float) -> None:
        if job.shop.holding and state["fired"] is None:
            state["fired"] = t
        if state["fired"] is not None and t >= state["fired"] + 3.0 and job.shop.holding:
            job.shop.resume(t)

    s = job.run_virtual(progress=progress)
    assert state["fired"] is not None
    resumed = [r for r in job.rows if r.t_s > state["fired"] + 3.0]
    assert any(r.mode == "AUTO" and r.u > 0 for r in resumed)
    assert any(e["event"] == "feed_hold_released" for e in s["shop"]["events"])
