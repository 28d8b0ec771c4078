"""SdNotifier and WatchdogPinger against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import itertools
import os
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog
from structlog.testing import capture_logs

from arsc_rt.runtime.clock import VirtualClock
from arsc_rt.service.notify import SdNotifier, WatchdogPinger, notify_address, watchdog_interval_s

WATCHDOG_SEC = 5.0


@pytest.fixture(autouse=True)
def _default_structlog() -> Iterator[None]:
    structlog.reset_defaults()
    yield
    structlog.reset_defaults()


class Manager:
    """The service manager's end: a bound datagram socket that collects what was sent."""

    def __init__(self, sock: socket.socket, env_value: str) -> None:
        self.sock = sock
        self.env_value = env_value
        self._messages: list[bytes] = []
        sock.setblocking(False)

    def drain(self) -> None:
        """Read what is queued, as systemd would (the kernel queues only ~10 datagrams)."""
        # Local AF_UNIX datagrams are queued by the time sendto() returns: no waiting needed.
        while True:
            try:
                self._messages.append(self.sock.recv(4096))
            except BlockingIOError:
                return

    def received(self) -> list[bytes]:
        """Every message received so far (and forget them)."""
        self.drain()
        out, self._messages = self._messages, []
        return out

    def notifier(self, **env: str) -> SdNotifier:
        return SdNotifier.from_env({"NOTIFY_SOCKET": self.env_value, **env})


@pytest.fixture
def manager(tmp_path: Path) -> Iterator[Manager]:
    path = tmp_path / "notify"
    assert len(str(path)) < 100, "AF_UNIX paths are limited to 108 bytes"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    yield Manager(sock, str(path))
    sock.close()


@pytest.fixture
def abstract_manager() -> Iterator[Manager]:
    name = f"arsc-rt-test-{os.getpid()}-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    yield Manager(sock, "@" + name)
    sock.close()


# ----------------------------------------------------------------------------- messages
def test_ready_is_sent_at_most_once(manager: Manager) -> None:
    notifier = manager.notifier()
    assert notifier.enabled
    assert notifier.ready() is True
    assert notifier.ready() is False
    assert manager.received() == [b"READY=1"]


def test_watchdog_status_and_stopping(manager: Manager) -> None:
    with manager.notifier() as notifier:
        assert notifier.watchdog()
        assert notifier.status("AUTO force_n=150.2 feed_mm_min=410")
        assert notifier.stopping()
    assert manager.received() == [b"WATCHDOG=1", b"STATUS=AUTO force_n=150.2 feed_mm_min=410", b"STOPPING=1"]
    assert notifier.sent == 3


def test_send_writes_one_datagram_and_cannot_inject_assignments(manager: Manager) -> None:
    notifier = manager.notifier()
    assert notifier.send(STATUS="line one\nREADY=1", ERRNO=0, WATCHDOG=True)
    assert manager.received() == [b"STATUS=line one READY=1\nERRNO=0\nWATCHDOG=1"]


def test_send_rejects_field_names_that_are_not_protocol_keys(manager: Manager) -> None:
    notifier = manager.notifier()
    with capture_logs() as events:
        assert notifier.send(status="x") is False
    assert manager.received() == []
    assert [e["event"] for e in events] == ["sd_notify_bad_field"]
    assert events[0]["fields"] == ["status"]


def test_reload_sequence(manager: Manager) -> None:
    notifier = manager.notifier()
    notifier.ready()
    assert notifier.reloading(monotonic_usec=123456)
    assert notifier.reloaded()
    assert manager.received() == [b"READY=1", b"RELOADING=1\nMONOTONIC_USEC=123456", b"READY=1"]


def test_abstract_namespace_socket(abstract_manager: Manager) -> None:
    assert abstract_manager.env_value.startswith("@")
    notifier = abstract_manager.notifier()
    assert notifier.enabled
    assert notifier.ready()
    assert notifier.watchdog()
    assert abstract_manager.received() == [b"READY=1", b"WATCHDOG=1"]


def test_notify_address_forms() -> None:
    assert notify_address({"NOTIFY_SOCKET": "/run/systemd/notify"}) == "/run/systemd/notify"
    assert (
        notify_address({"NOTIFY_SOCKET": "@/org/freedesktop/systemd1/notify"}) == "\0/org/freedesktop/systemd1/notify"
    )
    assert notify_address({"NOTIFY_SOCKET": ""}) is None
    assert notify_address({"NOTIFY_SOCKET": "@"}) is None
    assert notify_address({"NOTIFY_SOCKET": "vsock:2:1234"}) is None
    assert notify_address({}) is None


# --------------------------------------------------------------------------- no systemd
def test_without_notify_socket_everything_is_a_no_op() -> None:
    notifier = SdNotifier.from_env({})
    assert not notifier.enabled
    assert notifier.ready() is False
    assert notifier.watchdog() is False
    assert notifier.status("idle") is False
    assert notifier.stopping() is False
    assert notifier.send(STATUS="x") is False
    assert notifier.watchdog_interval_s() is None
    assert notifier.sent == 0 and notifier.failures == 0
    notifier.close()
    notifier.close()


def test_unsupported_address_family_is_a_logged_no_op() -> None:
    with capture_logs() as events:
        notifier = SdNotifier.from_env({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not notifier.enabled
    assert notifier.ready() is False
    assert [e["event"] for e in events] == ["sd_notify_unsupported_address"]


# ------------------------------------------------------------------------ broken socket
def test_missing_socket_never_raises_and_is_logged_once(tmp_path: Path) -> None:
    notifier = SdNotifier.from_env({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    with capture_logs() as events:
        assert notifier.ready() is False
        assert notifier.watchdog() is False
        assert notifier.status("x") is False
    assert notifier.failures == 3
    failed = [e for e in events if e["event"] == "sd_notify_failed"]
    assert len(failed) == 1 and len(events) == 1
    assert failed[0]["address"] == str(tmp_path / "gone")
    assert failed[0]["log_level"] == "warning"


def test_manager_going_away_mid_run(manager: Manager) -> None:
    notifier = manager.notifier()
    assert notifier.ready()
    manager.sock.close()
    os.unlink(manager.env_value)
    with capture_logs() as events:
        for _ in range(5):
            assert notifier.watchdog() is False
    assert notifier.failures == 5
    assert [e["event"] for e in events] == ["sd_notify_failed"]


def test_closed_notifier_sends_nothing(manager: Manager) -> None:
    notifier = manager.notifier()
    notifier.close()
    assert not notifier.enabled
    assert notifier.watchdog() is False
    notifier.close()
    assert manager.received() == []


# ---------------------------------------------------------------------- watchdog interval
@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "5000000"}, 5.0),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}, 5.0),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "x"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "five"}, None),
        ({}, None),
    ],
    ids=["usec", "own-pid", "other-pid", "bad-pid", "zero", "malformed", "unset"],
)
def test_watchdog_interval_from_environment(env: dict[str, str], expected: float | None) -> None:
    assert watchdog_interval_s(env) == expected


def test_watchdog_pid_can_be_given_explicitly() -> None:
    env = {"WATCHDOG_USEC": "2500000", "WATCHDOG_PID": "4242"}
    assert watchdog_interval_s(env, pid=4242) == 2.5
    assert watchdog_interval_s(env, pid=4243) is None
    assert SdNotifier.from_env({"NOTIFY_SOCKET": "/x", **env}, pid=4242).watchdog_interval_s() == 2.5


# ------------------------------------------------------------------------ watchdog pinger
def _run(
    pinger: WatchdogPinger, clock: VirtualClock, manager: Manager, until_s: float, step_s: float = 0.0025
) -> list[float]:
    """Tick the pinger at the 400 Hz sampler rate in virtual time; return the ping times."""
    pings: list[float] = []
    while clock.now() < until_s:
        if pinger.tick(clock.now()):
            pings.append(clock.now())
            manager.drain()
        clock.advance(step_s)
    return pings


def test_pinger_pings_at_least_twice_per_watchdog_interval(manager: Manager) -> None:
    notifier = manager.notifier(WATCHDOG_USEC=str(int(WATCHDOG_SEC * 1e6)))
    pinger = WatchdogPinger.for_notifier(notifier, lambda: True, fallback_period_s=60.0)
    assert pinger.period_s == WATCHDOG_SEC / 2
    clock = VirtualClock()
    pings = _run(pinger, clock, manager, until_s=60.0)

    assert pings[0] == 0.0
    for k in range(int(60.0 / WATCHDOG_SEC)):
        start = k * WATCHDOG_SEC
        assert sum(start <= t < start + WATCHDOG_SEC for t in pings) >= 2, f"window at {start} s"
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    assert max(gaps) < WATCHDOG_SEC / 2 + 0.01
    assert manager.received() == [b"WATCHDOG=1"] * len(pings)
    assert pinger.pings == len(pings) and pinger.withheld == 0


def test_pinger_sends_nothing_while_unhealthy(manager: Manager) -> None:
    notifier = manager.notifier(WATCHDOG_USEC="5000000")
    pinger = WatchdogPinger.for_notifier(notifier, lambda: False, fallback_period_s=60.0)
    clock = VirtualClock()
    with capture_logs() as events:
        assert _run(pinger, clock, manager, until_s=30.0) == []
    assert manager.received() == []
    assert pinger.pings == 0 and pinger.withheld > 0
    assert [e["event"] for e in events] == ["watchdog_withheld"]


def test_stalled_sampler_stops_the_pings_until_it_recovers(manager: Manager) -> None:
    healthy = {"ok": True}
    notifier = manager.notifier(WATCHDOG_USEC="5000000")
    pinger = WatchdogPinger.for_notifier(notifier, lambda: healthy["ok"], fallback_period_s=60.0)
    clock = VirtualClock()
    before = _run(pinger, clock, manager, until_s=10.0)
    healthy["ok"] = False
    with capture_logs() as events:
        stalled = _run(pinger, clock, manager, until_s=20.0)
        healthy["ok"] = True
        after = _run(pinger, clock, manager, until_s=30.0)
    assert len(before) >= 4
    assert stalled == []
    # Longer than WatchdogSec without a ping: systemd would have restarted the service.
    assert after[0] - before[-1] > WATCHDOG_SEC
    # The first healthy tick pings at once.
    assert after[0] == pytest.approx(20.0, abs=0.003)
    assert [e["event"] for e in events] == ["watchdog_withheld", "watchdog_resumed"]
    assert len(manager.received()) == len(before) + len(after)


def test_health_probe_that_raises_counts_as_unhealthy(manager: Manager) -> None:
    def probe() -> bool:
        raise RuntimeError("sampler thread died")

    pinger = WatchdogPinger(manager.notifier(), probe, period_s=2.5)
    with capture_logs() as events:
        assert pinger.tick(0.0) is False
    assert manager.received() == []
    assert events[0]["event"] == "watchdog_health_failed"
    assert "sampler thread died" in events[0]["error"]


def test_late_tick_pings_once_without_a_burst(manager: Manager) -> None:
    pinger = WatchdogPinger(manager.notifier(), lambda: True, period_s=2.5)
    assert pinger.tick(0.0)
    assert not pinger.tick(2.4)
    assert pinger.tick(12.0)  # four periods late: one ping, not four
    assert not pinger.tick(14.0)
    assert pinger.tick(14.5)
    assert len(manager.received()) == 3


def test_pinger_falls_back_to_the_config_period_without_watchdog_usec() -> None:
    pinger = WatchdogPinger.for_notifier(SdNotifier.from_env({}), lambda: True, fallback_period_s=5.0)
    assert pinger.period_s == 5.0
    assert pinger.tick(0.0)  # issued (to a no-op notifier)
    assert not pinger.tick(4.9)
    assert pinger.tick(5.0)


def test_pinger_rejects_a_non_positive_period() -> None:
    with pytest.raises(ValueError, match="period_s: got 0; expected"):
        WatchdogPinger(SdNotifier.from_env({}), lambda: True, period_s=0)
