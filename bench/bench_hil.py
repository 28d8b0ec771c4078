"""The hardware-in-the-loop runs as one table: regulation, link counters, timing.

Rows (each run lasts ``--duration-s`` of real time, 20 s by default, as in the acceptance):

- ``sim (reference)``: the in-process simulation of the same job and plant (backend sim,
  virtual clock), the figure the HIL runs are held to;
- ``serial HIL``: ``arsc-rt daq-sim configs/hil_serial.yaml --serial`` and
  ``arsc-rt run configs/hil_serial.yaml --set backend.serial.port=/dev/pts/N`` as two processes;
- ``CAN HIL``: ``configs/hil_can.yaml`` against :class:`arsc_rt.daqsim.CanDaqSim` on
  python-can's ``virtual`` bus, both in this process (a virtual bus is in-process only).

The error is measured after ``run.settle_s`` of closed loop, in % of the set point. The DAQ
emulator runs under SCHED_FIFO above the daemon's sampler where the system allows it (the
``daq`` column says), and the daemon's main thread under SCHED_FIFO 50, as its systemd unit
starts it. The runs use the harness of ``tests/hil`` (the acceptance tests).

Run: ``python bench/bench_hil.py [--duration-s 20] [--only serial|can]`` (prints a table).
``run(quick)`` returns the rows for a master bench script (``quick``: 5-s runs, no error
figures since the closed loop has not settled yet).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tests.hil.test_hil_can import run_can_job  # noqa: E402
from tests.hil.test_hil_serial import (  # noqa: E402
    HIL_SERIAL,
    DaqSimProcess,
    figures,
    reference_figures,
    run_daemon,
)

COLUMNS = (
    ("error_max_pct", "err_max_%", "{:.2f}"),
    ("error_rms_pct", "err_rms_%", "{:.2f}"),
    ("error_samples", "n_err", "{}"),
    ("crc_errors", "crc_err", "{}"),
    ("lost_frames", "lost", "{}"),
    ("passed_over", "passed_over", "{}"),
    ("stale_samples", "stale", "{}"),
    ("sample_jitter_p50_us", "jit_p50_us", "{:.0f}"),
    ("sample_jitter_p99_us", "jit_p99_us", "{:.0f}"),
    ("sample_jitter_max_us", "jit_max_us", "{:.0f}"),
    ("sample_overruns", "overruns", "{}"),
    ("daq", "daq", "{}"),
    ("daemon", "daemon main thread", "{}"),
)


def _serial(duration_s: float, out: Path) -> dict[str, Any]:
    with DaqSimProcess(job=HIL_SERIAL) as daq:
        run = run_daemon(daq.port, out / "serial", duration_s)
        stats = daq.stop()
    if run.returncode != 0:
        raise RuntimeError(f"the daemon exited with {run.returncode}: {run.stderr_other[-5:]}")
    row = figures(run.summary)
    row["daq"] = f"{daq.scheduling}, overruns={stats.get('overruns', '?')}"
    row["daemon"] = run.scheduling
    return row


def _can(duration_s: float, out: Path) -> dict[str, Any]:
    run = run_can_job(out / "can", duration_s)
    row = figures(run.summary)
    row["daq"] = f"{run.daq.scheduling}, overruns={run.daq.overruns}"
    row["daemon"] = run.scheduling
    return row


def run(quick: bool = False, duration_s: float | None = None, only: str | None = None) -> list[dict[str, Any]]:
    """Measure the rows; ``quick`` runs 5 s instead of 20 s."""
    duration_s = duration_s or (5.0 if quick else 20.0)
    reference = {"name": "sim (reference)", **reference_figures(duration_s), "daq": "-", "daemon": "-"}
    rows: list[dict[str, Any]] = [reference]
    with tempfile.TemporaryDirectory(prefix="bench_hil_") as tmp:
        if only in (None, "serial"):
            rows.append({"name": "serial HIL (2 processes, pty)", **_serial(duration_s, Path(tmp))})
        if only in (None, "can"):
            rows.append({"name": "CAN HIL (virtual bus, 1 process)", **_can(duration_s, Path(tmp))})
    return rows


def _cell(row: dict[str, Any], key: str, fmt: str) -> str:
    value = row.get(key)
    if value is None:
        return "-"
    try:
        return fmt.format(value)
    except (TypeError, ValueError):
        return str(value)


def _print_table(rows: list[dict[str, Any]], duration_s: float) -> None:
    width = max(len(str(r["name"])) for r in rows)
    cells = [[_cell(r, key, fmt) for key, _, fmt in COLUMNS] for r in rows]
    widths = [max(len(head), *(len(c[i]) for c in cells)) for i, (_, head, _) in enumerate(COLUMNS)]
    print(f"HIL runs of {duration_s:g} s (error after run.settle_s of closed loop, % of the set point)")
    print(f"{'run':<{width}}  " + "  ".join(f"{head:>{w}}" for (_, head, _), w in zip(COLUMNS, widths)))
    for r, c in zip(rows, cells):
        print(f"{r['name']:<{width}}  " + "  ".join(f"{v:>{w}}" for v, w in zip(c, widths)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=20.0, help="real time of each HIL run (default 20)")
    parser.add_argument("--only", choices=["serial", "can"], help="run one link only")
    args = parser.parse_args(argv)
    from arsc_rt.service.logs import configure_logging

    configure_logging("console", level="warning")  # the in-process CAN run logs; keep the table readable
    rows = run(duration_s=args.duration_s, only=args.only)
    _print_table(rows, args.duration_s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
