"""CAN backend (``can``): sample signals and the drive command on a python-can bus.

Section keys (``backend.can``): ``interface``, ``channel``, ``bitrate`` (passed to
``can.Bus``), ``timeout_s``, ``channels``, ``value_range``, ``safe_command_v`` and one of

- a signal map: ``signals`` (channel name → :class:`SignalSpec`: a little-endian integer
  of ``length`` bytes at ``start_byte`` of frame ``arbitration_id``, value =
  raw·scale + offset) and ``command`` (the actuator frame, same fields); or
- ``dbc_file``, decoded with cantools: every DBC signal whose name is one of ``channels``
  is that channel (its message is a sample frame); the signal named ``command_signal``
  (default ``command_v``) is the actuator command and its message is the command frame.
  Other signals of a sample message are ignored; other signals of the command message are
  sent at their DBC initial value (0 if none). The DBC's signal minimum/maximum also bound
  the accepted values. A channel missing from the DBC is a configuration error.

With neither, :data:`DEFAULT_SIGNALS` and :data:`DEFAULT_COMMAND` apply (they match
``configs/hil_can.dbc``): ``force_n`` and ``position_mm`` as int32 × 0.001 in bytes 0–3 and
4–7 of frame 0x100, the command as int16 × 0.001 V in bytes 0–1 of frame 0x200.
Identifiers above 0x7FF are sent as 29-bit extended identifiers; payloads over 8 bytes as
CAN FD.

Reading
    Received frames are drained with non-blocking ``recv()`` (no Notifier thread: the
    sampler thread is the only reader, and an error surfaces in the read that meets it).
    Each channel holds its newest value (``nan`` until first received); ``Sample.seq``
    counts the accepted frames that carry the first channel (one per sample, however many
    frames a sample spans), so an unchanged ``seq`` is stale and a jump of ``d`` means
    ``d - 1`` samples the read passed over or rejected; ``Sample.t_s`` is
    the frame's bus timestamp relative to the first one. The samples a read passed over (a
    reader that came late) are kept for :meth:`CanBackend.take_passed_over` until the next
    read. If nothing new is queued,
    ``read()`` waits for the next sample frame; when some sample frame has not been seen
    for ``timeout_s`` it raises :class:`HalError` (a peer that shut down or a bus that went
    quiet). An error frame (or a bus in the ERROR state) raises :class:`HalError` after the
    frames queued with it are taken; the next read carries on. Frames too short for their
    signals, undecodable, non-finite or outside ``value_range`` are rejected and counted.
"""

from __future__ import annotations

import math
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import can
import structlog
from pydantic import Field, field_validator

from hal.base import (
    BackendUnavailable,
    HalConfigError,
    HalError,
    Sample,
    StreamingBackend,
)
from hal.base import parse_section as base_parse_section
from hal.config import FEED_STOP_V, PositiveFloat, Range, Strict


# -------------------------------------------------------------- the backend's config section
class SignalSpec(Strict):
    """One field of a CAN frame: little-endian integer at a byte offset, value = raw*scale+offset."""

    arbitration_id: Annotated[int, Field(ge=0, le=0x1FFFFFFF)]
    start_byte: Annotated[int, Field(ge=0, le=63)] = 0
    length: Literal[1, 2, 4] = 2
    signed: bool = True
    scale: float = 1.0
    offset: float = 0.0


class CanSection(Strict):
    interface: str = "virtual"
    channel: str = "arsc0"
    bitrate: Annotated[int, Field(gt=0)] = 500000
    dbc_file: str | None = None
    timeout_s: PositiveFloat = 0.05
    #: Signal map: channel name → field; ``command`` → the actuator frame.
    signals: dict[str, SignalSpec] = Field(default_factory=dict)
    command: SignalSpec | None = None
    channels: list[str] = Field(default_factory=lambda: ["force_n", "position_mm"])
    #: With ``dbc_file``: the DBC signal that carries the actuator command (its message is the command frame).
    command_signal: str = "command_v"
    #: Physical range of each channel (values outside are rejected and counted).
    value_range: Range = (-1e6, 1e6)
    #: The feed-hold command written on activate, deactivate and every fault, in volts. It
    #: must be the command that stops the feed, 0 V (see FEED_STOP_V); any other value is refused.
    safe_command_v: float = FEED_STOP_V

    @field_validator("dbc_file")
    @classmethod
    def _dbc(cls, v: str | None) -> str | None:
        import os

        if v is not None and not os.path.isfile(v):
            raise ValueError(f"DBC file {v!r} does not exist")
        return v


log = structlog.get_logger(__name__)

DEFAULT_SIGNALS: dict[str, SignalSpec] = {
    "force_n": SignalSpec(arbitration_id=0x100, start_byte=0, length=4, signed=True, scale=0.001),
    "position_mm": SignalSpec(arbitration_id=0x100, start_byte=4, length=4, signed=True, scale=0.001),
}
DEFAULT_COMMAND = SignalSpec(arbitration_id=0x200, start_byte=0, length=2, signed=True, scale=0.001)

#: Error classes of a SocketCAN error frame (linux/can/error.h), carried in its identifier.
_ERROR_CLASSES = (
    (0x001, "TX timeout"),
    (0x002, "lost arbitration"),
    (0x004, "controller problem"),
    (0x008, "protocol violation"),
    (0x010, "transceiver status"),
    (0x020, "no ACK"),
    (0x040, "bus-off"),
    (0x080, "bus error"),
    (0x100, "controller restarted"),
)
#: Most frames taken by one read (bounds the work of one call under a flood).
_MAX_DRAIN_FRAMES = 4096


class CodecError(HalError):
    """A frame cannot be decoded, or a value cannot be encoded into its signal."""


def parse_section(section: Mapping[str, Any]) -> CanSection:
    """Validate a ``backend.can`` mapping; errors name the key and the value."""
    return base_parse_section(CanSection, section, "backend.can")


def open_bus(interface: str, channel: str, bitrate: int) -> can.BusABC:
    """Open a python-can bus; driver errors become :class:`HalError`.

    An interface type python-can does not know, or a SocketCAN channel that is not a network
    interface of this host, is a wrong job (:class:`HalConfigError`, naming the key).
    """
    if interface not in can.VALID_INTERFACES:
        raise HalConfigError(
            f"backend.can.interface: got {interface!r}; expected one of python-can's "
            f"interfaces, e.g. socketcan, virtual, pcan"
        )
    if interface == "socketcan" and not os.path.exists(f"/sys/class/net/{channel}"):
        raise HalConfigError(
            f"backend.can.channel: {channel!r} is not a network interface on this host; "
            f"expected a CAN interface such as can0 (ip link show type can)"
        )
    try:
        return can.Bus(interface=interface, channel=channel, bitrate=bitrate)
    except (can.CanError, ImportError, OSError, ValueError) as err:
        raise HalError(f"CAN bus {interface}:{channel}: cannot open ({err})") from err


def _payload_length(n_bytes: int) -> int:
    return n_bytes if n_bytes <= 8 else can.util.dlc2len(can.util.len2dlc(n_bytes))


def _message(arbitration_id: int, data: bytes, *, extended: bool | None = None) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id,
        data=data,
        is_extended_id=arbitration_id > 0x7FF if extended is None else extended,
        is_fd=len(data) > 8,
    )


class CanCodec(ABC):
    """Maps channel values and the command to CAN frames and back (shared with daqsim)."""

    channels: tuple[str, ...]
    #: Arbitration ids of the sample frames, and the channels each carries.
    sample_ids: dict[int, tuple[str, ...]]
    command_id: int

    @abstractmethod
    def decode_sample(self, msg: can.Message) -> dict[str, float]:
        """Channel values carried by ``msg`` (an id in ``sample_ids``); raises CodecError."""

    @abstractmethod
    def encode_samples(self, values: Mapping[str, float], *, saturate: bool = False) -> list[can.Message]:
        """The sample frames carrying ``values``; ``saturate`` clamps instead of raising."""

    @abstractmethod
    def encode_command(self, command_v: float) -> can.Message:
        """The command frame for ``command_v``; raises CodecError if it does not fit."""

    @abstractmethod
    def decode_command(self, msg: can.Message) -> float:
        """The command in a command frame; raises CodecError."""

    @abstractmethod
    def valid_range(self, channel: str) -> tuple[float, float]:
        """The physical range a channel's signal can carry."""


def _int_range(bits: int, signed: bool) -> tuple[int, int]:
    """Smallest and largest raw value of a ``bits``-wide integer signal."""
    return (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)


class MapCodec(CanCodec):
    """The signal-map codec: ``signals`` and ``command`` of the section."""

    def __init__(self, signals: Mapping[str, SignalSpec], command: SignalSpec, channels: tuple[str, ...]) -> None:
        missing = [c for c in channels if c not in signals]
        if missing:
            raise HalConfigError(
                f"backend.can.signals: no signal for channel(s) {missing}; expected one per channel {list(channels)}"
            )
        self.channels = channels
        self.specs = {c: signals[c] for c in channels}
        self.command = command
        self.command_id = command.arbitration_id
        by_id: dict[int, list[str]] = {}
        for name, spec in self.specs.items():
            if spec.scale == 0:
                raise HalConfigError(f"backend.can.signals.{name}.scale: got 0; expected a non-zero scale")
            by_id.setdefault(spec.arbitration_id, []).append(name)
        if command.scale == 0:
            raise HalConfigError("backend.can.command.scale: got 0; expected a non-zero scale")
        if self.command_id in by_id:
            raise HalConfigError(
                f"backend.can.command.arbitration_id: got {self.command_id:#x}; "
                f"expected an id not used by the sample signals {by_id[self.command_id]}"
            )
        for frame_id, names in by_id.items():
            spans = sorted(
                (spec.start_byte, spec.start_byte + spec.length, n) for n, spec in ((n, self.specs[n]) for n in names)
            )
            for (_, end_a, a), (start_b, _, b) in zip(spans, spans[1:]):
                if start_b < end_a:
                    raise HalConfigError(
                        f"backend.can.signals: {a} and {b} overlap in frame {frame_id:#x}; expected disjoint bytes"
                    )
        self.sample_ids = {i: tuple(names) for i, names in by_id.items()}
        self._lengths = {
            i: _payload_length(max(self.specs[n].start_byte + self.specs[n].length for n in names))
            for i, names in by_id.items()
        }

    @staticmethod
    def _range(spec: SignalSpec) -> tuple[float, float]:
        lo, hi = _int_range(8 * spec.length, spec.signed)
        a, b = lo * spec.scale + spec.offset, hi * spec.scale + spec.offset
        return (min(a, b), max(a, b))

    @staticmethod
    def _unpack(spec: SignalSpec, data: bytes | bytearray) -> float:
        end = spec.start_byte + spec.length
        if len(data) < end:
            raise CodecError(f"frame {spec.arbitration_id:#x} has {len(data)} bytes; expected at least {end}")
        raw = int.from_bytes(data[spec.start_byte : end], "little", signed=spec.signed)
        return raw * spec.scale + spec.offset

    @staticmethod
    def _pack(spec: SignalSpec, value: float, data: bytearray, *, saturate: bool, name: str) -> None:
        if not math.isfinite(value):
            raise CodecError(f"{name}: got {value}; expected a finite value")
        raw = round((value - spec.offset) / spec.scale)
        lo, hi = _int_range(8 * spec.length, spec.signed)
        if not lo <= raw <= hi:
            if not saturate:
                low, high = MapCodec._range(spec)
                raise CodecError(f"{name}: got {value}; expected a value in [{low:g}, {high:g}] for its signal")
            raw = min(max(raw, lo), hi)
        data[spec.start_byte : spec.start_byte + spec.length] = raw.to_bytes(spec.length, "little", signed=spec.signed)

    def decode_sample(self, msg: can.Message) -> dict[str, float]:
        return {n: self._unpack(self.specs[n], msg.data) for n in self.sample_ids[msg.arbitration_id]}

    def encode_samples(self, values: Mapping[str, float], *, saturate: bool = False) -> list[can.Message]:
        out = []
        for frame_id, names in self.sample_ids.items():
            data = bytearray(self._lengths[frame_id])
            for n in names:
                self._pack(self.specs[n], float(values[n]), data, saturate=saturate, name=n)
            out.append(_message(frame_id, bytes(data)))
        return out

    def encode_command(self, command_v: float) -> can.Message:
        spec = self.command
        data = bytearray(_payload_length(spec.start_byte + spec.length))
        self._pack(spec, command_v, data, saturate=False, name="command")
        return _message(spec.arbitration_id, bytes(data))

    def decode_command(self, msg: can.Message) -> float:
        return self._unpack(self.command, msg.data)

    def valid_range(self, channel: str) -> tuple[float, float]:
        return self._range(self.specs[channel])


class DbcCodec(CanCodec):
    """The DBC codec: messages and signals of a DBC file, encoded by cantools."""

    def __init__(self, path: str, channels: tuple[str, ...], command_signal: str) -> None:
        try:
            import cantools  # only the DBC path needs it
        except ImportError as err:
            raise BackendUnavailable(f"backend.can.dbc_file: decoding a DBC file needs cantools ({err})") from err

        try:
            self.db = cantools.database.load_file(path)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as err:
            raise HalConfigError(f"backend.can.dbc_file: cannot load {path!r} ({err})") from err
        self._errors: tuple[type[Exception], ...] = (
            cantools.database.DecodeError,
            cantools.database.EncodeError,
            ValueError,
            KeyError,
        )
        found: dict[str, Any] = {}
        command_msg = None
        for message in self.db.messages:
            for sig in message.signals:
                if sig.name in channels:
                    if sig.name in found:
                        raise HalConfigError(
                            f"backend.can.dbc_file: signal {sig.name!r} is in more than one message; expected one"
                        )
                    found[sig.name] = (message, sig)
                if sig.name == command_signal:
                    command_msg = message
        missing = [c for c in channels if c not in found]
        if missing:
            raise HalConfigError(
                f"backend.can.dbc_file: {path!r} has no signal(s) {missing}; expected one per channel {list(channels)}"
            )
        if command_msg is None:
            raise HalConfigError(
                f"backend.can.command_signal: {command_signal!r} is not a signal of {path!r}; "
                "expected the name of the command signal"
            )
        self.channels = channels
        self.command_signal = command_signal
        self._command_msg = command_msg
        self.command_id = command_msg.frame_id
        self._messages = {m.frame_id: m for m, _ in found.values()}
        if self.command_id in self._messages:
            raise HalConfigError(f"backend.can.command_signal: {command_signal!r} shares a message with a channel")
        self.sample_ids = {
            frame_id: tuple(c for c in channels if found[c][0].frame_id == frame_id) for frame_id in self._messages
        }
        self._ranges = {c: self._signal_range(sig) for c, (_, sig) in found.items()}
        self._command_range = self._signal_range(command_msg.get_signal_by_name(command_signal))

    @staticmethod
    def _signal_range(sig: Any) -> tuple[float, float]:
        if sig.is_float:
            low, high = -math.inf, math.inf
        else:
            lo, hi = _int_range(sig.length, sig.is_signed)
            a, b = lo * sig.scale + sig.offset, hi * sig.scale + sig.offset
            low, high = min(a, b), max(a, b)
        if sig.minimum is not None:
            low = max(low, float(sig.minimum))
        if sig.maximum is not None:
            high = min(high, float(sig.maximum))
        return (low, high)

    def _fill(self, message: Any, values: Mapping[str, float]) -> dict[str, float]:
        data = {}
        for sig in message.signals:
            if sig.name in values:
                data[sig.name] = values[sig.name]
            else:
                data[sig.name] = sig.initial if sig.initial is not None else 0
        return data

    def decode_sample(self, msg: can.Message) -> dict[str, float]:
        message = self._messages[msg.arbitration_id]
        try:
            decoded = message.decode(bytes(msg.data), decode_choices=False)
        except self._errors as err:
            raise CodecError(f"frame {msg.arbitration_id:#x} ({message.name}): {err}") from None
        return {c: float(decoded[c]) for c in self.sample_ids[msg.arbitration_id]}

    def _encode(self, message: Any, values: Mapping[str, float]) -> can.Message:
        try:
            data = message.encode(self._fill(message, values), strict=True)
        except self._errors as err:
            raise CodecError(f"{message.name}: {err}") from None
        return _message(message.frame_id, data, extended=message.is_extended_frame)

    def encode_samples(self, values: Mapping[str, float], *, saturate: bool = False) -> list[can.Message]:
        out = []
        for frame_id, names in self.sample_ids.items():
            frame_values = {}
            for n in names:
                v = float(values[n])
                low, high = self._ranges[n]
                if saturate and math.isfinite(v):
                    v = min(max(v, low), high)
                elif not low <= v <= high:
                    raise CodecError(f"{n}: got {v}; expected a value in [{low:g}, {high:g}] for its signal")
                frame_values[n] = v
            out.append(self._encode(self._messages[frame_id], frame_values))
        return out

    def encode_command(self, command_v: float) -> can.Message:
        low, high = self._command_range
        if not low <= command_v <= high:
            raise CodecError(
                f"command: got {command_v}; expected a value in [{low:g}, {high:g}] for {self.command_signal}"
            )
        return self._encode(self._command_msg, {self.command_signal: command_v})

    def decode_command(self, msg: can.Message) -> float:
        try:
            decoded = self._command_msg.decode(bytes(msg.data), decode_choices=False)
        except self._errors as err:
            raise CodecError(f"command frame {msg.arbitration_id:#x}: {err}") from None
        return float(decoded[self.command_signal])

    def valid_range(self, channel: str) -> tuple[float, float]:
        return self._ranges[channel]


def make_codec(cfg: CanSection) -> CanCodec:
    """The codec a section describes: DBC file, explicit signal map, or the default map."""
    channels = tuple(cfg.channels)
    if not channels:
        raise HalConfigError("backend.can.channels: got []; expected at least one channel")
    if cfg.dbc_file is not None:
        if cfg.signals or cfg.command is not None:
            raise HalConfigError(
                "backend.can: got both dbc_file and signals/command; expected one way to describe the frames"
            )
        return DbcCodec(cfg.dbc_file, channels, cfg.command_signal)
    if cfg.signals:
        if cfg.command is None:
            raise HalConfigError("backend.can.command: missing; expected the actuator frame next to signals")
        return MapCodec(cfg.signals, cfg.command, channels)
    return MapCodec(DEFAULT_SIGNALS, cfg.command or DEFAULT_COMMAND, channels)


def describe_error_frame(msg: can.Message) -> str:
    """Human-readable error classes of an error frame."""
    classes = [name for bit, name in _ERROR_CLASSES if msg.arbitration_id & bit]
    return ", ".join(classes) if classes else "unspecified"


class CanBackend(StreamingBackend):
    """A DAQ (or drive controller) that publishes samples and takes the command on CAN."""

    n_commands = 1
    section_aliases = ("channel", "interface")
    config_hints = (("dbc_file", "the path of an existing DBC file"), ("value_range", "[low, high] with low < high"))

    @classmethod
    def config_model(cls) -> type[CanSection]:
        return CanSection

    def process_problem(self) -> str | None:
        if self.config.interface == "virtual":
            return (
                "backend.can.interface 'virtual': python-can's virtual bus exists only inside one process, "
                "so the sampler process would see no frames"
            )
        return None

    def __init__(self, section: Mapping[str, Any], *, sample_period_s: float) -> None:
        super().__init__(section, sample_period_s=sample_period_s)
        self.config = parse_section(self.section)
        low, high = self.config.value_range
        if not low < high:
            raise HalConfigError(f"backend.can.value_range: got {[low, high]}; expected [low, high] with low < high")
        self.codec = make_codec(self.config)
        self.channels = self.codec.channels
        self._index = {name: i for i, name in enumerate(self.channels)}
        self._bounds = {
            name: (max(low, lo), min(high, hi))
            for name, (lo, hi) in ((c, self.codec.valid_range(c)) for c in self.channels)
        }
        self._bus: can.BusABC | None = None
        self._values = [math.nan] * len(self.channels)
        self._seq = 0
        #: The frame that carries the first channel: it counts the samples (Sample.seq).
        self._clock_id = next(i for i, names in self.codec.sample_ids.items() if self.channels[0] in names)
        self._t0_s: float | None = None
        self._t_s = 0.0
        self._seq_in_read: int | None = None  # seq of the last sample this read accepted
        self._last_rx_s: dict[int, float] = {}
        self._errors_seen: list[str] = []
        self._frames = 0
        self._error_frames = 0
        self._timeouts = 0
        self._rejected = 0
        self._ignored = 0
        self._commands_sent = 0

    @property
    def bus(self) -> can.BusABC | None:
        """The open python-can bus (``None`` before configure and after close)."""
        return self._bus

    # -- lifecycle hooks ---------------------------------------------------------
    def _configure(self) -> None:
        cfg = self.config
        self._bus = open_bus(cfg.interface, cfg.channel, cfg.bitrate)

    def _activate(self) -> None:
        bus = self._live_bus()
        try:
            # Frames queued while inactive are old; the first read waits for fresh ones.
            while bus.recv(timeout=0) is not None:
                pass
        except can.CanError as err:
            raise HalError(f"CAN {self._name()}: cannot flush the receive queue ({err})") from err
        now = time.monotonic()
        self._last_rx_s = {frame_id: now for frame_id in self.codec.sample_ids}

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is None:
            return
        try:
            bus.shutdown()
        except can.CanError as err:
            # Closing must release the rest even when the driver complains.
            log.warning("can_shutdown_failed", bus=self._name(), error=str(err))

    # -- I/O hooks ---------------------------------------------------------------
    def _read(self) -> Sample:
        bus = self._live_bus()
        self._passed, self._seq_in_read = [], None
        fresh = self._drain(bus, 0.0)
        while not fresh:
            remaining_s = min(self._last_rx_s.values()) + self.config.timeout_s - time.monotonic()
            if remaining_s <= 0:
                break
            fresh = self._drain(bus, remaining_s)
        self._check_timeouts()
        return Sample(self._t_s, self._seq, tuple(self._values))

    def _write(self, command: tuple[float, ...]) -> None:
        bus = self._live_bus()
        try:
            msg = self.codec.encode_command(command[0])
        except CodecError as err:
            raise HalError(f"CAN {self._name()}: command cannot be sent: {err}") from err
        try:
            bus.send(msg, timeout=self.config.timeout_s)
        except can.CanError as err:
            raise HalError(f"CAN {self._name()}: cannot send the command ({err})") from err
        self._commands_sent += 1

    def stats(self) -> dict[str, float | int]:
        return {
            "frames": self._frames,
            "error_frames": self._error_frames,
            "timeouts": self._timeouts,
            "rejected": self._rejected,
            "ignored": self._ignored,
            "commands_sent": self._commands_sent,
            "passed_over": self._passed_over,
        }

    # -- internals ---------------------------------------------------------------
    def _name(self) -> str:
        return f"{self.config.interface}:{self.config.channel}"

    def _live_bus(self) -> can.BusABC:
        if self._bus is None:
            raise HalError(f"CAN bus {self._name()} is not open")
        return self._bus

    def _drain(self, bus: can.BusABC, wait_s: float) -> bool:
        """Take every queued frame (waiting up to ``wait_s`` for the first); True if a sample changed."""
        fresh = False
        try:
            msg = bus.recv(timeout=wait_s)
            count = 0
            while msg is not None and count < _MAX_DRAIN_FRAMES:
                fresh = self._accept(msg) or fresh
                count += 1
                msg = bus.recv(timeout=0)
            state = bus.state
        except can.CanError as err:
            raise HalError(f"CAN {self._name()}: receive failed ({err})") from err
        if state is can.BusState.ERROR:
            self._errors_seen.append("bus in ERROR state (bus-off)")
        if self._errors_seen:
            errors, self._errors_seen = self._errors_seen, []
            raise HalError(f"CAN {self._name()}: {'; '.join(errors)} (error_frames={self._error_frames})")
        return fresh

    def _accept(self, msg: can.Message) -> bool:
        if msg.is_error_frame:
            self._error_frames += 1
            self._errors_seen.append(f"error frame ({describe_error_frame(msg)})")
            return False
        names = self.codec.sample_ids.get(msg.arbitration_id)
        if names is None or msg.is_remote_frame:
            self._ignored += 1
            return False
        try:
            decoded = self.codec.decode_sample(msg)
        except CodecError:
            return self._reject(msg)
        for name, value in decoded.items():
            low, high = self._bounds[name]
            if not low <= value <= high:  # also rejects nan
                return self._reject(msg)
        if msg.arbitration_id == self._clock_id and self._seq_in_read is not None:
            # A newer sample begins in this read: the one it replaces is passed over, whole.
            self._passed.append(Sample(self._t_s, self._seq_in_read, tuple(self._values)))
        for name, value in decoded.items():
            self._values[self._index[name]] = value
        if self._t0_s is None:
            self._t0_s = msg.timestamp
        self._t_s = msg.timestamp - self._t0_s
        if msg.arbitration_id == self._clock_id:
            self._seq += 1
            self._seq_in_read = self._seq
        self._frames += 1
        self._last_rx_s[msg.arbitration_id] = time.monotonic()
        return True

    def _reject(self, msg: can.Message) -> bool:
        self._rejected += 1
        if msg.arbitration_id == self._clock_id:
            self._seq += 1  # a rejected sample leaves a gap in seq, as on the serial link
        return False

    def _check_timeouts(self) -> None:
        now = time.monotonic()
        late = [(frame_id, now - t) for frame_id, t in self._last_rx_s.items() if now - t >= self.config.timeout_s]
        if late:
            self._timeouts += 1
            what = ", ".join(
                f"{frame_id:#x} ({'/'.join(self.codec.sample_ids[frame_id])}) for {age_s:.3f} s"
                for frame_id, age_s in late
            )
            raise HalError(f"CAN {self._name()}: no sample frame {what}; timeout_s={self.config.timeout_s}")


class CanPeer:
    """The device side of the CAN link (used by the DAQ emulator and tests).

    It publishes sample frames and takes command frames with the same codec as
    :class:`CanBackend`, so both ends agree by construction; python-can errors become
    :class:`HalError` here too.

    Parameters
    ----------
    cfg:
        The ``backend.can`` section (``interface``/``channel`` name the bus to serve).
    """

    def __init__(self, cfg: CanSection) -> None:
        self.config = cfg
        self.codec = make_codec(cfg)
        self.bus: can.BusABC | None = open_bus(cfg.interface, cfg.channel, cfg.bitrate)
        self.rejected = 0

    def _live_bus(self) -> can.BusABC:
        if self.bus is None:
            raise HalError(f"CAN peer {self.config.interface}:{self.config.channel} is shut down")
        return self.bus

    def _send(self, msg: can.Message) -> None:
        try:
            self._live_bus().send(msg, timeout=self.config.timeout_s)
        except can.CanError as err:
            raise HalError(f"CAN peer: cannot send frame {msg.arbitration_id:#x} ({err})") from err

    def send_samples(self, values: Mapping[str, float]) -> None:
        """Publish one sample; values beyond a signal's range saturate, like an ADC."""
        for msg in self.codec.encode_samples(values, saturate=True):
            self._send(msg)

    def send_error_frame(self, error_class: int = 0x080) -> None:
        """Publish an error frame of SocketCAN class ``error_class`` (default: bus error)."""
        self._send(can.Message(arbitration_id=error_class, is_error_frame=True, is_extended_id=False, data=bytes(8)))

    def receive_commands(self) -> list[float]:
        """Every command received since the last call, oldest first (never blocks)."""
        bus = self._live_bus()
        out: list[float] = []
        try:
            msg = bus.recv(timeout=0)
            count = 0
            while msg is not None and count < _MAX_DRAIN_FRAMES:
                count += 1
                if msg.arbitration_id == self.codec.command_id and not (msg.is_error_frame or msg.is_remote_frame):
                    try:
                        out.append(self.codec.decode_command(msg))
                    except CodecError:
                        self.rejected += 1
                msg = bus.recv(timeout=0)
        except can.CanError as err:
            raise HalError(f"CAN peer: receive failed ({err})") from err
        return out

    def shutdown(self) -> None:
        """Leave the bus; safe to call any number of times."""
        bus, self.bus = self.bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except can.CanError as err:
                log.warning("can_shutdown_failed", bus=f"{self.config.interface}:{self.config.channel}", error=str(err))
