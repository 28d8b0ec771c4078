"""The serial backend over real pseudo-terminals, against a test-side DAQ or the emulator."""

from __future__ import annotations

import os
import pty
import random
import select
import time
import tty
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import serial
from structlog.testing import capture_logs

from arsc_rt.daqsim import LinkFaults, PlantSpec, SerialDaqSim
from hal import HalConfigError, HalError, LifecycleState
from hal.protocol import Frame, FrameDecoder, FrameType, encode_sample
from hal.serial_daq import SerialBackend

PERIOD_S = 1.0 / 400.0
pytestmark = pytest.mark.timeout(30)


class PtyPeer:
    """The DAQ end of a real pseudo-terminal, written and read by the test."""

    def __init__(self) -> None:
        self.master, slave = pty.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        os.close(slave)
        self.decoder = FrameDecoder()

    def send(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def frames(self, count: int = 1, timeout_s: float = 2.0) -> list[Frame]:
        """Read until ``count`` frames arrived (bounded by ``timeout_s``)."""
        out: list[Frame] = []
        deadline = time.monotonic() + timeout_s
        while len(out) < count and time.monotonic() < deadline:
            ready, _, _ = select.select([self.master], [], [], max(0.0, deadline - time.monotonic()))
            if ready:
                out += self.decoder.feed(os.read(self.master, 4096))
        return out

    def close(self) -> None:
        if self.master >= 0:
            os.close(self.master)
            self.master = -1


def _section(port: str, **extra: Any) -> dict[str, Any]:
    section: dict[str, Any] = {
        "port": port,
        "timeout_s": 0.05,
        "reconnect_attempts": 2,
        "reconnect_delay_s": 0.01,
        "safe_command_v": 0.25,
        "value_range": (-1000.0, 1000.0),
    }
    section.update(extra)
    return section


@pytest.fixture
def peer() -> Iterator[PtyPeer]:
    p = PtyPeer()
    yield p
    p.close()


@pytest.fixture
def backend(peer: PtyPeer) -> Iterator[SerialBackend]:
    b = SerialBackend(_section(peer.port), sample_period_s=PERIOD_S)
    b.configure()
    b.activate()
    yield b
    b.close()


@pytest.fixture
def sim() -> Iterator[SerialDaqSim]:
    s = SerialDaqSim(PlantSpec.default()).start()
    yield s
    s.stop()


# -- reading -----------------------------------------------------------------------------
def test_read_returns_the_newest_frame_and_drains_the_backlog(peer: PtyPeer, backend: SerialBackend) -> None:
    peer.send(b"".join(encode_sample(k, [float(k), -float(k)]) for k in range(1, 6)))
    sample = backend.read()
    assert (sample.seq, sample.values) == (5, (5.0, -5.0))
    assert sample.t_s == pytest.approx(5 * PERIOD_S)
    assert backend.stats()["frames"] == 5


def test_no_new_frame_returns_the_previous_sample_with_the_same_seq(peer: PtyPeer, backend: SerialBackend) -> None:
    peer.send(encode_sample(1, [1.0, 2.0]))
    first = backend.read()
    again = backend.read()  # nothing new within timeout_s
    assert again == first
    assert backend.stats()["stale_reads"] == 1


def test_nothing_ever_received_raises(backend: SerialBackend) -> None:
    with pytest.raises(HalError, match="no valid sample frame within 0.05 s"):
        backend.read()


def test_seq_keeps_growing_across_wraps_and_a_daq_restart(peer: PtyPeer, backend: SerialBackend) -> None:
    seqs = []
    for frame_seq in (2**32 - 2, 2**32 - 1, 0, 1, 5, 1):  # wrap, a gap of 3, then a DAQ restart
        peer.send(encode_sample(frame_seq, [0.0, 0.0]))
        seqs.append(backend.read().seq)
    base = 2**32 - 2
    assert seqs == [base, base + 1, base + 2, base + 3, base + 7, base + 8]
    assert backend.stats()["lost_frames"] == 3 and backend.stats()["seq_restarts"] == 1


def test_bad_input_is_counted_and_every_valid_frame_is_decoded(peer: PtyPeer, backend: SerialBackend) -> None:
    good = [encode_sample(k, [k * 1.0, k * 2.0]) for k in range(1, 8)]
    bad_crc = bytearray(encode_sample(20, [1.0, 1.0]))
    bad_crc[13] ^= 0x01
    stream = b"".join(
        [
            b"\x00\x11garbage\xff",  # no sync byte in it
            good[0],
            bytes(bad_crc),
            good[1],
            encode_sample(21, [1.0, 1.0])[:14],  # truncated by the next frame
            good[2],
            encode_sample(22, [5000.0, 1.0]),  # out of range
            good[3],
            encode_sample(23, [float("nan"), 1.0]),  # not finite
            good[4],
            encode_sample(24, [1.0, 2.0, 3.0]),  # wrong value count
            good[5],
            good[6],
        ]
    )
    peer.send(stream)
    sample = backend.read()
    assert sample.values == (7.0, 14.0)
    stats = backend.stats()
    assert stats["frames"] == 7
    assert (stats["crc_errors"], stats["truncated"]) == (1, 1)
    assert (stats["rejected_frames"], stats["rejected_values"], stats["wrong_length"]) == (3, 2, 1)
    assert stats["resyncs"] == 3


def test_fuzzed_bytes_over_a_pty_never_crash_and_valid_frames_get_through(
    peer: PtyPeer, backend: SerialBackend
) -> None:
    rng = random.Random(11)
    garbage_bytes = 0
    seq = 0
    while garbage_bytes < 100 * 1024:
        junk = rng.randbytes(rng.randint(0, 1500))
        if rng.random() < 0.3:
            junk += b"\xa5\x5a\x01\x02" + rng.randbytes(rng.randint(0, 30))  # a plausible false header
        garbage_bytes += len(junk)
        seq += 1
        values = (float(rng.randint(-900, 900)), float(rng.randint(-900, 900)))
        peer.send(junk + encode_sample(seq, values))
        sample = backend.read()
        assert sample.values == values  # the newest valid frame, every time
    stats = backend.stats()
    assert stats["frames"] == seq
    assert stats["bytes_in"] >= 100 * 1024


# -- writing -----------------------------------------------------------------------------
def test_activate_writes_the_safe_command_first(peer: PtyPeer, backend: SerialBackend) -> None:
    first = peer.frames(1)[0]
    assert (first.kind, first.values) == (FrameType.COMMAND, (0.25,))
    assert backend.last_command == (0.25,)


def test_write_sends_a_command_frame_referencing_the_newest_sample(peer: PtyPeer, backend: SerialBackend) -> None:
    peer.send(encode_sample(41, [0.0, 0.0]) + encode_sample(42, [0.0, 0.0]))
    backend.read()
    backend.write([1.5])
    frames = peer.frames(2)
    assert [(f.seq, f.ref, f.values) for f in frames] == [(1, 0, (0.25,)), (2, 42, (1.5,))]


# -- link failures -------------------------------------------------------------------------
def test_closing_the_master_mid_run_raises_on_the_next_read(sim: SerialDaqSim) -> None:
    backend = SerialBackend(_section(sim.port), sample_period_s=PERIOD_S)
    with backend:
        for _ in range(10):
            backend.write([1.0])
            backend.read()
        sim.close_link()  # the DAQ end of the pty goes away mid-run
        with capture_logs() as events, pytest.raises(HalError, match="2 reconnect attempt") as info:
            backend.read()
        assert isinstance(info.value.__cause__, (serial.SerialException, OSError))
        names = [e["event"] for e in events]
        assert names.count("serial_reconnect_failed") == 2
        assert names[0] == "serial_link_lost" and names[-1] == "serial_link_failed"
        assert backend.stats()["reconnects"] == 0
        with pytest.raises(HalError, match="link lost"):
            backend.read()  # stays lost: raises at once
        with pytest.raises(HalError, match="link lost"):
            backend.write([1.0])
    assert backend.state is LifecycleState.FINALIZED


def test_a_lost_link_is_reopened_by_deactivate_and_activate(tmp_path: Path) -> None:
    first, second = PtyPeer(), PtyPeer()
    link = tmp_path / "ttyDAQ"
    link.symlink_to(first.port)
    backend = SerialBackend(_section(str(link), reconnect_attempts=0), sample_period_s=PERIOD_S)
    try:
        backend.configure()
        backend.activate()
        first.close()
        with pytest.raises(HalError, match="0 reconnect attempt"):
            backend.read()
        link.unlink()
        link.symlink_to(second.port)
        with pytest.raises(HalError):
            backend.deactivate()  # the feed-hold write meets the lost link
        backend.activate()
        second.send(encode_sample(3, [1.0, 2.0]))
        assert backend.read().values == (1.0, 2.0)
    finally:
        backend.close()
        second.close()


def test_reconnects_to_a_replugged_port(tmp_path: Path) -> None:
    """A stable symlink (like /dev/serial/by-id/…) that points at a new pty after a replug."""
    first = SerialDaqSim(PlantSpec.default()).start()
    second = SerialDaqSim(PlantSpec.default())
    link = tmp_path / "ttyDAQ"
    link.symlink_to(first.port)
    backend = SerialBackend(_section(str(link)), sample_period_s=PERIOD_S)
    try:
        with backend:
            before = backend.read()
            second.start()
            link.unlink()
            link.symlink_to(second.port)
            first.close_link()
            with capture_logs() as events:
                after = backend.read()
            assert backend.stats()["reconnects"] == 1
            assert "serial_reconnected" in [e["event"] for e in events]
            assert after.seq > before.seq  # the restarted DAQ's count does not pull seq back
    finally:
        first.stop()
        second.stop()


def test_opening_a_missing_port_raises(tmp_path: Path) -> None:
    """At start-up a port that does not exist is bad input naming the key (exit 2 in the CLI)."""
    backend = SerialBackend(_section(str(tmp_path / "no-such-tty")), sample_period_s=PERIOD_S)
    with pytest.raises(HalConfigError, match="backend.serial.port: .* does not exist"):
        backend.configure()
    backend.close()


def test_a_port_that_cannot_be_opened_raises_the_open_error(tmp_path: Path) -> None:
    path = tmp_path / "not-a-tty"
    path.write_text("")
    backend = SerialBackend(_section(str(path)), sample_period_s=PERIOD_S)
    with pytest.raises(HalError, match="cannot open") as info:
        backend.configure()
    assert isinstance(info.value.__cause__, serial.SerialException)
    backend.close()


# -- against the emulator ----------------------------------------------------------------------
def test_hil_sanity_two_seconds_at_400_hz_without_crc_errors_or_lost_frames(sim: SerialDaqSim) -> None:
    backend = SerialBackend(_section(sim.port), sample_period_s=PERIOD_S)
    seqs = []
    with backend:
        for _ in range(800):
            sample = backend.read()
            seqs.append(sample.seq)
            backend.write([2.0])
        stats = backend.stats()
    assert stats["crc_errors"] == 0
    assert stats["lost_frames"] == 0
    assert stats["truncated"] == 0 and stats["rejected_frames"] == 0
    # A read that found no new frame within its timeout (a loaded host) returns the last sample
    # and counts it as stale; every other read took a fresh frame.
    assert stats["frames"] + stats["stale_reads"] >= 800
    assert stats["stale_reads"] <= 8
    assert all(b >= a for a, b in zip(seqs, seqs[1:]))
    assert sim.commands[0] == 0.25 and sim.commands_received >= 700
    assert sim.plant.position_mm > 0.0  # the commanded feed moved the table


def test_injected_link_faults_are_counted_and_never_crash() -> None:
    faults = LinkFaults(
        garbage_rate=0.05, crc_error_rate=0.05, truncate_rate=0.05, out_of_range_rate=0.05, drop_rate=0.02, seed=5
    )
    with SerialDaqSim(PlantSpec.default(), faults=faults) as sim:
        backend = SerialBackend(_section(sim.port, value_range=(-1e6, 1e6)), sample_period_s=PERIOD_S)
        with backend:
            for _ in range(400):
                sample = backend.read()
                assert all(abs(v) <= 1e6 for v in sample.values)
            stats = backend.stats()
    assert stats["crc_errors"] + stats["truncated"] > 0
    assert stats["rejected_values"] > 0
    assert stats["resyncs"] > 0
    assert stats["lost_frames"] > 0
    assert stats["frames"] > 300


def test_wrong_value_count_is_explained(sim: SerialDaqSim) -> None:
    backend = SerialBackend(_section(sim.port, channels=["force_n", "position_mm", "spare"]), sample_period_s=PERIOD_S)
    with backend, pytest.raises(HalError, match="wrong_length=[1-9].*expected 3 values"):
        backend.read()


# -- configuration ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"baud": 9600}, "backend.serial.baud"),
        ({"timeout_s": 0}, "backend.serial.timeout_s"),
        ({"value_range": (5.0, 1.0)}, "backend.serial.value_range"),
        ({"channels": [f"c{i}" for i in range(17)]}, "backend.serial.channels"),
    ],
)
def test_bad_sections_are_rejected_up_front(extra: dict[str, Any], message: str) -> None:
    with pytest.raises(HalConfigError, match=message):
        SerialBackend(_section("/dev/null", **extra), sample_period_s=PERIOD_S)


def test_channels_come_from_the_section() -> None:
    spec = PlantSpec(**{**PlantSpec.default().__dict__, "serial": {"channels": ["force_n"]}})
    with SerialDaqSim(spec) as sim:
        backend = SerialBackend(_section(sim.port, channels=["force_n"]), sample_period_s=PERIOD_S)
        assert backend.channels == ("force_n",)
        with backend:
            assert len(backend.read().values) == 1
