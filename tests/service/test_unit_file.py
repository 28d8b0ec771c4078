"""systemd/arsc-rt@.service: the required directives, systemd-analyze verify, and install.sh.

About ``systemd-analyze verify``: besides syntax and unknown directives, it checks that every
``Exec*=`` binary exists and is executable. ``/opt/arsc-rt/.venv/bin/arsc-rt`` exists only
after ``systemd/install.sh``, so the test verifies a copy (named ``arsc-rt@test.service``, an
instance of the template) whose ExecStart binary is a stub script in ``tmp_path``; nothing
else is changed. Every message that remains is then a real problem and fails the test, which
is stricter than filtering the output for "missing binary" lines. The User= account need not
exist: verify does not resolve it. The test skips, with the reason, when ``systemd-analyze``
is absent or cannot run here at all.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "arsc-rt@.service"
INSTALL = REPO / "systemd" / "install.sh"
BINARY = "/opt/arsc-rt/.venv/bin/arsc-rt"


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """Sections → key → values (a key may repeat, e.g. DeviceAllow=); comments and continuations handled."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for raw in text.splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"directive outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not a key=value line: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT.read_text(encoding="utf-8"))


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit.get(section, {}).get(key)
    assert values, f"[{section}] {key}= is missing"
    assert len(values) == 1, f"[{section}] {key}= is set {len(values)} times"
    return values[0]


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        ("Type", "notify"),
        ("NotifyAccess", "main"),
        ("WatchdogSec", "5"),
        ("Restart", "on-failure"),
        ("ExecStart", f"{BINARY} run /etc/arsc-rt/%i.yaml --log json"),
        ("ExecReload", "/bin/kill -HUP $MAINPID"),
        ("KillSignal", "SIGTERM"),
        ("CPUSchedulingPolicy", "fifo"),
        ("LimitMEMLOCK", "infinity"),
        ("NoNewPrivileges", "yes"),
        ("ProtectSystem", "strict"),
        ("ReadWritePaths", "/var/lib/arsc-rt"),
        ("StateDirectory", "arsc-rt"),
        ("PrivateTmp", "yes"),
        ("ProtectHome", "yes"),
        ("User", "arsc-rt"),
        ("Group", "arsc-rt"),
        ("WorkingDirectory", "/var/lib/arsc-rt"),
    ],
)
def test_required_directive(unit: dict[str, dict[str, list[str]]], key: str, expected: str) -> None:
    assert one(unit, "Service", key) == expected


def test_timing_directives_are_positive(unit: dict[str, dict[str, list[str]]]) -> None:
    for key in ("RestartSec", "TimeoutStopSec", "TimeoutStartSec", "WatchdogSec"):
        assert float(one(unit, "Service", key)) > 0, key


def test_realtime_directives(unit: dict[str, dict[str, list[str]]]) -> None:
    priority = int(one(unit, "Service", "CPUSchedulingPriority"))
    limit = int(one(unit, "Service", "LimitRTPRIO"))
    assert 1 <= priority <= limit <= 99
    # SCHED_FIFO up to RLIMIT_RTPRIO and mlockall up to RLIMIT_MEMLOCK need no capability
    # (sched(7), mlock(2)): the limits replace CAP_SYS_NICE and CAP_IPC_LOCK.
    assert one(unit, "Service", "LimitMEMLOCK") == "infinity"
    assert one(unit, "Service", "CapabilityBoundingSet") == ""
    assert "AmbientCapabilities" not in unit["Service"]
    # RestrictRealtime=yes would forbid the SCHED_FIFO the service exists for.
    assert unit["Service"].get("RestrictRealtime", ["no"]) == ["no"]


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        ("SystemCallFilter", "@system-service"),
        ("SystemCallErrorNumber", "EPERM"),
        ("RemoveIPC", "yes"),
        ("ProcSubset", "pid"),
        ("PrivateMounts", "yes"),
        ("IPAddressDeny", "any"),
        ("KillMode", "mixed"),  # only the main process gets SIGTERM: a SIGTERM to the sampler alone is a fault
    ],
)
def test_hardening_directive(unit: dict[str, dict[str, list[str]]], key: str, expected: str) -> None:
    assert one(unit, "Service", key) == expected


def test_the_syscall_filter_keeps_what_the_realtime_settings_call() -> None:
    """@system-service must allow sched_setscheduler, sched_setaffinity and mlockall."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed")
    groups = {}
    for name in ("@resources", "@memlock"):
        out = subprocess.run(["systemd-analyze", "syscall-filter", name], capture_output=True, text=True).stdout
        groups[name] = set(out.split())
    listing = subprocess.run(
        ["systemd-analyze", "syscall-filter", "@system-service"], capture_output=True, text=True
    ).stdout.split()
    assert "@resources" in listing and "@memlock" in listing
    assert {"sched_setscheduler", "sched_setaffinity"} <= groups["@resources"]
    assert "mlockall" in groups["@memlock"]


def test_systemd_analyze_security_exposure_is_low() -> None:
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed")
    proc = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(UNIT)], capture_output=True, text=True)
    match = re.search(r"Overall exposure level for \S+: ([0-9.]+)", proc.stdout)
    if match is None:
        pytest.skip(f"this systemd-analyze has no offline security check: {proc.stderr.strip()[:200]}")
    print(f"\nFIGURES systemd-analyze security: {match.group(1)}")
    assert float(match.group(1)) <= 2.0


def test_reference_priorities_fit_under_limit_rtprio(unit: dict[str, dict[str, list[str]]]) -> None:
    limit = int(one(unit, "Service", "LimitRTPRIO"))
    realtime = yaml.safe_load((REPO / "configs" / "reference.yaml").read_text())["timing"]["realtime"]
    for key in ("sampler_priority", "estimator_priority", "gain_priority"):
        assert realtime[key] <= limit, key


def test_serial_ports_are_reachable(unit: dict[str, dict[str, list[str]]]) -> None:
    assert "dialout" in one(unit, "Service", "SupplementaryGroups").split()
    assert one(unit, "Service", "DevicePolicy") == "closed"
    allowed = unit["Service"].get("DeviceAllow", [])
    assert any(re.match(r"(char-tty\w*|/dev/tty\S*)\s+rw?", rule) for rule in allowed), allowed
    assert "PrivateDevices" not in unit["Service"]


def test_template_and_install_section(unit: dict[str, dict[str, list[str]]]) -> None:
    assert "%i" in one(unit, "Unit", "Description")
    assert one(unit, "Unit", "AssertPathExists") == "/etc/arsc-rt/%i.yaml"
    assert one(unit, "Install", "WantedBy") == "multi-user.target"
    # Exit status 2 (config error) must not be retried forever.
    # 2: config error, 3: a fault that ended in feed hold; neither may restart cutting unattended.
    assert one(unit, "Service", "RestartPreventExitStatus").split() == ["2", "3"]


def _verify(unit_path: Path) -> tuple[int, list[str]]:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed")
    try:
        proc = subprocess.run(
            [tool, "verify", "--man=no", str(unit_path)], check=False, capture_output=True, text=True, timeout=60
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"systemd-analyze cannot run here: {err}")
    lines = [line for line in (proc.stdout + proc.stderr).splitlines() if line.strip()]
    ours = [line for line in lines if unit_path.name in line]
    if proc.returncode != 0 and not ours:
        pytest.skip(f"systemd-analyze verify cannot run here (exit {proc.returncode}): {' | '.join(lines)[:300]}")
    return proc.returncode, ours


def _copy_for_verify(tmp_path: Path, name: str, text: str | None = None) -> Path:
    stub = tmp_path / "arsc-rt"
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    source = UNIT.read_text(encoding="utf-8") if text is None else text
    assert source.count(BINARY) == 1
    path = tmp_path / name
    path.write_text(source.replace(BINARY, str(stub)))
    return path


def test_systemd_analyze_verify(tmp_path: Path) -> None:
    code, problems = _verify(_copy_for_verify(tmp_path, "arsc-rt@test.service"))
    assert problems == []
    assert code == 0


def test_systemd_analyze_verify_would_catch_a_typo(tmp_path: Path) -> None:
    """The check above is only worth something if verify reports mistakes in this unit."""
    broken = UNIT.read_text(encoding="utf-8").replace("NoNewPrivileges=yes", "NoNewPrivilege=yes")
    _, problems = _verify(_copy_for_verify(tmp_path, "arsc-rt@typo.service", broken))
    assert any("NoNewPrivilege" in line for line in problems), problems


def test_install_script_dry_run_lists_every_step() -> None:
    bash = shutil.which("bash")
    if bash is None:
        pytest.skip("bash is not installed")
    proc = subprocess.run([bash, str(INSTALL), "--dry-run"], check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    steps = proc.stdout
    assert "useradd --system --user-group" in steps and " arsc-rt\n" in steps
    assert "| tar -C /opt/arsc-rt" in steps
    assert "-m venv /opt/arsc-rt/.venv" in steps
    assert "/opt/arsc-rt/.venv/bin/python -m pip install" in steps
    assert "install -d -m 0750 -o root -g arsc-rt /etc/arsc-rt" in steps
    assert "install -d -m 0750 -o arsc-rt -g arsc-rt /var/lib/arsc-rt" in steps
    assert "/etc/systemd/system/arsc-rt@.service" in steps
    assert steps.rstrip().endswith("dry run: nothing was changed")
    assert "systemctl daemon-reload" in steps


def test_install_script_rejects_unknown_arguments() -> None:
    bash = shutil.which("bash")
    if bash is None:
        pytest.skip("bash is not installed")
    proc = subprocess.run([bash, str(INSTALL), "--force"], check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "got unknown argument '--force'; expected" in proc.stderr
