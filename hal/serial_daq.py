"""Serial DAQ backend (``serial``): the framed protocol of :mod:`hal.protocol` over pyserial.

Section keys (``backend.serial``): ``port``, ``baudrate``, ``timeout_s``,
``reconnect_attempts``, ``reconnect_delay_s``, ``channels``, ``value_range``,
``safe_command_v``. ``port`` is anything ``serial.serial_for_url`` opens: a device such as
``/dev/ttyUSB0``, a pseudo-terminal ``/dev/pts/N`` or a stable symlink to one.

Reading
    ``read()`` takes every byte the driver holds, decodes all of it and returns the
    newest complete sample frame; the older ones it decoded on the way (a reader that came
    late) are kept for :meth:`SerialBackend.take_passed_over` until the next read. If no
    new frame has arrived it waits up to ``timeout_s`` for one; if none comes it returns the
    previous sample again, with the same ``seq`` (the supervisor counts an unchanged ``seq``
    as stale). If no frame has ever arrived within ``timeout_s`` it raises :class:`HalError`.
    ``Sample.seq`` is the DAQ's frame counter, unwrapped past 2**32 and past a DAQ
    restart so that it only grows; a rejected or lost frame leaves a gap.
    ``Sample.t_s = seq × sample_period_s`` on the DAQ's sample clock.
Writing
    ``write()`` sends one command frame whose ``ref`` is the newest sample's frame seq.
Disconnects
    A ``SerialException``/``OSError`` (the device vanished, EOF or hang-up on a pty) closes
    the port and starts the reconnect policy: up to ``reconnect_attempts`` reopens of
    ``port``, each after ``reconnect_delay_s``. If one succeeds the call carries on; if
    all fail the call raises :class:`HalError` (``from`` the driver error) and every
    later read or write raises at once, until ``deactivate()``/``activate()`` reopen the
    port. One call runs the policy at most once. A write that times out (the DAQ is not
    reading) raises without reconnecting: the link is up, the peer is stuck.
"""

from __future__ import annotations

import io
import os
import select
import time
from collections.abc import Mapping
from typing import Annotated, Any

import serial
import structlog
from pydantic import Field

from hal.base import HalConfigError, HalError, Sample, StreamingBackend
from hal.base import parse_section as base_parse_section
from hal.config import FEED_STOP_V, NonNegFloat, PositiveFloat, Range, Strict
from hal.protocol import (
    MAX_VALUES,
    SEQ_MODULO,
    SEQ_WINDOW,
    FrameDecoder,
    FrameType,
    ProtocolError,
    encode_command,
)

log = structlog.get_logger(__name__)

#: Most bytes taken from the driver by one read (bounds the work of one call under a flood).
_MAX_DRAIN_BYTES = 1 << 16


def _is_terminal(path: str) -> bool:
    """Whether ``path`` opens as a terminal (a serial port or a pseudo-terminal)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return True  # it exists but can't be opened (busy, permissions): a link matter, not the job's
    try:
        return os.isatty(fd)
    finally:
        os.close(fd)


class SerialSection(Strict):
    port: str = "/dev/ttyUSB0"
    baudrate: Annotated[int, Field(gt=0)] = 921600
    timeout_s: PositiveFloat = 0.05
    reconnect_attempts: Annotated[int, Field(ge=0)] = 3
    reconnect_delay_s: NonNegFloat = 0.2
    channels: list[str] = Field(default_factory=lambda: ["force_n", "position_mm"])
    #: Physical range of each channel (values outside are rejected and counted).
    value_range: Range = (-1e6, 1e6)
    #: The feed-hold command written on activate, deactivate and every fault, in volts. It
    #: must be the command that stops the feed, 0 V (see FEED_STOP_V); any other value is refused.
    safe_command_v: float = FEED_STOP_V


def parse_section(section: Mapping[str, Any]) -> SerialSection:
    """Validate a ``backend.serial`` mapping; errors name the key and the value."""
    return base_parse_section(SerialSection, section, "backend.serial")


class SerialBackend(StreamingBackend):
    """A DAQ streaming sample frames over a serial port and taking command frames."""

    n_commands = 1
    section_aliases = ("port", "baudrate")
    config_hints = (("value_range", "[low, high] with low < high"),)

    @classmethod
    def config_model(cls) -> type[SerialSection]:
        return SerialSection

    def __init__(self, section: Mapping[str, Any], *, sample_period_s: float) -> None:
        super().__init__(section, sample_period_s=sample_period_s)
        self.config = parse_section(self.section)
        self.channels = tuple(self.config.channels)
        if not 1 <= len(self.channels) <= MAX_VALUES:
            raise HalConfigError(
                f"backend.serial.channels: got {len(self.channels)} channels; "
                f"expected 1 to {MAX_VALUES} (the frame's value count)"
            )
        low, high = self.config.value_range
        if not low < high:
            raise HalConfigError(f"backend.serial.value_range: got {[low, high]}; expected [low, high] with low < high")
        self._decoder = FrameDecoder(value_range=(low, high), n_values=len(self.channels))
        self._port: Any = None
        self._lost_reason: str | None = None
        self._last: Sample | None = None
        self._last_frame_seq: int | None = None
        self._seq = 0
        self._command_seq = 1  # 0 in a sample frame's ref means "no command yet"
        self._reconnects = 0
        self._stale_reads = 0
        self._commands_sent = 0

    # -- lifecycle hooks ---------------------------------------------------------
    def _configure(self) -> None:
        port = self.config.port
        if "://" not in port and not os.path.exists(port):
            # At start-up a missing device is a wrong port in the job (bad input); later, in
            # a reconnect, the same absence is a link failure (HalError).
            raise HalConfigError(
                f"backend.serial.port: {port!r} does not exist; expected a serial device "
                f"such as /dev/ttyUSB0 or a pyserial URL"
            )
        try:
            self._port = self._open()
        except HalConfigError:
            raise
        except HalError as err:
            if "://" not in port and os.path.exists(port) and not _is_terminal(port):
                # A path that exists but is no serial device (/dev/null, a plain file) is a wrong
                # port in the job, not a link that failed: bad input at start-up.
                raise HalConfigError(
                    f"backend.serial.port: {port!r} cannot open; expected a serial device "
                    f"such as /dev/ttyUSB0 ({err.__cause__})"
                ) from err.__cause__
            raise

    def _activate(self) -> None:
        if self._port is None:
            self._port = self._open()
            self._lost_reason = None
        try:
            # Bytes queued while inactive are old; start from what the DAQ sends now.
            self._port.reset_input_buffer()
        except (serial.SerialException, OSError) as err:
            raise HalError(f"serial port {self.config.port!r}: cannot flush input ({err})") from err
        self._decoder.reset_buffer(sequences=True)
        self._last_frame_seq = None
        self._last = None

    def _close(self) -> None:
        self._close_port()

    # -- I/O hooks ---------------------------------------------------------------
    def _read(self) -> Sample:
        port = self._live_port()
        self._passed = []
        timeout_s = self.config.timeout_s
        deadline = time.monotonic() + timeout_s
        reconnected = False
        while True:
            try:
                data = self._drain(port, deadline - time.monotonic())
            except (serial.SerialException, OSError) as err:
                if reconnected:
                    raise self._give_up(err) from err
                port = self._reconnect(err)
                reconnected = True
                deadline = time.monotonic() + timeout_s
                continue
            sample = self._take(data) if data else None
            if sample is not None:
                return sample
            if time.monotonic() >= deadline:
                break
        if self._last is None:
            s = self._decoder.stats
            raise HalError(
                f"serial port {self.config.port!r}: no valid sample frame within {timeout_s} s "
                f"(bytes={s.bytes_in}, crc_errors={s.crc_errors}, wrong_length={s.wrong_length}, "
                f"rejected_frames={s.rejected_frames}; expected {len(self.channels)} values "
                f"{list(self.channels)} per frame)"
            )
        self._stale_reads += 1
        return self._last

    def _write(self, command: tuple[float, ...]) -> None:
        port = self._live_port()
        try:
            frame = encode_command(self._command_seq, command, ref=self._last_frame_seq or 0)
        except ProtocolError as err:
            raise HalError(f"command {command!r} cannot be sent: {err}") from err
        try:
            self._send(port, frame)
        except (serial.SerialException, OSError) as err:
            port = self._reconnect(err)
            try:
                self._send(port, frame)
            except (serial.SerialException, OSError) as again:
                raise self._give_up(again) from again
        self._command_seq = (self._command_seq + 1) % SEQ_MODULO
        self._commands_sent += 1

    def stats(self) -> dict[str, float | int]:
        out: dict[str, float | int] = dict(self._decoder.stats.as_dict())
        out.update(
            reconnects=self._reconnects,
            stale_reads=self._stale_reads,
            passed_over=self._passed_over,
            commands_sent=self._commands_sent,
        )
        return out

    # -- internals ---------------------------------------------------------------
    def _open(self) -> Any:
        cfg = self.config
        try:
            return serial.serial_for_url(
                cfg.port,
                baudrate=cfg.baudrate,
                timeout=0,
                write_timeout=cfg.timeout_s,
                exclusive=True,
            )
        except ValueError as err:
            raise HalConfigError(f"backend.serial: {err}") from err
        except (serial.SerialException, OSError) as err:
            raise HalError(f"serial port {cfg.port!r}: cannot open ({err})") from err

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is None:
            return
        try:
            port.close()
        except (serial.SerialException, OSError) as err:
            # The device is already gone; the descriptor is released either way.
            log.warning("serial_close_failed", port=self.config.port, error=str(err))

    def _live_port(self) -> Any:
        if self._lost_reason is not None:
            raise HalError(self._lost_reason)
        if self._port is None:
            raise HalError(f"serial port {self.config.port!r} is not open")
        return self._port

    def _send(self, port: Any, frame: bytes) -> None:
        try:
            port.write(frame)
        except serial.SerialTimeoutException as err:
            raise HalError(
                f"serial port {self.config.port!r}: command write timed out after "
                f"{self.config.timeout_s} s (the DAQ is not reading)"
            ) from err

    def _drain(self, port: Any, wait_s: float) -> bytes:
        """Wait up to ``wait_s`` for input, then take everything the driver holds."""
        if not self._wait_readable(port, max(0.0, wait_s)):
            return b""
        data = bytearray()
        while len(data) < _MAX_DRAIN_BYTES:
            waiting = port.in_waiting
            if waiting == 0 and data:
                break
            # Readable with nothing waiting means hang-up: read() then raises.
            chunk = port.read(waiting or 1)
            if not chunk:
                break
            data += chunk
        return bytes(data)

    def _wait_readable(self, port: Any, wait_s: float) -> bool:
        try:
            fd = port.fileno()
        except (AttributeError, io.UnsupportedOperation):
            # URL handlers without a descriptor (loop://, socket:// on some builds): poll.
            if port.in_waiting:
                return True
            time.sleep(min(wait_s, self.sample_period_s / 4))
            return bool(port.in_waiting)
        ready, _, _ = select.select([fd], [], [], wait_s)
        return bool(ready)

    def _take(self, data: bytes) -> Sample | None:
        newest = None
        for frame in self._decoder.feed(data):
            if frame.kind is not FrameType.SAMPLE:
                continue  # an echo of our own commands (loopback wiring) carries no sample
            if newest is not None:
                self._passed.append(Sample(self._seq * self.sample_period_s, self._seq, newest.values))
            if self._last_frame_seq is None:
                self._seq = frame.seq
            else:
                delta = (frame.seq - self._last_frame_seq) % SEQ_MODULO
                # A backward jump or one beyond the plausible window is a restart of the
                # DAQ's counter (or a forged one), not lost frames: keep counting up by one.
                self._seq += delta if delta <= SEQ_WINDOW else 1
            self._last_frame_seq = frame.seq
            newest = frame
        if newest is None:
            return None
        self._last = Sample(self._seq * self.sample_period_s, self._seq, newest.values)
        return self._last

    def _reconnect(self, err: BaseException) -> Any:
        """Run the reconnect policy; return the reopened port or raise HalError."""
        cfg = self.config
        self._close_port()
        log.warning("serial_link_lost", port=cfg.port, error=str(err), attempts=cfg.reconnect_attempts)
        for attempt in range(1, cfg.reconnect_attempts + 1):
            time.sleep(cfg.reconnect_delay_s)
            try:
                port = self._open()
            except HalError as open_err:
                log.info("serial_reconnect_failed", port=cfg.port, attempt=attempt, error=str(open_err))
                continue
            self._port = port
            self._reconnects += 1
            self._decoder.reset_buffer()
            log.info("serial_reconnected", port=cfg.port, attempt=attempt)
            return port
        raise self._give_up(err) from err

    def _give_up(self, err: BaseException) -> HalError:
        self._close_port()
        self._lost_reason = (
            f"serial port {self.config.port!r}: link lost ({err}); "
            f"{self.config.reconnect_attempts} reconnect attempt(s) failed"
        )
        log.error("serial_link_failed", port=self.config.port, error=str(err))
        return HalError(self._lost_reason)
