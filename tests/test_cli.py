"""The command line: design, learn, compare, report, check."""

from __future__ import annotations

import json

import yaml

from tests.conftest import CUTTING


def test_design_json_reports_gains_coefficients_residual_and_verdict(cli):
    proc = cli("design", str(CUTTING), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert set(rep["free_gains"]) == {"g01", "g11", "g13", "g22", "g31", "g32", "k"}
    # The learned structure (n = 1, m = 1): M = 9, three poles at z = 0 for its fixed modes.
    assert len(rep["desired_coefficients"]) == len(rep["achieved_coefficients"]) == 10
    assert rep["residual"] < 1e-9 and rep["verdict"]["accepted"] is True
    assert rep["fixed_modes_at_origin"] >= 1
    assert len(rep["closed_loop_poles"]) == 9
    # The seeds' CASE 2 at the eq. 29 estimates is structurally singular: refused, exit 3.
    proc = cli("design", "configs/end_milling_al2024_seeds.yaml", "--json", "--set", "control.pole_case=2")
    assert proc.returncode == 3
    assert json.loads(proc.stdout)["verdict"]["accepted"] is False


def test_learn_writes_a_model_fragment_with_the_fit_report(cli, tmp_path):
    out = tmp_path / "model.yaml"
    proc = cli("learn", str(CUTTING), "--steps", "150", "--out", str(out), "--set", "commission.depths_mm=[0.2]")
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    fragment = yaml.safe_load(text)
    model = fragment["model"]
    assert (model["n"], model["m"], model["d"]) == (1, 1, 1)
    assert len(model["theta0"]) == 2 and len(model["theta0"][0]) == 4
    assert model["directions"][0] is not None and model["directions"][1] is None
    assert fragment["commission"]["noise_n"] > 0
    # The report is in comments above the fragment: R², whiteness, standard errors, why this structure.
    report = yaml.safe_load("\n".join(line[2:] for line in text.splitlines() if line.startswith("# ")))
    cut = report["fit_quality"]["cuts"][0]
    assert min(cut["r2"]) > 0.99 and cut["residual_whiteness"] and cut["std_errors"]
    assert "hold-out" in report["fit_quality"]["structure"]["why"]
    # A job with the fragment: `design --auto --model` designs it and writes a runnable job.
    job = tmp_path / "job.yaml"
    proc = cli("design", str(CUTTING), "--auto", "--model", str(out), "--out", str(job), timeout=300)
    assert proc.returncode in (0, 3), proc.stderr
    assert "automatic robust design" in proc.stdout
    proc = cli("check", str(job))
    assert proc.returncode == 0, proc.stderr


def test_learn_stops_on_a_fault_with_one_line(cli):
    # A dead force sensor (NaN samples) half a second into the cut.
    proc = cli(
        "learn",
        str(CUTTING),
        "--steps",
        "60",
        "--set",
        "backend.sim.faults=[{kind: nan, at_s: 0.5}]",
        "--set",
        "commission.depths_mm=[]",
    )  # one cut on the job's own path, faults included
    assert proc.returncode == 3
    assert "learning cut failed" in proc.stderr and "Traceback" not in proc.stderr


def test_compare_prints_one_table(cli):
    proc = cli("compare", str(CUTTING), "--set", "run.duration_s=15")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # the table alone: the runs' events are not logged
    lines = proc.stdout.splitlines()
    assert lines[1].split()[:3] == ["controller", "err", "max"]
    # One row per controller, each ending in its final state (the notes below may name a FAULT too).
    assert sum(1 for line in lines if line.endswith("FINALIZED") or line.endswith(")") and " FAULT (" in line) == 6
    assert any(line.startswith("ARSC, commissioned by learn") for line in lines)


def test_report_redraws_figures(cli, tmp_path):
    proc = cli("simulate", str(CUTTING), "--set", "run.duration_s=3", "--no-figures", "--out", str(tmp_path))
    assert proc.returncode == 0 and not list(tmp_path.glob("*.png"))
    proc = cli("report", str(tmp_path))
    assert proc.returncode == 0
    assert {p.name for p in tmp_path.glob("*.png")} >= {"fig_output.png", "fig_feed.png", "fig_overview.png"}


def test_logs_go_to_stderr_and_results_to_stdout(cli, tmp_path):
    proc = cli(
        "simulate", str(CUTTING), "--set", "run.duration_s=2", "--no-figures", "--log", "json", "--out", str(tmp_path)
    )
    assert proc.returncode == 0
    assert "state_change" not in proc.stdout
    assert any(json.loads(line)["event"] == "state_change" for line in proc.stderr.splitlines() if line.startswith("{"))


def test_a_job_check_accepts_starts(tmp_path):
    """`check` runs what start-up runs: each shipped simulated job it accepts also simulates (exit 0).

    Each command is a process of its own, forked from one runner that imported the CLI once
    (``check`` and ``simulate`` in a new interpreter each are end-to-end tests elsewhere)."""
    from tests.config.cli_runner import run_batch
    from tests.conftest import CONFIGS, ROBOT, SEEDS

    configs = (CUTTING, SEEDS, ROBOT, CONFIGS / "reference.yaml")
    runs = []
    for config in configs:
        (tmp_path / "check" / config.stem).mkdir(parents=True)
        runs.append({"argv": ["check", str(config)], "cwd": str(tmp_path / "check" / config.stem)})
        out = tmp_path / "simulate" / config.stem
        runs.append({"argv": ["simulate", str(config), "--set", "run.duration_s=1", "--no-figures", "--out", str(out)]})
        runs[-1]["cwd"] = str(tmp_path)
    results = run_batch(runs)
    for config, check, simulate in zip(configs, results[::2], results[1::2], strict=True):
        assert check["code"] == 0 and check["stderr"] == "", (config, check["stderr"])
        # The record-folder probe leaves nothing behind.
        assert list((tmp_path / "check" / config.stem).iterdir()) == [], config
        assert simulate["code"] == 0, (config, simulate["stderr"])
        assert (tmp_path / "simulate" / config.stem / "steps.csv").is_file()


def test_config_errors_are_one_line_and_exit_2_for_every_command(cli, tmp_path):
    bad = ("--set", "safety.hard_force_limit_n=.inf")
    for command in (("check",), ("simulate", "--no-figures"), ("design",), ("compare",), ("learn", "--steps", "5")):
        proc = cli(command[0], str(CUTTING), *command[1:], *bad, cwd=tmp_path)
        assert proc.returncode == 2, (command, proc.stderr)
        assert proc.stderr.splitlines() == [
            "arsc-rt: config error: --set safety.hard_force_limit_n: got inf; expected a finite number (no NaN or infinity)"
        ]
    assert list(tmp_path.iterdir()) == []
