"""The hardware abstraction: one small ABC with a lifecycle, ``read()`` and ``write()``.

Modelled on python-can's ``BusABC`` and ros2_control's hardware interface:

- the public methods (``configure``, ``activate``, ``read``, ``write``, ``close`` …) are
  written once here and enforce the lifecycle; a backend implements the ``_``-prefixed
  hooks only;
- driver exceptions are translated at the boundary into :class:`HalError`;
- ``close()`` may be called any number of times, and a backend is a context manager.

A backend exposes named input ``channels`` (for example ``("force_n", "position_mm")``)
and takes a command vector of ``n_commands`` actuator values in physical units (volts).
Its :meth:`Backend.safe_command` is the feed-hold command, which the supervisor writes
on every fault.

What the machine says about the running operation (control enabled by the program, a set
point from the program, the tool in the spindle) reaches the runtime through
:meth:`Backend.operation`, read after every sample; a backend that says nothing returns
``None`` and the job's config rules.
"""

from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any


class HalError(Exception):
    """A hardware backend failed: timeout, disconnect, bus-off, protocol error."""


class HalConfigError(HalError, ValueError):
    """A backend section of the configuration is wrong; the message names the key."""


class BackendUnavailable(HalError):
    """The backend is unknown, or its driver library cannot be imported."""


def parse_section(model: Any, section: Mapping[str, Any], prefix: str) -> Any:
    """Validate a backend's config ``section`` with the pydantic ``model``.

    The error names the key (under ``prefix``, e.g. ``backend.can``), the value and what
    was expected, as :class:`HalConfigError`.
    """
    from pydantic import ValidationError

    try:
        return model.model_validate(dict(section))
    except ValidationError as err:
        first = err.errors()[0]
        key = ".".join(str(p) for p in first["loc"])
        if first["type"] == "extra_forbidden":
            known = ", ".join(model.model_fields)
            raise HalConfigError(f"{prefix}.{key}: unknown key; expected one of {known}") from None
        msg = str(first["msg"])
        raise HalConfigError(f"{prefix}.{key}: got {first.get('input')!r}; {msg[:1].lower() + msg[1:]}") from None


class LifecycleState(enum.Enum):
    """ros2_control-style lifecycle of a hardware component."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


@dataclass(frozen=True, slots=True)
class Sample:
    """One timestamped reading of every channel.

    Attributes
    ----------
    t_s:
        Time of the sample in seconds on the backend's own sample clock.
    seq:
        Sample sequence number as counted by the backend (gaps mean lost samples).
    values:
        Channel values in the order of ``Backend.channels``, in physical units.
        A channel that could not be read is ``nan``.
    """

    t_s: float
    seq: int
    values: tuple[float, ...]

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in self.values)


@dataclass(frozen=True)
class Operation:
    """What the machine says about the current operation.

    Attributes
    ----------
    enabled:
        The program enables adaptive control. While False the law is paused (its
        histories kept, bumpless re-entry) and :meth:`Backend.manual_command` is applied.
    setpoint:
        A set point from the program, in the regulated output's physical unit; it
        replaces the job's reference while not ``None``.
    tool:
        The tool in the spindle (``None``: unknown). A change is announced to the
        input task's ``on_tool_change`` subscribers.
    """

    enabled: bool = True
    setpoint: float | None = None
    tool: int | None = None


class Backend(ABC):
    """Base class of every hardware backend.

    Parameters
    ----------
    section:
        The backend's own configuration section, as a mapping.
    sample_period_s:
        The sampler's period; a simulated backend advances its plant by this much
        per ``read()``.
    """

    #: Names of the input channels, in the order of ``Sample.values``.
    channels: tuple[str, ...] = ()
    #: Number of actuator commands taken by ``write``.
    n_commands: int = 1
    #: The key of the backend's own section under ``backend:`` in a job file (``None``: its
    #: registry name). Two backends may share one (the simulated bench and robot: ``sim``).
    config_key: str | None = None
    #: True when the host ends the daemon with SIGTERM as a normal stop (a machine
    #: controller's shutdown, say): SIGTERM of the process, or of a sampler process, is
    #: then an orderly stop rather than a fault.
    stopped_by_host_sigterm: bool = False

    def __init__(self, section: Mapping[str, Any], *, sample_period_s: float) -> None:
        if not sample_period_s > 0:
            raise HalConfigError(f"sample_period_s: got {sample_period_s!r}; expected a positive number of seconds")
        self.section = dict(section)
        self.sample_period_s = float(sample_period_s)
        self._state = LifecycleState.UNCONFIGURED
        self._last_command: tuple[float, ...] | None = None

    # -- lifecycle -------------------------------------------------------------
    @property
    def state(self) -> LifecycleState:
        return self._state

    @property
    def last_command(self) -> tuple[float, ...] | None:
        """The last command written (``None`` before the first write)."""
        return self._last_command

    def configure(self) -> None:
        """UNCONFIGURED → INACTIVE: open the port or bus, check the configuration."""
        self._require(LifecycleState.UNCONFIGURED, "configure")
        self._configure()
        self._state = LifecycleState.INACTIVE

    def activate(self) -> None:
        """INACTIVE → ACTIVE: start streaming; the safe command is written first."""
        self._require(LifecycleState.INACTIVE, "activate")
        self._activate()
        self._state = LifecycleState.ACTIVE
        self.write_safe()

    def deactivate(self) -> None:
        """ACTIVE → INACTIVE: write the safe command, stop streaming."""
        if self._state is not LifecycleState.ACTIVE:
            return
        try:
            self.write_safe()
        finally:
            self._deactivate()
            self._state = LifecycleState.INACTIVE

    def close(self) -> None:
        """Any state → FINALIZED. Safe to call any number of times."""
        if self._state is LifecycleState.FINALIZED:
            return
        try:
            if self._state is LifecycleState.ACTIVE:
                try:
                    self.deactivate()
                except HalError:
                    pass  # the link is already gone; closing must still release it
        finally:
            self._state = LifecycleState.FINALIZED
            self._close()

    def __enter__(self) -> "Backend":
        if self._state is LifecycleState.UNCONFIGURED:
            self.configure()
        if self._state is LifecycleState.INACTIVE:
            self.activate()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- I/O -------------------------------------------------------------------
    def read(self) -> Sample:
        """Read one sample of every channel. Raises :class:`HalError` on failure."""
        self._require(LifecycleState.ACTIVE, "read")
        return self._read()

    def write(self, command: Sequence[float]) -> None:
        """Write one actuator command vector (physical units)."""
        self._require(LifecycleState.ACTIVE, "write")
        values = tuple(float(v) for v in command)
        if len(values) != self.n_commands:
            raise HalError(f"command has {len(values)} values; expected n_commands={self.n_commands}")
        if not all(math.isfinite(v) for v in values):
            # A non-finite command never reaches an actuator: feed hold instead.
            values = self.safe_command()
        self._write(values)
        self._last_command = values

    def safe_command(self) -> tuple[float, ...]:
        """The feed-hold command (zero drive voltage unless the section says otherwise)."""
        safe = self.section.get("safe_command_v", 0.0)
        if isinstance(safe, (int, float)):
            return (float(safe),) * self.n_commands
        return tuple(float(v) for v in safe)

    @classmethod
    def config_model(cls) -> type[Any] | None:
        """The pydantic model of the backend's own config section (``None``: a free mapping).

        The job schema validates the section with it, so a bad key is named when the job is
        loaded; the backend parses its section again with :func:`parse_section`.
        """
        return None

    @classmethod
    def section_for_job(cls, own: Mapping[str, Any], job: Mapping[str, Any]) -> dict[str, Any]:
        """The section handed to the constructor, from the backend's own section and the whole job.

        Both are plain mappings (``own`` as validated by :meth:`config_model`). A real
        backend needs its own section only (the default); a simulated one also takes what
        it simulates from the job.
        """
        return dict(own)

    @classmethod
    def section_channels(cls, own: Mapping[str, Any]) -> tuple[str, ...]:
        """The input channels a backend built from section ``own`` provides (checked at load).

        Default: the class's fixed ``channels``, else the section's ``channels`` list (a
        network backend is told its channels by its section).
        """
        return tuple(cls.channels) or tuple(own.get("channels") or ())

    @classmethod
    def check_job(cls, own: Mapping[str, Any], job: Mapping[str, Any]) -> None:
        """Cross-checks of the backend's section against the job; raise :class:`HalConfigError`."""
        return None

    #: What a field of the backend's own section expects, in words, for the one-line error of
    #: a field validator: (field, expectation) pairs.
    config_hints: tuple[tuple[str, str], ...] = ()
    #: Keys of the backend's own section that ``--set backend.KEY=…`` may abbreviate.
    section_aliases: tuple[str, ...] = ()
    #: ``configure()`` touches no hardware (a simulated backend): the pre-flight check of a
    #: job configures it, so a section it cannot be built from is refused before the run.
    offline_configure: bool = False

    # -- optional capabilities (defaults: a plain hardware backend) -------------------
    def take_passed_over(self) -> list[Sample]:
        """Samples the last ``read()`` decoded before the one it returned, oldest first (none)."""
        return []

    def process_problem(self) -> str | None:
        """Why this backend cannot be driven from a separate sampler process (None: it can)."""
        return None

    def finished(self) -> bool:
        """True when the machine has finished the job's path (a simulated path's end)."""
        return False

    def truth(self) -> dict[str, float]:
        """True plant values for records and tests; a real machine knows none."""
        return {}

    def manual_command(self) -> tuple[float, ...]:
        """The command applied while the operation is disabled (default: the safe command)."""
        return self.safe_command()

    def operation(self) -> Operation | None:
        """The newest :class:`Operation` the machine reported; ``None``: it says nothing."""
        return None

    def write_safe(self) -> None:
        """Write the feed-hold command; allowed in any non-finalized configured state."""
        if self._state is LifecycleState.ACTIVE:
            values = self.safe_command()
            self._write(values)
            self._last_command = values

    def stats(self) -> dict[str, float | int]:
        """Backend counters for the run summary (CRC errors, lost frames, …)."""
        return {}

    # -- hooks -----------------------------------------------------------------
    @abstractmethod
    def _configure(self) -> None: ...

    def _activate(self) -> None:
        return None

    def _deactivate(self) -> None:
        return None

    @abstractmethod
    def _read(self) -> Sample: ...

    @abstractmethod
    def _write(self, command: tuple[float, ...]) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    def _require(self, state: LifecycleState, action: str) -> None:
        if self._state is not state:
            raise HalError(f"cannot {action} a backend in state {self._state.value}; expected {state.value}")


class StreamingBackend(Backend):
    """A backend fed by a stream of frames (serial, CAN) rather than sampled on demand.

    ``read()`` returns the newest sample; the older ones a late read decoded on the way are
    kept for :meth:`take_passed_over`, so the sampler still checks and measures every sample
    (the hard force limit sees each one, and the tooth phase stays on the DAQ's clock).
    """

    def __init__(self, section: Mapping[str, Any], *, sample_period_s: float) -> None:
        super().__init__(section, sample_period_s=sample_period_s)
        self._passed: list[Sample] = []
        self._passed_over = 0  # samples handed out by take_passed_over

    def take_passed_over(self) -> list[Sample]:
        """The samples the last ``read()`` decoded before the one it returned, oldest first.

        Each is handed out once: the list is emptied.
        """
        out, self._passed = self._passed, []
        self._passed_over += len(out)
        return out
