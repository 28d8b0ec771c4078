"""The linuxcnc backend's configuration and shipped files, checked without starting LinuxCNC."""

from __future__ import annotations

import re

import pytest

from hal.base import BackendUnavailable, HalConfigError
from hal.linuxcnc import PINS, LinuxcncBackend, linuxcnc_hal
from tests.linuxcnc.machine import CONFIG_DIR, JOB


def test_the_shipped_job_is_valid_and_selects_the_linuxcnc_backend(cli):
    proc = cli("check", str(JOB))
    assert proc.returncode == 0, proc.stderr
    assert "backend linuxcnc" in proc.stdout


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("backend.linuxcnc.manual_adaptive_feed=1.5", "backend.linuxcnc.manual_adaptive_feed"),
        ("backend.linuxcnc.component=9bad name", "backend.linuxcnc.component"),
        ("backend.linuxcnc.watchdog_trip=ignore", "backend.linuxcnc.watchdog_trip"),
        ("backend.linuxcnc.safe_command_v=0.5", "backend.linuxcnc.safe_command_v"),
    ],
)
def test_a_bad_backend_key_is_one_line_naming_it_and_exit_2(cli, override, key):
    proc = cli("check", str(JOB), "--set", override)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in proc.stderr


def test_an_unknown_backend_key_is_refused_by_the_backend_too():
    with pytest.raises(HalConfigError, match="backend.linuxcnc.pins: unknown key"):
        LinuxcncBackend({"pins": 1}, sample_period_s=0.0025)


def test_no_hal_extension_in_python_dir_says_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.delitem(__import__("sys").modules, "_hal", raising=False)
    with pytest.raises(BackendUnavailable, match=re.escape(str(tmp_path))):
        linuxcnc_hal(str(tmp_path))


def test_the_hal_files_use_only_pins_the_component_has():
    text = "\n".join((CONFIG_DIR / name).read_text() for name in ("arsc.hal", "trace.hal"))
    used = set(re.findall(r"\barsc\.([a-z-]+)", text))
    assert used, "arsc.hal nets the component's pins"
    assert used <= set(PINS), used - set(PINS)
    # Every input the daemon reads is netted by the shipped snippet.
    assert {p for p, (_, d) in PINS.items() if d == "IN"} <= used
