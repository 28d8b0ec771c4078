"""Wake-up lateness of the daemon's 400 Hz sampler against floors measured in the same run.

Run as ``python bench/bench_sampler.py`` (20 s per row; ``--quick``: 5 s; ``--duration-s S``).

Rows, each measured for the same duration
------------------------------------------
* ``bare Python loop``: ``time.monotonic`` + ``time.sleep`` to absolute deadlines, nothing
  else, in its own interpreter, under SCHED_FIFO at ``timing.realtime.sampler_priority``
  where permitted (the daemon's sampler gets the same).
* ``C SCHED_FIFO loop``: ``bench/c/fifo_loop.c`` (``clock_nanosleep`` TIMER_ABSTIME on
  CLOCK_MONOTONIC, 400 Hz), built now with the machine's gcc into a temporary directory;
  the row is skipped with a note when gcc is missing.
* ``daemon thread`` / ``daemon process``: the sampler of a real run of the sim job
  (``configs/end_milling_al2024.yaml`` with ``timing.sampler`` set; estimator and gain tasks
  active, the run record written) through :class:`RealtimeRunner`, the code behind
  ``arsc-rt run``, in a fresh interpreter.
* ``… + hog``: the same beside a CPU hog: a pure-Python busy loop in its own process,
  under the normal scheduler, pinned to nothing.
* ``…, gain+5ms`` (beyond the issue's rows): every gain solve made 5 ms longer with
  pure-Python work. In the shipped job the estimator and gain computations finish within
  one sample period of the boundary that starts them, so they rarely overlap a sampler
  deadline; these rows show what happens when they do.

A row's duration is split into chunks measured round-robin (row 1, row 2, …, row 1, …),
so that the host's slow drifts fall on every row alike; each chunk is a fresh process.

Every row uses the sampler's rule: lateness = wake time − deadline; an overrun (lateness
≥ one period) skips ahead by whole periods and counts them.

Host stalls (the rule behind ``p99*``)
---------------------------------------
This VM stalls by itself (both vCPUs pause for up to ~60 ms). During every row a
monitor runs beside it: the same C loop at 1 kHz under SCHED_FIFO priority 70 (below the
sampler's 80, above the estimator's 60, so neither the daemon's workers nor the hog can
make it late, and it never preempts the sampler). A *host stall* is a monitor wake more
than 1 ms late; it covers [that wake's deadline − 1 monitor period, its wake time] (the
period back, because the stall may have begun up to one monitor period before the
monitor's deadline). A tick of the measured row is discarded when its deadline falls inside
a host stall; ``p99*`` is the p99 of the other ticks, and ``stall %`` the share discarded.
Without gcc there is no monitor and ``p99*`` is not computed.

Only ratios mean anything on this VM: each row's p50, p99, p99* and overruns are divided
by those of the bare Python loop (``/py``) and of the C loop (``/C``). The goal is
the daemon's p99* within 1.5× of the bare Python loop's, with and without the hog.
``busy``: sampler wakes that landed while an estimator or gain computation was running
(``JitterStats.wakes_while_busy``; thread mode: holding the sampler's interpreter; process
mode: in the parent, whose interpreter the sampler does not share). ``busyp50``: the median
lateness of the ticks whose deadline fell inside an estimator step or a gain solve, both
recorded by the same wrappers in either mode: the GIL's cost in thread mode.

Every child process (rows, monitor, hog, and through their process groups the sampler
process) is killed at the end, also on an error or Ctrl-C.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

JOB = ROOT / "configs" / "end_milling_al2024.yaml"
C_SOURCE = ROOT / "bench" / "c" / "fifo_loop.c"
RATE_HZ = 400.0
PERIOD_S = 1.0 / RATE_HZ
MONITOR_HZ = 1000.0
MONITOR_PRIORITY = 70
STALL_US = 1000.0
GOAL_RATIO = 1.5
#: Extra pure-Python work per gain solve in the "heavier gain task" rows (within its 50 ms budget).
HEAVY_GAIN_S = 0.005
#: The hog: busy, and gone within milliseconds if the benchmark dies without killing it.
HOG = "import os\nparent = os.getppid()\nwhile os.getppid() == parent:\n    for _ in range(100000):\n        pass\n"


# ---------------------------------------------------------------------------- children
class Children:
    """Every process the benchmark starts, each in its own session, killed group-wise at the end."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, argv: list[str], *, log: Path | None = None) -> subprocess.Popen[bytes]:
        """Start ``argv`` as the leader of a new session (its own children join its group)."""
        if log is None:
            proc = subprocess.Popen(
                argv,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                cwd=ROOT,
            )
        else:
            with open(log, "wb") as out:
                proc = subprocess.Popen(
                    argv,
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    start_new_session=True,
                    cwd=ROOT,
                )
        self.procs.append(proc)
        return proc

    @staticmethod
    def end(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, wait_s: float = 5.0) -> None:
        """Send ``sig`` to the process's group, wait for the leader, then SIGKILL what is left of the group."""
        for s in (sig, signal.SIGKILL):
            try:
                os.killpg(proc.pid, s)  # the group (e.g. the sampler process) may outlive its leader
            except (ProcessLookupError, PermissionError):
                pass  # the group is gone (a group id is not reused while any member lives)
            try:
                proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                pass

    def kill_all(self) -> None:
        for proc in self.procs:
            self.end(proc, signal.SIGKILL)
        self.procs.clear()


# ----------------------------------------------------------------------------- measured loops
def bare_python_loop(duration_s: float, period_s: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The floor: absolute deadlines with time.monotonic + time.sleep, the sampler's skip rule."""
    deadlines, late_us = array("d"), array("d")
    now, sleep = time.monotonic, time.sleep
    overruns = 0
    deadline = now() + period_s
    end = deadline + duration_s
    while deadline < end:
        remaining = deadline - now()
        if remaining > 0:
            sleep(remaining)
        late = now() - deadline
        deadlines.append(deadline)
        late_us.append(late * 1e6)
        if late >= period_s:
            skipped = int(late // period_s)
            overruns += skipped
            deadline += skipped * period_s
        deadline += period_s
    return np.frombuffer(deadlines), np.frombuffer(late_us), overruns


def deadlines_from_lateness(late_us: np.ndarray, period_s: float, last_wake_s: float) -> np.ndarray:
    """Rebuild SamplerLoop's deadlines from its lateness record and its last wake time.

    The loop moves its deadline by ``period × (1 + skipped)`` after each tick, where
    ``skipped = lateness // period`` on an overrun; walking back from the last deadline
    (last wake − last lateness) gives every deadline.
    """
    if late_us.size == 0:
        return np.empty(0)
    late_s = late_us * 1e-6
    skipped = np.where(late_s >= period_s, np.floor(late_s / period_s), 0.0)
    step = period_s * (1.0 + skipped[:-1])
    last_deadline = last_wake_s - late_s[-1]
    back = np.cumsum(step[::-1])[::-1]  # back[k] = deadline[-1] - deadline[k]
    return np.concatenate([last_deadline - back, [last_deadline]])


def pad_gain_solves(job: Any, pad_s: float) -> None:
    """Make every gain solve ``pad_s`` longer with pure-Python work, which holds the GIL."""
    solve = job.gain_task.solve

    def padded(request: Any) -> Any:
        result = solve(request)
        end = time.perf_counter() + pad_s
        while time.perf_counter() < end:
            pass
        return result

    job.gain_task.solve = padded


def record_worker_intervals(job: Any) -> array:
    """Record (start, end) on CLOCK_MONOTONIC of every estimator step and gain solve of ``job``.

    The same wrappers in both sampler modes, so "a deadline that fell while a worker
    computed" has one definition (JitterStats.wakes_while_busy samples a flag at the wake
    instead, which in process mode lives in the child).
    """
    spans = array("d")
    now = time.monotonic

    def timed(fn: Any) -> Any:
        def call(arg: Any) -> Any:
            t0 = now()
            try:
                return fn(arg)
            finally:
                spans.extend((t0, now()))

        return call

    job.estimator.step = timed(job.estimator.step)
    if job.gain_task is not None:
        job.gain_task.solve = timed(job.gain_task.solve)
    return spans


def worker(kind: str, duration_s: float, out: Path) -> None:
    """One measured chunk of a row, in its own interpreter (``--worker``): writes ``out`` (npz)."""
    from arsc_rt.config import load_job
    from arsc_rt.runtime import scheduling as rt

    mode, _, variant = kind.partition("_")
    cfg, raw = load_job(JOB, [] if kind == "py_floor" else [f"timing.sampler={mode}"])
    if kind == "py_floor":
        applied = (
            rt.set_fifo(cfg.timing.realtime.sampler_priority)
            if cfg.timing.realtime.sched_fifo
            else (False, "sched_fifo off")
        )
        deadlines, late_us, overruns = bare_python_loop(duration_s, PERIOD_S)
        info: dict[str, Any] = {"fifo": applied[0], "rt": applied[1]}
        np.savez(out, deadlines_s=deadlines, late_us=late_us, overruns=overruns, info=json.dumps(info))
        return
    from arsc_rt.runtime.engine import Job
    from arsc_rt.runtime.realtime import RealtimeRunner
    from arsc_rt.service.logs import configure_logging

    configure_logging("json")
    job = Job(cfg, raw, out.parent / f"record-{out.stem}")
    if variant == "heavy":
        pad_gain_solves(job, HEAVY_GAIN_S)
    spans = record_worker_intervals(job)
    runner = RealtimeRunner(job, duration_s=duration_s)
    summary = runner.run()
    late_us = np.frombuffer(runner.loop.stats.late_us, dtype=np.float64).copy()
    deadlines = deadlines_from_lateness(late_us, job.period_s, job.sampler.last_tick_s)
    keys = (
        "sample_overruns",
        "wakes_while_worker_busy",
        "late_commands",
        "estimator_exec_p99_us",
        "gain_exec_p99_us",
        "final_state",
        "realtime_applied",
        "realtime_unavailable",
        "control_steps",
    )
    info = {k: summary.get(k) for k in keys}
    np.savez(
        out,
        deadlines_s=deadlines,
        late_us=late_us,
        overruns=summary["sample_overruns"],
        info=json.dumps(info),
        worker_spans=np.frombuffer(spans, dtype=np.float64).reshape(-1, 2),
    )


# ----------------------------------------------------------------------------- statistics
def stall_windows(monitor: np.ndarray | None) -> np.ndarray:
    """Merged host-stall intervals [start, end] (s) from the monitor's (deadline, lateness) records."""
    if monitor is None or monitor.size == 0:
        return np.empty((0, 2))
    stalled = monitor[monitor[:, 1] > STALL_US]
    if stalled.size == 0:
        return np.empty((0, 2))
    return merge_windows(np.column_stack([stalled[:, 0] - 1.0 / MONITOR_HZ, stalled[:, 0] + stalled[:, 1] * 1e-6]))


def merge_windows(spans: np.ndarray) -> np.ndarray:
    """Sorted, non-overlapping union of the intervals ``spans`` (rows [start, end])."""
    if spans.size == 0:
        return np.empty((0, 2))
    spans = spans[np.argsort(spans[:, 0])]
    merged = [spans[0].copy()]
    for start, end in spans[1:]:
        if start <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append(np.array([start, end]))
    return np.array(merged)


def in_stalls(deadlines: np.ndarray, windows: np.ndarray) -> np.ndarray:
    """True for each deadline inside one of the windows [start, end] (sorted, not overlapping)."""
    if windows.size == 0:
        return np.zeros(deadlines.shape, dtype=bool)
    idx = np.searchsorted(windows[:, 0], deadlines, side="right") - 1
    ok = idx >= 0
    inside = np.zeros(deadlines.shape, dtype=bool)
    inside[ok] = deadlines[ok] <= windows[idx[ok], 1]
    return inside


def row_stats(name: str, late_us: np.ndarray, overruns: int, drop: np.ndarray | None, note: str = "") -> dict[str, Any]:
    """p50/p99/max, and p99* over the ticks not discarded by ``drop`` (None: no monitor)."""
    row: dict[str, Any] = {"name": name, "ticks": int(late_us.size), "overruns": int(overruns), "note": note}
    if late_us.size == 0:
        row.update(median_us=math.nan, p99_us=math.nan, max_us=math.nan, p99_nostall_us=None, stall_discarded_pct=None)
        return row
    row.update(
        median_us=float(np.percentile(late_us, 50)),
        p99_us=float(np.percentile(late_us, 99)),
        max_us=float(late_us.max()),
    )
    if drop is None:
        row.update(p99_nostall_us=None, stall_discarded_pct=None)
        return row
    kept = late_us[~drop]
    row["p99_nostall_us"] = float(np.percentile(kept, 99)) if kept.size else math.nan
    row["stall_discarded_pct"] = float(drop.mean() * 100.0)
    return row


def _ratio(a: float | int | None, b: float | int | None) -> float | None:
    if a is None or b is None or not b or b != b or a != a:
        return None
    return float(a) / float(b)


def add_ratios(rows: list[dict[str, Any]]) -> None:
    floors = {
        "py": next((r for r in rows if r["name"] == "bare Python loop"), None),
        "c": next((r for r in rows if r["name"] == "C SCHED_FIFO loop" and r["ticks"]), None),
    }
    for row in rows:
        for tag, floor in floors.items():
            for key, short in (
                ("median_us", "p50"),
                ("p99_us", "p99"),
                ("p99_nostall_us", "p99_nostall"),
                ("overruns", "overruns"),
            ):
                row[f"{short}_ratio_{tag}"] = _ratio(row.get(key), floor.get(key)) if floor else None


# ------------------------------------------------------------------------------- the run
def _build_c(tmp: Path) -> tuple[Path | None, str]:
    gcc = shutil.which("gcc")
    if gcc is None:
        return None, "gcc not found: no C floor and no host-stall monitor"
    exe = tmp / "fifo_loop"
    res = subprocess.run([gcc, "-O2", "-o", str(exe), str(C_SOURCE)], capture_output=True, text=True)
    if res.returncode != 0:
        return None, f"gcc failed: {res.stderr.strip()[:200]}"
    return exe, ""


def _c_records(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float64).reshape(-1, 2) if path.exists() else np.empty((0, 2))


def _measure(
    kind: str, duration_s: float, tag: str, tmp: Path, children: Children, c_exe: Path | None, hog: bool
) -> tuple[np.ndarray, np.ndarray, int, dict[str, Any], np.ndarray | None]:
    """One chunk of a row with its monitor (and hog): deadlines, lateness, overruns, info, monitor records."""
    hog_proc = children.start([sys.executable, "-c", HOG]) if hog else None
    monitor_proc = None
    if c_exe is not None:
        # Long enough for any row's start-up; stopped by SIGTERM once the row has ended.
        monitor_proc = children.start(
            [str(c_exe), str(duration_s + 120.0), str(MONITOR_HZ), str(MONITOR_PRIORITY), str(tmp / f"{tag}.monitor")],
            log=tmp / f"{tag}.monitor.log",
        )
    try:
        out = tmp / f"{tag}.npz"
        if kind == "c_floor":
            assert c_exe is not None
            argv = [str(c_exe), str(duration_s), str(RATE_HZ), str(_sampler_priority()), str(tmp / f"{tag}.bin")]
        else:
            argv = [
                sys.executable,
                str(Path(__file__).resolve()),
                "--worker",
                kind,
                "--duration-s",
                str(duration_s),
                "--out",
                str(out),
            ]
        proc = children.start(argv, log=tmp / f"{tag}.log")
        try:
            code = proc.wait(duration_s * 3 + 60.0)
        except subprocess.TimeoutExpired:
            code = None
        children.end(proc)
        if code != 0:
            tail = (tmp / f"{tag}.log").read_text(errors="replace")[-400:]
            raise RuntimeError(f"row {tag} failed (exit {code}): {tail}")
    finally:
        if hog_proc is not None:
            children.end(hog_proc)
        if monitor_proc is not None:
            children.end(monitor_proc)  # SIGTERM: it writes what it measured, then exits
    monitor = _c_records(tmp / f"{tag}.monitor") if c_exe is not None else None
    if kind == "c_floor":
        rec = _c_records(tmp / f"{tag}.bin")
        log_text = (tmp / f"{tag}.log").read_text()
        overruns = int(log_text.split("overruns=")[1].split()[0])
        return rec[:, 0], rec[:, 1], overruns, {"fifo": "fifo=1" in log_text}, monitor
    data = np.load(out)
    info = json.loads(str(data["info"]))
    if "worker_spans" in data:
        info["worker_spans"] = data["worker_spans"]
    return data["deadlines_s"], data["late_us"], int(data["overruns"]), info, monitor


def _sampler_priority() -> int:
    from arsc_rt.config import load_job

    cfg, _ = load_job(JOB)
    return cfg.timing.realtime.sampler_priority


#: (name, worker kind, hog beside it). The last two are beyond the issue's rows: a gain task
#: 5 ms longer, so that its computation overlaps sampler deadlines (in this job the workers
#: otherwise finish within one sample period of the boundary that woke them).
PLAN = [
    ("bare Python loop", "py_floor", False),
    ("C SCHED_FIFO loop", "c_floor", False),
    ("daemon thread", "thread", False),
    ("daemon thread + hog", "thread", True),
    ("daemon process", "process", False),
    ("daemon process + hog", "process", True),
    ("daemon thread, gain+5ms", "thread_heavy", False),
    ("daemon process, gain+5ms", "process_heavy", False),
]


def run(quick: bool = False, duration_s: float | None = None) -> list[dict[str, Any]]:
    """Run every row; returns rows ``{"name", "median_us", "p99_us", "max_us", "overruns", …}``.

    Each row's duration is split into chunks measured round-robin (4 chunks; 2 with
    ``quick``), so that slow drifts of the host's state are shared by every row.
    """
    duration = float(duration_s if duration_s is not None else (5.0 if quick else 20.0))
    n_chunks = 2 if quick else 4
    chunk_s = duration / n_chunks
    children = Children()
    parts: dict[str, dict[str, Any]] = {
        name: {"late": [], "deadlines": [], "drop": [], "busy": [], "overruns": 0, "infos": [], "monitor": True}
        for name, _, _ in PLAN
    }
    with tempfile.TemporaryDirectory(prefix="bench_sampler_") as tmp_name:
        tmp = Path(tmp_name)
        try:
            c_exe, c_note = _build_c(tmp)
            for chunk in range(n_chunks):
                for i, (name, kind, hog) in enumerate(PLAN):
                    if kind == "c_floor" and c_exe is None:
                        continue
                    deadlines, late_us, overruns, info, monitor = _measure(
                        kind, chunk_s, f"r{i}c{chunk}", tmp, children, c_exe, hog
                    )
                    acc = parts[name]
                    acc["late"].append(late_us)
                    acc["deadlines"].append(deadlines)
                    acc["overruns"] += overruns
                    acc["infos"].append(info)
                    acc["monitor"] = monitor is not None
                    if "worker_spans" in info:
                        acc["busy"].append(in_stalls(deadlines, merge_windows(info.pop("worker_spans"))))
                    if monitor is not None:
                        acc["drop"].append(in_stalls(deadlines, stall_windows(monitor)))
        finally:
            children.kill_all()
    rows = [_row(name, kind, parts[name], c_exe is not None, c_note) for name, kind, _ in PLAN]
    add_ratios(rows)
    for row in rows:
        row["duration_s"] = duration
        row["chunks"] = n_chunks
    return rows


def _row(name: str, kind: str, acc: dict[str, Any], have_c: bool, c_note: str) -> dict[str, Any]:
    """Statistics of one row over all its chunks."""
    if not acc["late"]:
        return {
            "name": name,
            "ticks": 0,
            "median_us": math.nan,
            "p99_us": math.nan,
            "max_us": math.nan,
            "overruns": 0,
            "p99_nostall_us": None,
            "stall_discarded_pct": None,
            "note": f"skipped: {c_note}",
        }
    late_us = np.concatenate(acc["late"])
    drop = np.concatenate(acc["drop"]) if have_c else None
    infos = acc["infos"]
    note = _note(kind, infos[0]) if have_c else f"{_note(kind, infos[0])}; {c_note}"
    row = row_stats(name, late_us, acc["overruns"], drop, note)
    if kind not in ("py_floor", "c_floor"):
        row["wakes_while_busy"] = sum(int(i["wakes_while_worker_busy"]) for i in infos)
        busy = np.concatenate(acc["busy"])
        row["busy_deadlines"] = int(busy.sum())
        row["busy_median_us"] = float(np.median(late_us[busy])) if busy.any() else None
        row["idle_median_us"] = float(np.median(late_us[~busy])) if (~busy).any() else None
        row["late_commands"] = sum(int(i["late_commands"]) for i in infos)
        row["estimator_exec_p99_us"] = max(float(i["estimator_exec_p99_us"]) for i in infos)
        row["gain_exec_p99_us"] = max(float(i["gain_exec_p99_us"]) for i in infos)
        row["final_states"] = sorted({str(i["final_state"]) for i in infos})
    return row


def _note(kind: str, info: dict[str, Any]) -> str:
    if kind in ("py_floor", "c_floor"):
        return "SCHED_FIFO" if info.get("fifo") else "normal scheduler (SCHED_FIFO not permitted)"
    unavailable = info.get("realtime_unavailable") or []
    sched = "SCHED_FIFO" if not unavailable else "partly normal scheduler: " + "; ".join(unavailable)
    return f"{sched}; {info.get('control_steps')} steps per chunk"


# ------------------------------------------------------------------------------ output
def _fmt(value: Any, digits: int = 0) -> str:
    if value is None or (isinstance(value, float) and value != value):
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def verdict(rows: list[dict[str, Any]]) -> list[str]:
    """The goal check per daemon row, the worst ratio per mode, and the GIL's cost where workers overlap."""
    lines = []
    worst: dict[str, float] = {}
    for row in rows:
        name = row["name"]
        if not name.startswith("daemon"):
            continue
        ratio, key = row.get("p99_nostall_ratio_py"), "p99*"
        if ratio is None:
            ratio, key = row.get("p99_ratio_py"), "p99"
        if ratio is None:
            continue
        goal_row = "gain+" not in name
        if goal_row:
            mode = name.split()[1]
            worst[mode] = max(worst.get(mode, 0.0), ratio)
        met = ("met" if ratio <= GOAL_RATIO else "missed") if goal_row else "(beyond the issue's rows)"
        lines.append(f"  {name:<26} {key} = {ratio:.2f}x the bare Python loop {met}")
    if len(worst) == 2:
        # No winner is named: on this VM the p99 tail moves between runs by more than the modes differ.
        lines.append(
            f"  worst-case {key} ratio over the issue's rows: thread {worst['thread']:.2f}x, "
            f"process {worst['process']:.2f}x"
        )
    heavy = {r["name"].split()[1].rstrip(","): r.get("busy_median_us") for r in rows if "gain+" in r["name"]}
    if heavy.get("thread") is not None and heavy.get("process") is not None:
        lines.append(
            f"  deadlines inside a worker computation (gain+5ms rows): median lateness thread "
            f"{heavy['thread']:.0f} µs, process {heavy['process']:.0f} µs"
        )
    return lines


def print_table(rows: list[dict[str, Any]]) -> None:
    cols = [
        ("name", 26, 0),
        ("ticks", 6, 0),
        ("median_us", 5, 0),
        ("p99_us", 5, 0),
        ("max_us", 7, 0),
        ("overruns", 4, 0),
        ("p99_nostall_us", 5, 0),
        ("stall_discarded_pct", 6, 1),
        ("p50_ratio_py", 6, 2),
        ("p99_ratio_py", 6, 2),
        ("p99_nostall_ratio_py", 7, 2),
        ("overruns_ratio_py", 6, 2),
        ("p50_ratio_c", 5, 2),
        ("p99_ratio_c", 5, 2),
        ("p99_nostall_ratio_c", 6, 2),
        ("overruns_ratio_c", 5, 2),
        ("wakes_while_busy", 5, 0),
        ("busy_median_us", 6, 0),
    ]
    heads = [
        "",
        "ticks",
        "p50",
        "p99",
        "max",
        "ovr",
        "p99*",
        "stall%",
        "p50/py",
        "p99/py",
        "p99*/py",
        "ovr/py",
        "p50/C",
        "p99/C",
        "p99*/C",
        "ovr/C",
        "busy",
        "busyp50",
    ]
    duration = rows[0]["duration_s"] if rows else 0.0
    chunks = rows[0].get("chunks", 1) if rows else 1
    print(
        f"Sampler wake-up lateness in µs: {duration:g} s per row at {RATE_HZ:g} Hz, in {chunks} round-robin chunks. "
        f"p99* = host stalls removed; x/py, x/C = ratio to the bare Python / C floor of this run; "
        f"'–' = undefined (e.g. a floor with 0 overruns); busy = wakes while a worker computed "
        f"(JitterStats.wakes_while_busy); busyp50 = median lateness of the ticks whose deadline fell inside "
        f"an estimator step or gain solve"
    )
    print("  ".join(f"{h:>{w}}" if i else f"{h:<{w}}" for i, (h, (_, w, _)) in enumerate(zip(heads, cols))))
    for row in rows:
        cells = []
        for i, (key, width, digits) in enumerate(cols):
            text = row["name"] if key == "name" else _fmt(row.get(key), digits)
            cells.append(f"{text:<{width}}" if i == 0 else f"{text:>{width}}")
        print("  ".join(cells))
    print("notes:")
    for row in rows:
        extra = ""
        if "late_commands" in row:
            extra = (
                f"; {row['busy_deadlines']} deadlines inside a worker computation, median lateness "
                f"{_fmt(row['busy_median_us'])} µs there and {_fmt(row['idle_median_us'])} µs elsewhere"
                f"; end state {'/'.join(row['final_states'])}; late commands {row['late_commands']}; "
                f"estimator p99 {_fmt(row['estimator_exec_p99_us'])} µs, gain p99 {_fmt(row['gain_exec_p99_us'])} µs"
            )
        print(f"  {row['name']:<26} {row['note']}{extra}")
    print(f"goal: the daemon's p99* within {GOAL_RATIO}x of the bare Python loop, with and without the hog")
    for line in verdict(rows):
        print(line)


def main(argv: list[str]) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 s per row instead of 20 s")
    parser.add_argument("--duration-s", type=float, default=None, help="seconds per row")
    parser.add_argument("--worker", choices=[kind for _, kind, _ in PLAN if kind != "c_floor"], help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        worker(args.worker, args.duration_s, args.out)
        return 0
    # SIGTERM unwinds like Ctrl-C, so that run() kills every child on the way out.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    print_table(run(quick=args.quick, duration_s=args.duration_s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
