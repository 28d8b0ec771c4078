"""Broken job files: ``arsc-rt check`` exits 2 with one line naming the key, the value and what was expected.

Each case starts from a minimal valid job built from configs/reference.yaml (its required
sections only) and applies one mutation. The check runs in a subprocess, in an empty working
directory, exactly as an operator would run it; afterwards that directory must hold nothing
but the config file (``check`` starts nothing: no run directory, no records).
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
REFERENCE = REPO / "configs" / "reference.yaml"
#: The sections a job cannot do without.
REQUIRED = ("measurement", "model", "control", "backend")

Job = dict[str, Any]


def minimal_job() -> Job:
    """The required sections of the reference job, which on their own make a valid job."""
    reference = yaml.safe_load(REFERENCE.read_text(encoding="utf-8"))
    return {key: copy.deepcopy(reference[key]) for key in REQUIRED}


def run_check(config: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """``python -m arsc_rt check CONFIG ARGS`` in the config's directory."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return subprocess.run(
        [sys.executable, "-m", "arsc_rt", "check", str(config), *args],
        cwd=config.parent,
        env=env,
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )


def files_in(directory: Path) -> list[Path]:
    return sorted(p for p in directory.rglob("*"))


@dataclass(frozen=True)
class Case:
    """One mutation of the minimal job and what the error line must name."""

    id: str
    key: str
    value: str
    mutate: Callable[[Job, Path], None] | None = None
    #: Raw file text instead of a mutated job (for YAML-level errors); "{job}" is the dumped job.
    text: str | None = None
    args: tuple[str, ...] = field(default_factory=tuple)


def _set(path: str, value: Any) -> Callable[[Job, Path], None]:
    """A mutation that sets a dotted path (list indices as numbers), creating sections as needed."""

    def key(node: Any, part: str) -> Any:
        # List indices, and the integer keys of mappings such as control.pole_cases.
        if isinstance(node, list) or (part.isdigit() and int(part) in node):
            return int(part)
        return part

    def mutate(job: Job, _tmp: Path) -> None:
        node: Any = job
        *parents, last = path.split(".")
        for part in parents:
            k = key(node, part)
            node = node[k] if isinstance(node, list) else node.setdefault(k, {})
        node[key(node, last)] = value

    return mutate


def _drop(section: str) -> Callable[[Job, Path], None]:
    def mutate(job: Job, _tmp: Path) -> None:
        del job[section]

    return mutate


def _can_with_missing_dbc(job: Job, tmp: Path) -> None:
    job["backend"] = {"name": "can", "can": {"dbc_file": str(tmp / "bench.dbc")}}


CASES = [
    Case("unknown-key", "control.perod_s", "0.15", _set("control.perod_s", 0.15)),
    Case("unknown-section", "controll", "{}", _set("controll", {})),
    Case("wrong-type", "model.n", "'two'", _set("model.n", "two")),
    Case("wrong-type-in-matrix", "model.theta0[1][2]", "'x'", _set("model.theta0.1.2", "x")),
    Case("section-not-a-mapping", "timing", "5", _set("timing", 5)),
    Case("negative-period", "control.period_s", "-0.15", _set("control.period_s", -0.15)),
    Case("period-not-whole-samples", "control.period_s", "0.1513", _set("control.period_s", 0.1513)),
    Case("pole-outside-unit-circle", "control.pole_cases[1]", "1.2", _set("control.pole_cases.1.1", {"r": 1.2, "times": 6})),
    Case("negative-pole-radius", "control.pole_cases[1][0].r", "-0.1", _set("control.pole_cases.1.0", {"r": -0.1})),
    Case("wrong-pole-count", "control.pole_cases[1]", "6 poles", _set("control.pole_cases.1.1", {"r": 0.21, "times": 5})),
    Case("pole-case-not-defined", "control.pole_case", "9", _set("control.pole_case", 9)),
    Case("theta0-row-length", "model.theta0[0]", "[0.4724, 0.1583]", _set("model.theta0.0", [0.4724, 0.1583])),
    Case("adapt-shape", "model.adapt", "[[True, False]]", _set("model.adapt", [[True, False]])),
    Case("direction-row-length", "model.directions[0][0]", "[1.0, 2.0]", _set("model.directions", [[[1.0, 2.0]], None])),
    Case("direction-zero", "model.directions[1][0]", "[0.0, 0.0, 0.0]", _set("model.directions", [None, [[0.0, 0.0, 0.0]]])),
    Case("directions-count", "model.directions", "1 entries", _set("model.directions", [None])),
    Case("negative-entry-ramp", "setpoint.entry_ramp_s", "-2", _set("setpoint.entry_ramp_s", -2.0)),
    Case("gain-matrix-shape", "control.structure.Ky", "[['g31']]", _set("control.structure.Ky", [["g31"]])),
    Case("gain-name-twice", "control.structure", "['k']", _set("control.structure.Ke", [["k", 1.0]])),
    Case("regulated-out-of-range", "model.regulated[0]", "2", _set("model.regulated", [2])),
    Case("unknown-channel", "measurement.outputs[0].channel", "'torque'", _set("measurement.outputs.0.channel", "torque")),
    Case("backend-without-its-section", "backend.serial", "'serial'", _set("backend.name", "serial")),
    Case("no-backend-section", "backend", "missing", _drop("backend")),
    Case("missing-required-section", "model", "missing", _drop("model")),
    Case("unknown-backend-name", "backend.name", "'modbus'", _set("backend.name", "modbus")),
    Case("missing-dbc-file", "backend.can.dbc_file", "bench.dbc'", _can_with_missing_dbc),
    Case("negative-sample-rate", "timing.sample_rate_hz", "-400", _set("timing.sample_rate_hz", -400)),
    Case("forgetting-above-one", "estimator.forgetting", "[0.9, 1.2]", _set("estimator.forgetting", [0.9, 1.2])),
    Case("forgetting-not-a-number", "estimator.forgetting", "'slow'", _set("estimator.forgetting", "slow")),
    Case("feed-max-below-feed-min", "limits.feed_max_mm_min", "1000", _set("limits", {"feed_min_mm_min": 3000, "feed_max_mm_min": 1000})),
    Case("actuator-max-below-min", "actuator.max_v", "1", _set("actuator", {"min_v": 5.0, "max_v": 1.0})),
    Case("sinusoid-without-frequency", "setpoint.frequency_hz", "0.0", _set("setpoint", {"kind": "sinusoid"})),
    Case("fault-kind", "backend.sim.faults[0].kind", "'boom'", _set("backend.sim.faults", [{"kind": "boom", "at_s": 1.0}])),
    Case("yaml-syntax-error", "YAML syntax error at line", "'bad_indent: 1'", text="{job}   bad_indent: 1\n"),
    Case("empty-file", ".yaml", "empty file", text=""),
    Case("top-level-list", ".yaml", "a list", text="- measurement\n- model\n"),
    Case("set-without-equals", "--set control.period_s:0.3", "'control.period_s:0.3'", args=("--set", "control.period_s:0.3")),
    Case("set-empty-key-part", "--set control..period_s=1", "'control..period_s'", args=("--set", "control..period_s=1")),
    Case("set-bad-yaml-value", "--set control.period_s", "'[0.3'", args=("--set", "control.period_s=[0.3")),
    Case("set-list-index-out-of-range", "--set model.theta0.5.0", "'5'", args=("--set", "model.theta0.5.0=1")),
    Case("set-value-rejected-by-schema", "control.period_s", "-1", args=("--set", "control.period_s=-1")),
]


def _write(case: Case, tmp_path: Path) -> Path:
    config = tmp_path / "job.yaml"
    job = minimal_job()
    if case.text is not None:
        dumped = yaml.safe_dump(job, sort_keys=False)
        config.write_text(case.text.replace("{job}", dumped), encoding="utf-8")
        return config
    if case.mutate is not None:
        case.mutate(job, tmp_path)
    config.write_text(yaml.safe_dump(job, sort_keys=False), encoding="utf-8")
    return config


def test_there_are_enough_cases() -> None:
    assert len(CASES) >= 15
    assert len({case.id for case in CASES}) == len(CASES)


def test_the_minimal_job_is_valid(tmp_path: Path) -> None:
    config = tmp_path / "job.yaml"
    config.write_text(yaml.safe_dump(minimal_job(), sort_keys=False), encoding="utf-8")
    proc = run_check(config)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert files_in(tmp_path) == [config]


@pytest.mark.parametrize("case", CASES, ids=[case.id for case in CASES])
def test_bad_config_is_rejected_with_one_clear_line(case: Case, tmp_path: Path) -> None:
    config = _write(case, tmp_path)
    proc = run_check(config, *case.args)

    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert line.startswith("arsc-rt: config error: "), line
    assert case.key in line, f"the key {case.key!r} is not named: {line}"
    assert case.value in line, f"the value {case.value!r} is not named: {line}"
    assert "expected" in line, line
    if case.text is not None:
        assert str(config) in line
    assert proc.stdout == ""
    # `check` starts nothing: no run directory, no record, nothing but the config file.
    assert files_in(tmp_path) == [config]


def test_yaml_syntax_error_names_the_line(tmp_path: Path) -> None:
    case = next(c for c in CASES if c.id == "yaml-syntax-error")
    config = _write(case, tmp_path)
    bad_line = config.read_text(encoding="utf-8").splitlines().index("   bad_indent: 1") + 1
    line = run_check(config).stderr.strip()
    assert f"YAML syntax error at line {bad_line}," in line


def test_unknown_key_suggests_the_documented_one(tmp_path: Path) -> None:
    case = next(c for c in CASES if c.id == "unknown-key")
    line = run_check(_write(case, tmp_path)).stderr.strip()
    assert "did you mean period_s?" in line
    assert "pole_cases" in line  # lists the keys control accepts


def test_missing_job_file(tmp_path: Path) -> None:
    proc = run_check(tmp_path / "nope.yaml")
    assert proc.returncode == 2
    (line,) = proc.stderr.splitlines()
    assert "nope.yaml: got no such file; expected a job YAML file" in line
    assert files_in(tmp_path) == []
