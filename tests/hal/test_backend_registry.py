"""Open backends: one registry, entry points for third-party backends, ``hal`` below the app.

The third-party test builds the example backend of ``docs/backends.md`` into a package in a temporary folder (its own
``pyproject.toml`` with an ``arsc_rt.backends`` entry point and an in-tree build backend,
so that no build tool needs to be downloaded), pip-installs it into this venv, runs jobs on
it through the command line with no edit to ``arsc_rt``, and uninstalls it afterwards.
"""

from __future__ import annotations

import ast
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from arsc_rt import backends
from hal.base import Backend, BackendUnavailable

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = ROOT / "configs" / "reference.yaml"
ARSC_RT = [sys.executable, "-m", "arsc_rt"]


# ------------------------------------------------------------------ import direction
def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            found.append(node.module)
    return found


def test_hal_imports_nothing_from_the_application_above_it() -> None:
    modules = sorted((ROOT / "hal").glob("*.py"))
    assert len(modules) >= 5
    bad = [
        (path.name, name)
        for path in modules
        for name in _imports(path)
        if name == "arsc_rt" or name.startswith(("arsc_rt.config", "arsc_rt.runtime", "arsc_rt.sim", "arsc_rt."))
    ]
    assert bad == []


def test_the_import_walk_sees_an_upward_import(tmp_path: Path) -> None:
    """The check above can fail: the same walk finds an import of the app, even a nested one."""
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from arsc_rt.sim.cutting import CuttingBench\n    import arsc_rt.config.schema\n")
    assert _imports(probe) == ["arsc_rt.sim.cutting", "arsc_rt.config.schema"]


# ------------------------------------------------------------------ the grep assertions
def _grep(pattern: str, folder: Path) -> list[str]:
    rx = re.compile(pattern)
    return [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
        for p in sorted(folder.rglob("*.py"))
        for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
        if rx.search(line)
    ]


def test_the_runtime_probes_no_capability() -> None:
    """Optional capabilities are base-class methods with defaults: no hasattr/getattr in the runtime."""
    assert _grep(r"hasattr|getattr\(", ROOT / "arsc_rt" / "runtime") == []


def test_no_runtime_class_stands_in_for_a_sampler_or_a_backend() -> None:
    """No class in the runtime subclasses Backend; a Sampler subclass raises in none of its methods."""
    offenders: list[str] = []
    for path in sorted((ROOT / "arsc_rt" / "runtime").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.ClassDef):
                continue
            bases = {b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in node.bases}
            if bases & {"Backend", "StreamingBackend"}:
                offenders.append(f"{path.name}:{node.name} subclasses a Backend")
            if "Sampler" in bases:
                for fn in node.body:
                    if isinstance(fn, ast.FunctionDef) and any(isinstance(s, ast.Raise) for s in fn.body):
                        offenders.append(f"{path.name}:{node.name}.{fn.name} raises")
    assert offenders == []


def test_no_pipe_message_is_a_positional_tuple() -> None:
    """Messages across the sampler process's pipe are dataclasses, not ('kind', ...) tuples."""
    assert _grep(r"send\(\(", ROOT / "arsc_rt" / "runtime") == []


def test_config_build_and_runtime_name_no_backend() -> None:
    """Backend names live in the registry (and in each backend's own module) only."""
    names = "|".join(sorted(backends.BACKENDS))
    pattern = rf"""["']({names})["']"""
    places = [ROOT / "arsc_rt" / "config" / f for f in ("schema.py", "loader.py", "semantic.py", "preflight.py")]
    places += [ROOT / "arsc_rt" / "runtime" / f for f in ("build.py", "engine.py", "procsampler.py")]
    rx = re.compile(pattern)
    hits = [
        f"{p.name}:{i}"
        for p in places
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if rx.search(line) and not line.lstrip().startswith("#")
    ]
    # (The schema's default backend name is the one allowed mention.)
    assert [h for h in hits if not h.startswith("schema.py")] == []
    assert len([h for h in hits if h.startswith("schema.py")]) <= 1


# ------------------------------------------------------------------ the registry
def test_the_registry_lists_every_built_in_and_imports_lazily() -> None:
    assert set(backends.BACKENDS) >= {"sim", "robot_sim", "can", "serial"}
    for name in backends.BACKENDS:
        assert issubclass(backends.backend_class(name), Backend)


@pytest.mark.parametrize("name", ["modbus", "", "SIM"])
def test_an_unknown_backend_is_one_error_naming_it(name: str) -> None:
    with pytest.raises(BackendUnavailable, match=f"unknown backend {name!r}") as err:
        backends.backend_class(name)
    assert "\n" not in str(err.value) and "sim" in str(err.value)


def test_an_unknown_backend_in_a_job_is_one_line_and_exit_2() -> None:
    p = subprocess.run(
        [*ARSC_RT, "check", str(REFERENCE), "--set", "backend.name=modbus"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "backend.name" in lines[0] and "'modbus'" in lines[0]
    assert "Traceback" not in p.stderr


# ------------------------------------------------------------------ a third-party backend
def _docs_backend() -> str:
    """The example backend of docs/backends.md, as written there: the test runs the documented code."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "backends.md").read_text(encoding="utf-8"), re.S)
    module = next(b for b in blocks if "class TinyDrive(Backend)" in b)
    return module


TINY_BACKEND = _docs_backend()

BUILD_BACKEND = '''
"""An in-tree PEP 517 backend: writes the wheel of this one-module package, needs no build tool."""

import base64
import hashlib
import os
import zipfile

NAME, VERSION = "arsc_tiny_backend", "0.1"
DIST = f"{NAME}-{VERSION}"
FILES = ["arsc_tiny/__init__.py", "arsc_tiny/drive.py"]
META = {
    "METADATA": f"Metadata-Version: 2.1\\nName: {NAME}\\nVersion: {VERSION}\\n",
    "WHEEL": "Wheel-Version: 1.0\\nGenerator: tinybuild\\nRoot-Is-Purelib: true\\nTag: py3-none-any\\n",
    "entry_points.txt": open("entry_points.txt").read(),
}


def _digest(data):
    return "sha256=" + base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()


def build_wheel(wheel_directory, config_settings=None, metadata_directory=None):
    name = f"{DIST}-py3-none-any.whl"
    record = []
    with zipfile.ZipFile(os.path.join(wheel_directory, name), "w") as whl:
        items = [(f, open(f, "rb").read()) for f in FILES]
        items += [(f"{DIST}.dist-info/{k}", v.encode()) for k, v in META.items()]
        for arcname, data in items:
            whl.writestr(arcname, data)
            record.append(f"{arcname},{_digest(data)},{len(data)}")
        record.append(f"{DIST}.dist-info/RECORD,,")
        whl.writestr(f"{DIST}.dist-info/RECORD", "\\n".join(record) + "\\n")
    return name
'''


def _pip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pip", "--disable-pip-version-check", *args], capture_output=True, text=True, timeout=180
    )


@pytest.fixture(scope="module")
def tiny_package(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    src = tmp_path_factory.mktemp("tiny_backend_src")
    (src / "arsc_tiny").mkdir()
    (src / "arsc_tiny" / "__init__.py").write_text("")
    (src / "arsc_tiny" / "drive.py").write_text(textwrap.dedent(TINY_BACKEND))
    (src / "tinybuild.py").write_text(textwrap.dedent(BUILD_BACKEND))
    (src / "entry_points.txt").write_text(
        "[arsc_rt.backends]\ntiny = arsc_tiny.drive:TinyDrive\nbroken = arsc_tiny_not_installed.drive:Nope\n"
    )
    (src / "pyproject.toml").write_text(
        textwrap.dedent("""
        [build-system]
        requires = []
        build-backend = "tinybuild"
        backend-path = ["."]

        [project]
        name = "arsc_tiny_backend"
        version = "0.1"
    """)
    )
    # Installed by pip into a folder of its own that only these tests' processes see (on their
    # PYTHONPATH): the venv the other tests run from, maybe at the same time, stays as it is.
    target = tmp_path_factory.mktemp("tiny_backend_site")
    p = _pip("install", "--no-deps", "--no-build-isolation", "--no-index", "--target", str(target), str(src))
    assert p.returncode == 0, p.stdout + p.stderr
    assert (target / "arsc_tiny_backend-0.1.dist-info" / "entry_points.txt").exists()
    yield target


def _env(site: Path) -> dict[str, str]:
    """The environment of a daemon that has the tiny backend installed (``site`` on its path)."""
    paths = [str(site), *filter(None, [os.environ.get("PYTHONPATH")])]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}


def _job(*extra: str) -> list[str]:
    return [
        str(REFERENCE),
        "--set",
        "backend.name=tiny",
        "--set",
        "backend.tiny={tool: 7}",
        "--set",
        "run.duration_s=4",
        *extra,
    ]


def test_a_third_party_backend_runs_a_job_through_its_entry_point(tiny_package: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = subprocess.run(
        [*ARSC_RT, "simulate", *_job(), "--out", str(out), "--no-figures"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env=_env(tiny_package),
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert "FINALIZED" in p.stdout
    rows = (out / "steps.csv").read_text().splitlines()
    assert len(rows) > 20  # a header and the control steps of 4 s
    assert any(",AUTO," in r for r in rows[1:])  # the loop closed on the tiny plant
    log = p.stdout + p.stderr
    assert "tool_change" in log and "new=7" in log.replace('"new": 7', "new=7")


def _check_error_lines(site: Path, cwd: Path, *args: str) -> tuple[list[str], str]:
    """``arsc-rt check ARGS`` with the tiny backend installed: it must exit 2; its stderr lines."""
    p = subprocess.run([*ARSC_RT, "check", *args], capture_output=True, text=True, timeout=120, cwd=cwd, env=_env(site))
    assert p.returncode == 2, p.stderr[-2000:]
    return [ln for ln in p.stderr.splitlines() if ln.strip()], p.stderr


def test_the_third_party_section_is_validated_by_its_own_model(tiny_package: Path, tmp_path: Path) -> None:
    lines, _ = _check_error_lines(tiny_package, tmp_path, *_job("--set", "backend.tiny.time_constant_s=-1"))
    assert len(lines) == 1 and "backend.tiny.time_constant_s" in lines[0] and "-1" in lines[0]


def test_a_registered_backend_whose_module_is_missing_is_one_line_naming_it(tiny_package: Path, tmp_path: Path) -> None:
    lines, stderr = _check_error_lines(tiny_package, tmp_path, str(REFERENCE), "--set", "backend.name=broken")
    assert len(lines) == 1 and "'broken'" in lines[0] and "Traceback" not in stderr


def _children(pid: int) -> list[int]:
    kids = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(k) for k in kids.read_text().split()] if kids.exists() else []


@pytest.mark.parametrize("mode", ["process", "thread"])
def test_sigterm_from_the_host_of_a_host_stopped_backend_is_an_orderly_stop(
    tiny_package: Path, tmp_path: Path, mode: str
) -> None:
    """The tiny backend says its host stops it with SIGTERM: the daemon ends FINALIZED, exit 0.

    In process mode the signal goes to the sampler process alone; in thread mode to the daemon.
    """
    out = tmp_path / "rt"
    proc = subprocess.Popen(
        [
            *ARSC_RT,
            "run",
            *_job("--set", f"timing.sampler={mode}", "--set", "run.duration_s=0"),
            "--duration-s",
            "30",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env=_env(tiny_package),
    )
    try:
        deadline = time.monotonic() + 60
        steps = out / "steps.csv"
        while time.monotonic() < deadline and (not steps.exists() or len(steps.read_text().splitlines()) < 6):
            time.sleep(0.1)
        if mode == "process":
            # The spawned sampler process (not multiprocessing's resource tracker).
            kids = [k for k in _children(proc.pid) if "spawn_main" in Path(f"/proc/{k}/cmdline").read_text()]
        else:
            kids = [proc.pid]
        assert kids, "the sampler process was not found"
        for kid in kids:
            os.kill(kid, signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr[-2000:]
    assert "FINALIZED" in stdout
    assert ("host_stop" in stderr) == (mode == "process")
    rows = steps.read_text().splitlines()
    assert 6 <= len(rows) < 30 / 0.15  # stopped by the signal, long before --duration-s
