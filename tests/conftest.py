"""Shared fixtures: the shipped configs, loaded and overridden, and a structlog capture."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
CUTTING = CONFIGS / "end_milling_al2024.yaml"
ROBOT = CONFIGS / "robot_arm_tracking.yaml"
SEEDS = CONFIGS / "end_milling_al2024_seeds.yaml"


def edited(text: str, edit) -> str:
    """A job file's text after ``edit(doc)`` changed its parsed YAML in place (for reload tests)."""
    import yaml

    doc = yaml.safe_load(text)
    edit(doc)
    return yaml.safe_dump(doc, sort_keys=False)


def scale_running_poles(doc: dict, factor: float = 1.2) -> None:
    """New poles for the running pole case: its radii × ``factor`` (a reloadable change; another
    case may bring its own fixed structure, which takes effect only at start)."""
    for pole in doc["control"]["pole_cases"][doc["control"]["pole_case"]]["poles"]:
        pole["r"] = round(factor * pole["r"], 6)


def load(path: Path, *overrides: str):
    from arsc_rt.config import load_job

    return load_job(path, list(overrides))


@pytest.fixture
def cli():
    """Run ``python -m arsc_rt ARGS`` in a subprocess; returns CompletedProcess."""
    import subprocess

    def run(*args: str, timeout: float = 120, **kw):
        return subprocess.run(
            [sys.executable, "-m", "arsc_rt", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=kw.pop("cwd", ROOT),
            **kw,
        )

    return run
