"""A tool's learned model takes over at a tool change in the middle of a job (bench, virtual clock).

Tool 1 and tool 2 each have a model learned by ``arsc-rt learn`` on the bench, tool 2's with
twice the cutting coefficient; the job's control is ``design --auto`` for tool 1's model. On
the bench tool 2 cuts twice as deep after the change, which doubles the process gain as its
coefficient would. The same job without tool 2's model keeps tool 1's model across the change.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from arsc_rt.config import load_job
from arsc_rt.control.rls import RLSEstimator
from arsc_rt.errors import ConfigError
from arsc_rt.shop.supervisor import ShopSupervisor
from tests.shop.helpers import learn_tool_models, run, tool_table, two_model_job, write_job

CLOSED = ("AUTO", "FALLBACK")
SETTLE_S = 5.0  # the job's run.settle_s


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], dict[str, Any]]:
    return learn_tool_models(tmp_path_factory.mktemp("models"))


def _err(rows: list[Any]) -> tuple[float, float]:
    e = np.array([(r.output - r.reference) / r.reference * 100.0 for r in rows])
    assert e.size > 10
    return float(np.max(np.abs(e))), float(np.sqrt(np.mean(e * e)))


def _windows(job: Any, s: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """Force error (max, rms %) of: the first entry, tool 1 settled, the re-entry after the change, tool 2 settled."""
    rows = job.rows[:-1]  # (the last row is the end of the path)
    t_change = next(e["t_s"] for e in s["shop"]["events"] if e["event"] == "tool_change")
    t0 = next(r.t_s for r in rows if r.mode in CLOSED)
    t_gap = next(r.t_s for r in rows if r.t_s > t0 and r.mode == "AIRCUT")
    t_re = next(r.t_s for r in rows if r.t_s > t_change and r.mode in CLOSED)
    cl = [r for r in rows if r.mode in CLOSED]
    return {
        "entry": _err([r for r in cl if r.t_s < t0 + SETTLE_S]),
        "before": _err([r for r in cl if t0 + SETTLE_S <= r.t_s < t_gap - 1.0]),
        "re_entry": _err([r for r in cl if t_re <= r.t_s < t_re + SETTLE_S]),
        "after": _err([r for r in cl if r.t_s >= t_re + SETTLE_S]),
    }


def _steps(job: Any) -> list[dict[str, str]]:
    with open(job.out_dir / "steps.csv", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_second_tools_model_takes_over_at_the_change(tmp_path: Path, models, seed: int) -> None:
    paths, control = models
    theta2 = np.array(yaml.safe_load(paths[1].read_text())["model"]["theta0"], dtype=float)
    theta1 = np.array(yaml.safe_load(paths[0].read_text())["model"]["theta0"], dtype=float)
    assert theta2[0][1] > 1.5 * theta1[0][1]  # the two tools' models differ (the feed's force gain)

    captured: dict[str, Any] = {}
    original = ShopSupervisor._apply_model

    def spy(self: ShopSupervisor, t_s: float) -> None:
        original(self, t_s)
        est = self.law.servo.estimator
        captured[self.tool] = {"theta": est.theta, "P": est.P_full, "gains": self.law.gains()}

    (tmp_path / "with").mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ShopSupervisor, "_apply_model", spy)
        job, s = run(two_model_job(tmp_path / "with", models[0], control, seed=seed, tool2_model=True))
    (tmp_path / "without").mkdir()
    job0, s0 = run(two_model_job(tmp_path / "without", models[0], control, seed=seed, tool2_model=False))
    assert s["final_state"] == s0["final_state"] == "FINALIZED"

    # At the change: the estimator is re-seeded with tool 2's θ0 and its initial covariance
    # (its directions and k0), the gains are designed for that θ0.
    names = [e["event"] for e in s["shop"]["events"]]
    assert names == ["tool_change", "tool_model"], names
    event = s["shop"]["events"][1]
    assert event["design_accepted"] is True
    np.testing.assert_allclose(captured[2]["theta"], theta2, rtol=0, atol=1e-12)
    tool_cfg = job.cfg.shop.tool_model(2)
    fresh = RLSEstimator(
        job.law.servo.structure,
        theta2,
        k0=tool_cfg.estimator.k0,
        adapt_directions=tool_cfg.model.directions,
        forgetting=tool_cfg.estimator.forgetting,
    )
    np.testing.assert_allclose(captured[2]["P"], fresh.P_full, rtol=0, atol=1e-12)
    assert tool_cfg.estimator.k0 != job.cfg.estimator.k0  # tool 2's own settings, not the job's
    # The record: θ of the change's period is tool 2's θ0 (the air cut only observes), and the
    # gains of the design hold until the first solve submitted after the change (older ones dropped).
    steps = _steps(job)
    i = next(k for k, r in enumerate(steps) if int(r["step"]) == event["step"])
    theta_cols = [c for c in steps[0] if c.startswith("theta")]
    np.testing.assert_allclose([float(steps[i][c]) for c in theta_cols], theta2.ravel(), atol=1e-6)
    gain_cols = [c for c in steps[0] if c.startswith("gain_")]
    np.testing.assert_allclose([float(steps[i][c]) for c in gain_cols], captured[2]["gains"], atol=1e-6)
    assert [float(steps[i - 1][c]) for c in theta_cols] != [float(steps[i][c]) for c in theta_cols]

    # Without tool 2's model the running model goes on: θ continuous across the change.
    assert [e["event"] for e in s0["shop"]["events"]] == ["tool_change"]
    steps0 = _steps(job0)
    assert [steps0[i - 1][c] for c in theta_cols] == [steps0[i][c] for c in theta_cols]

    w, w0 = _windows(job, s), _windows(job0, s0)
    # The re-entry with tool 2's model is as good as the job's first entry with tool 1's ...
    assert w["re_entry"][1] <= 1.2 * w["entry"][1], w
    # ... and as good as keeping tool 1's model. (The running estimator, on the gains of its own
    # estimate every period and with a memory of a few periods, follows tool 2 within the re-entry
    # too; both re-entries are the entry transient from the air cut.)
    assert w["re_entry"][1] <= 1.2 * w0["re_entry"][1], (w, w0)
    # Settled, tool 2 is within the bars tool 1 set before the change.
    assert w["after"][1] <= 1.5 * w["before"][1], w
    assert w["after"][0] <= 2.0 * w["before"][0], w


def test_a_mid_job_tools_model_must_have_the_jobs_structure(tmp_path: Path, models, cli) -> None:
    paths, _ = models
    frag = yaml.safe_load(paths[1].read_text())
    frag["model"]["n"] = 2
    frag["model"]["theta0"] = [[0.1, 0.1, 0.1, 0.1, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]]
    frag["model"]["directions"] = None
    (tmp_path / "t2.model.yaml").write_text(yaml.safe_dump(frag))
    path = write_job(tmp_path, tool_table(**{"2": {"learned_model": "t2.model.yaml"}}))
    with pytest.raises(ConfigError) as err:
        load_job(path)
    msg = str(err.value)
    assert "tools[2].learned_model" in msg and "model.n: got 2; expected the job's 1" in msg and "\n" not in msg
    proc = cli("check", str(path))
    assert proc.returncode == 2 and "tools[2].learned_model" in proc.stderr and "Traceback" not in proc.stderr
    # A model that does not validate with the job is refused naming its key.
    (tmp_path / "t2.model.yaml").write_text(yaml.safe_dump({"model": {"theta0": [[0.1, 0.1], [0.1, 0.1]]}}))
    with pytest.raises(ConfigError, match=r"tools\[2\]\.learned_model .*theta0"):
        load_job(path)


def test_a_learn_fragment_with_its_estimator_section_is_a_tools_model(tmp_path: Path, models) -> None:
    paths, control = models
    frags = [yaml.safe_load(p.read_text()) for p in paths]
    assert all("estimator" in f for f in frags)  # what `arsc-rt learn --out` writes
    cfg, _ = load_job(two_model_job(tmp_path, paths, control, seed=1, tool2_model=True))
    # The first tool's model and estimator settings are the job's; the second's are kept for its change.
    assert cfg.model.theta0 == frags[0]["model"]["theta0"]
    assert cfg.estimator.k0 == pytest.approx(frags[0]["estimator"]["k0"])
    tool2 = cfg.shop.tool_model(2)
    assert tool2.model.theta0 == frags[1]["model"]["theta0"]
    assert tool2.estimator.k0 == pytest.approx(frags[1]["estimator"]["k0"])
    assert tool2.control == cfg.control  # the job's control: the structure is the job's


def test_a_tool_change_the_backend_reports_re_seeds_with_the_tools_model(
    tmp_path: Path, models, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hal.base import Operation
    from tests.shop.test_tools import scheduled_job

    paths, control = models
    theta2 = np.array(yaml.safe_load(paths[1].read_text())["model"]["theta0"], dtype=float)
    path = two_model_job(tmp_path, paths, control, seed=1, tool2_model=True)
    job_data = yaml.safe_load(path.read_text())
    job_data["shop"]["tool_changes"] = []  # the machine reports the tool (Operation.tool), not the schedule
    job_data["timing"] = {"sampler": "thread"}
    path.write_text(yaml.safe_dump(job_data, sort_keys=False))
    captured: list[np.ndarray] = []
    original = ShopSupervisor._apply_model

    def spy(self: ShopSupervisor, t_s: float) -> None:
        original(self, t_s)
        captured.append(self.law.servo.estimator.theta)

    monkeypatch.setattr(ShopSupervisor, "_apply_model", spy)
    # The change in the air gap between the two cuts (tool 1 leaves the cut at about 25 s).
    job = scheduled_job(path, ((0.0, Operation(tool=1)), (25.6, Operation(tool=2))))
    s = job.run_virtual()
    assert s["final_state"] == "FINALIZED"
    events = [e for e in s["shop"]["events"] if e["event"] in ("tool_change", "tool_model")]
    assert [e["event"] for e in events] == ["tool_change", "tool_model"]
    assert 25.6 <= events[1]["t_s"] <= 25.6 + 2 * job.control_period_s
    assert len(captured) == 1
    np.testing.assert_allclose(captured[0], theta2, rtol=0, atol=1e-12)
    # The loop re-enters tool 2's cut and regulates it: settled after the re-entry, within the bars
    # tool 1 set before the change. (The re-entry itself, the force jumping as the tool enters the
    # 1 mm cut, is 39 % rms over its first 5 s against the first entry's 28 %; with the schedule,
    # whose change comes earlier in the gap, 29 %.)
    w = _windows(job, s)
    assert w["after"][1] <= 1.5 * w["before"][1], w
    assert w["after"][0] <= 2.0 * w["before"][0], w


def test_a_reported_tool_whose_model_does_not_fit_keeps_the_running_model(tmp_path: Path) -> None:
    from hal.base import Operation
    from tests.shop.test_tools import scheduled_job

    frag = {"model": {"n": 2, "theta0": [[0.1] * 6, [0.1] * 6]}}
    (tmp_path / "t3.model.yaml").write_text(yaml.safe_dump(frag))
    table = tool_table(**{"3": {"setpoint_n": 120.0, "learned_model": "t3.model.yaml"}})
    path = write_job(tmp_path, table, shop={"tool_changes": []}, run={"duration_s": 25.0}, timing={"sampler": "thread"})
    cfg, _ = load_job(path)  # tool 3 is not the job's: its model does not refuse the job
    assert cfg.shop.tool_model(3) is None
    job = scheduled_job(path, ((0.0, Operation(tool=1)), (12.0, Operation(tool=3))))
    s = job.run_virtual()
    names = [e["event"] for e in s["shop"]["events"]]
    assert names == ["tool_change", "tool_model_refused"], names
    assert "model.n: got 2; expected the job's 1" in s["shop"]["events"][1]["reason"]
    # The set point of tool 3 applies; the model is the job's, adapting on.
    t = s["shop"]["events"][0]["t_s"]
    assert {r.reference for r in job.rows if r.mode == "AUTO" and r.t_s > t + 1e-6} == {120.0}
    assert s["final_state"] == "FINALIZED"
