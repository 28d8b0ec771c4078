"""Timing and link faults: an impossible sample rate, wall-time duration, rate-limited overrun
logs, and a sequence jump that is a resync rather than a billion lost frames."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
import structlog

from arsc_rt.runtime import build
from arsc_rt.runtime.engine import Job
from arsc_rt.runtime.realtime import RealtimeRunner
from arsc_rt.runtime.tasks import RateLimitedLog
from arsc_rt.sim.backend import SimBench
from hal.protocol import FrameDecoder, encode_sample
from hal.serial_daq import SerialBackend
from tests.conftest import CUTTING, ROOT, load
from tests.hal.test_serial_backend import PERIOD_S, PtyPeer, _section

pytestmark = pytest.mark.timeout(60)

FORGED = 3_000_000_000  # the forged frame's seq offset


# -- sequence numbers ------------------------------------------------------------------------
def test_a_forged_seq_jump_is_a_resync_not_a_billion_lost_frames():
    dec = FrameDecoder()
    seqs = [1, 2, 3, 3 + FORGED, 4, 5, 9]  # a forged frame, the genuine stream again, then 3 lost
    frames = dec.feed(b"".join(encode_sample(s % 2**32, [1.0]) for s in seqs))
    assert [f.seq for f in frames] == [s % 2**32 for s in seqs]
    assert dec.stats.lost_frames == 3
    assert dec.stats.seq_restarts == 2  # into the forged sequence and back out of it


def test_the_serial_backend_counts_a_forged_jump_as_one_sample_on(tmp_path):
    peer = PtyPeer()
    backend = SerialBackend(_section(peer.port), sample_period_s=PERIOD_S)
    try:
        backend.configure()
        backend.activate()
        seqs = []
        for frame_seq in (10, 11, 11 + FORGED, 12, 13):
            peer.send(encode_sample(frame_seq % 2**32, [0.0, 0.0]))
            seqs.append(backend.read().seq)
        assert seqs == [10, 11, 12, 13, 14]
        stats = backend.stats()
        assert stats["lost_frames"] == 0 and stats["seq_restarts"] == 2
    finally:
        backend.close()
        peer.close()


# -- rate-limited overrun log ------------------------------------------------------------------
def test_the_overrun_log_is_rate_limited_with_counts():
    limited = RateLimitedLog("overrun", interval_s=10.0, task="sampler")
    with structlog.testing.capture_logs() as logs:
        for _ in range(100_000):
            limited.hit()
        limited.final()
    assert [e["event"] for e in logs] == ["overrun", "overrun_total"]
    assert logs[0]["total"] == 1 and logs[-1]["total"] == 100_000 and logs[-1]["suppressed"] == 99_999


# -- a sample rate the host cannot keep ----------------------------------------------------------
@pytest.mark.parametrize("mode", ["thread", "process"])
def test_a_sample_rate_the_host_cannot_keep_faults_on_its_overrun_budget(tmp_path, mode):
    t0 = time.monotonic()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "arsc_rt",
            "run",
            str(CUTTING),
            "--set",
            "timing.sample_rate_hz=1e6",
            "--set",
            "timing.ring_samples=600000",
            "--set",
            f"timing.sampler={mode}",
            "--duration-s",
            "60",
            "--out",
            str(tmp_path / "run"),
            "--log",
            "json",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    wall_s = time.monotonic() - t0
    lines = proc.stderr.splitlines()
    print(
        f"\nFIGURES 1e6 Hz {mode}: exit {proc.returncode}, {wall_s:.2f} s, {len(lines)} log lines, "
        f"{sum('overrun' in x for x in lines)} overrun lines"
    )
    if proc.returncode == 2:  # refused by validation: one line naming the key
        assert len(lines) == 1 and "timing.sample_rate_hz" in lines[0], lines
        return
    assert proc.returncode == 3, lines[-5:]
    assert len(lines) < 40 and wall_s < 15
    events = [json.loads(x) for x in lines if x.startswith("{")]
    faults = [e for e in events if e["event"] == "fault"]
    assert len(faults) == 1 and faults[0]["reason"] == "sampler_overrun", faults
    assert faults[0]["skipped"] > 0.5 * faults[0]["expected"]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["final_state"] == "FAULT" and summary["last_command_v"] == summary["safe_command_v"]


# -- --duration-s is wall time ----------------------------------------------------------------
class SlowSim(SimBench):
    """The simulated bench with a read that takes 1.5 sample periods: the sampler lags."""

    def _read(self):
        time.sleep(1.5 * self.sample_period_s)
        return super()._read()


def test_the_run_duration_is_wall_time_even_when_the_sampler_lags():
    cfg, raw = load(CUTTING, "timing.sampler=thread", "timing.realtime.sched_fifo=false")
    job = Job(cfg, raw, None, backend_factory=lambda: SlowSim(build.backend_section(cfg), sample_period_s=1 / 400))
    runner = RealtimeRunner(job, duration_s=1.5)
    t0 = time.monotonic()
    summary = runner.run()
    wall_s = time.monotonic() - t0
    sampled_s = job.sampler.n * job.period_s
    print(f"\nFIGURES duration 1.5 s: wall {wall_s:.2f} s, sampled {sampled_s:.2f} s of samples")
    assert summary["finished_reason"] == "duration"
    assert 1.5 <= wall_s < 2.5
    assert sampled_s < 1.3  # the samples alone would have run it far longer
