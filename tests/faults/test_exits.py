"""Every way a run ends leaves a parsable summary.json (all but SIGKILL), and a run that cannot
start leaves one line, exit 2 (bad input) or 3 (runtime fault), no traceback and no run folder.

Also the reload (SIGHUP): a config that fails validation or changes a safety value is
refused with one line and the run goes on with the old config; never "reload" while the
old values stay in force.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import CUTTING, ROOT, edited, scale_running_poles
from tests.faults.harness import Daemon
from tests.hil.test_hil_serial import HIL_CAN, HIL_SERIAL

pytestmark = pytest.mark.timeout(60)

EXIT_OK, EXIT_CONFIG, EXIT_FAULT = 0, 2, 3


@contextlib.contextmanager
def tmpfs(path: Path, size: str, *options: str) -> Iterator[Path]:
    """A real small file system (tmpfs) at ``path``; the test is skipped where mount is refused."""
    path.mkdir(parents=True, exist_ok=True)
    opts = ",".join([f"size={size}", *options])
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def run_cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "arsc_rt", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def assert_one_line(proc: subprocess.CompletedProcess[str], code: int, *words: str) -> None:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == code, (proc.returncode, lines[-10:])
    assert len(lines) == 1 and "Traceback" not in proc.stderr, lines
    for w in words:
        assert w in lines[0], lines[0]


# -- summary.json after every exit -------------------------------------------------------------
@pytest.mark.parametrize("mode", ["thread", "process"])
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_stop_leaves_a_summary(tmp_path, mode, sig):
    with Daemon(tmp_path / "run", sets=(f"timing.sampler={mode}",), notify=False) as d:
        d.wait_event("mode_change", new="AUTO")
        d.signal(sig)
        d.finish()
    assert d.returncode == EXIT_OK, d.other[-10:]
    summary = d.summary
    assert summary["final_state"] == "FINALIZED" and summary["finished_reason"] == "stopped"
    assert summary["last_command_v"] == summary["safe_command_v"]
    assert not (tmp_path / "run" / ".summary.reserve").exists()


def test_a_full_disk_mid_run_faults_with_feed_hold_and_still_leaves_a_summary(tmp_path):
    """A real full disk: the record folder on a 64 kB tmpfs, filled by the raw samples."""
    with tmpfs(tmp_path / "disk", "64k") as disk:
        with Daemon(disk / "run", sets=("timing.sampler=thread", "record.raw_samples=true"), duration_s=20) as d:
            d.finish()
        assert d.returncode == EXIT_FAULT, d.other[-10:]
        faults = d.named("fault")
        assert len(faults) == 1 and faults[0]["reason"] == "record_failed", faults
        assert "No space left on device" in faults[0]["error"]
        summary = d.summary  # written into the space reserved for it
        assert summary["final_state"] == "FAULT" and summary["fault"]["reason"] == "record_failed"
        assert summary["last_command_v"] == summary["safe_command_v"]
        print(
            f"\nFIGURES tmpfs full disk: fault at t={summary['machining_time_s']:.2f} s, "
            f"summary {(disk / 'run' / 'summary.json').stat().st_size} bytes"
        )


# -- reload -------------------------------------------------------------------------------------
def _job(tmp_path: Path) -> tuple[Path, str]:
    text = CUTTING.read_text()
    job = tmp_path / "job.yaml"
    job.write_text(text)
    return job, text


def test_a_reload_that_fails_validation_is_refused_and_the_run_goes_on(tmp_path):
    job, text = _job(tmp_path)
    with Daemon(tmp_path / "run", job=job, sets=("timing.sampler=thread",), notify=False) as d:
        d.wait_event("mode_change", new="AUTO")
        job.write_text(edited(text, lambda doc: doc["setpoint"].update(value=float("nan"))))
        d.signal(signal.SIGHUP)
        refused = d.wait_event("reload_refused")
        n = len(d.named("state_change"))
        time.sleep(0.8)  # the run goes on: rows keep coming, nothing faults
        d.signal(signal.SIGTERM)
        d.finish()
    assert d.returncode == EXIT_OK, d.other[-10:]
    assert not d.named("reload") and not d.named("setpoint_changed") and not d.named("fault")
    assert len(d.named("reload_refused")) == 1
    assert "setpoint.value" in str(refused) or "nan" in str(refused).lower()
    summary = d.summary
    assert summary["final_state"] == "FINALIZED" and summary["late_commands"] == 0
    assert len(d.named("state_change")) == n + 1  # only ACTIVE → FINALIZED after the refusal


def test_a_reload_that_changes_a_safety_value_is_refused_whole_with_the_reason(tmp_path):
    job, text = _job(tmp_path)
    poles_only = edited(text, scale_running_poles)

    def poles_and_safety(doc: dict) -> None:
        scale_running_poles(doc)
        assert doc["safety"]["hard_force_limit_n"] == 300.0
        doc["safety"]["hard_force_limit_n"] = 250.0

    new = edited(text, poles_and_safety)
    with Daemon(tmp_path / "run", job=job, sets=("timing.sampler=thread",), notify=False) as d:
        d.wait_event("mode_change", new="AUTO")
        job.write_text(new)
        d.signal(signal.SIGHUP)
        refused = d.wait_event("reload_refused")
        job.write_text(poles_only)  # poles only: applied
        d.signal(signal.SIGHUP)
        applied = d.wait_event("reload")
        d.wait_event("poles_changed")
        d.signal(signal.SIGTERM)
        d.finish()
    assert d.returncode == EXIT_OK, d.other[-10:]
    assert refused["keys"] == ["safety.hard_force_limit_n"] and refused["safety_keys"] == refused["keys"]
    assert applied["keys"] and all(k.startswith("control.pole_cases.") for k in applied["keys"])
    assert len(d.named("poles_changed")) == 1  # the refused reload changed nothing, the poles included
    assert d.summary["final_state"] == "FINALIZED"


# -- start-up errors -------------------------------------------------------------------------------
def test_a_serial_port_that_does_not_exist_is_one_line_exit_2_and_no_run_folder(tmp_path):
    proc = run_cli(
        "run",
        str(HIL_SERIAL),
        "--set",
        f"backend.serial.port={tmp_path}/ttyNONE",
        "--set",
        "timing.sampler=thread",
        "--out",
        str(tmp_path / "run"),
        "--duration-s",
        "2",
    )
    assert_one_line(proc, EXIT_CONFIG, "backend.serial.port")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "sets, key",
    [
        (("backend.can.interface=socketcan", "backend.can.channel=nosuchcan0"), "backend.can.channel"),
        (("backend.can.interface=nosuchbus",), "backend.can.interface"),
    ],
)
def test_a_can_interface_that_does_not_exist_is_one_line_exit_2(tmp_path, sets, key):
    args = [a for s in sets for a in ("--set", s)]
    proc = run_cli(
        "run",
        str(HIL_CAN),
        *args,
        "--set",
        "timing.sampler=thread",
        "--out",
        str(tmp_path / "run"),
        "--duration-s",
        "2",
    )
    assert_one_line(proc, EXIT_CONFIG, key)
    assert not (tmp_path / "run").exists()


# The start-up check (the same one `check` runs) probes the record folder, so a folder that takes
# no files is refused as bad input, exit 2, before anything is created.
def test_a_read_only_record_folder_is_one_line_exit_2_and_nothing_written(tmp_path):
    with tmpfs(tmp_path / "ro", "64k", "ro") as ro:
        proc = run_cli(
            "run", str(CUTTING), "--set", "timing.sampler=thread", "--out", str(ro / "run"), "--duration-s", "2"
        )
        assert_one_line(proc, EXIT_CONFIG, "record folder", "Read-only")
        assert os.listdir(ro) == []


def test_a_record_folder_full_at_start_is_one_line_exit_2_and_no_half_written_folder(tmp_path):
    with tmpfs(tmp_path / "full", "16k") as disk:
        filler = disk / "filler"
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
        with contextlib.suppress(OSError):
            while True:
                os.write(fd, b"x" * 1024)
        os.close(fd)
        proc = run_cli(
            "run", str(CUTTING), "--set", "timing.sampler=thread", "--out", str(disk / "run"), "--duration-s", "2"
        )
        assert_one_line(proc, EXIT_CONFIG, "record folder", "No space left")
        assert os.listdir(disk) == ["filler"]
