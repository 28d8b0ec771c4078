"""The daemon in real time: signals, sd_notify, crash-safe records, virtual = real time."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from arsc_rt.runtime.engine import Job
from arsc_rt.runtime.realtime import RealtimeRunner
from arsc_rt.service.record import read_steps
from tests.conftest import CUTTING, ROOT, edited, load, scale_running_poles

RUN = [sys.executable, "-m", "arsc_rt", "run"]


def start_daemon(out: Path, *extra: str, job: Path = CUTTING, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [*RUN, str(job), "--out", str(out), "--log", "json", *extra],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )


def wait_rows(path: Path, n: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            try:
                if len(read_steps(path)[1]) >= n:
                    return
            except (StopIteration, ValueError):
                pass
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {n} rows in {timeout_s} s")


def events(stderr: str) -> list[dict]:
    out = []
    for line in stderr.splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> tuple[int, str, str]:
    proc.send_signal(sig)
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, stdout, stderr


def test_sigterm_writes_the_safe_output_last_and_a_complete_record(tmp_path):
    proc = start_daemon(tmp_path, "--duration-s", "60")
    wait_rows(tmp_path / "steps.csv", 25)
    code, stdout, stderr = stop(proc)
    assert code == 0, stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["final_state"] == "FINALIZED" and summary["finished_reason"] == "stopped"
    assert summary["last_command_v"] == summary["safe_command_v"]
    header, rows = read_steps(tmp_path / "steps.csv")
    assert len(rows) == summary["control_steps"] >= 25
    assert [r["step"] for r in rows] == list(range(1, len(rows) + 1))
    assert (tmp_path / "config.yaml").exists()
    order = [e["event"] for e in events(stderr) if e["event"] in ("state_change",)]
    assert order[-1] == "state_change"


def test_sigkill_leaves_steps_csv_readable_up_to_the_last_flush(tmp_path):
    proc = start_daemon(tmp_path, "--duration-s", "60", "--set", "record.flush_rows=5")
    wait_rows(tmp_path / "steps.csv", 22)
    proc.kill()
    proc.communicate(timeout=10)
    header, rows = read_steps(tmp_path / "steps.csv")
    assert len(rows) >= 20
    assert [r["step"] for r in rows] == list(range(1, len(rows) + 1))
    assert all(isinstance(r["output"], float) for r in rows)
    assert not (tmp_path / "summary.json").exists()


class NotifySocket:
    """A fake systemd manager: a real AF_UNIX datagram socket collecting notify messages."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            for line in data.decode().splitlines():
                self.messages.append((time.monotonic(), line))

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2)
        self.sock.close()

    def lines(self, prefix: str) -> list[tuple[float, str]]:
        return [(t, m) for t, m in self.messages if m.startswith(prefix)]


def test_sd_notify_ready_watchdog_status_and_stopping(tmp_path):
    nsock = NotifySocket(tmp_path / "notify.sock")
    watchdog_s = 1.0
    try:
        proc = start_daemon(
            tmp_path / "run",
            "--duration-s",
            "60",
            env={"NOTIFY_SOCKET": nsock.path, "WATCHDOG_USEC": str(int(watchdog_s * 1e6))},
        )
        wait_rows(tmp_path / "run" / "steps.csv", 5)
        time.sleep(3.2)
        code, _, stderr = stop(proc)
        time.sleep(0.2)
    finally:
        nsock.close()
    assert code == 0, stderr[-2000:]
    ready = nsock.lines("READY=1")
    assert len(ready) == 1
    # READY comes after the backend was activated: the activation is logged before any message.
    stopping = nsock.lines("STOPPING=1")
    assert len(stopping) == 1 and stopping[0][0] > ready[0][0]
    pings = [t for t, _ in nsock.lines("WATCHDOG=1") if ready[0][0] <= t <= stopping[0][0]]
    span = stopping[0][0] - ready[0][0]
    assert len(pings) >= int(2 * span / watchdog_s) - 1
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    assert max(gaps) <= watchdog_s / 2 + 0.3  # at least twice per WatchdogSec
    status = nsock.lines("STATUS=")
    assert status and "force=" in status[-1][1] and "feed=" in status[-1][1]


def test_sighup_reloads_the_poles_without_a_missed_sample(tmp_path):
    job_file = tmp_path / "job.yaml"
    text = CUTTING.read_text()
    job_file.write_text(text)
    # New poles for the running pole case. Switching to another case is a reload too, but a
    # commissioned case may bring its own fixed structure, which only takes effect at start
    # (test_sighup_to_a_case_with_another_structure_is_refused).
    new_text = edited(text, scale_running_poles)
    proc = start_daemon(tmp_path / "run", "--duration-s", "60", job=job_file)
    try:
        wait_rows(tmp_path / "run" / "steps.csv", 20)
        job_file.write_text(new_text)
        proc.send_signal(signal.SIGHUP)
        wait_rows(tmp_path / "run" / "steps.csv", 45)
    finally:
        code, _, stderr = stop(proc)
    assert code == 0, stderr[-2000:]
    ev = events(stderr)
    assert any(e["event"] == "reload" for e in ev)
    changed = [e for e in ev if e["event"] == "poles_changed"]
    assert len(changed) == 1
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["late_commands"] == 0
    header, rows = read_steps(tmp_path / "run" / "steps.csv")
    assert [r["step"] for r in rows] == list(range(1, len(rows) + 1))
    j = changed[0]["step"]
    before, after = rows[j - 3], rows[j + 3]
    assert before["gain_k"] != after["gain_k"]  # the new poles gave new gains


def test_sighup_to_a_case_with_another_structure_is_refused(tmp_path):
    cfg, raw = load(CUTTING)
    job = Job(cfg, raw, None)
    cases = cfg.control.pole_cases
    other = next(
        (
            n
            for n in cases
            if n != cfg.control.pole_case
            and load(CUTTING, f"control.pole_case={n}")[0].control.structure != cfg.control.structure
        ),
        None,
    )
    if other is None:
        pytest.skip("every pole case of the preset shares the running structure")
    new_cfg, _ = load(CUTTING, f"control.pole_case={other}")
    applied, fields = job.reload(new_cfg)
    assert not applied and any(k.startswith("control.structure") for k in fields["keys"])


def test_virtual_and_real_time_runs_give_the_same_steps():
    cfg, raw = load(CUTTING, "run.duration_s=2.25")
    virtual = Job(cfg, raw, None)
    virtual.run_virtual()
    real = Job(cfg, raw, None)
    # The job ends itself after its 2.25 s (run.duration_s, on the sample clock); the wall-time
    # limit is only a backstop, so it cannot race the last boundary at exactly 2.25 s.
    summary = RealtimeRunner(real, duration_s=3.0).run()
    key = lambda r: (round(r.t_s, 9), r.mode, r.output, r.u, r.feed_mm_min)  # noqa: E731
    assert [key(r) for r in real.rows] == [key(r) for r in virtual.rows]
    assert len(real.rows) == 15
    for k in (
        "sample_jitter_p50_us",
        "sample_jitter_p99_us",
        "sample_jitter_max_us",
        "sample_overruns",
        "estimator_exec_p99_us",
        "estimator_budget_us",
        "gain_exec_p99_us",
        "gain_budget_us",
    ):
        assert k in summary
    assert summary["estimator_exec_p99_us"] < summary["estimator_budget_us"]
