"""DAQ emulator: the simulated bench plant behind the serial protocol or CAN, in real time.

``arsc-rt daq-sim [JOB.yaml] (--serial | --can INTERFACE:CHANNEL) [--duration-s S] [--peer-timeout-s S] [--set k=v …]``

Every sample period (``timing.sample_rate_hz``, on absolute ``time.monotonic`` deadlines
slept with ``time.sleep``) the emulator applies the newest command received, advances the
plant (:class:`~arsc_rt.sim.cutting.CuttingBench`, from the job's ``backend.sim`` and
``job`` sections) by one period and sends one sample frame. On an overrun it skips ahead
by whole periods and counts them (``overruns``); it never bursts to catch up. The plant
advances once per frame sent, so the frame ``seq`` and the plant time stay in step
(``t_s = seq / sample_rate_hz``) and an overrun by itself loses no frame.

Sections the job does not give take their defaults: ``backend.sim`` (the plant),
``backend.serial`` (``channels``, ``value_range``) and ``backend.can`` (signal map or DBC,
``channels``). The dynamometer noise refers to ``setpoint.value`` (150 N if it is 0).
A ``disconnect`` fault in ``backend.sim.faults`` closes the link at its ``at_s``.

``--serial``
    Creates a pseudo-terminal pair (``pty.openpty``, raw mode via ``tty.setraw``), prints
    ``port: /dev/pts/N`` as the first line of stdout and serves it. When the host closes
    the port the emulator keeps serving: the kernel discards frames while nobody has the
    port open, and a host may open it again at any time.
``--can INTERFACE:CHANNEL``
    Serves a python-can bus (prints ``can: INTERFACE:CHANNEL`` first). python-can's
    ``virtual`` interface is in-process only, so for it use :class:`CanDaqSim` in the
    same process as the daemon (``start()``/``stop()`` run it in a thread).

It stops on SIGTERM/SIGINT, after ``--duration-s``, when it closes the link
(``--close-after-s``) or when its peer has gone, then prints one summary line.

**The peer has gone** when no command frame has arrived for ``--peer-timeout-s`` (default
5 s; 0 = never) after the first one. A host sends one command every control period, so
this is how either link tells that the daemon exited, crashed or closed the port: a
pseudo-terminal reports a closed slave only as EIO, the same as before the host first
opened it, and a CAN bus has no notion of a peer at all. A host that never commands (a
reader only) is served until another stop. Fault hooks (per-frame
probabilities, seeded by ``--fault-seed``): ``--garbage-rate``, ``--crc-error-rate``,
``--truncate-rate`` (serial only), ``--error-frame-rate`` (CAN only), ``--out-of-range-rate``
and ``--drop-rate`` (both).
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import os
import pty
import random
import signal
import sys
import threading
import tty
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import FrameType as StackFrame
from types import TracebackType
from typing import Any

from arsc_rt.config.schema import CanSection, JobConfig, JobSection, SerialSection, SimSection
from arsc_rt.errors import ConfigError
from arsc_rt.runtime.clock import Clock, MonotonicClock
from arsc_rt.sim.cutting import CuttingBench
from hal.base import HalError
from hal.protocol import HEADER_LEN, SEQ_MODULO, FrameDecoder, FrameType, encode_sample

EXIT_OK, EXIT_FAULT, EXIT_CONFIG = 0, 1, 2  # the same codes as arsc_rt.cli
DEFAULT_JOB = "configs/hil_serial.yaml"
#: A host commands every control period (150 ms in the shipped jobs): 5 s of silence is a peer gone.
DEFAULT_PEER_TIMEOUT_S = 5.0
#: Most bytes read from the pty per period (the host sends one 18-byte command per sample).
_RX_CHUNK_BYTES = 4096
_PLANT_CHANNELS = ("force_n", "position_mm")


@dataclass(frozen=True)
class PlantSpec:
    """What the emulator needs from a job: plant sections, sample rate, link sections."""

    sim: dict[str, Any]
    job: dict[str, Any]
    sample_rate_hz: float = 400.0
    noise_ref_n: float = 150.0
    serial: dict[str, Any] | None = None
    can: dict[str, Any] | None = None

    @classmethod
    def default(cls) -> "PlantSpec":
        """The default plant and links (every section at its schema default)."""
        return cls(sim=SimSection().model_dump(), job=JobSection().model_dump())

    @classmethod
    def from_job(cls, cfg: JobConfig) -> "PlantSpec":
        sim = cfg.backend.sim or SimSection()
        if sim.plant != "cutting":
            raise ConfigError(
                f"backend.sim.plant: got {sim.plant!r}; expected 'cutting' (daq-sim serves the milling bench)"
            )
        setpoint_n = abs(cfg.setpoint.value)
        return cls(
            sim=sim.model_dump(),
            job=cfg.job.model_dump(),
            sample_rate_hz=cfg.timing.sample_rate_hz,
            noise_ref_n=setpoint_n if setpoint_n > 0 else 150.0,
            serial=cfg.backend.serial.model_dump() if cfg.backend.serial else None,
            can=cfg.backend.can.model_dump() if cfg.backend.can else None,
        )

    def serial_section(self) -> SerialSection:
        return SerialSection.model_validate(self.serial or {})

    def can_section(self) -> CanSection:
        return CanSection.model_validate(self.can or {})


@dataclass(frozen=True)
class LinkFaults:
    """Deterministic link faults: per-frame probabilities, a seed, a link-close time."""

    garbage_rate: float = 0.0
    crc_error_rate: float = 0.0
    truncate_rate: float = 0.0
    out_of_range_rate: float = 0.0
    drop_rate: float = 0.0
    error_frame_rate: float = 0.0
    close_after_s: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in (
            "garbage_rate",
            "crc_error_rate",
            "truncate_rate",
            "out_of_range_rate",
            "drop_rate",
            "error_frame_rate",
        ):
            rate = getattr(self, name)
            if not 0.0 <= rate <= 1.0:
                raise ValueError(f"{name}: got {rate}; expected a probability in [0, 1]")
        if self.close_after_s is not None and self.close_after_s < 0:
            raise ValueError(f"close_after_s: got {self.close_after_s}; expected a time >= 0 s")


class DaqSim(ABC):
    """The real-time loop shared by the serial and CAN emulators.

    Subclasses set ``channels`` (names from ``force_n``, ``position_mm``) and the link hooks.

    Parameters
    ----------
    cfg:
        A validated job, or a :class:`PlantSpec`.
    faults:
        Link faults to inject (none by default).
    duration_s:
        Stop after this long (``None``: until :meth:`stop` or a signal).
    clock:
        The deadline clock: :class:`MonotonicClock` (``time.monotonic`` and ``time.sleep``
        to absolute deadlines) by default; a virtual clock runs the loop as fast as the CPU.
    peer_timeout_s:
        Stop (``"peer gone"``) when no command has arrived for this long after the first
        one (``None``: never).
    """

    channels: tuple[str, ...] = _PLANT_CHANNELS

    def __init__(
        self,
        cfg: JobConfig | PlantSpec,
        *,
        faults: LinkFaults | None = None,
        duration_s: float | None = None,
        clock: Clock | None = None,
        peer_timeout_s: float | None = None,
    ) -> None:
        self.clock = clock or MonotonicClock()
        if peer_timeout_s is not None and not peer_timeout_s > 0:
            raise ValueError(f"peer_timeout_s: got {peer_timeout_s}; expected seconds > 0 or None")
        self.peer_timeout_s = peer_timeout_s
        self._last_command_s: float | None = None
        self.spec = cfg if isinstance(cfg, PlantSpec) else PlantSpec.from_job(cfg)
        self.period_s = 1.0 / self.spec.sample_rate_hz
        self.plant = CuttingBench(
            self.spec.sim, self.spec.job, sample_period_s=self.period_s, noise_ref_n=self.spec.noise_ref_n
        )
        self.faults = faults or LinkFaults()
        self.duration_s = duration_s
        self._rng = random.Random(self.faults.seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.command_v = 0.0  # feed hold until the host commands
        #: Commands received, oldest first (bounded).
        self.commands: deque[float] = deque(maxlen=4096)
        self.commands_received = 0
        self.frames_sent = 0
        self.overruns = 0
        self.injected: Counter[str] = Counter()
        self.stop_reason = ""
        self.error: BaseException | None = None

    # -- link hooks ----------------------------------------------------------------
    @abstractmethod
    def open(self) -> None:
        """Create the link (idempotent)."""

    @abstractmethod
    def close_link(self) -> None:
        """Close the link (idempotent)."""

    @abstractmethod
    def _poll_commands(self) -> None:
        """Take every command received since the last period; set ``command_v``."""

    @abstractmethod
    def _send(self, seq: int, values: list[float]) -> None:
        """Send one sample (faults applied)."""

    def channel_values(self, force_n: float, position_mm: float) -> list[float]:
        """The sample's values in the order of the link's channels."""
        plant = {"force_n": force_n, "position_mm": position_mm}
        return [plant[c] for c in self.channels]

    # -- running -------------------------------------------------------------------
    def serve(self) -> str:
        """Run the loop in the calling thread until stopped; return why it stopped."""
        self.open()
        clock = self.clock
        start_s = clock.now()
        close_at_s = None if self.faults.close_after_s is None else start_s + self.faults.close_after_s
        end_at_s = None if self.duration_s is None else start_s + self.duration_s
        k = 0  # index of the current deadline; deadlines are start_s + k·period_s
        while not self._stop.is_set():
            now_s = clock.now()
            if close_at_s is not None and now_s >= close_at_s:
                self.close_link()
                return "closed"
            if end_at_s is not None and now_s >= end_at_s:
                return "duration"
            if self.plant.faults.disconnected(self.plant.t_s):
                self.close_link()
                return "disconnect fault"
            self._poll_commands()
            if self._peer_gone(clock.now()):
                self.close_link()
                return "peer gone"
            _, force_n, position_mm = self.plant.step(self.command_v)
            self._send(self.plant.k, self.channel_values(force_n, position_mm))
            k += 1
            late_s = clock.now() - (start_s + k * self.period_s)
            if late_s > 0:
                missed = int(late_s / self.period_s) + 1
                self.overruns += missed
                k += missed
            clock.sleep_until(start_s + k * self.period_s)
        return "stopped"

    def _peer_gone(self, now_s: float) -> bool:
        """True when the host commanded once and has been silent for ``peer_timeout_s`` since."""
        last = self._last_command_s
        return self.peer_timeout_s is not None and last is not None and now_s - last >= self.peer_timeout_s

    def _run_thread(self) -> None:
        try:
            self.stop_reason = self.serve()
        except (HalError, OSError) as err:
            self.error = err
            self.stop_reason = f"error: {err}"
            self.close_link()

    def start(self) -> "DaqSim":
        """Open the link and serve it in a daemon thread."""
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_thread, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def request_stop(self) -> None:
        """Ask the loop to stop after the current period (safe from a signal handler)."""
        self._stop.set()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop, wait for it and close the link. Safe to call any number of times."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self.close_link()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> "DaqSim":
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def stats(self) -> dict[str, int | float]:
        out: dict[str, int | float] = {
            "frames_sent": self.frames_sent,
            "commands_received": self.commands_received,
            "overruns": self.overruns,
            "t_s": self.plant.t_s,
            "position_mm": self.plant.position_mm,
        }
        out.update({f"injected_{k}": v for k, v in sorted(self.injected.items())})
        return out

    def _hit(self, rate: float, kind: str) -> bool:
        if rate > 0.0 and self._rng.random() < rate:
            self.injected[kind] += 1
            return True
        return False

    def _record_command(self, values: Sequence[float]) -> None:
        self._last_command_s = self.clock.now()
        self.command_v = float(values[0])
        self.commands.append(self.command_v)
        self.commands_received += 1


class SerialDaqSim(DaqSim):
    """The emulator behind the framed serial protocol on a pseudo-terminal.

    ``port`` (the slave path, ``/dev/pts/N``) is known once :meth:`open`/:meth:`start`
    returned. Sample frames carry ``backend.serial.channels`` (from ``force_n`` and
    ``position_mm``); their ``ref`` is the seq of the newest command applied.
    """

    def __init__(
        self,
        cfg: JobConfig | PlantSpec,
        *,
        faults: LinkFaults | None = None,
        duration_s: float | None = None,
        clock: Clock | None = None,
        peer_timeout_s: float | None = None,
    ) -> None:
        super().__init__(cfg, faults=faults, duration_s=duration_s, clock=clock, peer_timeout_s=peer_timeout_s)
        section = self.spec.serial_section()
        self.channels = tuple(section.channels)
        _check_channels(self.channels, "backend.serial.channels")
        self.value_range = section.value_range
        self.port = ""
        self._master: int | None = None
        self._lock = threading.Lock()
        self._decoder = FrameDecoder()
        self._command_seq = 0
        self._tx_pending = b""
        self.tx_dropped = 0

    def open(self) -> None:
        with self._lock:
            if self._master is not None:
                return
            master, slave = pty.openpty()
            try:
                tty.setraw(slave)
                self.port = os.ttyname(slave)
            finally:
                # The host opens the slave by name; holding it here would hide its hang-ups.
                os.close(slave)
            flags = fcntl.fcntl(master, fcntl.F_GETFL)
            fcntl.fcntl(master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
            self._master = master

    def close_link(self) -> None:
        with self._lock:
            master, self._master = self._master, None
        if master is not None:
            os.close(master)

    def _poll_commands(self) -> None:
        master = self._master
        if master is None:
            return
        data = bytearray()
        while True:
            try:
                chunk = os.read(master, _RX_CHUNK_BYTES)
            except BlockingIOError:
                break
            except OSError as err:
                if err.errno == errno.EIO:
                    break  # no host has the port open
                raise
            if not chunk:
                break
            data += chunk
        if not data:
            return
        for frame in self._decoder.feed(data):
            if frame.kind is FrameType.COMMAND:
                self._command_seq = frame.seq
                self._record_command(frame.values)

    def stats(self) -> dict[str, int | float]:
        out = super().stats()
        out["tx_dropped"] = self.tx_dropped
        rx = self._decoder.stats
        out.update(rx_frames=rx.frames, rx_crc_errors=rx.crc_errors, rx_lost_frames=rx.lost_frames)
        return out

    def _send(self, seq: int, values: list[float]) -> None:
        f = self.faults
        if self._hit(f.out_of_range_rate, "out_of_range"):
            low, high = self.value_range
            values = [high + (high - low)] + values[1:]
        frame = encode_sample(seq % SEQ_MODULO, values, ref=self._command_seq)
        if self._hit(f.drop_rate, "drop"):
            return
        if self._hit(f.crc_error_rate, "crc_error"):
            corrupt = bytearray(frame)
            corrupt[self._rng.randrange(4, len(frame) - 2)] ^= 1 << self._rng.randrange(8)
            frame = bytes(corrupt)
        if self._hit(f.truncate_rate, "truncate"):
            frame = frame[: self._rng.randrange(HEADER_LEN // 2, len(frame) - 1)]
        if self._hit(f.garbage_rate, "garbage"):
            frame = self._rng.randbytes(self._rng.randint(1, 48)) + frame
        self._write(frame)

    def _write(self, data: bytes) -> None:
        master = self._master
        if master is None:
            return
        try:
            if self._tx_pending:
                # Finish the frame a full buffer cut short, so the stream stays framed.
                n = os.write(master, self._tx_pending)
                self._tx_pending = self._tx_pending[n:]
                if self._tx_pending:
                    self.tx_dropped += 1
                    return
            n = os.write(master, data)
        except BlockingIOError:
            self.tx_dropped += 1
            return
        self._tx_pending = data[n:]
        self.frames_sent += 1


class CanDaqSim(DaqSim):
    """The emulator on a python-can bus, in a thread of the calling process.

    Parameters
    ----------
    cfg:
        A validated job, or a :class:`PlantSpec`; its ``backend.can`` section (or the
        default) gives the signal map or DBC and the channels.
    channel:
        The bus channel to serve (for ``virtual``: any name shared with the backend).
    interface:
        The python-can interface.
    """

    def __init__(
        self,
        cfg: JobConfig | PlantSpec,
        channel: str,
        *,
        interface: str = "virtual",
        faults: LinkFaults | None = None,
        duration_s: float | None = None,
        clock: Clock | None = None,
        peer_timeout_s: float | None = None,
    ) -> None:
        super().__init__(cfg, faults=faults, duration_s=duration_s, clock=clock, peer_timeout_s=peer_timeout_s)
        section = self.spec.can_section().model_copy(update={"interface": interface, "channel": channel})
        self.section = section
        self.channels = tuple(section.channels)
        _check_channels(self.channels, "backend.can.channels")
        self._peer: Any = None
        self._lock = threading.Lock()

    def open(self) -> None:
        from hal.can_bus import CanPeer

        with self._lock:
            if self._peer is None:
                self._peer = CanPeer(self.section)

    def close_link(self) -> None:
        with self._lock:
            peer, self._peer = self._peer, None
        if peer is not None:
            peer.shutdown()

    def _poll_commands(self) -> None:
        peer = self._peer
        if peer is None:
            return
        for command_v in peer.receive_commands():
            self._record_command((command_v,))

    def _send(self, seq: int, values: list[float]) -> None:
        peer = self._peer
        if peer is None:
            return
        f = self.faults
        if self._hit(f.error_frame_rate, "error_frame"):
            peer.send_error_frame()
        if self._hit(f.out_of_range_rate, "out_of_range"):
            values = [1e12] + values[1:]  # saturates at the signal's limit
        if self._hit(f.drop_rate, "drop"):
            return
        peer.send_samples(dict(zip(self.channels, values)))
        self.frames_sent += 1


def _check_channels(channels: tuple[str, ...], key: str) -> None:
    unknown = [c for c in channels if c not in _PLANT_CHANNELS]
    if unknown or not channels:
        raise ConfigError(f"{key}: got {list(channels)}; expected channels from {list(_PLANT_CHANNELS)} for daq-sim")


# -- command line ----------------------------------------------------------------------
def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"got {text!r}; expected a probability in [0, 1]") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"got {value}; expected a probability in [0, 1]")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"got {text!r}; expected seconds >= 0") from None
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"got {value}; expected seconds >= 0")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``daq-sim`` arguments to ``parser``."""
    parser.add_argument("job", nargs="?", default=DEFAULT_JOB, help=f"the job YAML file (default {DEFAULT_JOB})")
    link = parser.add_mutually_exclusive_group(required=True)
    link.add_argument(
        "--serial", action="store_true", help="serve a new pseudo-terminal; prints 'port: /dev/pts/N' first"
    )
    link.add_argument("--can", metavar="INTERFACE:CHANNEL", help="serve a python-can bus, e.g. virtual:arsc0")
    parser.add_argument(
        "--duration-s", type=_seconds, default=0.0, metavar="S", help="stop after this long (0 = until SIGTERM/SIGINT)"
    )
    parser.add_argument(
        "--peer-timeout-s",
        type=_seconds,
        default=DEFAULT_PEER_TIMEOUT_S,
        metavar="S",
        help=f"exit when no command frame has come for this long after the first one (default {DEFAULT_PEER_TIMEOUT_S:g}; 0 = never)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set timing.sample_rate_hz=200 (repeatable)",
    )
    faults = parser.add_argument_group("fault injection (per-frame probabilities)")
    for flag, what in (
        ("--garbage-rate", "random bytes before a frame (serial)"),
        ("--crc-error-rate", "one bit flipped in a frame (serial)"),
        ("--truncate-rate", "frame cut short (serial)"),
        ("--out-of-range-rate", "force value outside value_range"),
        ("--drop-rate", "frame not sent (a sequence gap)"),
        ("--error-frame-rate", "error frame before a sample (CAN)"),
    ):
        faults.add_argument(flag, type=_probability, default=0.0, metavar="P", help=what)
    faults.add_argument("--fault-seed", type=int, default=0, metavar="N", help="seed of the fault draws")
    faults.add_argument(
        "--close-after-s", type=_seconds, default=None, metavar="S", help="close the link after this long, then exit"
    )


def run(args: argparse.Namespace) -> int:
    """Run ``daq-sim``; returns the exit code. A bad job raises ConfigError (exit 2 in the CLI)."""
    from arsc_rt.config import load_job

    cfg, _ = load_job(args.job, args.overrides)
    faults = LinkFaults(
        garbage_rate=args.garbage_rate,
        crc_error_rate=args.crc_error_rate,
        truncate_rate=args.truncate_rate,
        out_of_range_rate=args.out_of_range_rate,
        drop_rate=args.drop_rate,
        error_frame_rate=args.error_frame_rate,
        close_after_s=args.close_after_s,
        seed=args.fault_seed,
    )
    duration_s = args.duration_s or None
    peer_timeout_s = args.peer_timeout_s or None
    sim: DaqSim
    try:
        if args.serial:
            sim = SerialDaqSim(cfg, faults=faults, duration_s=duration_s, peer_timeout_s=peer_timeout_s)
            sim.open()
            print(f"port: {sim.port}", flush=True)
        else:
            interface, _, channel = str(args.can).partition(":")
            if not interface or not channel:
                raise ConfigError(f"--can: got {args.can!r}; expected INTERFACE:CHANNEL, e.g. virtual:arsc0")
            sim = CanDaqSim(
                cfg, channel, interface=interface, faults=faults, duration_s=duration_s, peer_timeout_s=peer_timeout_s
            )
            sim.open()
            print(f"can: {interface}:{channel}", flush=True)
    except HalError as err:
        print(f"arsc-rt daq-sim: {err}", file=sys.stderr)
        return EXIT_FAULT
    restore = _install_stop_handlers(sim.request_stop)
    try:
        reason = sim.serve()
    except (HalError, OSError) as err:
        print(f"arsc-rt daq-sim: link failed: {err}", file=sys.stderr)
        return EXIT_FAULT
    finally:
        restore()
        sim.close_link()
    summary = " ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}" for k, v in sim.stats().items())
    print(f"daq-sim: {reason}; {summary}", flush=True)
    return EXIT_OK


def _install_stop_handlers(stop: Callable[[], None]) -> Callable[[], None]:
    """SIGTERM/SIGINT request a clean stop; returns a function restoring the old handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, frame: StackFrame | None) -> None:
        stop()

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}

    def restore() -> None:
        for sig, previous in old.items():
            signal.signal(sig, previous)

    return restore


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m arsc_rt.daqsim …``: the subcommand on its own."""
    parser = argparse.ArgumentParser(prog="arsc-rt daq-sim", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ConfigError as err:
        print(f"arsc-rt: config error: {err}", file=sys.stderr)
        return EXIT_CONFIG


if __name__ == "__main__":
    raise SystemExit(main())
