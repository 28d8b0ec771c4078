"""Broken job files: ``arsc-rt check`` exits 2 with one line naming the key, the value and what was expected.

Each case starts from a minimal valid job built from configs/reference.yaml (its required
sections only) and applies one mutation. The check runs in a process of its own, in an empty
working directory; afterwards that directory must hold nothing but the config file (``check``
starts nothing: no run directory, no records). The cases run in one batch, each a process forked
from a runner that imported the CLI once (:mod:`tests.config.cli_runner`); the valid job and a
few cases also run in a new interpreter, exactly as an operator would run them.
"""

from __future__ import annotations

import copy
import math
import os
import random
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.config.cli_runner import run_batch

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
    #: Raw file bytes (random bytes, a 50 MB file), built when the case runs.
    content: Callable[[], bytes] | None = None
    #: The command run: check, or simulate (which must refuse the job before writing anything).
    command: str = "check"
    #: Run in a new interpreter (``python -m arsc_rt``) rather than a process forked from the runner.
    fresh: bool = False
    #: How the fault is injected, for the table (default: from mutate/content/text/args).
    note: str = ""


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

    mutate.__doc__ = f"file: {path} = {value!r}"
    return mutate


def _drop(section: str) -> Callable[[Job, Path], None]:
    def mutate(job: Job, _tmp: Path) -> None:
        del job[section]

    mutate.__doc__ = f"file: no {section} section"
    return mutate


def _can_with_missing_dbc(job: Job, tmp: Path) -> None:
    """file: backend can with a dbc_file that does not exist"""
    job["backend"] = {"name": "can", "can": {"dbc_file": str(tmp / "bench.dbc")}}


CASES = [
    Case("unknown-key", "control.perod_s", "0.15", _set("control.perod_s", 0.15)),
    Case("unknown-section", "controll", "{}", _set("controll", {})),
    Case("wrong-type", "model.n", "'two'", _set("model.n", "two")),
    Case("wrong-type-in-matrix", "model.theta0[1][2]", "'x'", _set("model.theta0.1.2", "x")),
    Case("section-not-a-mapping", "timing", "5", _set("timing", 5)),
    Case("negative-period", "control.period_s", "-0.15", _set("control.period_s", -0.15)),
    Case("period-not-whole-samples", "control.period_s", "0.1513", _set("control.period_s", 0.1513)),
    Case(
        "pole-outside-unit-circle",
        "control.pole_cases[1]",
        "1.2",
        _set("control.pole_cases.1.1", {"r": 1.2, "times": 6}),
    ),
    Case("negative-pole-radius", "control.pole_cases[1][0].r", "-0.1", _set("control.pole_cases.1.0", {"r": -0.1})),
    Case(
        "wrong-pole-count", "control.pole_cases[1]", "6 poles", _set("control.pole_cases.1.1", {"r": 0.21, "times": 5})
    ),
    Case("pole-case-not-defined", "control.pole_case", "9", _set("control.pole_case", 9)),
    Case("theta0-row-length", "model.theta0[0]", "[0.4724, 0.1583]", _set("model.theta0.0", [0.4724, 0.1583])),
    Case("adapt-shape", "model.adapt", "[[True, False]]", _set("model.adapt", [[True, False]])),
    Case(
        "direction-row-length", "model.directions[0][0]", "[1.0, 2.0]", _set("model.directions", [[[1.0, 2.0]], None])
    ),
    Case(
        "direction-zero",
        "model.directions[1][0]",
        "[0.0, 0.0, 0.0]",
        _set("model.directions", [None, [[0.0, 0.0, 0.0]]]),
    ),
    Case("directions-count", "model.directions", "1 entries", _set("model.directions", [None])),
    Case("negative-entry-ramp", "setpoint.entry_ramp_s", "-2", _set("setpoint.entry_ramp_s", -2.0)),
    Case("gain-matrix-shape", "control.structure.Ky", "[['g31']]", _set("control.structure.Ky", [["g31"]])),
    Case("gain-name-twice", "control.structure", "['k']", _set("control.structure.Ke", [["k", 1.0]])),
    Case("regulated-out-of-range", "model.regulated[0]", "2", _set("model.regulated", [2])),
    Case(
        "unknown-channel", "measurement.outputs[0].channel", "'torque'", _set("measurement.outputs.0.channel", "torque")
    ),
    Case("backend-without-its-section", "backend.serial", "'serial'", _set("backend.name", "serial")),
    Case("no-backend-section", "backend", "missing", _drop("backend")),
    Case("missing-required-section", "model", "missing", _drop("model")),
    Case("unknown-backend-name", "backend.name", "'modbus'", _set("backend.name", "modbus")),
    Case("missing-dbc-file", "backend.can.dbc_file", "bench.dbc'", _can_with_missing_dbc),
    Case("negative-sample-rate", "timing.sample_rate_hz", "-400", _set("timing.sample_rate_hz", -400)),
    Case("forgetting-above-one", "estimator.forgetting", "[0.9, 1.2]", _set("estimator.forgetting", [0.9, 1.2])),
    Case("forgetting-not-a-number", "estimator.forgetting", "'slow'", _set("estimator.forgetting", "slow")),
    Case(
        "feed-max-below-feed-min",
        "limits.feed_max_mm_min",
        "1000",
        _set("limits", {"feed_min_mm_min": 3000, "feed_max_mm_min": 1000}),
    ),
    Case("actuator-max-below-min", "actuator.max_v", "1", _set("actuator", {"min_v": 5.0, "max_v": 1.0})),
    Case("sinusoid-without-frequency", "setpoint.frequency_hz", "0.0", _set("setpoint", {"kind": "sinusoid"})),
    Case(
        "fault-kind",
        "backend.sim.faults[0].kind",
        "'boom'",
        _set("backend.sim.faults", [{"kind": "boom", "at_s": 1.0}]),
    ),
    Case("yaml-syntax-error", "YAML syntax error at line", "'bad_indent: 1'", text="{job}   bad_indent: 1\n"),
    Case("empty-file", ".yaml", "empty file", text=""),
    Case("top-level-list", ".yaml", "a list", text="- measurement\n- model\n"),
    Case(
        "set-without-equals",
        "--set control.period_s:0.3",
        "'control.period_s:0.3'",
        args=("--set", "control.period_s:0.3"),
    ),
    Case(
        "set-empty-key-part", "--set control..period_s=1", "'control..period_s'", args=("--set", "control..period_s=1")
    ),
    Case("set-bad-yaml-value", "--set control.period_s", "'[0.3'", args=("--set", "control.period_s=[0.3")),
    Case("set-list-index-out-of-range", "--set model.theta0.5.0", "'5'", args=("--set", "model.theta0.5.0=1")),
    Case("set-value-rejected-by-schema", "control.period_s", "-1", args=("--set", "control.period_s=-1")),
]


def _write(case: Case, tmp_path: Path) -> Path:
    config = tmp_path / "job.yaml"
    if case.content is not None:
        config.write_bytes(case.content())
        return config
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


@pytest.fixture(scope="module")
def checked(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict[str, Any]]]:
    """``check`` of every case, each in an empty folder of its own: case id -> (config, result)."""
    root = tmp_path_factory.mktemp("checks")
    configs, runs = [], []
    for case in CASES:
        tmp = root / case.id
        tmp.mkdir()
        config = _write(case, tmp)
        configs.append(config)
        runs.append({"argv": ["check", str(config), *case.args], "cwd": str(tmp), "fresh": case.fresh})
    results = run_batch(runs)
    return {case.id: (config, res) for case, config, res in zip(CASES, configs, results, strict=True)}


@pytest.mark.parametrize("case", CASES, ids=[case.id for case in CASES])
def test_bad_config_is_rejected_with_one_clear_line(
    case: Case, checked: dict[str, tuple[Path, dict[str, Any]]]
) -> None:
    config, res = checked[case.id]

    assert res["code"] == 2, (res["code"], res["stdout"], res["stderr"])
    lines = res["stderr"].splitlines()
    assert len(lines) == 1, res["stderr"]
    line = lines[0]
    assert line.startswith("arsc-rt: config error: "), line
    assert case.key in line, f"the key {case.key!r} is not named: {line}"
    assert case.value in line, f"the value {case.value!r} is not named: {line}"
    assert "expected" in line, line
    if case.text is not None:
        assert str(config) in line
    assert res["stdout"] == ""
    # `check` starts nothing: no run directory, no record, nothing but the config file.
    assert files_in(config.parent) == [config]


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


# ----------------------------------------------------------------------------------------
# Safety values, bounded loading, start-up checks and paths: each case through the real CLI,
# in its own process (tests/config/cli_runner.py), measured: exit 2, one line naming the key,
# at most BOUND_S of CPU and BOUND_MB of peak RSS.

#: The bounds every bad config must stay within (issue acceptance: 2 s, 200 MB).
BOUND_S = 2.0
BOUND_MB = 200.0
#: Wall time is a hang check only (the machine is shared): generous.
WALL_HANG_S = 20.0


def _bomb() -> str:
    """file: a billion-laughs alias bomb under job.material: nine levels of nine aliases, 9^9 strings."""
    levels = ['&l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    levels += [f"&l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, 9)]
    return "{job}job:\n  material: [" + ", ".join(levels) + "]\n"


def _random_bytes() -> bytes:
    """file: 4 KiB of random bytes"""
    data = random.Random(14).randbytes(4096)
    assert b"\xff" in data  # never valid UTF-8
    return data


def _flow_list_50mb() -> bytes:
    """file: job.material = a 50 MB flow list"""
    head = yaml.safe_dump(minimal_job(), sort_keys=False).encode()
    return head + b"job:\n  material: [" + b"0, " * (50 * 2**20 // 3) + b"0]\n"


def _flow_list_under_1mb() -> bytes:
    """file: job.material = a flow list filling the file to just under 1 MiB"""
    head = yaml.safe_dump(minimal_job(), sort_keys=False).encode()
    body = b"0," * ((2**20 - len(head) - 40) // 2)
    return head + b"job:\n  material: [" + body + b"0]\n"


def _deep_flow() -> str:
    """file: job.material = a list nested 20,000 deep"""
    return "{job}job:\n  material: " + "[" * 20000 + "]" * 20000 + "\n"


def _deep_map() -> str:
    """file: job.material = a mapping nested 20,000 deep"""
    return "{job}job:\n  material: " + "{k: " * 20000 + "1" + "}" * 20000 + "\n"


def _latin1() -> bytes:
    """file: Latin-1 text (café)"""
    return (yaml.safe_dump(minimal_job(), sort_keys=False) + "job:\n  material: caf\xe9\n").encode("latin-1")


def _big_file() -> bytes:
    """file: a valid job plus a 1 MiB comment"""
    head = yaml.safe_dump(minimal_job(), sort_keys=False).encode()
    return head + b"# " + b"x" * (2**20) + b"\n"


def _dup_safety() -> str:
    """file: two safety: sections"""
    return "{job}safety:\n  hard_force_limit_n: 200.0\n  stale_samples: 4\nsafety:\n  stale_samples: 4\n"


def _dup_nested() -> str:
    """file: safety.hard_force_limit_n written twice"""
    return "{job}safety:\n  hard_force_limit_n: 300.0\n  hard_force_limit_n: 5000.0\n"


def _serial_backend(safe: float) -> Callable[[Job, Path], None]:
    def mutate(job: Job, _tmp: Path) -> None:
        job["backend"] = {"name": "serial", "serial": {"port": "/dev/null", "safe_command_v": safe}}

    mutate.__doc__ = f"file: backend serial, safe_command_v = {safe}"
    return mutate


def _case_raises_setpoint(job: Job, _tmp: Path) -> None:
    """file: pole case 9 (not selected) with set: {setpoint.value: 290}"""
    job["control"]["pole_cases"][9] = {"poles": job["control"]["pole_cases"][1], "set": {"setpoint.value": 290.0}}


def _case_sets_nan(job: Job, _tmp: Path) -> None:
    """file: pole case 9 (not selected) with set: {setpoint.value: .nan}"""
    job["control"]["pole_cases"][9] = {"poles": job["control"]["pole_cases"][1], "set": {"setpoint.value": math.nan}}


def _symlink_escape(job: Job, tmp: Path) -> None:
    """file: record.dir/escape is a symbolic link to a folder outside, job.name = escape"""
    outside = tmp / "outside"
    outside.mkdir()
    (tmp / "runs").mkdir()
    (tmp / "runs" / "escape").symlink_to(outside)
    job["job"] = {"name": "escape"}
    job["record"] = {"dir": str(tmp / "runs")}


BOMB_NOTE = "file: a billion-laughs alias bomb under job.material (9^9 strings)"
BOMB_SET = (
    "["
    + ", ".join(
        ["&a [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
        + [f"&{c} [{', '.join([f'*{p}'] * 9)}]" for p, c in zip("abcdefgh", "bcdefghi")]
    )
    + "]"
)

SAFETY_CASES = [
    # -- the list, one by one
    Case("hard-limit-inf", "safety.hard_force_limit_n", "inf", _set("safety.hard_force_limit_n", math.inf)),
    Case("set-hard-limit-inf", "safety.hard_force_limit_n", "inf", args=("--set", "safety.hard_force_limit_n=.inf")),
    Case("hard-limit-below-setpoint", "safety.hard_force_limit_n", "140.0", _set("safety.hard_force_limit_n", 140.0)),
    Case(
        "hard-limit-within-margin", "safety.hard_force_limit_n", "20%", args=("--set", "safety.hard_force_limit_n=170")
    ),
    Case(
        "hard-limit-at-setpoint",
        "safety.hard_force_limit_n",
        "setpoint.value 150",
        args=("--set", "safety.hard_force_limit_n=150"),
    ),
    Case("hard-limit-case-setpoint", "control.pole_cases[9].set", "safety.hard_force_limit_n", _case_raises_setpoint),
    Case("actuator-max-inf", "actuator.max_v", "inf", _set("actuator.max_v", math.inf)),
    Case("set-actuator-max-inf", "actuator.max_v", "inf", args=("--set", "actuator.max_v=.inf")),
    Case("actuator-min-5", "actuator.min_v", "5.0", _set("actuator.min_v", 5.0)),
    Case("set-actuator-min-5", "actuator.min_v", "5", args=("--set", "actuator.min_v=5")),
    Case("actuator-range-excludes-stop", "actuator.max_v", "-1.0", _set("actuator", {"min_v": -10.0, "max_v": -1.0})),
    Case("manual-outside-limits", "actuator.manual_v", "12.0", _set("actuator.manual_v", 12.0)),
    Case("duplicate-safety-section", "safety", "twice", text=_dup_safety(), note="file: two safety: sections"),
    Case(
        "duplicate-nested-key",
        "safety.hard_force_limit_n",
        "twice",
        text=_dup_nested(),
        note="file: safety.hard_force_limit_n written twice",
    ),
    Case("serial-safe-command", "backend.serial.safe_command_v", "2.0", _serial_backend(2.0)),
    Case("set-can-safe-command", "backend.can.safe_command_v", "-1", args=("--set", "backend.can.safe_command_v=-1")),
    Case("force-channel-typo", "safety.force_channel", "'forse_n'", _set("safety.force_channel", "forse_n")),
    Case("alias-bomb", "job.material", "100,000 values", text=_bomb(), note=BOMB_NOTE, fresh=True),
    Case("set-alias-bomb", "--set job.material", "100,000 values", args=("--set", f"job.material={BOMB_SET}")),
    Case("flow-list-50mb", "job.yaml", "larger than 1,048,576 bytes", content=_flow_list_50mb, fresh=True),
    Case("flow-list-under-1mb", "job.material", "100,000 values", content=_flow_list_under_1mb, fresh=True),
    Case("file-over-1mb", "job.yaml", "larger than 1,048,576 bytes", content=_big_file),
    # libyaml's own limit (1,000 flow levels) answers first: a syntax error naming the line of job.material.
    Case(
        "nesting-20000-flow",
        "material: [[[",
        "exceeded maximum nesting depth",
        text=_deep_flow(),
        note="file: job.material = a list nested 20,000 deep",
        fresh=True,
    ),
    Case(
        "nesting-20000-map",
        "job.material.k.k",
        "deeper than 32 levels",
        text=_deep_map(),
        note="file: job.material = a mapping nested 20,000 deep",
        fresh=True,
    ),
    Case(
        "set-deep-nesting",
        "--set job.material",
        "exceeded maximum nesting depth",
        args=("--set", "job.material=" + "[" * 20000 + "]" * 20000),
    ),
    Case("random-bytes", "job.yaml", "not UTF-8", content=_random_bytes, fresh=True),
    Case("latin-1-file", "job.yaml", "byte 0xe9", content=_latin1),
    Case("sample-rate-inf", "timing.sample_rate_hz", "inf", _set("timing.sample_rate_hz", math.inf)),
    Case("set-sample-rate-inf", "timing.sample_rate_hz", "inf", args=("--set", "timing.sample_rate_hz=.inf")),
    Case("setpoint-nan", "setpoint.value", "nan", _set("setpoint.value", math.nan)),
    Case("set-setpoint-inf", "setpoint.value", "inf", args=("--set", "setpoint.value=.inf")),
    Case("theta0-nan", "model.theta0[0][1]", "nan", _set("model.theta0.0.1", math.nan)),
    Case("set-theta0-minus-inf", "--set model.theta0.1.0", "-inf", args=("--set", "model.theta0.1.0=-.inf")),
    Case("direction-inf", "model.directions[0][0][0]", "inf", _set("model.directions", [[[math.inf, 0.0, 0.0]], None])),
    Case("case-setting-nan", "control.pole_cases[9].set.setpoint.value", "nan", _case_sets_nan),
    Case("ring-1e11", "timing.ring_samples", "100000000000.0", args=("--set", "timing.ring_samples=1e11")),
    Case("ring-100-billion", "timing.ring_samples", "MiB", args=("--set", "timing.ring_samples=100000000000")),
    Case("huge-int", "job.flutes", "31-digit number", _set("job.flutes", 10**30)),
    Case("job-name-300", "job.name", "300 characters", _set("job.name", "n" * 300)),
    Case("record-dir-read-only", "record.dir", "takes no new files", args=("--set", "record.dir={ro}")),
    Case("record-dir-full", "record.dir", "is full", args=("--set", "record.dir={full}/runs")),
    Case("record-dir-is-a-file", "record.dir", "expected a directory", args=("--set", "record.dir=job.yaml/runs")),
    Case("scale-string", "measurement.outputs[0].scale", "'150'", _set("measurement.outputs.0.scale", "150")),
    Case(
        "set-scale-string", "measurement.outputs[0].scale", "'150'", args=("--set", "measurement.outputs.0.scale='150'")
    ),
    Case("period-true", "control.period_s", "True", _set("control.period_s", True)),
    Case("set-period-true", "control.period_s", "True", args=("--set", "control.period_s=true")),
    Case("set-ring-true", "timing.ring_samples", "True", args=("--set", "timing.ring_samples=true")),
    Case("set-negative-index", "--set model.theta0.-1.0", "'-1'", args=("--set", "model.theta0.-1.0=0.5")),
    Case("set-negative-index-last", "--set model.regulated.-1", "'-1'", args=("--set", "model.regulated.-1=0")),
    Case("name-dot-dot", "job.name", "'../../x'", args=("--set", "job.name=../../x")),
    Case("name-absolute", "job.name", "'/tmp/arsc-escape'", args=("--set", "job.name=/tmp/arsc-escape")),
    Case("name-separator", "job.name", "'a/b'", _set("job.name", "a/b")),
    Case("name-nul", "job.name", "'a\\x00b'", _set("job.name", "a\x00b")),
    Case("name-hidden", "job.name", "'.x'", _set("job.name", ".x")),
    Case("name-symlink-escape", "job.name", "'escape'", _symlink_escape),
    Case(
        "initial-design-fails",
        "control",
        "initial design",
        args=("--set", "model.theta0=[[1e300,1e300,1e300],[1e300,1e300,1e300]]"),
    ),
    Case(
        "sampler-cpu-huge",
        "timing.realtime.sampler_cpu",
        "1099511627776",
        args=("--set", "timing.realtime.sampler_cpu=1099511627776"),
    ),
    Case("sim-seed-negative", "backend.sim.seed", "-1", args=("--set", "backend.sim.seed=-1")),
    Case(
        "value-range-reversed",
        "backend.serial.value_range",
        "[5, 1]",
        _serial_backend(0.0),
        args=("--set", "backend.serial.value_range=[5, 1]"),
    ),
    Case(
        "can-without-command-frame",
        "backend.can.command",
        "missing",
        _set("backend", {"name": "can", "can": {"signals": {"force_n": {"arbitration_id": 256}}}}),
    ),
    Case(
        "set-duplicate-key",
        "--set safety.hard_force_limit_n",
        "twice",
        args=("--set", "safety={hard_force_limit_n: 300, hard_force_limit_n: 5}"),
    ),
    Case(
        "recursive-alias",
        "job.material[0]",
        "recursive alias",
        text="{job}job:\n  material: &r [*r]\n",
        note="file: job.material: &r [*r]",
    ),
    Case(
        "complex-key",
        "job",
        "plain keys",
        text="{job}job:\n  ? [a, b]\n  : 1\n",
        note="file: a list [a, b] as a key of job",
    ),
    # -- simulate refuses the same jobs before it writes anything
    Case(
        "simulate-name-dot-dot",
        "job.name",
        "'../../x'",
        args=("--set", "job.name=../../x"),
        command="simulate",
        fresh=True,
    ),
    Case(
        "simulate-name-absolute",
        "job.name",
        "'/tmp/arsc-escape'",
        args=("--set", "job.name=/tmp/arsc-escape"),
        command="simulate",
    ),
    Case(
        "simulate-hard-limit-inf",
        "safety.hard_force_limit_n",
        "inf",
        args=("--set", "safety.hard_force_limit_n=.inf"),
        command="simulate",
    ),
    Case("simulate-min-5", "actuator.min_v", "5", args=("--set", "actuator.min_v=5"), command="simulate"),
    Case("simulate-setpoint-nan", "setpoint.value", "nan", _set("setpoint.value", math.nan), command="simulate"),
    Case(
        "simulate-ring-1e11",
        "timing.ring_samples",
        "MiB",
        args=("--set", "timing.ring_samples=100000000000"),
        command="simulate",
    ),
    Case(
        "simulate-alias-bomb",
        "job.material",
        "100,000 values",
        text=_bomb(),
        note=BOMB_NOTE,
        command="simulate",
        fresh=True,
    ),
    Case(
        "simulate-duplicate-safety",
        "safety",
        "twice",
        text=_dup_safety(),
        note="file: two safety: sections",
        command="simulate",
    ),
    Case(
        "simulate-read-only", "record.dir", "takes no new files", args=("--set", "record.dir={ro}"), command="simulate"
    ),
    Case("simulate-symlink-escape", "job.name", "'escape'", _symlink_escape, command="simulate"),
]


@pytest.fixture(scope="module")
def record_places(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """A read-only folder and a full one: small tmpfs mounts when root, else a mode-0555 folder (no full one)."""
    base = tmp_path_factory.mktemp("places")
    ro, full = base / "ro", base / "full"
    ro.mkdir()
    full.mkdir()
    mounted: list[Path] = []
    places = {"ro": str(ro)}
    if os.geteuid() == 0 and shutil.which("mount"):
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)], capture_output=True)
        if ok.returncode == 0:
            mounted.append(ro)
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(full)], capture_output=True)
        if ok.returncode == 0:
            mounted.append(full)
            with open(full / "fill", "wb") as fh:
                try:
                    fh.write(b"\0" * (64 << 10))
                    fh.flush()
                except OSError:
                    pass
            places["full"] = str(full)
    if ro not in mounted:
        ro.chmod(0o555)
        if os.access(ro, os.W_OK):  # root without mount: no read-only folder to offer
            del places["ro"]
    try:
        yield places
    finally:
        for point in mounted:
            subprocess.run(["umount", "-l", str(point)], capture_output=True)
        ro.chmod(0o755)


def _acceptance_runs(tmp_root: Path, places: dict[str, str]) -> tuple[list[Case], list[dict[str, Any]], list[Path]]:
    cases, runs, configs = [], [], []
    for case in [*CASES, *SAFETY_CASES]:
        if any("{" + name + "}" in arg for arg in case.args for name in ("ro", "full") if name not in places):
            continue  # this machine cannot offer that folder
        tmp = tmp_root / case.id
        tmp.mkdir()
        config = _write(case, tmp)
        args = list(case.args)
        for name, place in places.items():
            args = [arg.replace("{" + name + "}", place) for arg in args]
        argv = [case.command, str(config), *args]
        if case.command == "simulate":
            argv += ["--no-figures", "--log", "json"]
        cases.append(case)
        configs.append(config)
        runs.append({"argv": argv, "cwd": str(tmp), "fresh": case.fresh})
    return cases, runs, configs


def _how(case: Case) -> str:
    """How the case injects its fault, for the table."""
    if case.note:
        return case.note
    parts = []
    for source in (case.mutate, case.content):
        if source is not None:
            parts.append((source.__doc__ or source.__name__).strip())
    if case.text is not None:
        parts.append("file: " + (case.text.replace("{job}", "").strip().splitlines() or ["(empty)"])[0][:50])
    if case.args:
        parts.append(" ".join(case.args)[:70])
    text = "; ".join(part if len(part) <= 80 else part[:77] + "..." for part in parts) or "file"
    return text.replace("|", "\\|").replace("\n", " ")


def _outside_probe() -> set[Path]:
    """What an escaping job name would create (checked to be absent afterwards)."""
    return {Path("/tmp/arsc-escape")}


def test_acceptance_every_bad_config_exits_2_with_one_line_within_bounds(
    tmp_path: Path, record_places: dict[str, str]
) -> None:
    before = {p for p in _outside_probe() if p.exists()}
    cases, runs, configs = _acceptance_runs(tmp_path, record_places)
    results = run_batch(runs)
    table = []
    failures = []
    for case, _run, config, res in zip(cases, runs, configs, results, strict=True):
        lines = res["stderr"].splitlines()
        line = lines[0] if lines else ""
        problems = []
        if res["code"] != 2:
            problems.append(f"exit {res['code']}")
        if len(lines) != 1:
            problems.append(f"{len(lines)} stderr lines")
        if not line.startswith("arsc-rt: config error: ") or case.key not in line or case.value not in line:
            problems.append("the line does not name the key/value")
        if "expected" not in line:
            problems.append("no 'expected'")
        if res["stdout"]:
            problems.append("stdout not empty")
        if res["cpu_s"] > BOUND_S or res["wall_s"] > WALL_HANG_S:
            problems.append(f"took {res['cpu_s']:.2f} s CPU, {res['wall_s']:.2f} s wall")
        if res["maxrss_mb"] > BOUND_MB:
            problems.append(f"peak RSS {res['maxrss_mb']:.0f} MB")
        # Nothing written: no run directory, no record (the symlink case keeps what it built).
        left = [
            p
            for p in files_in(config.parent)
            if p != config
            and not p.is_relative_to(config.parent / "runs")
            and not p.is_relative_to(config.parent / "outside")
        ]
        if left or any((config.parent / "outside").glob("*")):
            problems.append(f"left files {left}")
        if problems:
            failures.append(f"{case.id}: {'; '.join(problems)}: {res['stderr'][:400]!r}")
        table.append(
            (case.id, case.command, _how(case), case.key, res["code"], res["wall_s"], res["cpu_s"], res["maxrss_mb"])
        )
    report = tmp_path.parent / "bad_config_table.md"
    rows = ["| case | command | how injected | key named | exit | wall s | CPU s | RSS MB |", "|---" * 8 + "|"]
    rows += [f"| {r[0]} | {r[1]} | {r[2]} | `{r[3]}` | {r[4]} | {r[5]:.2f} | {r[6]:.2f} | {r[7]:.0f} |" for r in table]
    report.write_text("\n".join(rows) + "\n", encoding="utf-8")
    print(
        f"\n{len(table)} bad configs: max wall {max(r[5] for r in table):.2f} s, max CPU {max(r[6] for r in table):.2f} s, "
        f"max RSS {max(r[7] for r in table):.0f} MB; table: {report}"
    )
    assert not failures, "\n".join(failures)
    assert {p for p in _outside_probe() if p.exists()} == before
    ids = {case.id for case in cases}
    assert len([c for c in SAFETY_CASES if c.id in ids]) >= 40
    assert sum(1 for c in cases if c.command == "simulate") >= 8
