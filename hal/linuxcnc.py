"""LinuxCNC backend (``linuxcnc``): arsc-rt as a userspace HAL component on ``motion.adaptive-feed``.

The daemon runs inside a LinuxCNC machine, started by its HAL file (``loadusr -Wn arsc
arsc-rt run JOB``, see ``configs/linuxcnc/arsc.hal``). ``configure()`` creates the HAL
component ``backend.linuxcnc.component`` (default ``arsc``) with these pins and marks it ready:

====================  =====  ===  ======================================================
pin                   type   dir  meaning
====================  =====  ===  ======================================================
``force``             float  in   the cutting force (× ``force_scale_n`` = N), e.g. a DAQ
``feed``              float  in   ``motion.current-vel``, machine units/s
``position``          float  in   the position along the cut, e.g. ``joint.0.pos-fb``
``enable``            bit    in   control on for this operation (M62–M65 on a
                                  ``motion.digital-out-NN``)
``setpoint``          float  in   the force set point in N from the program (M67/M68 on a
                                  ``motion.analog-out-NN``); <= 0 = the job's own
``adaptive-feed``     float  out  the command, clamped to [0, 1]; net it (through the
                                  watchdog fallback) to ``motion.adaptive-feed``
``feed-hold``         bit    out  the daemon holds the feed (adaptive-feed 0)
``fault``             bit    out  the hold came from a fault while running
``heartbeat``         bit    out  toggled on every sample, for LinuxCNC's ``watchdog``
``active``            bit    out  the daemon is sampling; its rising edge arms the watchdog
``watchdog-ok``       bit    in   the watchdog's ``ok-out``: the heartbeat reached HAL
====================  =====  ===  ======================================================

Arming: LinuxCNC's ``watchdog`` starts monitoring on a rising edge of its ``enable-in``, seen
by its servo-thread function; the daemon may become ready before the threads run, so it pulses
``active`` with the heartbeat until ``watchdog-ok`` comes up (within ``arm_timeout_s``), then
holds it high. A later drop of ``watchdog-ok`` means the heartbeat missed the timeout (the
daemon stalled) and HAL held the feed: with ``watchdog_trip: rearm`` the daemon, running again,
logs it, counts it (``watchdog_trips`` in :meth:`stats`) and re-arms; with ``fault``, ``read()``
raises :class:`HalError`.

Channels: ``force_n``, ``position_mm`` and ``feed_mm_min`` (from ``feed`` × ``units_mm`` × 60).
The command is the adaptive-feed fraction itself: in the job, ``actuator.min_v: 0``,
``actuator.max_v: 1`` and ``actuator.feed_per_volt_mm_min`` = the programmed F (FMAX). The safe
command is adaptive-feed 0. While ``enable`` is low the operation is off and
:meth:`manual_command` is ``manual_adaptive_feed`` (1: the programmed F).

Reading samples the pins at once (a HAL pin always holds its newest value); ``Sample.seq`` is
counted on the monotonic clock in sample periods since activation, so a late read leaves a
gap instead of shifting the tooth phase. Each write records the time since the read it
follows (the latency from the force sample to the adaptive-feed pin), summarized in
:meth:`stats`.

LinuxCNC's Python module ``hal`` is a thin wrapper over its C extension ``_hal`` and lives in
Debian's dist-packages, built for CPython 3.11. Our own top-level package is also called
``hal``, so ``import hal`` cannot reach LinuxCNC's: :func:`linuxcnc_hal` loads the extension
``_hal`` from its file in ``python_dir`` under its own name instead (no path is added to
``sys.path``, so nothing of ours is shadowed).
"""

from __future__ import annotations

import glob
import importlib.machinery
import importlib.util
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping
from types import ModuleType
from typing import Annotated, Any, Literal

import structlog
from pydantic import Field

from hal.base import Backend, BackendUnavailable, HalError, LifecycleState, Operation, Sample
from hal.base import parse_section as base_parse_section
from hal.config import FEED_STOP_V, NonNegFloat, PositiveFloat, Range, Strict

log = structlog.get_logger(__name__)

DEFAULT_PYTHON_DIR = "/usr/lib/python3/dist-packages"

#: The component's pins: name -> (HAL type, direction), as in the table above.
PINS: dict[str, tuple[str, str]] = {
    "force": ("FLOAT", "IN"),
    "feed": ("FLOAT", "IN"),
    "position": ("FLOAT", "IN"),
    "enable": ("BIT", "IN"),
    "setpoint": ("FLOAT", "IN"),
    "watchdog-ok": ("BIT", "IN"),
    "adaptive-feed": ("FLOAT", "OUT"),
    "feed-hold": ("BIT", "OUT"),
    "fault": ("BIT", "OUT"),
    "heartbeat": ("BIT", "OUT"),
    "active": ("BIT", "OUT"),
}

#: At most this many write latencies are kept for the summary (about 1 h of control periods).
_MAX_LATENCIES = 1 << 15


class LinuxcncSection(Strict):
    """A LinuxCNC machine: arsc-rt as the userspace HAL component ``component`` (see this module)."""

    #: The HAL component's name (its pins are ``<component>.force`` …).
    component: str = Field(default="arsc", pattern=r"^[a-zA-Z][a-zA-Z0-9_-]{0,40}$")
    #: Newtons per unit of the force pin (1 for a force component that writes newtons).
    force_scale_n: PositiveFloat = 1.0
    #: Millimetres per machine unit (1 for a metric machine, 25.4 for inches).
    units_mm: PositiveFloat = 1.0
    #: The adaptive-feed written while the program has switched control off (enable pin low):
    #: 1 runs the programmed F.
    manual_adaptive_feed: Annotated[float, Field(ge=0.0, le=1.0)] = 1.0
    #: Read the set point pin (M67/M68 on motion.analog-out-NN); a value <= 0 there means
    #: "the job's set point".
    setpoint_pin: bool = True
    #: If > 0: activation waits up to this long for the enable pin (the program's M62/M64), the
    #: heartbeat running and adaptive-feed 0, so sampling starts with the operation.
    wait_for_enable_s: NonNegFloat = 0.0
    #: The HAL file arms LinuxCNC's watchdog on the heartbeat and nets watchdog.ok-out to the
    #: component's watchdog-ok pin: arm it at start and fault when it drops.
    watchdog: bool = True
    #: SCHED_FIFO priority of the thread that activates the backend (it beats the heartbeat
    #: until sampling starts, and samples in a learning cut); 0 = leave it; ignored if not permitted.
    sched_fifo_priority: Annotated[int, Field(ge=0, le=99)] = 70
    #: After the watchdog tripped (the daemon stalled past its timeout, HAL held the feed):
    #: re-arm it and go on, or fault the run.
    watchdog_trip: Literal["rearm", "fault"] = "rearm"
    #: Seconds after activation within which the watchdog must report ok.
    arm_timeout_s: PositiveFloat = 2.0
    #: The folder holding LinuxCNC's Python extension ``_hal`` (Debian's python3 dist-packages).
    python_dir: str = DEFAULT_PYTHON_DIR
    channels: list[str] = Field(default_factory=lambda: ["force_n", "position_mm", "feed_mm_min"])
    #: Physical range of each channel (values outside are rejected and counted).
    value_range: Range = (-1e6, 1e6)
    #: The feed-hold command, adaptive-feed 0 (see FEED_STOP_V); any other value is refused.
    safe_command_v: float = FEED_STOP_V


def parse_section(section: Mapping[str, Any]) -> LinuxcncSection:
    """Validate a ``backend.linuxcnc`` mapping; errors name the key and the value."""
    return base_parse_section(LinuxcncSection, section, "backend.linuxcnc")


def linuxcnc_hal(python_dir: str = DEFAULT_PYTHON_DIR) -> ModuleType:
    """LinuxCNC's HAL extension ``_hal``, loaded from its file in ``python_dir``.

    Raises :class:`BackendUnavailable` if no ``_hal`` built for this interpreter is there.
    """
    loaded = sys.modules.get("_hal")
    if loaded is not None:
        return loaded
    suffixes = importlib.machinery.EXTENSION_SUFFIXES
    paths = [p for sfx in suffixes for p in glob.glob(os.path.join(glob.escape(python_dir), "_hal" + sfx))]
    if not paths:
        found = sorted(os.path.basename(p) for p in glob.glob(os.path.join(glob.escape(python_dir), "_hal*")))
        raise BackendUnavailable(
            f"backend.linuxcnc.python_dir: no LinuxCNC _hal extension for this Python "
            f"({sys.version_info.major}.{sys.version_info.minor}, suffixes {suffixes[0]}) in {python_dir!r}"
            f"{'; found ' + ', '.join(found) if found else ''}; install linuxcnc-uspace and run arsc-rt "
            f"under the CPython it was built for"
        )
    spec = importlib.util.spec_from_file_location("_hal", paths[0])
    assert spec is not None and spec.loader is not None
    # Initializing the extension sets SIGTERM (and SIGINT) to raise KeyboardInterrupt; the
    # daemon's own handlers (SIGTERM = an orderly stop) are put back.
    main = threading.current_thread() is threading.main_thread()
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)} if main else {}
    try:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except ImportError as err:
        raise BackendUnavailable(f"backend.linuxcnc: cannot load {paths[0]} ({err})") from err
    finally:
        for sig, handler in saved.items():
            if handler is not None:
                signal.signal(sig, handler)
    sys.modules["_hal"] = module
    return module


class LinuxcncBackend(Backend):
    """The userspace HAL component between a LinuxCNC machine's pins and the sampler."""

    n_commands = 1
    #: LinuxCNC ends its userspace components with SIGTERM when it shuts down: a normal stop.
    stopped_by_host_sigterm = True
    config_hints = (("value_range", "[low, high] with low < high"),)

    @classmethod
    def config_model(cls) -> type[LinuxcncSection]:
        return LinuxcncSection

    def __init__(self, section: Mapping[str, Any], *, sample_period_s: float) -> None:
        super().__init__(section, sample_period_s=sample_period_s)
        self.config = parse_section(self.section)
        self.channels = tuple(self.config.channels)
        if len(self.channels) != 3:
            raise HalError(
                f"backend.linuxcnc.channels: got {list(self.channels)}; expected three names "
                f"(force, position, feed), e.g. [force_n, position_mm, feed_mm_min]"
            )
        self._hal: ModuleType | None = None
        self._comp: Any = None
        self._t0_ns = 0
        self._seq = -1
        self._beat = False
        self._read_ns = 0
        self._latencies_ns: list[int] = []
        self._commanded = False
        self._late_samples = 0
        self._reads = 0
        self._armed = False
        self._arm_deadline = 0.0
        self._trips = 0
        self._operation = Operation(enabled=False)
        self._raised_tid: int | None = None
        self._raised_from: tuple[int, int] | None = None

    # -- lifecycle hooks ---------------------------------------------------------
    def _configure(self) -> None:
        self._hal = hal = linuxcnc_hal(self.config.python_dir)
        name = self.config.component
        try:
            comp = hal.component(name)
        except Exception as err:  # _hal raises RuntimeError (no HAL running, name taken)
            raise HalError(
                f"backend.linuxcnc: cannot create HAL component {name!r} ({err}); "
                f"expected a running LinuxCNC (arsc-rt is started by its HAL file with loadusr -Wn {name})"
            ) from err
        for pin, (kind, direction) in PINS.items():
            comp.newpin(pin, getattr(hal, f"HAL_{kind}"), getattr(hal, f"HAL_{direction}"))
        comp["feed-hold"] = True
        comp.ready()
        self._comp = comp

    def _activate(self) -> None:
        self._raise_priority()
        self._seq = -1
        self._commanded = False
        self._armed = False
        self._arm_deadline = time.monotonic() + self.config.arm_timeout_s
        wait_s = self.config.wait_for_enable_s
        if wait_s > 0:
            self._wait_for_enable(wait_s)

    def _raise_priority(self) -> None:
        """SCHED_FIFO for the thread that activates (and, in a learning cut, samples): its heartbeat
        must not miss the watchdog's timeout while the host is busy. Not permitted: left as is."""
        prio = self.config.sched_fifo_priority
        if prio <= 0 or self._raised_tid is not None:
            return
        try:
            before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            if before[0] in (os.SCHED_FIFO, os.SCHED_RR) and before[1] >= prio:
                return  # already realtime at least as high (the runtime's sampler thread): never lowered
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError):
            return
        self._raised_tid, self._raised_from = threading.get_native_id(), before

    def _restore_priority(self) -> None:
        """Another thread samples (the runtime's sampler thread, with its own priority): the
        activating thread goes back to its former scheduling."""
        tid, before = self._raised_tid, self._raised_from
        self._raised_tid = self._raised_from = None
        if tid is None or before is None:
            return
        try:
            os.sched_setscheduler(tid, before[0], os.sched_param(before[1]))
        except OSError:
            pass  # the thread has ended

    def _wait_for_enable(self, wait_s: float) -> None:
        """Heartbeat on, adaptive-feed 0, until the program raises the enable pin."""
        comp = self._live()
        comp["adaptive-feed"] = 0.0
        end = time.monotonic() + wait_s
        while not comp["enable"]:
            if time.monotonic() > end:
                raise HalError(
                    f"backend.linuxcnc.wait_for_enable_s: the enable pin {self.config.component}.enable stayed "
                    f"low for {wait_s:g} s; expected the program to switch control on (M62/M64)"
                )
            self._beat_once(comp)
            time.sleep(self.sample_period_s)

    def _beat_once(self, comp: Any) -> None:
        """Toggle the heartbeat; arm the watchdog (pulse ``active``) until it reports ok."""
        self._beat = not self._beat
        comp["heartbeat"] = self._beat
        if not self.config.watchdog:
            comp["active"] = True
            return
        ok = bool(comp["watchdog-ok"])
        if self._armed:
            if ok:
                return
            if self.config.watchdog_trip == "fault":
                raise HalError(
                    f"backend.linuxcnc: LinuxCNC's watchdog dropped {self.config.component}.watchdog-ok (the "
                    f"heartbeat missed its timeout: the daemon stalled); HAL holds the feed"
                )
            # The daemon stalled past the timeout and HAL held the feed; it runs again: re-arm.
            self._armed = False
            self._trips += 1
            self._arm_deadline = time.monotonic() + self.config.arm_timeout_s
            log.warning(
                "linuxcnc_watchdog_tripped",
                trips=self._trips,
                sample=self._seq,
                note="the heartbeat missed the watchdog timeout; HAL held the feed; re-arming",
            )
        if ok and comp["active"]:
            self._armed = True
            return
        if time.monotonic() > self._arm_deadline:
            raise HalError(
                f"backend.linuxcnc.arm_timeout_s: {self.config.component}.watchdog-ok stayed low for "
                f"{self.config.arm_timeout_s:g} s; expected watchdog.ok-out netted to it and the watchdog's "
                f"functions in the servo thread (see configs/linuxcnc/arsc.hal)"
            )
        comp["active"] = not comp["active"]  # a rising edge every other beat

    def _deactivate(self) -> None:
        comp = self._live()
        comp["active"] = False
        comp["fault"] = False

    def _close(self) -> None:
        comp, self._comp = self._comp, None
        if comp is not None:
            try:
                comp["active"] = False
                comp["adaptive-feed"] = 0.0
                comp.exit()
            except Exception:
                pass  # HAL is already gone (LinuxCNC shut down first)

    # -- I/O hooks ---------------------------------------------------------------
    def _read(self) -> Sample:
        comp = self._live()
        if self._raised_tid is not None and self._raised_tid != threading.get_native_id():
            self._restore_priority()
        period_ns = self.sample_period_s * 1e9
        now = time.monotonic_ns()
        if self._seq < 0:
            self._t0_ns, seq = now, 0
        else:
            # Like a DAQ, a sample is there once per period: a caller that reads faster (the
            # learning cut's loop) waits for it; one that reads on its own deadlines never does.
            due = self._t0_ns + (self._seq + 1) * period_ns
            if due - now > period_ns / 2:
                time.sleep((due - now) / 1e9)
                now = time.monotonic_ns()
            seq = max(self._seq + 1, round((now - self._t0_ns) / period_ns))
            self._late_samples += seq - self._seq - 1
        self._seq = seq
        cfg = self.config
        try:
            force = float(comp["force"]) * cfg.force_scale_n
            position = float(comp["position"]) * cfg.units_mm
            feed = float(comp["feed"]) * cfg.units_mm * 60.0
            enabled = bool(comp["enable"])
            setpoint = float(comp["setpoint"]) if cfg.setpoint_pin else 0.0
            self._beat_once(comp)
        except HalError:
            raise
        except Exception as err:
            raise HalError(f"backend.linuxcnc: HAL pin access failed ({err})") from err
        low, high = cfg.value_range
        values = tuple(v if low <= v <= high else math.nan for v in (force, position, feed))
        op = self._operation
        sp = setpoint if math.isfinite(setpoint) and setpoint > 0 else None
        if op.enabled != enabled or op.setpoint != sp:
            self._operation = Operation(enabled=enabled, setpoint=sp)
        self._read_ns = time.perf_counter_ns()
        self._reads += 1
        return Sample(seq * self.sample_period_s, seq, values)

    def _write(self, command: tuple[float, ...]) -> None:
        comp = self._live()
        value = min(max(command[0], 0.0), 1.0)
        safe = value == self.safe_command()[0]
        try:
            comp["adaptive-feed"] = value
            comp["feed-hold"] = safe
            if not safe:
                self._commanded = True
                comp["fault"] = False
            elif self._commanded and self.state is LifecycleState.ACTIVE:
                comp["fault"] = True
        except Exception as err:
            raise HalError(f"backend.linuxcnc: HAL pin access failed ({err})") from err
        if self._read_ns and len(self._latencies_ns) < _MAX_LATENCIES:
            self._latencies_ns.append(time.perf_counter_ns() - self._read_ns)

    # -- the operation ---------------------------------------------------------------
    def operation(self) -> Operation:
        """The enable and set point pins as of the newest sample (a set point <= 0 = the job's own)."""
        return self._operation

    def manual_command(self) -> tuple[float, ...]:
        """While the program has control off: ``manual_adaptive_feed`` (1 = the programmed F)."""
        return (float(self.config.manual_adaptive_feed),)

    def stats(self) -> dict[str, float | int]:
        lat = sorted(self._latencies_ns)
        out: dict[str, float | int] = {
            "reads": self._reads,
            "late_samples": self._late_samples,
            "watchdog_trips": self._trips,
            "writes_timed": len(lat),
        }
        if lat:
            out["write_latency_p50_us"] = lat[len(lat) // 2] / 1e3
            out["write_latency_p99_us"] = lat[min(len(lat) - 1, int(0.99 * len(lat)))] / 1e3
            out["write_latency_max_us"] = lat[-1] / 1e3
        return out

    def _live(self) -> Any:
        if self._comp is None:
            raise HalError("backend.linuxcnc: the HAL component is not open")
        return self._comp
