"""The CAN backend on python-can's real ``virtual`` interface (in-process bus)."""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from arsc_rt.config.schema import CanSection
from arsc_rt.daqsim import CanDaqSim, LinkFaults, PlantSpec
from hal import HalConfigError, HalError
from hal.can_bus import DEFAULT_COMMAND, DEFAULT_SIGNALS, CanBackend, CanPeer, DbcCodec, MapCodec, make_codec

PERIOD_S = 1.0 / 400.0
DBC = str(Path(__file__).resolve().parents[2] / "configs" / "hil_can.dbc")
pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def channel() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"  # a fresh virtual bus per test


@pytest.fixture
def raw_bus(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


def _section(channel: str, **extra: Any) -> dict[str, Any]:
    section = CanSection(channel=channel, safe_command_v=0.25).model_dump()
    section.update(extra)
    return section


@pytest.fixture
def backend(channel: str) -> Iterator[CanBackend]:
    b = CanBackend(_section(channel), sample_period_s=PERIOD_S)
    b.configure()
    b.activate()
    yield b
    b.close()


def _sample(force_n: float, position_mm: float) -> can.Message:
    data = round(force_n * 1000).to_bytes(4, "little", signed=True) + round(position_mm * 1000).to_bytes(
        4, "little", signed=True
    )
    return can.Message(arbitration_id=0x100, data=data, is_extended_id=False)


# -- reading -----------------------------------------------------------------------------
def test_read_returns_the_newest_value_of_each_channel(raw_bus: can.BusABC, backend: CanBackend) -> None:
    for k in range(1, 4):
        raw_bus.send(_sample(10.0 * k, 0.5 * k))
    sample = backend.read()
    assert sample.values == pytest.approx((30.0, 1.5))
    assert sample.seq == 3
    assert backend.stats()["frames"] == 3


def test_read_waits_for_the_next_frame_from_the_emulator(channel: str) -> None:
    with CanDaqSim(PlantSpec.default(), channel) as sim:
        backend = CanBackend(_section(channel), sample_period_s=PERIOD_S)
        with backend:
            seqs = []
            for _ in range(100):
                seqs.append(backend.read().seq)
                backend.write([2.0])
        assert all(b > a for a, b in zip(seqs, seqs[1:]))  # every read brought a new sample
        assert sim.commands[0] == 0.25 and 2.0 in sim.commands


def test_channels_split_over_frames_with_offset_and_unsigned_fields(raw_bus: can.BusABC, channel: str) -> None:
    signals = {
        "force_n": {
            "arbitration_id": 0x181,
            "start_byte": 2,
            "length": 2,
            "signed": False,
            "scale": 0.1,
            "offset": -100.0,
        },
        "position_mm": {"arbitration_id": 0x18FF0001, "start_byte": 0, "length": 4, "signed": True, "scale": 0.01},
    }
    command = {"arbitration_id": 0x201, "start_byte": 1, "length": 2, "signed": True, "scale": 0.01}
    backend = CanBackend(_section(channel, signals=signals, command=command), sample_period_s=PERIOD_S)
    with backend:
        raw_bus.send(
            can.Message(arbitration_id=0x181, data=b"\x00\x00" + (1500).to_bytes(2, "little"), is_extended_id=False)
        )
        first = backend.read()
        assert first.values[0] == pytest.approx(50.0) and math.isnan(first.values[1])  # nan until first received
        raw_bus.send(
            can.Message(arbitration_id=0x18FF0001, data=(-1234).to_bytes(4, "little", signed=True), is_extended_id=True)
        )
        assert backend.read().values == pytest.approx((50.0, -12.34))
        backend.write([3.3])
        msgs = [m for m in iter(lambda: raw_bus.recv(timeout=0.5), None) if m.arbitration_id == 0x201]
        assert int.from_bytes(msgs[-1].data[1:3], "little", signed=True) == 330


def test_dbc_file_and_default_signal_map_describe_the_same_frames() -> None:
    dbc = make_codec(CanSection(dbc_file=DBC))
    default = make_codec(CanSection())
    assert isinstance(dbc, DbcCodec) and isinstance(default, MapCodec)
    values = {"force_n": 123.456, "position_mm": -7.25}
    assert [m.data for m in dbc.encode_samples(values)] == [m.data for m in default.encode_samples(values)]
    assert dbc.encode_command(2.5).data == default.encode_command(2.5).data
    assert dbc.sample_ids == default.sample_ids == {0x100: ("force_n", "position_mm")}
    assert dbc.command_id == default.command_id == DEFAULT_COMMAND.arbitration_id
    assert DEFAULT_SIGNALS["force_n"].arbitration_id == 0x100
    assert default.decode_sample(dbc.encode_samples(values)[0]) == pytest.approx(values)


def test_dbc_backend_against_the_dbc_emulator(channel: str) -> None:
    spec = PlantSpec(**{**PlantSpec.default().__dict__, "can": {"dbc_file": DBC}})
    with CanDaqSim(spec, channel):
        backend = CanBackend(_section(channel, dbc_file=DBC), sample_period_s=PERIOD_S)
        with backend:
            for _ in range(20):
                sample = backend.read()
                backend.write([1.0])
            assert sample.is_finite() and backend.stats()["frames"] >= 20


# -- faults ----------------------------------------------------------------------------------
def test_peer_shutdown_gives_hal_error_on_timeout(channel: str) -> None:
    sim = CanDaqSim(PlantSpec.default(), channel).start()
    backend = CanBackend(_section(channel), sample_period_s=PERIOD_S)
    with backend:
        for _ in range(5):
            backend.read()
        sim.stop()  # the peer leaves the bus
        with pytest.raises(HalError, match=r"no sample frame 0x100 \(force_n/position_mm\)"):
            backend.read()
        assert backend.stats()["timeouts"] == 1


def test_nothing_ever_received_times_out(backend: CanBackend) -> None:
    with pytest.raises(HalError, match="timeout_s=0.05"):
        backend.read()


def test_error_frame_raises_then_the_link_carries_on(raw_bus: can.BusABC, backend: CanBackend) -> None:
    raw_bus.send(_sample(1.0, 2.0))
    raw_bus.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
    with pytest.raises(HalError, match="error frame \\(bus-off\\)"):
        backend.read()
    assert backend.stats()["error_frames"] == 1
    raw_bus.send(_sample(3.0, 4.0))
    assert backend.read().values == pytest.approx((3.0, 4.0))


def test_own_bus_shut_down_raises_from_the_can_error(backend: CanBackend) -> None:
    assert backend.bus is not None
    backend.bus.shutdown()
    with pytest.raises(HalError, match="receive failed") as info:
        backend.read()
    assert isinstance(info.value.__cause__, can.CanOperationError)
    with pytest.raises(HalError, match="cannot send"):
        backend.write([1.0])


def test_short_out_of_range_and_foreign_frames_are_rejected_or_ignored(
    raw_bus: can.BusABC, backend: CanBackend
) -> None:
    raw_bus.send(can.Message(arbitration_id=0x100, data=b"\x01\x02", is_extended_id=False))  # too short
    raw_bus.send(_sample(2_000_000.0, 0.0))  # beyond value_range
    raw_bus.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))  # someone else's
    raw_bus.send(_sample(5.0, 6.0))
    assert backend.read().values == pytest.approx((5.0, 6.0))
    stats = backend.stats()
    assert (stats["frames"], stats["rejected"], stats["ignored"]) == (1, 2, 1)


def test_emulator_faults_are_counted(channel: str) -> None:
    faults = LinkFaults(error_frame_rate=0.05, out_of_range_rate=0.1, seed=3)
    with CanDaqSim(PlantSpec.default(), channel, faults=faults) as sim:
        backend = CanBackend(_section(channel), sample_period_s=PERIOD_S)
        errors = 0
        with backend:
            for _ in range(200):
                try:
                    sample = backend.read()
                except HalError:
                    errors += 1
                    continue
                assert abs(sample.values[0]) <= 1e6
            stats = backend.stats()
    assert 0 < errors <= stats["error_frames"]  # two in one batch raise once
    assert stats["rejected"] > 0
    assert sim.injected["out_of_range"] > 0


# -- commands ---------------------------------------------------------------------------------
def test_activate_writes_the_safe_command_then_write_sends_commands(channel: str) -> None:
    peer = CanPeer(CanSection(channel=channel))
    try:
        backend = CanBackend(_section(channel), sample_period_s=PERIOD_S)
        with backend:
            backend.write([2.5])
            assert peer.receive_commands() == pytest.approx([0.25, 2.5])
        assert peer.receive_commands() == pytest.approx([0.25])  # close() holds the feed
    finally:
        peer.shutdown()
        peer.shutdown()


def test_unrepresentable_command_raises(backend: CanBackend) -> None:
    with pytest.raises(HalError, match=r"command: got 40.0; expected a value in \[-32.768, 32.767\]"):
        backend.write([40.0])


# -- configuration -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"dbc_file": DBC, "signals": {"force_n": {"arbitration_id": 1}}}, "both dbc_file and signals"),
        (
            {"signals": {"force_n": {"arbitration_id": 1}, "position_mm": {"arbitration_id": 2}}},
            "backend.can.command: missing",
        ),
        (
            {"signals": {"force_n": {"arbitration_id": 1}}, "command": {"arbitration_id": 3}},
            r"no signal for channel\(s\) \['position_mm'\]",
        ),
        (
            {
                "signals": {
                    "force_n": {"arbitration_id": 1, "length": 4},
                    "position_mm": {"arbitration_id": 1, "start_byte": 2},
                },
                "command": {"arbitration_id": 3},
            },
            "overlap in frame 0x1",
        ),
        (
            {
                "signals": {"force_n": {"arbitration_id": 1}, "position_mm": {"arbitration_id": 2}},
                "command": {"arbitration_id": 2},
            },
            "command.arbitration_id",
        ),
        ({"channels": ["force_n", "spindle_w"], "dbc_file": DBC}, r"no signal\(s\) \['spindle_w'\]"),
        ({"dbc_file": DBC, "command_signal": "throttle"}, "backend.can.command_signal"),
        ({"dbc_file": "/no/such.dbc"}, "backend.can.dbc_file"),
        ({"bitrat": 1}, "backend.can.bitrat"),
    ],
)
def test_bad_sections_are_rejected_up_front(extra: dict[str, Any], message: str) -> None:
    with pytest.raises(HalConfigError, match=message):
        CanBackend(_section("unused", **extra), sample_period_s=PERIOD_S)


def test_unknown_interface_is_a_config_error_naming_the_key() -> None:
    backend = CanBackend(_section("x", interface="no_such_interface"), sample_period_s=PERIOD_S)
    with pytest.raises(HalConfigError, match="backend.can.interface: got 'no_such_interface'"):
        backend.configure()
    backend.close()


def test_a_socketcan_channel_that_does_not_exist_is_a_config_error_naming_the_key() -> None:
    backend = CanBackend(_section("nosuchcan7", interface="socketcan"), sample_period_s=PERIOD_S)
    with pytest.raises(HalConfigError, match="backend.can.channel: 'nosuchcan7' is not a network interface"):
        backend.configure()
    backend.close()
