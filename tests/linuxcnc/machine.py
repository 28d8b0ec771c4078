"""Run the test mill of ``configs/linuxcnc`` under the real LinuxCNC (linuxcnc-uspace), once.

Used by the LinuxCNC tests and by ``bench/bench_linuxcnc.py``. One :func:`run_machine` call:

1. copies ``configs/linuxcnc`` into a fresh writable folder (LinuxCNC writes ``sim.var``
   there) and edits the copy's INI: the daemon command, the job, the G-code, the force
   simulation, the trace file;
2. runs ``linuxcnc -r arsc_mill.ini`` as root with ``RTAPI_UID`` naming a non-root user
   (created with ``useradd`` if missing) and ``RTAPI_FIFO_PATH`` in a folder that user owns;
3. waits for the DISPLAY program (``run_job.py``) to end the session, then runs
   ``halrun -U`` with the same variables.

Only one LinuxCNC may run per host (fixed lock file and shared-memory keys): every run holds
an exclusive ``flock`` on :data:`LOCK_PATH` for its whole length, across processes.
"""

from __future__ import annotations

import fcntl
import json
import os
import pwd
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = ROOT / "configs" / "linuxcnc"
JOB = ROOT / "configs" / "linuxcnc_mill.yaml"
LOCK_PATH = Path(tempfile.gettempdir()) / "arsc-rt-linuxcnc.lock"
RTAPI_USER = "arsc-rtapi"
SERVO_PERIOD_S = 0.001
#: Columns of trace.hal's sampler, in order.
TRACE_COLUMNS = (
    "vel",
    "adaptive_feed",
    "force",
    "x",
    "watchdog_ok",
    "active",
    "heartbeat",
    "dt_ns",
    "last_period",
    "heartbeat_age",
)


def unavailable_reason() -> str | None:
    """Why LinuxCNC cannot run here (None = it can)."""
    for tool in ("linuxcnc", "halrun", "halsampler"):
        if shutil.which(tool) is None:
            return (
                f"{tool} not found: the linuxcnc-uspace package is not installed and `make linuxcnc` "
                f"could not install it here"
            )
    if os.geteuid() != 0 and not os.environ.get("RTAPI_UID"):
        return "LinuxCNC's rtapi_app needs root (with RTAPI_UID) on this host; the tests run as a normal user"
    return None


def rtapi_uid() -> int:
    """The uid rtapi_app falls back to: RTAPI_UID if set, else the user RTAPI_USER (created if missing)."""
    if os.environ.get("RTAPI_UID"):
        return int(os.environ["RTAPI_UID"])
    try:
        return pwd.getpwnam(RTAPI_USER).pw_uid
    except KeyError:
        subprocess.run(
            ["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", RTAPI_USER],
            check=True,
            capture_output=True,
        )
        return pwd.getpwnam(RTAPI_USER).pw_uid


@contextmanager
def machine_lock() -> Iterator[None]:
    end_hal_session()  # this process's component-only HAL session would hold the lock against us
    with open(LOCK_PATH, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def set_ini(text: str, section: str, key: str, value: object) -> str:
    """``text`` with ``KEY = value`` in ``[section]`` (replaced, or added at the section's end)."""
    lines = text.splitlines()
    start = lines.index(f"[{section}]")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("[")), len(lines))
    for i in range(start + 1, end):
        if lines[i].split("=", 1)[0].strip() == key and not lines[i].lstrip().startswith("#"):
            lines[i] = f"{key} = {value}"
            break
    else:
        lines.insert(end, f"{key} = {value}")
    return "\n".join(lines) + "\n"


@dataclass
class MachineRun:
    folder: Path
    returncode: int
    output: str
    result: dict[str, object]
    trace: np.ndarray | None
    run_dir: Path
    wall_s: float
    daemon_pid: int | None = None
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, object]:
        return json.loads((self.run_dir / "summary.json").read_text())

    def column(self, name: str) -> np.ndarray:
        assert self.trace is not None
        return self.trace[:, 1 + TRACE_COLUMNS.index(name)]


def read_trace(path: Path) -> np.ndarray | None:
    """halsampler -t output as an array: column 0 the sample number, then TRACE_COLUMNS."""
    if not path.exists():
        return None
    rows = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 1 + len(TRACE_COLUMNS):
            try:
                rows.append([float(v) for v in parts])
            except ValueError:
                continue
    return np.asarray(rows) if rows else None


def run_machine(
    tmp: Path,
    *,
    job: Path = JOB,
    program: str | None = None,
    mode: str = "run",
    sim: Mapping[str, object] | None = None,
    display: Mapping[str, object] | None = None,
    job_edits: Mapping[str, object] | None = None,
    trace: bool = True,
    timeout_s: float = 240.0,
    kill_daemon_at_x: float | None = None,
    stall_servo_at_x: float | None = None,
    stall_s: float = 0.08,
) -> MachineRun:
    """One LinuxCNC session on the test mill; see the module docstring.

    ``program``: G-code text (default: the shipped job.ngc). ``sim``/``display``: keys of the
    INI's ``[ARSC_SIM]``/``[DISPLAY]``. ``job_edits``: dotted keys set in a copy of ``job``.
    ``kill_daemon_at_x``: SIGKILL the daemon once the trace's X passes this position.
    ``stall_servo_at_x``: there, stop rtapi_app (SIGSTOP, its servo thread with it) for
    ``stall_s`` seconds while the daemon runs on, as a host that preempts the servo thread's
    CPU does; on SIGCONT the thread runs its missed periods back to back.
    """
    import yaml

    folder = tmp / "machine"
    shutil.copytree(CONFIG_DIR, folder)
    run_dir = tmp / ({"learn": "learned.yaml", "tune": "tuned.yaml"}.get(mode, "run"))
    job_doc = yaml.safe_load(Path(job).read_text())
    for key, value in (job_edits or {}).items():
        node = job_doc
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    job_copy = folder / "job.yaml"
    job_copy.write_text(yaml.safe_dump(job_doc, sort_keys=False))
    if program is not None:
        (folder / "job.ngc").write_text(program)
    bin_dir = Path(sys.executable).parent
    ini = (folder / "arsc_mill.ini").read_text()
    ini = set_ini(ini, "ARSC", "DAEMON", bin_dir / "arsc-rt")
    ini = set_ini(ini, "ARSC", "MODE", mode)
    ini = set_ini(ini, "ARSC", "JOB", job_copy)
    ini = set_ini(ini, "ARSC", "OUT", run_dir)
    ini = set_ini(ini, "ARSC_SIM", "PYTHON", sys.executable)
    trace_path = folder / "trace.txt"
    result_path = folder / "result.json"
    ini = set_ini(ini, "DISPLAY", "TRACE", trace_path if trace else "")
    ini = set_ini(ini, "DISPLAY", "RESULT", result_path)
    for key, value in (sim or {}).items():
        ini = set_ini(ini, "ARSC_SIM", key, value)
    for key, value in (display or {}).items():
        ini = set_ini(ini, "DISPLAY", key, value)
    (folder / "arsc_mill.ini").write_text(ini)
    fifo_dir = Path(tempfile.mkdtemp(prefix="arsc-rtapi-"))
    uid = rtapi_uid()
    os.chown(fifo_dir, uid, -1)
    env = dict(os.environ, RTAPI_UID=str(uid), RTAPI_FIFO_PATH=str(fifo_dir / "rtapi_fifo"), HOME=str(folder))
    env.pop("DISPLAY", None)
    notes: list[str] = []
    daemon_pid = None
    with machine_lock():
        subprocess.run(["halrun", "-U"], env=env, capture_output=True, timeout=30)  # a previous session's leftovers
        t0 = time.monotonic()
        log = open(folder / "linuxcnc.log", "w+")
        proc = subprocess.Popen(
            ["linuxcnc", "-r", str(folder / "arsc_mill.ini")],
            cwd=folder,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        threading.Thread(target=raise_rtapi_threads, args=(proc,), daemon=True).start()
        try:
            if kill_daemon_at_x is not None:
                daemon_pid = _kill_at(proc, trace_path, kill_daemon_at_x, str(bin_dir / "arsc-rt"), timeout_s)
                if daemon_pid is None:
                    notes.append("the daemon was not killed (X never reached, or no daemon found)")
            if stall_servo_at_x is not None and not _stall_at(proc, trace_path, stall_servo_at_x, stall_s, timeout_s):
                notes.append("the servo thread was not stalled (X never reached, or no rtapi_app found)")
            proc.wait(timeout=max(1.0, timeout_s - (time.monotonic() - t0)))
        except subprocess.TimeoutExpired:
            notes.append(f"LinuxCNC did not end within {timeout_s} s; killed")
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        finally:
            # A daemon that left HAL may still be working (`arsc-rt tune` designs after its learning cut).
            end = time.monotonic() + 120.0
            while _daemon_pid(str(bin_dir / "arsc-rt")) is not None and time.monotonic() < end:
                time.sleep(0.1)
            wall = time.monotonic() - t0
            subprocess.run(["halrun", "-U"], env=env, capture_output=True, timeout=30)
            shutil.rmtree(fifo_dir, ignore_errors=True)
        log.seek(0)
        output = log.read()
        log.close()
    result = json.loads(result_path.read_text()) if result_path.exists() else {}
    return MachineRun(folder, proc.returncode, output, result, read_trace(trace_path), run_dir, wall, daemon_pid, notes)


#: SCHED_FIFO priority given to rtapi_app's threads (LinuxCNC's servo thread among them).
RTAPI_PRIORITY = 90


def raise_rtapi_threads(proc: subprocess.Popen[bytes], until_s: float = 6.0) -> None:
    """Give rtapi_app's threads SCHED_FIFO, as they have on a realtime kernel.

    On a kernel without PREEMPT_RT, LinuxCNC's uspace build runs its threads as ordinary ones
    ("POSIX non-realtime"). On a busy host the servo thread is then late and catches up in a
    burst of back-to-back periods: in HAL time the daemon's heartbeat seems to stop (the
    watchdog trips) though it never did. Run in a thread: it watches for new rtapi_app
    threads (the servo thread starts after the HAL files) for ``until_s`` seconds.
    """
    end = time.monotonic() + until_s
    done: set[int] = set()
    while time.monotonic() < end and proc.poll() is None:
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                if (Path("/proc") / entry / "comm").read_text().strip() != "rtapi_app":
                    continue
                tids = [int(t) for t in os.listdir(Path("/proc") / entry / "task")]
            except OSError:
                continue
            for tid in tids:
                if tid in done:
                    continue
                try:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(RTAPI_PRIORITY))
                    done.add(tid)
                except OSError:
                    pass
        time.sleep(0.02)


def _daemon_pid(exe: str) -> int | None:
    """The pid of the running arsc-rt daemon (its command line starts with the venv's arsc-rt)."""
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = (Path("/proc") / entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(part.decode(errors="replace") == exe for part in cmd[:2]):
            return int(entry)
    return None


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = (Path("/proc") / entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def _reached_x(proc: subprocess.Popen[bytes], trace_path: Path, x_mm: float, timeout_s: float) -> bool:
    """Wait until the trace file's newest X is past ``x_mm`` (False: the session ended first)."""
    end = time.monotonic() + timeout_s
    col = 1 + TRACE_COLUMNS.index("x")
    while time.monotonic() < end and proc.poll() is None:
        time.sleep(0.05)
        try:
            with open(trace_path, "rb") as fh:
                fh.seek(0, os.SEEK_END)
                size = fh.tell()
                fh.seek(max(0, size - 400))
                lines = fh.read().decode(errors="replace").splitlines()
        except OSError:
            continue
        if len(lines) < 2:
            continue
        parts = lines[-2].split()
        if len(parts) == 1 + len(TRACE_COLUMNS) and float(parts[col]) >= x_mm:
            return True
    return False


def _kill_at(proc: subprocess.Popen[bytes], trace_path: Path, x_mm: float, exe: str, timeout_s: float) -> int | None:
    """SIGKILL the daemon once the trace file's newest X is past ``x_mm``."""
    if not _reached_x(proc, trace_path, x_mm, timeout_s):
        return None
    pid = _daemon_pid(exe)
    if pid is not None:
        # The whole daemon at once: its sampler process (which owns the HAL component) too,
        # so nothing of arsc-rt writes a last feed hold: only HAL's fallback can stop the motion.
        for victim in [*_children(pid), pid]:
            try:
                os.kill(victim, signal.SIGKILL)
            except ProcessLookupError:
                pass
    return pid


def _stall_at(proc: subprocess.Popen[bytes], trace_path: Path, x_mm: float, stall_s: float, timeout_s: float) -> bool:
    """SIGSTOP rtapi_app for ``stall_s`` once the trace's X is past ``x_mm``, then SIGCONT."""
    if not _reached_x(proc, trace_path, x_mm, timeout_s):
        return False
    pids = []
    for entry in os.listdir("/proc"):
        try:
            if entry.isdigit() and (Path("/proc") / entry / "comm").read_text().strip() == "rtapi_app":
                pids.append(int(entry))
        except OSError:
            continue
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    time.sleep(stall_s)
    for pid in pids:
        os.kill(pid, signal.SIGCONT)
    return bool(pids)


def program(*body: str) -> str:
    """A G-code program on the test mill: approach at X-5 in the air, ``body``, retract, end."""
    head = ["G21 G17 G90 G94 G61", "G0 Z5", "G0 X-5 Y0", "G0 Z0"]
    tail = ["G0 Z5", "M52 P0", "M65 P0", "M2"]
    return "\n".join([*head, *body, *tail]) + "\n"


def first_index(mask: np.ndarray, start: int = 0) -> int | None:
    hits = np.nonzero(mask[start:])[0]
    return int(hits[0]) + start if hits.size else None


_SESSION: dict[str, object] = {}


def hal_session() -> None:
    """Make HAL usable by this process without a machine (for tests of the component alone).

    Sets RTAPI_UID/RTAPI_FIFO_PATH as rtapi_app needs them, takes the machine lock for the
    rest of the process (one HAL per host), and clears HAL with ``halrun -U`` at exit. Skips
    the calling test where LinuxCNC cannot run.
    """
    import atexit

    import pytest

    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    if _SESSION:
        return
    fifo_dir = Path(tempfile.mkdtemp(prefix="arsc-rtapi-"))
    uid = rtapi_uid()
    os.chown(fifo_dir, uid, -1)
    os.environ["RTAPI_UID"] = str(uid)
    os.environ["RTAPI_FIFO_PATH"] = str(fifo_dir / "rtapi_fifo")
    lock = open(LOCK_PATH, "w")
    fcntl.flock(lock, fcntl.LOCK_EX)
    subprocess.run(["halrun", "-U"], capture_output=True, timeout=30)

    def end() -> None:
        subprocess.run(["halrun", "-U"], capture_output=True, timeout=30)
        shutil.rmtree(fifo_dir, ignore_errors=True)
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()
        for key in ("RTAPI_UID", "RTAPI_FIFO_PATH"):
            os.environ.pop(key, None)

    atexit.register(end_hal_session)
    _SESSION["lock"] = lock
    _SESSION["end"] = end


def end_hal_session() -> None:
    """End this process's :func:`hal_session`, if any: clear HAL and give the machine lock back.

    A machine started later in the same process takes the lock anew (flock locks of two open
    files conflict even within one process, so the session must end first).
    """
    end = _SESSION.pop("end", None)
    _SESSION.clear()
    if end is not None:
        end()  # type: ignore[operator]
