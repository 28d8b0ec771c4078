"""configs/reference.yaml documents every key of the schema; every shipped config passes ``check``."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from pydantic import BaseModel

from arsc_rt.config import JobConfig, load_job, validate
from arsc_rt.config.schema import CanSection, SerialSection, SignalSpec
from arsc_rt.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"
REFERENCE = CONFIGS / "reference.yaml"


def _models_in(annotation: Any) -> Iterator[type[BaseModel]]:
    """The pydantic models an annotation refers to (through lists, dicts, unions, Annotated)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        yield annotation
        return
    for arg in typing.get_args(annotation):
        yield from _models_in(arg)


def schema_fields(model: type[BaseModel] = JobConfig, prefix: str = "") -> Iterator[tuple[str, str]]:
    """(dotted path, field name) of every field of every model reachable from ``model``."""
    for name, info in model.model_fields.items():
        path = f"{prefix}{name}"
        yield path, name
        for sub in dict.fromkeys(_models_in(info.annotation)):
            yield from schema_fields(sub, path + ".")


def _is_optional_model(annotation: Any) -> bool:
    """``SomeSection | None``: a section that is legitimately absent (e.g. backend.can)."""
    if typing.get_origin(annotation) not in (typing.Union, types.UnionType):
        return False
    args = typing.get_args(annotation)
    return type(None) in args and any(isinstance(a, type) and issubclass(a, BaseModel) for a in args)


def test_schema_walk_reaches_the_nested_models() -> None:
    paths = {path for path, _ in schema_fields()}
    assert {"control.acceptance.max_residual", "timing.realtime.sampler_cpu", "backend.sim.robot.kt"} <= paths
    assert {"backend.can.signals.arbitration_id", "backend.sim.faults.at_s", "control.pole_cases.times"} <= paths
    assert len(paths) > 120


@pytest.mark.parametrize("path,name", sorted(set(schema_fields())), ids=lambda v: str(v))
def test_every_schema_field_appears_as_a_key(path: str, name: str) -> None:
    """Written out, or in a comment (the can/serial sections), as ``name:``."""
    text = REFERENCE.read_text(encoding="utf-8")
    assert re.search(rf"(?m)(^|[\s{{,#-]){re.escape(name)}:(\s|$)", text), f"{path} is not documented"


def test_active_sections_are_written_out_in_full() -> None:
    """Every section present in the reference lists all its keys, not only the non-default ones."""
    data = yaml.safe_load(REFERENCE.read_text(encoding="utf-8"))
    missing: list[str] = []

    def walk(model: type[BaseModel], node: dict[str, Any], prefix: str) -> None:
        for name, info in model.model_fields.items():
            if name not in node:
                if not _is_optional_model(info.annotation):
                    missing.append(prefix + name)
                continue
            subs = list(_models_in(info.annotation))
            # Sections (not list items such as pole specs, whose optional keys may be left out).
            if len(subs) == 1 and isinstance(node[name], dict) and typing.get_origin(info.annotation) is not dict:
                walk(subs[0], node[name], f"{prefix}{name}.")

    walk(JobConfig, data, "")
    assert missing == []


def _commented_section(name: str) -> dict[str, Any]:
    """The commented-out ``backend.NAME`` example of the reference, uncommented and parsed."""
    lines = REFERENCE.read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"  # {name}: "))
    block = [lines[start][4:]]
    for line in lines[start + 1 :]:
        if not line.startswith("  #  "):
            break
        block.append(line[4:])
    section: dict[str, Any] = yaml.safe_load("\n".join(block))[name]
    return section


def test_commented_backend_examples_are_valid() -> None:
    can = _commented_section("can")
    assert can["dbc_file"] == "/etc/arsc-rt/hil_can.dbc"
    can["dbc_file"] = str(CONFIGS / "hil_can.dbc")  # where the installed file comes from
    serial = _commented_section("serial")
    # Every key of these sections is written out in the example, as in the active sections.
    assert set(can) == set(CanSection.model_fields)
    assert set(can["signals"]["force_n"]) == set(SignalSpec.model_fields)
    assert set(serial) == set(SerialSection.model_fields)
    for name, section in (("can", can), ("serial", serial)):
        data = yaml.safe_load(REFERENCE.read_text(encoding="utf-8"))
        data["backend"] = {"name": name, name: section}
        validate(data)


def test_reference_is_a_sim_job() -> None:
    cfg, _ = load_job(REFERENCE)
    assert cfg.backend.name == "sim"
    assert cfg.backend.sim is not None and cfg.backend.sim.plant == "cutting"


def _shipped() -> list[Path]:
    return sorted(CONFIGS.glob("*.yaml"))


def test_configs_directory_holds_the_reference() -> None:
    assert REFERENCE in _shipped()


@pytest.mark.parametrize("config", _shipped(), ids=lambda p: p.name)
def test_check_accepts_every_shipped_config(config: Path, tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    proc = subprocess.run(
        [sys.executable, "-m", "arsc_rt", "check", str(config)],
        cwd=tmp_path,
        env=env,
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert proc.stdout.startswith(f"{config}: ok")
    assert list(tmp_path.iterdir()) == []


def test_set_overrides_dotted_keys_and_list_indices() -> None:
    cfg, raw = load_job(
        REFERENCE,
        [
            "control.pole_case=3",
            "model.theta0.0.1=0.2",
            "model.adapt.1.2=true",
            "estimator.forgetting=[0.95, 1.0]",
            "control.structure.G0.0.1=0.4",
            "timing.realtime.sampler_cpu=2",
            "job.name=bench 7",
        ],
    )
    assert cfg.control.pole_case == 3
    assert cfg.model.theta0[0] == [0.4724, 0.2, 0.0]
    assert cfg.model.adapt is not None and cfg.model.adapt[1][2] is True
    assert cfg.estimator.forgetting == [0.95, 1.0]
    assert cfg.control.structure.G0[0] == ["g01", 0.4]
    assert cfg.timing.realtime.sampler_cpu == 2
    assert cfg.job.name == "bench 7"
    assert raw["model"]["theta0"][0][1] == 0.2
    # The file itself is untouched.
    again, _ = load_job(REFERENCE)
    assert again.control.pole_case == 1 and again.model.theta0[0][1] == 0.1583


def test_set_override_into_an_absent_section() -> None:
    cfg, raw = load_job(REFERENCE, ["backend.sim.servo.gain=500"])
    assert cfg.backend.sim is not None and cfg.backend.sim.servo.gain == 500.0
    assert raw["backend"]["sim"]["servo"]["gain"] == 500


def test_set_override_is_validated_like_the_file() -> None:
    with pytest.raises(
        ConfigError, match=r"control\.pole_case: got 9; expected one of the keys of control\.pole_cases"
    ):
        load_job(REFERENCE, ["control.pole_case=9"])
    with pytest.raises(ConfigError, match=r"--set model\.theta0\.7\.0: got index '7'"):
        load_job(REFERENCE, ["model.theta0.7.0=1"])


def test_set_through_the_command_line(tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "arsc_rt",
            "check",
            str(REFERENCE),
            "--set",
            "control.pole_case=4",
            "--set",
            "job.name=x",
        ],
        cwd=tmp_path,
        env=env,
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "ok (x, backend sim)" in proc.stdout


def _job_with_case_settings(tmp_path: Path, settings: object) -> Path:
    data = yaml.safe_load(REFERENCE.read_text(encoding="utf-8"))
    data["control"]["pole_cases"][5] = {
        "poles": [{"r": 0.0}, {"r": 0.25, "times": 6}],
        "set": settings,
    }
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def test_a_pole_case_carries_the_settings_of_its_design(tmp_path: Path) -> None:
    path = _job_with_case_settings(
        tmp_path, {"control.structure.G0": [["g01", 0.4], [0.0, 0.1]], "estimator.forgetting": [0.95, 1.0]}
    )
    base, _ = load_job(path)
    assert base.control.structure.G0[0] == ["g01", 0.5]  # case 1 selected: the file's own design
    cfg, raw = load_job(path, ["control.pole_case=5"])
    assert cfg.control.structure.G0[0] == ["g01", 0.4]
    assert cfg.estimator.forgetting == [0.95, 1.0]
    assert len(cfg.control.pole_list()) == 7
    assert raw["control"]["structure"]["G0"][0][1] == 0.4  # the record holds what was run
    # A --set of the same key wins over the case's setting.
    cfg, _ = load_job(path, ["control.pole_case=5", "estimator.forgetting=[0.9, 1.0]"])
    assert cfg.estimator.forgetting == [0.9, 1.0]


def test_a_bad_pole_case_setting_is_named(tmp_path: Path) -> None:
    path = _job_with_case_settings(tmp_path, {"model.theta0.9.0": 1.0})
    with pytest.raises(ConfigError, match=r"control\.pole_cases\[5\]\.set\.model\.theta0\.9\.0: got index '9'"):
        load_job(path, ["control.pole_case=5"])
    path = _job_with_case_settings(tmp_path, {"model.n": "two"})
    with pytest.raises(ConfigError, match=r"model\.n: got 'two'"):
        load_job(path, ["control.pole_case=5"])
    path = _job_with_case_settings(tmp_path, ["model.n", 1])
    with pytest.raises(ConfigError, match=r"control\.pole_cases\[5\]\.set: got .*expected a mapping"):
        load_job(path, ["control.pole_case=5"])


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_every_pole_case_of_the_cutting_preset_checks(case: int) -> None:
    cfg, _ = load_job(REPO / "configs" / "end_milling_al2024.yaml", [f"control.pole_case={case}"])
    assert cfg.control.pole_case == case
    assert cfg.model.m == 1  # the structure learned from the learning cuts (n = 1, m = 1)
