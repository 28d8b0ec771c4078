"""The daemon's Prometheus metrics, scraped over 127.0.0.1 during real-time runs of ``arsc-rt run``.

What is compared with the run's ``summary.json``, for each sampler mode:

- ``arsc_task_execution_seconds_count``: ``sample_ticks`` (sampler), ``estimator_runs``,
  ``gain_runs``; ``arsc_task_period_seconds_count``: the same minus one (the first cycle
  of a task has no predecessor);
- ``arsc_overruns_total``: ``sample_overruns``, ``estimator_overruns``, ``gain_overruns``;
- ``arsc_control_steps_total``: ``control_steps``; ``arsc_late_commands_total``: ``late_commands``.

In the text file written at stop these are equal; in every scrape during the run they are
at most the final value and never decrease from one scrape to the next.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

ROOT = Path(__file__).resolve().parents[2]
JOB = ROOT / "configs" / "end_milling_al2024.yaml"
TASK_RUNS = {"sampler": "sample_ticks", "estimator": "estimator_runs", "gain": "gain_runs"}
OVERRUNS = {"sampler": "sample_overruns", "estimator": "estimator_overruns", "gain": "gain_overruns"}


def counts(text: str) -> dict[tuple[str, str], float]:
    """(sample name, task label) → value, for the counts this test compares."""
    out: dict[tuple[str, str], float] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name.endswith(("_count", "_total")):
                out[(s.name, s.labels.get("task", ""))] = s.value
    return out


def expected(summary: dict) -> dict[tuple[str, str], float]:
    out: dict[tuple[str, str], float] = {}
    for task, key in TASK_RUNS.items():
        out[("arsc_task_execution_seconds_count", task)] = summary[key]
        out[("arsc_task_period_seconds_count", task)] = summary[key] - 1
        out[("arsc_overruns_total", task)] = summary[OVERRUNS[task]]
        out[("arsc_task_records_dropped_total", task)] = 0
    out[("arsc_control_steps_total", "")] = summary["control_steps"]
    out[("arsc_late_commands_total", "")] = summary["late_commands"]
    return out


class Daemon:
    """``arsc-rt run`` in a subprocess; its JSON log lines are read as they come."""

    def __init__(self, *args: str, cwd: Path) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("NOTIFY_SOCKET", None)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "arsc_rt", "run", *args, "--log", "json"],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.events: list[dict] = []
        self.stderr: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr.append(line)
            try:
                self.events.append(json.loads(line))
            except ValueError:
                pass

    def event(self, name: str, timeout_s: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for e in list(self.events):
                if e.get("event") == name:
                    return e
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"no {name!r} event; stderr:\n{''.join(self.stderr)[-3000:]}")

    def wait(self, timeout_s: float = 60.0) -> int:
        rc = self.proc.wait(timeout_s)
        self._reader.join(5.0)
        return rc


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_scrapes_during_a_realtime_run_match_the_summary(tmp_path: Path, mode: str) -> None:
    prom = tmp_path / "arsc.prom"
    daemon = Daemon(
        str(JOB),
        "--duration-s",
        "4",
        "--out",
        str(tmp_path / "run"),
        "--set",
        "metrics.enabled=true",
        "--set",
        "metrics.port=0",
        "--set",
        f"metrics.textfile={prom}",
        "--set",
        "metrics.textfile_every_s=1",
        "--set",
        "metrics.labels.machine=mill-07",
        "--set",
        f"timing.sampler={mode}",
        cwd=tmp_path,
    )
    port = daemon.event("metrics_serving")["port"]
    assert daemon.event("state_change")  # the job runs
    scrapes: list[dict[tuple[str, str], float]] = []
    texts: list[str] = []
    while daemon.proc.poll() is None and len(scrapes) < 4:
        time.sleep(0.7)
        try:
            text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        except OSError:
            break  # the run ended between the poll and the scrape
        texts.append(text)
        scrapes.append(counts(text))
    assert daemon.wait() == 0, "".join(daemon.stderr)[-3000:]
    assert len(scrapes) >= 2, "fewer than two scrapes during the run"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    final = counts(prom.read_text())
    want = expected(summary)
    assert {k: final.get(k) for k in want} == want
    assert summary["sample_ticks"] > 1000  # 4 s at 400 Hz
    for earlier, later in zip(scrapes, scrapes[1:] + [final]):
        for key in want:
            assert earlier[key] <= later[key], key
    for scrape in scrapes:
        for task in TASK_RUNS:
            n = scrape[("arsc_task_execution_seconds_count", task)]
            assert scrape[("arsc_task_period_seconds_count", task)] == max(n - 1, 0)
    assert scrapes[-1][("arsc_task_execution_seconds_count", "sampler")] > 0
    # Fleet labels on every sample, and the live gauges of the last control step.
    fams = {f.name: f for f in text_string_to_metric_families(texts[-1])}
    for fam in fams.values():
        for s in fam.samples:
            assert s.labels["machine"] == "mill-07" and s.labels["job"] == "end_milling_al2024", s
    for name in (
        "arsc_force_newtons",
        "arsc_setpoint_newtons",
        "arsc_feed_mm_per_minute",
        "arsc_feed_scale_ratio",
        "arsc_process_gain_newtons_per_mm_per_minute",
    ):
        assert len(fams[name].samples) == 1, name
    state = {s.labels["state"]: s.value for s in fams["arsc_state"].samples}
    assert state["ACTIVE"] == 1.0 and sum(state.values()) == 1.0


def test_the_sampler_period_histogram_holds_the_measured_intervals(tmp_path: Path) -> None:
    """Σ periods = (cycles − 1 + skipped periods) × period, up to the first and last wake's lateness."""
    prom = tmp_path / "arsc.prom"
    daemon = Daemon(
        str(JOB),
        "--duration-s",
        "3",
        "--out",
        str(tmp_path / "run"),
        "--set",
        "metrics.enabled=true",
        "--set",
        "metrics.port=0",
        "--set",
        f"metrics.textfile={prom}",
        "--set",
        "timing.sampler=thread",
        cwd=tmp_path,
    )
    assert daemon.wait() == 0, "".join(daemon.stderr)[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    hist = {}
    for fam in text_string_to_metric_families(prom.read_text()):
        for s in fam.samples:
            if s.labels.get("task") == "sampler" and fam.name == "arsc_task_period_seconds":
                hist[s.name] = s.value
    period_s = 1 / 400
    cycles = hist["arsc_task_period_seconds_count"]
    nominal = (cycles + summary["sample_overruns"]) * period_s
    assert abs(hist["arsc_task_period_seconds_sum"] - nominal) < 0.1, (hist, summary["sample_overruns"])
    assert 2.5 < hist["arsc_task_period_seconds_sum"] < 3.5


def test_a_port_in_use_is_bad_input_naming_the_key(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        daemon = Daemon(
            str(JOB),
            "--duration-s",
            "1",
            "--out",
            str(tmp_path / "run"),
            "--set",
            "metrics.enabled=true",
            "--set",
            f"metrics.port={port}",
            "--set",
            "timing.sampler=thread",
            cwd=tmp_path,
        )
        assert daemon.wait() == 2
    err = [line for line in daemon.stderr if line.startswith("arsc-rt:")]
    assert len(err) == 1 and "metrics.port" in err[0] and str(port) in err[0]
    assert "Traceback" not in "".join(daemon.stderr)
    assert not (tmp_path / "run").exists()  # a run that never started leaves no run folder


NO_PROMETHEUS = (
    "import sys; sys.modules['prometheus_client'] = None; from arsc_rt.cli import main; sys.exit(main(sys.argv[1:]))"
)


@pytest.mark.parametrize("enabled,rc", [("false", 0), ("true", 2)])
def test_the_daemon_runs_without_prometheus_client_when_metrics_are_off(tmp_path: Path, enabled: str, rc: int) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            NO_PROMETHEUS,
            "run",
            str(JOB),
            "--duration-s",
            "0.5",
            "--out",
            str(tmp_path / "run"),
            "--set",
            f"metrics.enabled={enabled}",
            "--set",
            "timing.sampler=thread",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == rc, proc.stderr[-2000:]
    if rc:
        lines = [line for line in proc.stderr.splitlines() if line.startswith("arsc-rt:")]
        assert len(lines) == 1 and "metrics.enabled" in lines[0] and "prometheus_client" in lines[0]
        assert "Traceback" not in proc.stderr


BAD_METRICS = [
    ("metrics.address=localhost", "metrics.address"),
    ("metrics.port=65536", "metrics.port"),
    ("metrics.textfile=/no/such/dir/arsc.prom", "metrics.textfile"),
    ("metrics.textfile=arsc.txt", "metrics.textfile"),
    ("metrics.labels.machine=a\tb", "metrics.labels.machine"),
    ("metrics.labels.host=m1", "metrics.labels.host"),
    ("metrics.enabled=1", "metrics.enabled"),
]


@pytest.fixture(scope="module")
def bad_metrics_checks(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """``check --set OVERRIDE`` of each bad metrics setting, each a process of its own in an empty folder,
    forked from one runner that imported the CLI once: override -> result."""
    from tests.config.cli_runner import run_batch

    runs = [
        {"argv": ["check", str(JOB), "--set", override], "cwd": str(tmp_path_factory.mktemp("check"))}
        for override, _ in BAD_METRICS
    ]
    return {override: res for (override, _), res in zip(BAD_METRICS, run_batch(runs), strict=True)}


@pytest.mark.parametrize("override,key", BAD_METRICS)
def test_bad_metrics_config_is_one_line_naming_the_key(bad_metrics_checks: dict, override: str, key: str) -> None:
    res = bad_metrics_checks[override]
    assert res["code"] == 2
    lines = res["stderr"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"arsc-rt: config error: {key}"), res["stderr"]


def backend_counters(text: str) -> dict[str, float]:
    return {
        s.labels["counter"]: s.value
        for fam in text_string_to_metric_families(text)
        for s in fam.samples
        if s.name == "arsc_backend_counter_total"
    }


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_the_backends_counters_are_live_over_a_real_serial_link(tmp_path: Path, mode: str) -> None:
    """The serial DAQ on a pseudo-terminal: frames, CRC errors... while the job runs and, at stop, the summary's."""
    from tests.hil.test_hil_serial import HIL_SERIAL, DaqSimProcess

    prom = tmp_path / "arsc.prom"
    with DaqSimProcess() as daq:
        daemon = Daemon(
            str(HIL_SERIAL),
            "--duration-s",
            "3",
            "--out",
            str(tmp_path / "run"),
            "--set",
            f"backend.serial.port={daq.port}",
            "--set",
            f"timing.sampler={mode}",
            "--set",
            "metrics.enabled=true",
            "--set",
            "metrics.port=0",
            "--set",
            f"metrics.textfile={prom}",
            cwd=tmp_path,
        )
        port = daemon.event("metrics_serving")["port"]
        daemon.event("state_change")
        time.sleep(2.0)
        live = backend_counters(urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode())
        assert daemon.wait() == 0, "".join(daemon.stderr)[-3000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert live.get("frames", 0) > 100 and "crc_errors" in live, live  # 2 s at 400 frames/s, give or take start-up
    final = backend_counters(prom.read_text())
    assert final == {k: float(v) for k, v in summary["backend_stats"].items()}
    assert final["frames"] >= live["frames"]
