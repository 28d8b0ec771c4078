"""arsc-rt on a real LinuxCNC (linuxcnc-uspace): the seed job, its conservative-feed baseline, timing.

Runs the headless test mill of configs/linuxcnc (trivkins XYZ, 1 ms servo thread, forcesim.py
as the force sensor) with arsc-rt as its HAL component ``arsc``. Needs root (rtapi_app runs with
RTAPI_UID, see tests/linuxcnc/machine.py) and linuxcnc-uspace (`make linuxcnc`).

    python bench/bench_linuxcnc.py job [--runs N]   # the seed job (job.ngc) N times + the baseline
    python bench/bench_linuxcnc.py kill [--runs N]  # SIGKILL mid-cut: last heartbeat -> motion stopped
    python bench/bench_linuxcnc.py limit [--runs N] # force over the hard limit -> adaptive-feed 0
    python bench/bench_linuxcnc.py commission       # learning cut + robust design under LinuxCNC:
                                                    # writes configs/linuxcnc_mill.yaml

``job``: every run is configs/linuxcnc/job.ngc (one 1000 mm pass, depth 0.2 -> 1.0 -> 0.2 mm,
F3600 = FMAX, M52 P1) with another noise seed; it prints the force error after settle (max, rms,
from summary.json), the machining time, and the latency from the force sample to the new
adaptive-feed on the pin (the daemon's own measurement, p50/p99, against the 2.5 ms sampling
period). The baseline is the same pass with adaptive feed off (M52 P0) at the conservative feed:
the feed at which the deepest part of the pass reaches the set point, read from the adaptive
runs (their median feed around the deepest point), rounded down to 10 mm/min.
Figures are printed and written to runs/bench_linuxcnc.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.linuxcnc.machine import (  # noqa: E402
    CONFIG_DIR,
    JOB,
    SERVO_PERIOD_S,
    first_index,
    program,
    run_machine,
    unavailable_reason,
)

SAMPLE_PERIOD_MS = 2.5


@contextmanager
def _folder() -> Iterator[str]:
    """A fresh folder for one session, kept (the record, the trace, LinuxCNC's log) for inspection."""
    yield tempfile.mkdtemp(prefix="bench-lcnc-")


def _rows(run) -> list[dict[str, str]]:
    with open(run.run_dir / "steps.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _cut_time_s(run, x0: float = 0.0, x1: float = 1000.0) -> float:
    """Servo-thread time the tool spent moving between x0 and x1 (from the HAL trace)."""
    x, vel = run.column("x"), run.column("vel")
    inside = (x > x0) & (x < x1) & (vel > 0)
    return float(inside.sum() * SERVO_PERIOD_S)


def bench_job(runs: int, out: dict, first_seed: int = 1) -> None:
    results = []
    for seed in range(first_seed, first_seed + runs):
        with _folder() as tmp:
            run = run_machine(Path(tmp), sim={"SEED": seed}, timeout_s=180)
            s = run.summary()
            stats = s.get("backend_stats", {})
            x = np.array([float(r["t_s"]) for r in _rows(run)])
            rows = _rows(run)
            deep = [float(r["feed_mm_min"]) for r in rows if r["mode"] == "AUTO"]
            trace_x, trace_v = run.column("x"), run.column("vel")
            at_deep = (trace_x > 490) & (trace_x < 510)
            results.append(
                {
                    "seed": seed,
                    "final_state": s["final_state"],
                    "error_max_pct": s["error_max_pct"],
                    "error_rms_pct": s["error_rms_pct"],
                    "error_samples": s["error_samples"],
                    "program_s": run.result.get("machining_s"),
                    "cut_s": _cut_time_s(run),
                    "latency_p50_us": stats.get("write_latency_p50_us"),
                    "latency_p99_us": stats.get("write_latency_p99_us"),
                    "latency_max_us": stats.get("write_latency_max_us"),
                    "watchdog_trips": stats.get("watchdog_trips"),
                    "late_samples": stats.get("late_samples"),
                    "rows": len(x),
                    "deep_feed_mm_min": float(np.median(trace_v[at_deep]) * 60.0) if at_deep.any() else float("nan"),
                    "auto_rows": len(deep),
                    "fault": (s.get("fault") or {}).get("reason"),
                    "folder": tmp,
                }
            )
            r = results[-1]
            print(
                f"seed {seed}: {r['final_state']}, error after settle max {r['error_max_pct']:.2f} % rms "
                f"{r['error_rms_pct']:.2f} % ({r['error_samples']} periods), program {r['program_s']:.2f} s, "
                f"cut {r['cut_s']:.2f} s, latency p50 {r['latency_p50_us']:.0f} us p99 {r['latency_p99_us']:.0f} us, "
                f"watchdog trips {r['watchdog_trips']}{', fault ' + r['fault'] if r['fault'] else ''} ({tmp})",
                flush=True,
            )
    out["adaptive"] = results
    conservative = float(np.floor(min(r["deep_feed_mm_min"] for r in results) / 10.0) * 10.0)
    gcode = program("M65 P0", "M52 P0", f"G1 X1000 F{conservative:g}")
    with _folder() as tmp:
        run = run_machine(
            Path(tmp), program=gcode, job_edits={"backend.linuxcnc.wait_for_enable_s": 0.0}, timeout_s=240
        )
        force = [float(r["output"]) for r in _rows(run) if r["output"] not in ("", "nan")]
        base = {
            "feed_mm_min": conservative,
            "program_s": run.result.get("machining_s"),
            "cut_s": _cut_time_s(run),
            "force_max_n": max(force) if force else float("nan"),
            "end": run.result.get("end"),
            "folder": tmp,
        }
    out["conservative"] = base
    prog = [r["program_s"] for r in results]
    cut = [r["cut_s"] for r in results]
    print(
        f"conservative feed F{conservative:g} with adaptive feed off: program {base['program_s']:.2f} s, cut "
        f"{base['cut_s']:.2f} s, largest period force {base['force_max_n']:.1f} N"
    )
    print(
        f"machining time, adaptive / conservative: program {np.mean(prog):.2f} / {base['program_s']:.2f} s "
        f"({100 * (1 - np.mean(prog) / base['program_s']):.1f} % saved), cut {np.mean(cut):.2f} / "
        f"{base['cut_s']:.2f} s"
    )
    p50 = [r["latency_p50_us"] for r in results]
    p99 = [r["latency_p99_us"] for r in results]
    print(
        f"latency force sample -> adaptive-feed pin: p50 {np.median(p50):.0f} us, p99 {np.max(p99):.0f} us "
        f"(worst run) against the {SAMPLE_PERIOD_MS} ms sampling period"
    )
    emax = [r["error_max_pct"] for r in results]
    erms = [r["error_rms_pct"] for r in results]
    print(
        f"force error after settle over {runs} runs: max {min(emax):.2f}..{max(emax):.2f} %, rms "
        f"{min(erms):.2f}..{max(erms):.2f} % (bars: max <= 10 %, rms <= 3 %)"
    )


def bench_kill(runs: int, out: dict) -> None:
    stops = []
    for i in range(runs):
        with _folder() as tmp:
            run = run_machine(
                Path(tmp),
                program=program("M64 P0", "M52 P1", "G1 X300 F3600", "M63 P0"),
                sim={"DEPTH_PROFILE": "0,0.2 300,0.2", "SEED": i + 1},
                kill_daemon_at_x=100.0 + 20 * i,
                timeout_s=60,
            )
            vel, hb, ok = run.column("vel"), run.column("heartbeat"), run.column("watchdog_ok")
            drop = first_index(np.diff(ok) < 0)
            if drop is None:
                print(f"run {i + 1}: the watchdog never dropped ({run.notes})")
                continue
            last_beat = int(np.nonzero(np.diff(hb[: drop + 1]) != 0)[0][-1] + 1)
            stop = first_index(vel <= 1e-6, drop)
            ms = (stop - last_beat) * SERVO_PERIOD_S * 1e3 if stop is not None else float("nan")
            stops.append(
                {
                    "stop_ms": ms,
                    "watchdog_ms": (drop - last_beat) * SERVO_PERIOD_S * 1e3,
                    "vel_at_drop_mm_s": float(vel[drop]),
                }
            )
            print(
                f"run {i + 1}: SIGKILL -> last heartbeat -> motion stopped in {ms:.0f} ms (watchdog after "
                f"{stops[-1]['watchdog_ms']:.0f} ms, from {vel[drop]:.1f} mm/s)",
                flush=True,
            )
    out["sigkill"] = stops


def bench_limit(runs: int, out: dict) -> None:
    delays = []
    for i in range(runs):
        with _folder() as tmp:
            run = run_machine(
                Path(tmp),
                program=program("M64 P0", "M52 P1", "G1 X300 F3600", "M63 P0"),
                sim={"DEPTH_PROFILE": "0,0.2 300,0.2", "SPIKE_AT_X": 80 + 30 * i, "SPIKE_N": 400, "SEED": i + 1},
                timeout_s=60,
            )
            force, af = run.column("force"), run.column("adaptive_feed")
            cross = first_index(force > 300.0)
            zero = first_index(af == 0.0, cross) if cross is not None else None
            ms = (zero - cross) * SERVO_PERIOD_S * 1e3 if zero is not None else float("nan")
            delays.append({"delay_ms": ms, "fault": run.summary().get("fault", {}).get("reason")})
            print(
                f"run {i + 1}: force > 300 N -> adaptive-feed 0 after {ms:.0f} ms in HAL ({delays[-1]['fault']})",
                flush=True,
            )
    out["hard_limit"] = delays


def commission(out: dict, dest: Path = JOB) -> None:
    """`arsc-rt tune` as the HAL component: the learning cut on learn.ngc, then the design."""
    with _folder() as tmp:
        run = run_machine(
            Path(tmp),
            job=CONFIG_DIR / "mill_source.yaml",
            mode="tune",
            program=(CONFIG_DIR / "learn.ngc").read_text(),
            sim={"DEPTH_PROFILE": "0,0.2 2000,0.2"},
            display={"STOP_WHEN_GONE": "arsc"},
            timeout_s=240,
        )
        tuned = run.run_dir
        if not tuned.exists():
            raise SystemExit(f"commissioning failed: no {tuned.name}\n{run.output[-3000:]}")
        text = tuned.read_text()
    lines = text.splitlines()
    body = lines[lines.index("#") :]  # tune's header names the temporary copy of the source: replaced
    head = (
        "# GENERATED by `arsc-rt tune configs/linuxcnc/mill_source.yaml` as the HAL component of LinuxCNC\n"
        "# (python bench/bench_linuxcnc.py commission): the learning cut ran on this backend. Do not edit the\n"
        "# numbers by hand."
    )
    dest.write_text(head + "\n" + "\n".join(body) + "\n")
    print(f"wrote {dest}")
    out["commission"] = {"job": str(dest)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", nargs="?", default="job", choices=("job", "kill", "limit", "commission", "all"))
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=1, help="job: the noise seed of the first run")
    p.add_argument("--out", type=Path, default=JOB, help="commission: the commissioned job to write")
    args = p.parse_args()
    reason = unavailable_reason()
    if reason is not None:
        print(f"bench_linuxcnc: skipped: {reason}")
        return 0
    out: dict = {}
    if args.what == "commission":
        commission(out, args.out)
    if args.what in ("job", "all"):
        bench_job(args.runs, out, args.first_seed)
    if args.what in ("kill", "all"):
        bench_kill(args.runs, out)
    if args.what in ("limit", "all"):
        bench_limit(args.runs, out)
    dest = ROOT / "runs" / "bench_linuxcnc.json"
    dest.parent.mkdir(exist_ok=True)
    old = json.loads(dest.read_text()) if dest.exists() else {}
    dest.write_text(json.dumps({**old, **out}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
