"""job.name cannot write outside record.dir: the real ``simulate`` and ``run`` commands, in processes of their own.

The escaping names run in one batch, each command a process forked from a runner that imported
the CLI once (:mod:`tests.config.cli_runner`); the plain name runs in a new interpreter.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from arsc_rt.config import run_dir, validate
from arsc_rt.errors import ConfigError
from tests.config.cli_runner import run_batch
from tests.conftest import CONFIGS, ROOT

REFERENCE = CONFIGS / "reference.yaml"


def arsc(cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, "-m", "arsc_rt", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def tree(root: Path) -> set[Path]:
    return {p.relative_to(root) for p in root.rglob("*")}


def make_sandbox(tmp_path: Path) -> tuple[Path, Path]:
    """``tmp/work/job.yaml`` with record.dir ``tmp/work/deep/er/runs``: ``../../x`` would land in ``tmp/work/deep``."""
    work = tmp_path / "work"
    work.mkdir(parents=True)
    data = yaml.safe_load(REFERENCE.read_text(encoding="utf-8"))
    data["record"]["dir"] = str(work / "deep" / "er" / "runs")
    data["record"]["figures"] = False
    data["run"]["duration_s"] = 1.0
    config = work / "job.yaml"
    config.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return tmp_path, config


@pytest.fixture
def sandbox(tmp_path: Path) -> tuple[Path, Path]:
    return make_sandbox(tmp_path)


COMMANDS = ("simulate", "run")
NAMES = ("../../x", "../x", "/tmp/arsc-path-escape", "a/../../x", "..")


@pytest.fixture(scope="module")
def escapes(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], tuple[Path, set[Path], dict]]:
    """Each command with each escaping name, in a sandbox of its own: (command, name) -> (root, tree before, result)."""
    cases, runs = [], []
    for command in COMMANDS:
        for name in NAMES:
            root, config = make_sandbox(tmp_path_factory.mktemp(command))
            extra = ["--duration-s", "0.5"] if command == "run" else ["--no-figures"]
            cases.append(((command, name), root, tree(root)))
            runs.append(
                {"argv": [command, str(config), "--set", f"job.name={name}", *extra], "cwd": str(config.parent)}
            )
    results = run_batch(runs)
    return {key: (root, before, res) for (key, root, before), res in zip(cases, results, strict=True)}


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("name", NAMES)
def test_job_name_cannot_write_outside_record_dir(escapes: dict, command: str, name: str) -> None:
    root, before, res = escapes[command, name]
    assert res["code"] == 2, res["stderr"]
    (line,) = res["stderr"].splitlines()
    assert line.startswith("arsc-rt: config error: job.name: got ")
    assert tree(root) == before  # nothing written anywhere, inside record.dir or out of it
    assert not Path("/tmp/arsc-path-escape").exists()


def test_a_plain_name_writes_only_inside_record_dir(sandbox: tuple[Path, Path]) -> None:
    root, config = sandbox
    before = tree(root)
    proc = arsc(config.parent, "simulate", str(config), "--set", "job.name=plain_name-1.0", "--no-figures")
    assert proc.returncode == 0, proc.stderr
    runs = config.parent / "deep" / "er" / "runs"
    new = tree(root) - before
    assert new and all((root / p).is_relative_to(runs) or runs.is_relative_to(root / p) for p in new)
    assert (runs / "plain_name-1.0" / "steps.csv").is_file()


def test_a_symlink_in_record_dir_cannot_lead_out(tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "job").symlink_to(outside)
    data = yaml.safe_load(REFERENCE.read_text(encoding="utf-8"))
    data["job"]["name"] = "job"
    data["record"]["dir"] = str(runs)
    cfg = validate(data)
    with pytest.raises(ConfigError, match=r"^job\.name: got 'job', which leads to .*outside; expected a run directory"):
        run_dir(cfg)
    assert run_dir(cfg, "-20260101T000000Z") == runs / "job-20260101T000000Z"
