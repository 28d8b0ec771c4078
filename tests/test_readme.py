"""The README's two set-up commands, and the main job they run."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from tests.conftest import ROOT


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```sh\n(.*?)```", text, re.S)
    assert block, "the README opens with a sh block"
    return [line.split("#")[0].strip() for line in block.group(1).strip().splitlines()]


def test_readme_opens_with_exactly_two_setup_commands():
    assert readme_commands() == ["make run", "make test"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_run_sets_itself_up_and_runs_the_default_job():
    dry = subprocess.run(["make", "-n", "-B", "run"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert "-m venv .venv" in dry and "pip install" in dry
    assert "arsc-rt simulate configs/end_milling_al2024.yaml --out runs/default" in dry
    dry_test = subprocess.run(["make", "-n", "-B", "test"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert "-m venv .venv" in dry_test and "pytest" in dry_test
    assert (
        "ruff check ." in dry_test
        and "ruff format --check ." in dry_test
        and "mypy arsc_rt/control hal/base.py" in dry_test
    )


def test_the_run_command_simulates_the_default_job_and_prints_the_summary(cli, tmp_path):
    # The exact command of `make run`, through this interpreter instead of the venv's script.
    out = tmp_path / "default"
    proc = cli("simulate", "configs/end_milling_al2024.yaml", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    for key in ("error_max_pct", "error_rms_pct", "machining_time_s", "final_state"):
        assert key in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_state"] == "FINALIZED" and summary["error_max_pct"] <= 10
    assert (out / "fig_overview.png").stat().st_size > 10_000
