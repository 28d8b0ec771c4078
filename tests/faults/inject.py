"""Fault injection into the real runtime: test-only subclasses of its tasks, installed by name.

A spec ``TASK:KIND:AT[:SECONDS]`` chooses one fault:

- ``estimator:raise:J`` / ``estimator:stall:J:S`` — the estimator task raises (or blocks
  for S seconds) in its step at boundary J;
- ``gain:raise:N`` — the gain task's N-th solve raises;
- ``recorder:raise:N`` — the record raises on its N-th row;
- ``recorder:stall:N:S`` — the record's N-th row blocks for S seconds (a hung disk);
- ``recorder:enospc:N`` — steps.csv is on a "disk" that is full from row N on: its file
  object raises ``OSError(ENOSPC)`` on the write that would hold row N;
- ``sampler:raise:N`` / ``sampler:stall:N:S`` — the sampler (thread mode) raises on (or
  blocks for S seconds before) its N-th sample.

:func:`install` replaces the class the job is built from in :mod:`arsc_rt.runtime.engine`
(``setattr`` is ``monkeypatch.setattr`` in a test, plain ``setattr`` in a subprocess), so
everything else runs unchanged. Each injection logs one ``injected`` event (the task, the
boundary or sample it hit) just before it acts.

As a program, for the daemon in a subprocess::

    python -m tests.faults.inject SPEC -- run JOB.yaml --out DIR ...
"""

from __future__ import annotations

import errno
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import structlog

from arsc_rt.runtime import engine
from arsc_rt.runtime.estimator import InputTask
from arsc_rt.runtime.sampler import Sampler
from arsc_rt.runtime.tasks import GainJob, GainOutcome, GainTask
from arsc_rt.service.record import RunRecord

log = structlog.get_logger("tests.faults.inject")


class InjectedFault(RuntimeError):
    """The exception an injection raises."""


def _estimator(kind: str, at: int, seconds: float) -> type[InputTask]:
    class FaultyEstimator(InputTask):
        def _step(self, b: Any) -> None:
            if b.index == at:
                log.warning("injected", task="estimator", kind=kind, boundary=b.index)
                if kind == "raise":
                    raise InjectedFault(f"injected into the estimator at boundary {at}")
                time.sleep(seconds)
            super()._step(b)

    return FaultyEstimator


def _gain(at: int) -> type[GainTask]:
    class FaultyGainTask(GainTask):
        solves = 0

        def _execute(self, job: GainJob) -> GainOutcome:
            type(self).solves += 1
            if type(self).solves == at:
                log.warning("injected", task="gain", kind="raise", boundary=job.step_index, solve=at)
                raise InjectedFault(f"injected into gain solve {at}")
            return super()._execute(job)

    return FaultyGainTask


class FullDiskFile:
    """A text file object on a disk that is full from row ``at`` on (the header is row 0).

    ``code`` is the errno raised: ENOSPC (full), EIO (a failing disk), EDQUOT ...
    """

    def __init__(self, fh: Any, at: int, code: int = errno.ENOSPC) -> None:
        self._fh, self._at, self._rows, self._code = fh, at, 0, code
        self._logged = False

    def write(self, text: str) -> int:
        self._rows += text.count("\n")
        if self._rows > self._at:
            if not self._logged:
                self._logged = True
                log.warning("injected", task="recorder", kind="enospc", row=self._at)
            raise OSError(self._code, os.strerror(self._code))
        return self._fh.write(text)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fh, name)


def _record(kind: str, at: int, seconds: float) -> type[RunRecord]:
    class FaultyRecord(RunRecord):
        def _open_stream(self, path: Any) -> Any:
            fh = super()._open_stream(path)
            if kind == "enospc" and path.name == "steps.csv":
                return FullDiskFile(fh, at)
            return fh

        def row(self, values: Any) -> None:
            if kind in ("raise", "stall") and self.rows + 1 == at:
                log.warning("injected", task="recorder", kind=kind, row=at)
                if kind == "raise":
                    raise InjectedFault(f"injected into the record at row {at}")
                time.sleep(seconds)
            super().row(values)

    return FaultyRecord


def _sampler(kind: str, at: int, seconds: float) -> type[Sampler]:
    class FaultySampler(Sampler):
        def tick(self) -> Any:
            if self.n + 1 == at and self.fault is None:
                log.warning("injected", task="sampler", kind=kind, sample=at)
                if kind == "raise":
                    raise InjectedFault(f"injected into the sampler at sample {at}")
                time.sleep(seconds)
            return super().tick()

    return FaultySampler


def install(spec: str, setattr_: Callable[[Any, str, Any], None] = setattr) -> None:
    """Install the injection ``spec`` (see the module docstring) into the runtime."""
    if spec == "none":
        return
    parts = spec.split(":")
    task, kind, at = parts[0], parts[1], int(parts[2])
    seconds = float(parts[3]) if len(parts) > 3 else 0.0
    if task == "estimator" and kind in ("raise", "stall"):
        setattr_(engine, "InputTask", _estimator(kind, at, seconds))
    elif task == "gain" and kind == "raise":
        setattr_(engine, "GainTask", _gain(at))
    elif task == "recorder" and kind in ("raise", "stall", "enospc"):
        setattr_(engine, "RunRecord", _record(kind, at, seconds))
    elif task == "sampler" and kind in ("raise", "stall"):
        setattr_(engine, "Sampler", _sampler(kind, at, seconds))
    else:
        raise ValueError(f"unknown injection {spec!r}")


def main(argv: list[str]) -> int:
    spec, sep, *rest = argv
    assert sep == "--", "usage: python -m tests.faults.inject SPEC -- ARSC-RT ARGS"
    install(spec)
    from arsc_rt.cli import main as cli_main

    return cli_main(rest)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
