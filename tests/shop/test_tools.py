"""The per-tool table: strict validation, and each tool's values from its change on (bench, virtual clock)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from arsc_rt.config import load_job
from arsc_rt.errors import ConfigError
from arsc_rt.runtime import build
from arsc_rt.runtime.engine import Job
from hal.base import Backend, Operation
from tests.runtime.test_operation import ScheduledOperation
from tests.shop.helpers import JOB, run, tool_table, write_job

#: Tool 2 regulates a lower force under a feed ceiling below what that force needs at this depth.
TWO_TOOLS = {"1": {"setpoint_n": 140.0}, "2": {"setpoint_n": 100.0, "feed_min_mm_min": 300.0, "feed_max_mm_min": 700.0}}
FEED_PER_V = 450.0


def test_the_shipped_table_and_job_load() -> None:
    cfg, _ = load_job(JOB)
    assert cfg.shop is not None and cfg.shop.tool == 1
    assert set(cfg.shop.table.tools) == {1, 2}
    assert cfg.shop.entry(1).overload.reaction == "alarm" and cfg.shop.entry(2).overload.reaction == "feed_hold"


@pytest.mark.parametrize(
    "edit,needle",
    [
        ({"1": {"overlaod": {"reaction": "alarm"}}}, "tools[1].overlaod: unknown key; expected one of description"),
        ({"1": {"wear": {"limt": 2.0}}}, "tools[1].wear.limt: unknown key; expected one of reference_coefficient"),
        ({"1": {"setpoint_n": float("nan")}}, "setpoint_n"),
        ({"1": {"feed_min_mm_min": "1200"}}, "feed_min_mm_min"),
        ({"1": {"overload": {"reaction": "retract"}}}, "reaction"),
        ({"1": {"overload": {"margin_pct": float("inf")}}}, "margin_pct"),
        ({"1": {"wear": {"warning": 1.6, "limit": 1.5}}}, "limit"),
        ({"2": {"feed_min_mm_min": 800.0, "feed_max_mm_min": 700.0}}, "feed_max_mm_min"),
        ({"1": {"setpoint_n": 290.0}}, "setpoint_n"),
    ],
)
def test_a_bad_tool_table_is_one_line_naming_the_key(tmp_path: Path, edit, needle) -> None:
    path = write_job(tmp_path, tool_table(**edit))
    with pytest.raises(ConfigError) as err:
        load_job(path)
    message = str(err.value)
    assert needle in message and "tools.yaml" in message and "\n" not in message


def test_a_duplicate_key_and_an_unknown_tool_are_refused(tmp_path: Path) -> None:
    path = write_job(tmp_path)
    (tmp_path / "tools.yaml").write_text("tools:\n  1: {setpoint_n: 150.0}\n  1: {setpoint_n: 120.0}\n")
    with pytest.raises(ConfigError, match="tools"):
        load_job(path)
    path = write_job(tmp_path, shop={"tool_changes": [{"x_mm": 100.0, "tool": 7}]})
    with pytest.raises(ConfigError, match=r"shop.tool_changes\[0\].tool: got tool 7"):
        load_job(path)
    with pytest.raises(ConfigError, match="shop.tools_fle"):
        load_job(write_job(tmp_path, shop={"tools_fle": "x.yaml"}))
    (tmp_path / "tools.yaml").write_text("tool:\n  1: {setpoint_n: 150.0}\n")
    with pytest.raises(ConfigError, match=r"tools.yaml: tool: unknown key; expected the one top-level key tools"):
        load_job(path)
    (tmp_path / "tools.yaml").unlink()
    with pytest.raises(ConfigError, match="shop.tools_file: got .*tools.yaml'?, which is not a file"):
        load_job(path)


def test_the_cli_check_exits_2_on_a_bad_table(tmp_path: Path, cli) -> None:
    path = write_job(tmp_path, tool_table(**{"2": {"idle_feed_mm_min": -5.0}}))
    proc = cli("check", str(path))
    assert proc.returncode == 2
    assert "idle_feed_mm_min" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_the_learned_model_of_the_first_tool_is_the_jobs_model(tmp_path: Path) -> None:
    fragment = {"model": {"theta0": [[0.4724, 0.2, 0.0], [-0.4512, 0.5488, 0.4512]]}, "commission": {"noise_n": 1.5}}
    (tmp_path / "t1.model.yaml").write_text(yaml.safe_dump(fragment))
    path = write_job(tmp_path, tool_table(**{"1": {"learned_model": "t1.model.yaml"}}))
    cfg, _ = load_job(path)
    assert cfg.model.theta0[0][1] == 0.2 and cfg.commission.noise_n == 1.5
    (tmp_path / "t1.model.yaml").write_text(yaml.safe_dump({**fragment, "control": {}}))
    with pytest.raises(ConfigError, match="control: got an unknown section"):
        load_job(path)


def scheduled_job(path: Path, schedule: tuple) -> Job:
    """The job on the bench whose backend reports the machine's operation on ``schedule``."""
    cfg, raw = load_job(path)

    def factory() -> Backend:
        b = ScheduledOperation(build.backend_section(cfg), sample_period_s=1.0 / cfg.timing.sample_rate_hz)
        b.schedule = schedule
        return b

    return Job(cfg, raw, None, backend_factory=factory)


def _check_two_tools(job: Job, t_change: float) -> None:
    t_change -= 1e-6  # (the event's time is rounded to 0.1 ms)
    before = [r for r in job.rows if r.t_s < t_change and r.mode == "AUTO"]
    after = [r for r in job.rows if r.t_s >= t_change and r.mode == "AUTO"]
    assert before and after
    # Tool 1 from the start: its set point 140 N (the job's is 150 N) and its feed floor of
    # 1200 mm/min (nominal) on the command.
    assert all(r.reference == 140.0 for r in before), sorted({r.reference for r in before})
    assert all(r.u >= 1200.0 / FEED_PER_V - 1e-9 for r in before)
    # Tool 2, from the change on: set point 100 N, floor 300 mm/min, ceiling 700 mm/min.
    assert all(r.reference == 100.0 for r in after)
    assert all(r.u >= 300.0 / FEED_PER_V - 1e-9 for r in after)
    settled = [r for r in after if r.t_s > t_change + 5.0]
    # (The governor cuts a reading past its tolerance, 2 samples of a 60-sample slope, 3.3 %, in
    # the next period.)
    assert max(r.feed_mm_min for r in settled) < 700.0 * (1.0 + job.period_guard.feed_max_tolerance) * 1.02
    # The ceiling binds: the force stays under tool 2's set point, which tool 1 would exceed.
    assert max(r.output for r in settled) < 100.0
    assert min(r.output for r in before if r.t_s > 10.0) > 120.0


@pytest.mark.parametrize("seed", [1, 2])
def test_a_scheduled_tool_change_applies_the_new_tools_limits_and_set_point(tmp_path: Path, seed: int) -> None:
    path = write_job(
        tmp_path,
        tool_table(**TWO_TOOLS),
        backend={"name": "sim", "sim": {"depth_profile": [[0.0, 0.5], [1000.0, 0.5]], "seed": seed}},
    )
    job, s = run(path)
    change = [e for e in s["shop"]["events"] if e["event"] == "tool_change"]
    assert len(change) == 1 and change[0]["old"] == 1 and change[0]["new"] == 2
    assert 495.0 <= change[0]["x_mm"] <= 510.0
    _check_two_tools(job, change[0]["t_s"])
    assert [t["tool"] for t in s["shop"]["tools"]] == [1, 2]


def test_a_tool_change_the_backend_reports_applies_from_then_on(tmp_path: Path) -> None:
    path = write_job(
        tmp_path,
        tool_table(**TWO_TOOLS),
        shop={"tool_changes": []},
        run={"duration_s": 40.0},
        timing={"sampler": "thread"},
    )
    job = scheduled_job(path, ((0.0, Operation(tool=1)), (15.0, Operation(tool=2))))
    s = job.run_virtual()
    change = [e for e in s["shop"]["events"] if e["event"] == "tool_change"]
    assert len(change) == 1 and 15.0 <= change[0]["t_s"] <= 15.0 + 2 * job.control_period_s
    _check_two_tools(job, change[0]["t_s"])


def test_an_unknown_reported_tool_keeps_the_values_in_force(tmp_path: Path) -> None:
    path = write_job(
        tmp_path,
        tool_table(**TWO_TOOLS),
        shop={"tool_changes": []},
        run={"duration_s": 25.0},
        timing={"sampler": "thread"},
    )
    job = scheduled_job(path, ((0.0, Operation(tool=1)), (12.0, Operation(tool=9))))
    s = job.run_virtual()
    names = [e["event"] for e in s["shop"]["events"]]
    assert names == ["unknown_tool"] and s["shop"]["tool"] == 1
    assert all(r.reference == 140.0 for r in job.rows if r.mode == "AUTO")


def test_a_feed_hold_is_resumed_by_the_machines_re_enable(tmp_path: Path) -> None:
    from tests.shop.test_reactions import HARD_SPOT

    table = tool_table(**{"1": {"overload": {"reaction": "feed_hold"}}})
    path = write_job(
        tmp_path,
        table,
        shop={"tool_changes": []},
        run={"duration_s": 45.0},
        timing={"sampler": "thread"},
        backend={"name": "sim", "sim": {"depth_profile": HARD_SPOT}},
    )
    job = scheduled_job(path, ((0.0, Operation()), (30.0, Operation(enabled=False)), (31.0, Operation())))
    s = job.run_virtual()
    fired = [e for e in s["shop"]["events"] if e["event"] == "overload_reaction"]
    assert fired and fired[0]["t_s"] < 30.0
    held = [r for r in job.rows if fired[0]["t_s"] < r.t_s < 30.0]
    assert held and all(r.u == 0.0 for r in held)
    assert any(e["event"] == "feed_hold_released" and e["t_s"] >= 31.0 for e in s["shop"]["events"])
    assert any(r.mode == "AUTO" for r in job.rows if r.t_s > 31.5)
