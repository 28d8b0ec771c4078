"""The backend contract, for every backend in the registry (with a live peer where needed)."""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest

from arsc_rt import backends
from arsc_rt.config.schema import CanSection, JobSection, SerialSection, SimSection
from arsc_rt.daqsim import CanDaqSim, DaqSim, PlantSpec, SerialDaqSim
from hal import Backend, BackendUnavailable, HalError, LifecycleState

PERIOD_S = 1.0 / 400.0
SAFE_V = 0.25
pytestmark = pytest.mark.timeout(30)


@dataclass
class Rig:
    """A way to build one backend, plus the emulator at the other end of its link (if any)."""

    make: Callable[[], Backend]
    peer: DaqSim | None
    safe_v: float

    def peer_commands(self, count: int, timeout_s: float = 2.0) -> list[float]:
        """The first ``count`` commands the peer received (waits at most ``timeout_s``)."""
        assert self.peer is not None
        deadline = time.monotonic() + timeout_s
        while len(self.peer.commands) < count and time.monotonic() < deadline:
            time.sleep(PERIOD_S)
        return list(self.peer.commands)


def _rig(name: str) -> Rig:
    if name == "sim":
        section = {"sim": SimSection().model_dump(), "job": JobSection().model_dump(), "noise_ref_n": 150.0}
        return Rig(lambda: backends.create_backend(name, section, sample_period_s=PERIOD_S), None, 0.0)
    if name == "robot_sim":
        section = {
            "sim": SimSection(plant="robot").model_dump(),
            "plant_period_s": 0.05,
            "amplitude_rad": 0.785,
            "frequency_hz": 1 / 12,
        }
        return Rig(lambda: backends.create_backend(name, section, sample_period_s=PERIOD_S), None, 0.0)
    if name == "serial":
        serial_sim = SerialDaqSim(PlantSpec.default()).start()
        section = SerialSection(port=serial_sim.port, safe_command_v=SAFE_V, reconnect_attempts=0).model_dump()
        return Rig(lambda: backends.create_backend(name, section, sample_period_s=PERIOD_S), serial_sim, SAFE_V)
    if name == "can":
        channel = f"contract-{uuid.uuid4().hex[:8]}"
        can_sim = CanDaqSim(PlantSpec.default(), channel).start()
        section = CanSection(channel=channel, safe_command_v=SAFE_V).model_dump()
        return Rig(lambda: backends.create_backend(name, section, sample_period_s=PERIOD_S), can_sim, SAFE_V)
    if name == "linuxcnc":
        from hal.linuxcnc import LinuxcncSection
        from tests.linuxcnc.machine import hal_session

        hal_session()  # HAL without a machine: the component alone (its watchdog wiring is tested with LinuxCNC)
        section = LinuxcncSection(
            component=f"contract{uuid.uuid4().hex[:8]}", watchdog=False, safe_command_v=SAFE_V
        ).model_dump()
        return Rig(lambda: backends.create_backend(name, section, sample_period_s=PERIOD_S), None, SAFE_V)
    raise AssertionError(f"no rig for backend {name!r}: add one when adding a backend to backends.BACKENDS")


@pytest.fixture(params=sorted(backends.BACKENDS))
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    r = _rig(request.param)
    yield r
    if r.peer is not None:
        r.peer.stop()


@pytest.fixture(scope="module", autouse=True)
def _end_hal_session() -> Iterator[None]:
    yield
    if "linuxcnc" in backends.BACKENDS:
        from tests.linuxcnc.machine import end_hal_session

        end_hal_session()  # give the one-per-host LinuxCNC lock back for the machine tests


def test_registry_covers_the_five_backends() -> None:
    assert set(backends.BACKENDS) == {"sim", "robot_sim", "can", "serial", "linuxcnc"}
    for name in backends.BACKENDS:
        assert issubclass(backends.backend_class(name), Backend)


def test_unknown_backend_is_unavailable_and_named() -> None:
    with pytest.raises(BackendUnavailable, match="'no_such_daq'"):
        backends.create_backend("no_such_daq", {}, sample_period_s=PERIOD_S)


def test_double_close_is_harmless(rig: Rig) -> None:
    backend = rig.make()
    backend.configure()
    backend.activate()
    backend.close()
    backend.close()
    assert backend.state is LifecycleState.FINALIZED
    unused = rig.make()
    unused.close()  # closing a backend that never opened is fine too
    unused.close()


def test_read_and_write_before_configure_raise(rig: Rig) -> None:
    backend = rig.make()
    with pytest.raises(HalError, match="cannot read a backend in state unconfigured"):
        backend.read()
    with pytest.raises(HalError, match="cannot write"):
        backend.write([0.0])
    backend.close()


def test_context_manager_configures_activates_and_closes(rig: Rig) -> None:
    backend = rig.make()
    with backend as active:
        assert active is backend and backend.state is LifecycleState.ACTIVE
        sample = backend.read()
        assert len(sample.values) == len(backend.channels) >= 1
        backend.write([0.5] * backend.n_commands)
    assert backend.state is LifecycleState.FINALIZED
    with pytest.raises(HalError):
        backend.read()


def test_activate_writes_the_safe_command_first(rig: Rig) -> None:
    backend = rig.make()
    backend.configure()
    assert backend.last_command is None
    backend.activate()
    assert backend.last_command == backend.safe_command() == (rig.safe_v,) * backend.n_commands
    if rig.peer is not None:
        assert rig.peer_commands(1)[0] == pytest.approx(rig.safe_v)
    backend.close()


def test_write_safe_writes_the_safe_command(rig: Rig) -> None:
    with rig.make() as backend:
        backend.write([1.5] * backend.n_commands)
        backend.write_safe()
        assert backend.last_command == backend.safe_command()
        if rig.peer is not None:
            assert rig.peer_commands(3)[:3] == pytest.approx([rig.safe_v, 1.5, rig.safe_v])


def test_non_finite_command_becomes_the_safe_command(rig: Rig) -> None:
    with rig.make() as backend:
        backend.write([math.nan] * backend.n_commands)
        assert backend.last_command == backend.safe_command()


@pytest.mark.parametrize("extra", [-1, 1])
def test_wrong_command_length_raises(rig: Rig, extra: int) -> None:
    with rig.make() as backend:
        with pytest.raises(HalError, match="expected n_commands"):
            backend.write([0.0] * (backend.n_commands + extra))


def test_stats_are_numbers(rig: Rig) -> None:
    with rig.make() as backend:
        backend.read()
        stats = backend.stats()
    assert all(isinstance(k, str) and isinstance(v, (int, float)) for k, v in stats.items())
