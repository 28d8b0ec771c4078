"""The DAQ emulator: its real-time loop (on a virtual clock), its faults, and its CLI."""

from __future__ import annotations

import argparse
import os
import select
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from arsc_rt import daqsim
from arsc_rt.config import validate
from arsc_rt.daqsim import CanDaqSim, LinkFaults, PlantSpec, SerialDaqSim
from arsc_rt.errors import ConfigError
from arsc_rt.runtime.clock import VirtualClock
from hal import HalError
from hal.can_bus import CanBackend
from hal.serial_daq import SerialBackend

ROOT = Path(__file__).resolve().parents[2]
PERIOD_S = 1.0 / 400.0
pytestmark = pytest.mark.timeout(30)

JOB = {
    "job": {"name": "hil-test"},
    "setpoint": {"value": 150.0},
    "measurement": {"outputs": [{"kind": "force_peak", "channel": "force_n", "scale": 150.0}]},
    "model": {"n": 2, "m": 0, "d": 1, "computational_delay": 1, "theta0": [[1.0, 0.0, 0.5]]},
    "control": {"period_s": 0.15, "poles": [{"r": 0.5, "times": 3}], "structure": {"Ky": [["ky"]], "Kn": [["kn"]]}},
    "backend": {"name": "serial", "sim": {"seed": 3}, "serial": {"port": "/dev/null"}},
}


class StallingClock(VirtualClock):
    """A virtual clock whose wake-up at ``stall_at_s`` comes ``stall_s`` late, once."""

    def __init__(self, stall_at_s: float, stall_s: float) -> None:
        super().__init__()
        self.stall_at_s, self.stall_s, self._stalled = stall_at_s, stall_s, False

    def sleep_until(self, deadline_s: float) -> None:
        super().sleep_until(deadline_s)
        if not self._stalled and self.now() >= self.stall_at_s:
            self._stalled = True
            self.advance(self.stall_s)


def _serial(port: str) -> SerialBackend:
    section = {"port": port, "timeout_s": 0.05, "reconnect_attempts": 1, "reconnect_delay_s": 0.01}
    return SerialBackend(section, sample_period_s=PERIOD_S)


@pytest.fixture
def job_file(tmp_path: Path) -> Path:
    path = tmp_path / "hil.yaml"
    path.write_text(yaml.safe_dump(JOB), encoding="utf-8")
    return path


@pytest.fixture
def cli(job_file: Path) -> Iterator[list[subprocess.Popen[str]]]:
    """Start ``daq-sim`` processes; every one is killed at the end of the test."""
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        assert proc.stdout is not None
        proc.stdout.close()


def _start(procs: list[subprocess.Popen[str]], *args: str) -> tuple[subprocess.Popen[str], str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "arsc_rt.daqsim", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    procs.append(proc)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 20.0)
    assert ready, "daq-sim printed nothing within 20 s"
    return proc, proc.stdout.readline().strip()


# -- the loop on a virtual clock ------------------------------------------------------------------
def test_one_frame_per_period_on_absolute_deadlines() -> None:
    sim = SerialDaqSim(PlantSpec.default(), duration_s=1.0, clock=VirtualClock())
    assert sim.serve() == "duration"
    sim.close_link()
    assert sim.frames_sent == 400 and sim.overruns == 0
    assert sim.plant.t_s == pytest.approx(1.0)


def test_an_overrun_skips_whole_periods_and_never_bursts() -> None:
    sim = SerialDaqSim(PlantSpec.default(), duration_s=1.0, clock=StallingClock(0.5, 3.5 * PERIOD_S))
    sim.serve()
    sim.close_link()
    assert sim.overruns == 3
    assert sim.frames_sent + sim.overruns == 400  # the missed periods are skipped, not caught up
    assert sim.plant.k == sim.frames_sent  # the plant advances once per frame: seq stays plant time


def test_fault_injection_is_deterministic_for_a_seed() -> None:
    faults = LinkFaults(
        garbage_rate=0.1, crc_error_rate=0.1, truncate_rate=0.1, out_of_range_rate=0.1, drop_rate=0.1, seed=9
    )
    runs = []
    for _ in range(2):
        sim = SerialDaqSim(PlantSpec.default(), faults=faults, duration_s=1.0, clock=VirtualClock())
        sim.serve()
        sim.close_link()
        runs.append(dict(sim.injected))
    assert runs[0] == runs[1]
    assert set(runs[0]) == {"garbage", "crc_error", "truncate", "out_of_range", "drop"}


def test_close_after_s_closes_the_link_and_stops() -> None:
    sim = SerialDaqSim(PlantSpec.default(), faults=LinkFaults(close_after_s=0.1), clock=VirtualClock())
    assert sim.serve() == "closed"
    assert sim.frames_sent == 40
    sim.close_link()  # already closed: harmless


def test_a_disconnect_fault_in_the_plant_section_closes_the_link() -> None:
    base = PlantSpec.default()
    spec = PlantSpec(**{**base.__dict__, "sim": {**base.sim, "faults": [{"kind": "disconnect", "at_s": 0.25}]}})
    sim = SerialDaqSim(spec, clock=VirtualClock())
    assert sim.serve() == "disconnect fault"
    assert sim.frames_sent == 100


def test_link_faults_are_validated() -> None:
    with pytest.raises(ValueError, match="crc_error_rate: got 1.5"):
        LinkFaults(crc_error_rate=1.5)
    with pytest.raises(ValueError, match="close_after_s"):
        LinkFaults(close_after_s=-1.0)


# -- plant and links from a job --------------------------------------------------------------------
def test_plant_spec_comes_from_the_job() -> None:
    cfg = validate(JOB)
    spec = PlantSpec.from_job(cfg)
    assert spec.sim["seed"] == 3 and spec.sample_rate_hz == 400.0 and spec.noise_ref_n == 150.0
    assert spec.serial_section().port == "/dev/null"
    assert spec.can_section().channel == "arsc0"  # no backend.can: the defaults


def test_a_robot_plant_is_refused() -> None:
    job = {**JOB, "backend": {"name": "serial", "sim": {"plant": "robot"}, "serial": {}}}
    with pytest.raises(ConfigError, match="backend.sim.plant"):
        PlantSpec.from_job(validate(job))


def test_unknown_channels_are_refused() -> None:
    spec = PlantSpec(**{**PlantSpec.default().__dict__, "serial": {"channels": ["torque_nm"]}})
    with pytest.raises(ConfigError, match="backend.serial.channels"):
        SerialDaqSim(spec)


# -- in-process emulators ----------------------------------------------------------------------------
def test_serial_emulator_keeps_serving_after_the_host_closes() -> None:
    with SerialDaqSim(PlantSpec.default()) as sim:
        with _serial(sim.port) as first:
            seq_before = first.read().seq
        with _serial(sim.port) as second:  # the host comes back on the same port
            assert second.read().seq > seq_before
        assert sim.running


def test_can_emulator_runs_in_a_thread_next_to_the_backend() -> None:
    channel = f"daqsim-{uuid.uuid4().hex[:8]}"
    sim = CanDaqSim(PlantSpec.default(), channel)
    sim.start()
    backend = CanBackend({"channel": channel}, sample_period_s=PERIOD_S)
    with backend:
        for _ in range(10):
            backend.read()
            backend.write([1.0])
    sim.stop()
    sim.stop()
    assert sim.frames_sent >= 10 and sim.commands_received >= 10
    assert not sim.running


# -- the command line ------------------------------------------------------------------------------
def test_arguments_and_the_default_job() -> None:
    parser = argparse.ArgumentParser()
    daqsim.add_arguments(parser)
    args = parser.parse_args(["--serial"])
    assert args.job == "configs/hil_serial.yaml" and args.serial and args.duration_s == 0.0
    args = parser.parse_args(["job.yaml", "--can", "virtual:arsc0", "--set", "a.b=1", "--drop-rate", "0.5"])
    assert (args.job, args.can, args.overrides, args.drop_rate) == ("job.yaml", "virtual:arsc0", ["a.b=1"], 0.5)
    with pytest.raises(SystemExit):
        parser.parse_args([])  # --serial or --can is required


def test_run_in_process_prints_the_link_first(job_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    daqsim.add_arguments(parser)
    args = parser.parse_args([str(job_file), "--can", f"virtual:{uuid.uuid4().hex[:8]}", "--duration-s", "0.05"])
    assert daqsim.run(args) == daqsim.EXIT_OK
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("can: virtual:")
    assert lines[-1].startswith("daq-sim: duration; frames_sent=")


def test_bad_job_or_link_exits_with_the_config_code(job_file: Path) -> None:
    assert daqsim.main([str(job_file), "--can", "nocolon"]) == daqsim.EXIT_CONFIG
    assert daqsim.main([str(job_file.with_name("missing.yaml")), "--serial"]) == daqsim.EXIT_CONFIG


def test_cli_serial_prints_the_port_first_and_stops_cleanly_on_sigterm(
    cli: list[subprocess.Popen[str]], job_file: Path
) -> None:
    proc, first_line = _start(cli, str(job_file), "--serial")
    assert first_line.startswith("port: /dev/pts/")
    with _serial(first_line.removeprefix("port: ")) as backend:
        for _ in range(20):
            backend.read()
            backend.write([1.0])
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == daqsim.EXIT_OK
    assert proc.stdout is not None
    summary = proc.stdout.read()
    assert "daq-sim: stopped;" in summary and "commands_received=0" not in summary


def test_cli_peer_process_exit_mid_run_raises_on_the_next_read(
    cli: list[subprocess.Popen[str]], job_file: Path
) -> None:
    proc, first_line = _start(cli, str(job_file), "--serial", "--duration-s", "30")
    with _serial(first_line.removeprefix("port: ")) as backend:
        for _ in range(20):
            backend.read()
        proc.kill()
        proc.wait(timeout=10)
        with pytest.raises(HalError, match="link lost"):
            backend.read()


def test_cli_close_after_s_ends_the_link_and_exits_zero(cli: list[subprocess.Popen[str]], job_file: Path) -> None:
    proc, first_line = _start(cli, str(job_file), "--serial", "--close-after-s", "0.3")
    with _serial(first_line.removeprefix("port: ")) as backend:
        with pytest.raises(HalError, match="link lost"):
            for _ in range(4000):  # bounded: 0.3 s of samples plus start-up, far below this
                backend.read()
    assert proc.wait(timeout=10) == daqsim.EXIT_OK
    assert proc.stdout is not None and "daq-sim: closed;" in proc.stdout.read()
