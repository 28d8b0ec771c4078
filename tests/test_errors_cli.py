"""Bad input on the command line: one line naming the thing, exit 2, and no run folder left behind."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import CONFIGS, CUTTING

HIL_SERIAL = CONFIGS / "hil_serial.yaml"
HIL_CAN = CONFIGS / "hil_can.yaml"


def _one_line_exit_2(proc, *, names: str) -> str:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr and names in lines[0], lines
    return lines[0]


@pytest.mark.parametrize(
    "port",
    [None, "/dev/pts/99", "/dev/ttyUSB97", "/dev/null", "FILE"],
    ids=["placeholder", "no-such-pty", "no-such-usb", "not-a-tty-device", "plain-file"],
)
def test_a_missing_or_wrong_serial_port_is_one_line_and_exit_2(cli, tmp_path: Path, port: str | None) -> None:
    out = tmp_path / "run"
    if port == "FILE":  # a path that exists but is no serial device
        plain = tmp_path.parent / f"{tmp_path.name}-not-a-port.txt"
        plain.write_text("")
        port = str(plain)
    extra = ["--set", f"backend.serial.port={port}"] if port else []
    proc = cli("run", str(HIL_SERIAL), *extra, "--duration-s", "1", "--out", str(out), cwd=tmp_path)
    line = _one_line_exit_2(proc, names="backend.serial.port")
    assert (port or "/dev/pts/N") in line
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("key", "value"),
    [("backend.can.channel", "nosuch0"), ("backend.can.interface", "nosuchbus")],
    ids=["no-such-network-interface", "no-such-python-can-interface"],
)
def test_a_can_interface_that_does_not_exist_is_one_line_and_exit_2(cli, tmp_path: Path, key: str, value: str) -> None:
    out = tmp_path / "run"
    sets = ["--set", f"{key}={value}"]
    if key == "backend.can.channel":
        sets += ["--set", "backend.can.interface=socketcan"]
    proc = cli("run", str(HIL_CAN), *sets, "--duration-s", "1", "--out", str(out), cwd=tmp_path)
    line = _one_line_exit_2(proc, names=key)
    assert value in line
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["run", "simulate"])
def test_an_unwritable_record_folder_is_one_line_and_exit_2(cli, tmp_path: Path, command: str) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    extra = ["--duration-s", "1"] if command == "run" else ["--no-figures"]
    for out in (blocker / "run", Path("/proc/arsc-rt-test/run")):
        proc = cli(command, str(CUTTING), *extra, "--out", str(out), cwd=tmp_path)
        line = _one_line_exit_2(proc, names="--out")
        assert str(out) in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_report_on_a_folder_without_a_record_is_one_line_and_exit_2(cli, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "summary.json").write_text("{}")  # a folder with something in it, but no steps.csv
    line = _one_line_exit_2(cli("report", str(empty)), names=str(empty))
    assert "no steps.csv" in line
    line = _one_line_exit_2(cli("report", str(tmp_path / "nowhere")), names="nowhere")
    assert "does not exist" in line
    torn = tmp_path / "torn"
    torn.mkdir()
    (torn / "steps.csv").write_text("")  # a crash before the header was flushed
    assert "empty steps.csv" in _one_line_exit_2(cli("report", str(torn)), names=str(torn))
    assert sorted(p.name for p in empty.iterdir()) == ["summary.json"]  # nothing drawn, nothing written


def test_a_reader_that_went_away_is_no_traceback(tmp_path: Path) -> None:
    """`arsc-rt design JOB | head -1`: stdout's reader has gone before the report is printed."""
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT

    for command in (("design", str(CUTTING)), ("check", str(CUTTING))):
        read_end, write_end = os.pipe()
        os.close(read_end)  # every write to stdout now fails with EPIPE
        proc = subprocess.run(
            [sys.executable, "-m", "arsc_rt", *command],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            timeout=120,
        )
        os.close(write_end)
        assert proc.returncode == 0 and proc.stderr == "", (command, proc.stderr)
