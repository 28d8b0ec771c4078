"""The learned (teach-in) set point of a tool: teach-in job, stored reference, controlled job (bench, virtual clock)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from arsc_rt.config import load_job
from arsc_rt.errors import ConfigError
from arsc_rt.service import record
from arsc_rt.shop import teachin
from tests.shop.helpers import run, tool_table, write_job

FEED_PER_V = 450.0
PROGRAMMED = 1500.0
FACTOR = 1.1


def learned_table(**tool1: Any) -> dict[str, Any]:
    """The shipped table with tool 1's set point learned (programmed feed 1500 mm/min, factor 1.1)."""
    table = tool_table()
    entry = table["tools"][1]
    del entry["setpoint_n"]
    entry.update({"learned_setpoint": {"factor": FACTOR}, "programmed_feed_mm_min": PROGRAMMED, **tool1})
    return {"tools": {k: {n: v for n, v in e.items() if v is not None} for k, e in table["tools"].items()}}


def teach_then_control(tmp: Path, seed: int) -> tuple[Any, dict[str, Any], Any, dict[str, Any]]:
    sim = {"name": "sim", "sim": {"depth_profile": [[0.0, 0.5], [1000.0, 0.5]], "noise_pct": 1.0, "seed": seed}}
    path = write_job(tmp, learned_table(), shop={"teach_in": [1]}, backend=sim)
    teach, s_teach = run(path, name="teach")
    path = write_job(tmp, learned_table(), backend={**sim, "sim": {**sim["sim"], "seed": seed + 50}})
    job, s = run(path, name="controlled")
    return teach, s_teach, job, s


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_teach_in_job_then_a_controlled_job_with_the_learned_set_point(tmp_path: Path, seed: int) -> None:
    teach, st, job, s = teach_then_control(tmp_path, seed)
    assert st["final_state"] == s["final_state"] == "FINALIZED"
    t_change = next(e["t_s"] for e in st["shop"]["events"] if e["event"] == "tool_change")
    # The teach-in: tool 1 cuts with the control off at its programmed feed (PAUSED), no AUTO period.
    tool1 = [r for r in teach.rows if r.t_s < t_change - 1e-6]
    assert {r.mode for r in tool1} == {"PAUSED"}
    assert all(abs(r.u - PROGRAMMED / FEED_PER_V) < 1e-9 for r in tool1 if r.t_s > 1.0)
    names = [e["event"] for e in st["shop"]["events"]]
    assert names == ["teach_in_start", "teach_in", "tool_change"], names
    # The stored reference is the force of the teach-in cut: on the bench the force is the
    # cutting coefficient x the depth x the feed (the truth, for the comparison).
    stored = teachin.load_learned(tmp_path / "tools.learned.json")
    assert set(stored) == {1}  # the second tool is not taught
    ref = stored[1]["reference_n"]
    engaged = [r for r in tool1 if r.t_s > 2.0]
    true_force = float(np.median([0.25 * 0.5 * r.feed_mm_min for r in engaged]))
    assert ref == pytest.approx(true_force, rel=0.01)
    assert stored[1]["periods"] >= len(engaged) - 2
    assert st["shop"]["teach_in"]["1"]["stored"] is True
    # The controlled job: tool 1 at factor x the learned reference, under control.
    sp = FACTOR * ref
    t_change2 = next(e["t_s"] for e in s["shop"]["events"] if e["event"] == "tool_change")
    before = [r for r in job.rows if r.mode == "AUTO" and r.t_s < t_change2 - 1e-6]
    assert before and all(r.reference == pytest.approx(sp, rel=1e-12) for r in before)
    settled = [r.output for r in before if r.t_s > 10.0]
    assert abs(float(np.mean(settled)) - sp) / sp < 0.02
    assert s["shop"]["learned_setpoints"] == {"1": pytest.approx(sp)}
    # The second tool is unaffected: its own set point in both jobs, under control.
    for j, t in ((teach, t_change), (job, t_change2)):
        after = [r for r in j.rows if r.t_s > t + 1.0 and r.mode != "AIRCUT"]
        assert after and {r.mode for r in after} == {"AUTO"} and {r.reference for r in after} == {100.0}


def test_a_job_needing_a_learned_reference_that_is_missing_is_refused(tmp_path: Path, cli) -> None:
    path = write_job(tmp_path, learned_table())
    with pytest.raises(ConfigError) as err:
        load_job(path)
    msg = str(err.value)
    assert "tools[1].learned_setpoint: tool 1 has no learned reference" in msg and "shop.teach_in" in msg
    assert "\n" not in msg
    proc = cli("check", str(path))
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "tools[1].learned_setpoint" in proc.stderr and "Traceback" not in proc.stderr
    proc = cli("simulate", str(path))
    assert proc.returncode == 2 and "tools[1].learned_setpoint" in proc.stderr
    assert not (tmp_path / "tools.learned.json").exists()


@pytest.mark.parametrize(
    "tool1,shop,needle",
    [
        ({"setpoint_n": 150.0}, {}, "learned_setpoint: got setpoint_n too"),
        ({"programmed_feed_mm_min": None}, {}, "expected the feed of the teach-in cut"),
        (
            {"learned_setpoint": {"factr": 1.0}},
            {},
            "tools[1].learned_setpoint.factr: unknown key; expected one of factor",
        ),
        ({"learned_setpoint": {"factor": 0.0}}, {}, "factor"),
        ({"programmed_feed_mm_min": 1000.0}, {}, "programmed_feed_mm_min: got 1000; expected the feed of the teach-in"),
        ({}, {"teach_in": [2]}, "shop.teach_in[0]: got tool 2, whose entry"),
        ({}, {"teach_in": [7]}, "shop.teach_in[0]: got tool 7; expected a tool of"),
    ],
)
def test_bad_learned_set_point_settings_are_one_line(tmp_path: Path, tool1, shop, needle) -> None:
    table = learned_table(**tool1)
    path = write_job(tmp_path, table, shop={"teach_in": [1], **shop})
    with pytest.raises(ConfigError) as err:
        load_job(path)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_a_learned_set_point_over_the_hard_limit_margin_is_refused(tmp_path: Path) -> None:
    teachin.store_reference(tmp_path / "tools.learned.json", 1, {"reference_n": 240.0})
    path = write_job(tmp_path, learned_table())
    with pytest.raises(ConfigError, match=r"tools\[1\].learned_setpoint: the learned set point 264 N"):
        load_job(path)


def test_history_shows_the_learned_set_points(tmp_path: Path, cli) -> None:
    path = write_job(tmp_path, learned_table(), shop={"teach_in": [1]}, run={"duration_s": 12.0})
    _, s = run(path, name="teach")
    ref = teachin.load_learned(tmp_path / "tools.learned.json")[1]["reference_n"]
    proc = cli("history", str(tmp_path / "runs"), "--tools", str(tmp_path / "tools.yaml"))
    assert proc.returncode == 0, proc.stderr
    line = next(x for x in proc.stdout.splitlines() if x.strip().startswith("tool 1: reference"))
    assert f"{ref:.2f} N x 1.1 = set point {FACTOR * ref:.2f} N" in line
    (tmp_path / "tools.learned.json").write_text("{not json")
    proc = cli("history", str(tmp_path / "runs"), "--tools", str(tmp_path / "tools.yaml"))
    assert proc.returncode == 2 and "tools.learned.json: got an unreadable store" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_faulted_teach_in_stores_nothing(tmp_path: Path) -> None:
    path = write_job(tmp_path, learned_table(), shop={"teach_in": [1]}, run={"duration_s": 12.0})
    cfg, raw = load_job(path)
    from arsc_rt.runtime.engine import Job

    job = Job(cfg, raw, None)
    shop = job.shop
    shop.teach = teachin.TeachIn(1, feed_mm_min=PROGRAMMED, skip_s=0.0, engaged_n=5.0)
    shop.teach.add(1.0, 90.0)
    out = shop.finish({"final_state": "FAULT", "fault": {"reason": "hard_force_limit"}})
    assert out["teach_in"]["1"]["stored"] is False
    assert [e["event"] for e in out["events"]][-1] == "teach_in_failed"
    assert not (tmp_path / "tools.learned.json").exists()


def test_the_store_is_rewritten_atomically(tmp_path: Path, monkeypatch) -> None:
    store = tmp_path / "t.learned.json"
    teachin.store_reference(store, 1, {"reference_n": 80.0})
    before = store.read_bytes()

    def boom(src: Any, dst: Any) -> None:
        raise OSError("disk gone")

    monkeypatch.setattr(record.os, "replace", boom)  # the store is written by the record's atomic writer
    with pytest.raises(OSError):
        teachin.store_reference(store, 2, {"reference_n": 90.0})
    assert store.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["t.learned.json"]


KILL_SCRIPT = """
import sys
from arsc_rt.shop import teachin
i = 0
while True:
    i += 1
    teachin.store_reference(sys.argv[1], 1 + i % 3, {"reference_n": float(i), "pad": "x" * 20000})
"""


def test_a_process_killed_while_storing_leaves_a_readable_store(tmp_path: Path) -> None:
    store = tmp_path / "t.learned.json"
    teachin.store_reference(store, 1, {"reference_n": 1.0})
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    for delay in (0.15, 0.3, 0.45, 0.6):
        proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(store)], env=env)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        data = teachin.load_learned(store)  # never half written
        assert 1 in data and all(v["reference_n"] > 0 for v in data.values())
        json.loads(store.read_text())


def test_a_teach_in_of_the_second_tool_after_a_mid_job_change(tmp_path: Path) -> None:
    table = tool_table(
        **{"2": {"learned_setpoint": {"factor": 1.0}, "programmed_feed_mm_min": 1200.0, "feed_min_mm_min": 300.0}}
    )
    del table["tools"][2]["setpoint_n"]
    teach, st = run(write_job(tmp_path, table, shop={"teach_in": [2]}), name="teach")
    assert st["final_state"] == "FINALIZED"
    t_change = next(e["t_s"] for e in st["shop"]["events"] if e["event"] == "tool_change")
    # Tool 1 is controlled at its own 150 N; tool 2 cuts with the control off at 1200 mm/min.
    assert {r.reference for r in teach.rows if r.mode == "AUTO" and r.t_s < t_change - 1e-6} == {150.0}
    after = [r for r in teach.rows if r.t_s > t_change + 1e-6]
    assert {r.mode for r in after} == {"PAUSED"}
    ref = teachin.load_learned(tmp_path / "tools.learned.json")[2]["reference_n"]
    engaged = [r for r in after if r.t_s > t_change + 3.0]
    assert ref == pytest.approx(float(np.median([0.25 * 0.5 * r.feed_mm_min for r in engaged])), rel=0.01)
    job, s = run(write_job(tmp_path, table), name="controlled")
    t2 = next(e["t_s"] for e in s["shop"]["events"] if e["event"] == "tool_change")
    refs = [r.reference for r in job.rows if r.mode == "AUTO" and r.t_s > t2 + 1e-6]
    assert refs and all(r == pytest.approx(ref, rel=1e-12) for r in refs)
