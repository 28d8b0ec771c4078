"""Safety values as safety values, the loader a reload uses, and safety_changes."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
import yaml

from arsc_rt.config import SAFETY_VALUES, load_checked, safety_changes, validate
from arsc_rt.config.bounded import MAX_NODES, load_text
from arsc_rt.config.schema import FEED_STOP_V, SetpointSection
from arsc_rt.config.semantic import HARD_LIMIT_MARGIN, check_safety, setpoint_peak
from arsc_rt.errors import ConfigError
from arsc_rt.runtime import build
from tests.conftest import CONFIGS

REFERENCE = CONFIGS / "reference.yaml"


def reference() -> dict:
    return yaml.safe_load(REFERENCE.read_text(encoding="utf-8"))


def write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


@pytest.mark.parametrize("config", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_config_and_runtime_agree_on_the_feed_hold_command(config: Path) -> None:
    """The runtime hands the backend clamp(0, min_v, max_v); the config guarantees that is the feed stop."""
    cfg, _ = load_checked(config)
    assert cfg.safe_command_v == FEED_STOP_V == 0.0
    assert build.backend_section(cfg)["safe_command_v"] == cfg.safe_command_v
    assert cfg.actuator.min_v <= cfg.safe_command_v < cfg.actuator.max_v


@pytest.mark.parametrize("min_v", [0.5, 5.0, 9.0])
def test_a_positive_min_v_would_make_feed_hold_a_feed_and_is_refused(min_v: float) -> None:
    data = reference()
    data["actuator"]["min_v"] = min_v
    with pytest.raises(ConfigError, match=r"^actuator\.min_v: got .*feed-hold command 0\.0 V"):
        validate(data)


def test_a_negative_min_v_keeps_zero_inside_and_is_allowed() -> None:
    data = reference()
    data["actuator"]["min_v"] = -2.0
    assert validate(data).actuator.min_v == -2.0


@pytest.mark.parametrize("safe", [0.5, -1.0, 10.0])
def test_safe_command_other_than_the_feed_stop_is_refused(safe: float) -> None:
    data = reference()
    data["backend"] = {"name": "serial", "serial": {"safe_command_v": safe}}
    with pytest.raises(ConfigError, match=r"^backend\.serial\.safe_command_v: got"):
        validate(data)
    data["backend"]["serial"]["safe_command_v"] = 0.0
    validate(data)


@pytest.mark.parametrize("setpoint", [50.0, 150.0, 1000.0])
def test_the_hard_limit_margin_scales_with_the_set_point(setpoint: float) -> None:
    data = reference()
    data["setpoint"]["value"] = setpoint
    floor = (1 + HARD_LIMIT_MARGIN) * setpoint
    data["safety"]["hard_force_limit_n"] = floor * 0.999
    with pytest.raises(ConfigError, match=r"^safety\.hard_force_limit_n: got .* 20% above the force set point"):
        validate(data)
    data["safety"]["hard_force_limit_n"] = floor * 1.001
    validate(data)


def test_a_negative_force_set_point_counts_by_its_magnitude() -> None:
    data = reference()
    data["setpoint"]["value"] = -400.0
    with pytest.raises(ConfigError, match=r"^safety\.hard_force_limit_n"):
        validate(data)


def test_a_sinusoid_set_point_counts_its_peak() -> None:
    cfg = validate(reference())
    sine = SetpointSection(kind="sinusoid", value=150.0, amplitude=60.0, frequency_hz=0.5)
    tracking = cfg.model_copy(update={"setpoint": sine})
    assert setpoint_peak(tracking) == 210.0
    channels = ("force_n", "position_mm")
    check_safety(tracking, channels)  # 300 N >= 1.2 * 210 N
    tight = tracking.model_copy(update={"safety": cfg.safety.model_copy(update={"hard_force_limit_n": 250.0})})
    with pytest.raises(ConfigError, match=r"setpoint\.value 150\.0 \+ amplitude 60\.0"):
        check_safety(tight, channels)


def test_the_robot_job_regulates_an_angle_and_has_no_force_limit_to_check() -> None:
    cfg, _ = load_checked(CONFIGS / "robot_arm_tracking.yaml")
    assert cfg.measurement.outputs[0].kind == "value" and cfg.safety.force_channel == "none"


def test_a_pole_case_that_raises_the_set_point_is_checked_by_check(tmp_path: Path) -> None:
    data = reference()
    data["control"]["pole_cases"][7] = {"poles": data["control"]["pole_cases"][1], "set": {"setpoint.value": 260.0}}
    path = write(tmp_path / "job.yaml", data)
    with pytest.raises(ConfigError, match=r"^control\.pole_cases\[7\]\.set: with pole case 7 selected: safety\.hard"):
        load_checked(path)
    with pytest.raises(ConfigError, match=r"^safety\.hard_force_limit_n"):
        load_checked(path, ["control.pole_case=7"])


# ---------------------------------------------------------------- the loader a reload uses
@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda d: d["setpoint"].update(value=math.nan), "setpoint.value"),
        (lambda d: d["model"]["theta0"][0].__setitem__(0, math.inf), "model.theta0[0][0]"),
        (lambda d: d["safety"].update(hard_force_limit_n=100.0), "safety.hard_force_limit_n"),
        (lambda d: d["actuator"].update(min_v=5.0), "actuator.min_v"),
        (lambda d: d["job"].update(name="../../x"), "job.name"),
        (lambda d: d["timing"].update(ring_samples=10**11), "timing.ring_samples"),
    ],
)
def test_the_reload_loader_refuses_what_check_refuses(tmp_path: Path, edit, key: str) -> None:
    """A SIGHUP reads the edited file with load_checked: the running job keeps its values."""
    data = reference()
    path = write(tmp_path / "job.yaml", data)
    load_checked(path)
    edited = copy.deepcopy(data)
    edit(edited)
    write(path, edited)
    with pytest.raises(ConfigError) as err:
        load_checked(path)
    assert str(err.value).startswith(key), err.value
    assert "\n" not in str(err.value)


def test_the_reload_loader_refuses_a_duplicate_section(tmp_path: Path) -> None:
    path = tmp_path / "job.yaml"
    path.write_text(REFERENCE.read_text() + "\nsafety:\n  stale_samples: 4\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"job\.yaml: safety: got the key twice"):
        load_checked(path)


def test_cmd_run_reloads_through_load_checked() -> None:
    import inspect

    from arsc_rt import cli

    source = inspect.getsource(cli.cmd_run)
    assert "load_checked(args.job, args.overrides)" in source.split("def reload")[1]
    assert "load_job" not in source


# ------------------------------------------------------------------------- safety_changes
def test_safety_changes_is_empty_for_the_same_values() -> None:
    a = validate(reference())
    b = validate(reference())
    assert safety_changes(a, b) == []


def test_safety_changes_names_each_changed_safety_value() -> None:
    old = validate(reference())
    data = reference()
    data["safety"]["hard_force_limit_n"] = 250.0
    data["actuator"]["max_v"] = 8.0
    data["limits"] = {"feed_min_mm_min": 0.0, "feed_max_mm_min": 5000.0}
    data["setpoint"]["value"] = 160.0  # not a safety value: the reload may move it freely
    data["control"]["pole_case"] = 2
    new = validate(data)
    assert safety_changes(old, new) == ["safety.hard_force_limit_n", "actuator.max_v", "limits.feed_max_mm_min"]
    assert safety_changes(new, old) == ["safety.hard_force_limit_n", "actuator.max_v", "limits.feed_max_mm_min"]


@pytest.mark.parametrize("key", [k for k in SAFETY_VALUES if k.startswith("safety.")])
def test_safety_changes_covers_every_key_of_the_safety_section(key: str) -> None:
    old = validate(reference())
    field = key.split(".", 1)[1]
    value = getattr(old.safety, field)
    if isinstance(value, bool) or isinstance(value, str):
        other = {"degraded": "fixed_law" if value == "hold_gains" else "hold_gains"}.get(field, value + "_x")
    elif isinstance(value, int):
        other = value + 1
    else:
        other = value * 1.5 + 1.0
    new = old.model_copy(update={"safety": old.safety.model_copy(update={field: other})})
    assert safety_changes(old, new) == [key]


def test_safety_changes_sees_the_backend_value_range() -> None:
    old = validate(reference())
    data = reference()
    data["backend"] = {"name": "serial", "serial": {"value_range": [-1000.0, 1000.0]}}
    data["measurement"]["outputs"] = old.model_dump()["measurement"]["outputs"]
    new = validate(data)
    assert "backend.value_range" in safety_changes(old, new)


# ------------------------------------------------------------------------ bounded loading
def test_merge_keys_are_not_duplicates() -> None:
    assert load_text("base: &b {a: 1, c: 2}\nx:\n  <<: *b\n  a: 3\n") == {
        "base": {"a": 1, "c": 2},
        "x": {"a": 3, "c": 2},
    }


def test_integer_and_string_keys_differ_but_repeats_do_not() -> None:
    assert load_text("p: {1: a, '1': b}") == {"p": {1: "a", "1": "b"}}
    with pytest.raises(ConfigError, match=r"p\[1\]: got the key twice"):
        load_text("p: {1: a, 0x1: b}")


def test_exponents_without_a_dot_are_numbers() -> None:
    assert load_text("[1e8, 1.0e8, 2.5E-3, 1e, '1e5']") == [1e8, 1e8, 2.5e-3, "1e", "1e5"]


def test_aliases_within_the_node_budget_are_fine() -> None:
    nine = "[" + ", ".join(["1"] * 9) + "]"
    text = f"a: &a {nine}\nb: [{', '.join(['*a'] * 9)}]\n"
    assert load_text(text)["b"][8][8] == 1
    levels = [f"&l0 {nine}"] + [f"&l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, 6)]
    with pytest.raises(ConfigError, match=f"more than {MAX_NODES:,} values"):
        load_text("x: [" + ", ".join(levels) + "]")


def test_the_depth_limit_is_exact() -> None:
    from arsc_rt.config.bounded import MAX_DEPTH

    def nested(levels: int) -> str:
        return "{a: " * (levels - 1) + "[1]" + "}" * (levels - 1)

    assert load_text(nested(MAX_DEPTH)) is not None
    with pytest.raises(ConfigError, match=f"deeper than {MAX_DEPTH} levels"):
        load_text(nested(MAX_DEPTH + 1))


def test_the_size_limit_is_exact(tmp_path: Path) -> None:
    from arsc_rt.config import read_yaml
    from arsc_rt.config.bounded import MAX_FILE_BYTES

    text = REFERENCE.read_text(encoding="utf-8")
    path = tmp_path / "job.yaml"
    path.write_bytes(text.encode() + b"#" * (MAX_FILE_BYTES - len(text.encode())))
    assert read_yaml(path)["job"]["name"] == "reference"
    path.write_bytes(path.read_bytes() + b"#")
    with pytest.raises(ConfigError, match=r"job\.yaml: got a file larger than 1,048,576 bytes"):
        read_yaml(path)


def test_the_shipped_jobs_are_far_inside_the_limits() -> None:
    from arsc_rt.config.bounded import MAX_FILE_BYTES, _scan

    for config in sorted(CONFIGS.glob("*.yaml")):
        text = config.read_text(encoding="utf-8")
        assert len(text.encode()) < MAX_FILE_BYTES / 20
        _scan(text, "", ())  # no limit reached
