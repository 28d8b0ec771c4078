"""The daemon under fault injection: a subprocess, its JSON log read live, a real notify socket."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from tests.conftest import CUTTING, ROOT
from tests.runtime.test_daemon import NotifySocket

#: systemd's watchdog timeout given to the daemon (it pings every half of it).
WATCHDOG_S = 0.4


def event_s(event: dict[str, Any]) -> float:
    """A log event's wall-clock time (its ISO 8601 UTC ``timestamp``), in seconds."""
    return datetime.fromisoformat(event["timestamp"].replace("Z", "+00:00")).timestamp()


@dataclass
class Daemon:
    """``python -m tests.faults.inject SPEC -- run JOB --out DIR --log json ...`` in a subprocess.

    The JSON log (stderr) is collected by a thread, so a test can wait for an event while the
    daemon runs; the notify socket collects READY/WATCHDOG/STATUS/STOPPING with arrival times.
    """

    out: Path
    spec: str = "none"
    sets: tuple[str, ...] = ()
    job: Path = CUTTING
    duration_s: float = 8.0
    notify: bool = True
    events: list[dict[str, Any]] = field(default_factory=list)
    other: list[str] = field(default_factory=list)
    stdout: str = ""
    returncode: int | None = None

    def start(self) -> "Daemon":
        self.nsock = NotifySocket(self.out.parent / f"{self.out.name}.notify") if self.notify else None
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        if self.nsock is not None:
            env.update(NOTIFY_SOCKET=self.nsock.path, WATCHDOG_USEC=str(int(WATCHDOG_S * 1e6)))
        args = [
            sys.executable,
            "-m",
            "tests.faults.inject",
            self.spec,
            "--",
            "run",
            str(self.job),
            "--out",
            str(self.out),
            "--log",
            "json",
            "--duration-s",
            str(self.duration_s),
        ]
        for s in self.sets:
            args += ["--set", s]
        self.proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                item = json.loads(line)
            except json.JSONDecodeError:
                self.other.append(line.rstrip("\n"))
                continue
            if isinstance(item, dict):
                self.events.append(item)
            else:
                self.other.append(line.rstrip("\n"))

    def wait_event(self, name: str, timeout_s: float = 20.0, **fields: Any) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for e in list(self.events):
                if e.get("event") == name and all(e.get(k) == v for k, v in fields.items()):
                    return e
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.01)
        raise AssertionError(
            f"no {name!r} event {fields} within {timeout_s} s; log tail: {self.events[-5:]}; "
            f"other output: {self.other[-30:]}; returncode {self.proc.poll()}"
        )

    def signal(self, sig: int) -> float:
        self.proc.send_signal(sig)
        return time.time()

    def finish(self, timeout_s: float = 30.0) -> "Daemon":
        try:
            self.proc.wait(timeout=timeout_s)  # (stderr is the reader thread's: no communicate())
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(timeout=5)
            self._reader.join(timeout=5)
            assert self.proc.stdout is not None
            self.stdout = self.proc.stdout.read()
            if self.nsock is not None:
                time.sleep(0.05)
                self.nsock.close()
        self.returncode = self.proc.returncode
        return self

    def named(self, name: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("event") == name]

    @property
    def summary(self) -> dict[str, Any]:
        return json.loads((self.out / "summary.json").read_text(encoding="utf-8"))

    def notify_lines(self) -> list[tuple[float, str]]:
        return list(self.nsock.messages) if self.nsock is not None else []

    def __enter__(self) -> "Daemon":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            try:
                for pid in sampler_pids(self):
                    os.kill(pid, signal.SIGCONT)
            except (AssertionError, ProcessLookupError):
                pass
            self.proc.kill()
        self.finish(timeout_s=10)


def sampler_pids(d: Daemon) -> list[int]:
    """The sampler process's pid, as the daemon logged it."""
    return [int(e["pid"]) for e in d.named("sampler_process_started")]
