"""Run many ``arsc-rt`` command lines, each in its own process, measuring each one.

Usage: ``python -m tests.config.cli_runner < runs.json > results.json``, where each run is
``{"argv": [...], "cwd": "...", "fresh": bool}``; from a test, :func:`run_batch`.

- ``fresh: false``: the runner, which has imported the CLI once (as a CLI process would),
  forks a child per run that calls :func:`arsc_rt.cli.main` with the run's argv. The child
  is a real process with its own stdout/stderr, exit status and resource usage; it starts in
  milliseconds, so dozens of cases fit in a short test.
- ``fresh: true``: a new interpreter, ``python -m arsc_rt ARGV``, exactly as an operator runs it.

Each result holds the exit code, stdout, stderr, the child's peak RSS (``ru_maxrss`` from
``wait4``), its CPU time and its wall time. Guards keep a regression from taking the machine
down: every child gets an address-space limit of its start size + 1 GiB and a 30 s alarm.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
#: Extra address space a child may take beyond what it starts with.
GUARD_BYTES = 1 << 30
GUARD_S = 30


def _vm_size() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def _guard() -> None:
    """In the child: bound its address space and its lifetime."""
    limit = _vm_size() + GUARD_BYTES
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    signal.alarm(GUARD_S)


def _measure(pid: int, t0: float) -> dict[str, Any]:
    _, status, usage = os.wait4(pid, 0)
    return {
        "code": os.waitstatus_to_exitcode(status),
        "wall_s": time.monotonic() - t0,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "maxrss_mb": usage.ru_maxrss / 1024.0,
    }


def run_forked(argv: list[str], cwd: str) -> dict[str, Any]:
    from arsc_rt.cli import main

    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        sys.stdout.flush()
        sys.stderr.flush()
        t0 = time.monotonic()
        pid = os.fork()
        if pid == 0:  # the child
            code = 1
            try:
                _guard()
                os.chdir(cwd)
                os.dup2(out.fileno(), 1)
                os.dup2(err.fileno(), 2)
                code = main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
            except BaseException:  # noqa: BLE001 - reported as the traceback a CLI would print
                import traceback

                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        result = _measure(pid, t0)
        out.seek(0)
        err.seek(0)
        result["stdout"] = out.read().decode("utf-8", "replace")
        result["stderr"] = err.read().decode("utf-8", "replace")
    return result


def run_fresh(argv: list[str], cwd: str) -> dict[str, Any]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.monotonic()
        proc = subprocess.Popen(
            [sys.executable, "-m", "arsc_rt", *argv],
            cwd=cwd,
            env=env,
            stdout=out,
            stderr=err,
            preexec_fn=_guard,
        )
        result = _measure(proc.pid, t0)
        proc.returncode = result["code"]  # reaped by wait4
        out.seek(0)
        err.seek(0)
        result["stdout"] = out.read().decode("utf-8", "replace")
        result["stderr"] = err.read().decode("utf-8", "replace")
    return result


def preload() -> None:
    """Import what the commands import, once, as a CLI process does before it reads the job."""
    import arsc_rt.cli  # noqa: F401
    import arsc_rt.config.preflight  # noqa: F401
    import arsc_rt.runtime.build  # noqa: F401
    import arsc_rt.runtime.engine  # noqa: F401


def run_batch(runs: list[dict[str, Any]], timeout_s: float = 600) -> list[dict[str, Any]]:
    """Run ``runs`` through this runner in a new interpreter (as ``python -m tests.config.cli_runner``);
    their results, in order."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    proc = subprocess.run(
        [sys.executable, "-m", "tests.config.cli_runner"],
        input=json.dumps(runs),
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    if proc.returncode != 0:
        raise AssertionError(f"the runner failed (exit {proc.returncode}): {proc.stderr[-3000:]}")
    return json.loads(proc.stdout)


def main() -> None:
    runs = json.load(sys.stdin)
    preload()
    results = [(run_fresh if r.get("fresh") else run_forked)(r["argv"], r["cwd"]) for r in runs]
    json.dump(results, sys.stdout)


if __name__ == "__main__":
    main()
