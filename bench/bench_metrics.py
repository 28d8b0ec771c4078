"""The cost of the Prometheus metrics: the sampler's p99 wake-up lateness with metrics on against off.

Run as ``python bench/bench_metrics.py`` (24 rounds of 3 s per sampler mode, about 4 min; ``--quick``:
4 rounds of 2.5 s; ``--rounds N --duration-s S --scrape-s S --mode thread|process``).

One run measures both conditions, interleaved: for each sampler mode (``thread``,
``process``), rounds alternate off, on, on, off, off, on, … (ABBA, so that a slow drift of
the host falls on both alike); each round is a fresh interpreter running the sim job
(``configs/end_milling_al2024.yaml``, estimator and gain tasks active, the run record
written) through :class:`RealtimeRunner` and ``start_metrics``, the code behind
``arsc-rt run``. With metrics on, the round serves the endpoint, writes the node_exporter
text file every second, and is scraped every ``SCRAPE_S`` by a separate process (a
Prometheus stand-in, scraping 30 times as often as Prometheus's usual 15 s). With metrics
off, the same scraper scrapes a stand-in endpoint in another process, which answers with
as many bytes: the scraper's own load (its CPU, the loopback TCP) is on both conditions,
as Prometheus's is whether or not this daemon exports, and what differs is the daemon's
side only (recorders, exporter thread, HTTP answers, text file).

Per mode and condition the lateness of every round is pooled; the figures are its p50,
p99 and, as in ``bench/bench_sampler.py``, ``p99*``: the p99 of the ticks whose deadline
did not fall into a host stall (this VM pauses both vCPUs now and then; a 1 kHz C monitor
under SCHED_FIFO beside each round marks those stalls; without gcc there is no monitor
and ``p99*`` is the p99). The goal: ``p99*`` on / off ≤ ``GOAL_RATIO`` in each mode. Also
printed: the ratio of the pooled p99, and of the median over the rounds of each round's p99.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from bench_sampler import (  # noqa: E402 - the same children, monitor and deadline rules as the sampler bench
    MONITOR_HZ,
    MONITOR_PRIORITY,
    Children,
    _build_c,
    _c_records,
    deadlines_from_lateness,
    in_stalls,
    stall_windows,
)

JOB = ROOT / "configs" / "end_milling_al2024.yaml"
GOAL_RATIO = 1.1
SCRAPE_S = 0.5
MODES = ("thread", "process")
SCRAPER = (
    "import os, sys, time, urllib.request\n"
    "url, count_path, every = sys.argv[1], sys.argv[2], float(sys.argv[3])\n"
    "n = 0\n"
    "while True:\n"
    "    time.sleep(every)\n"
    "    try:\n"
    "        urllib.request.urlopen(url, timeout=2).read()\n"
    "    except OSError:\n"
    "        continue\n"
    "    n += 1\n"
    "    open(count_path + '.tmp', 'w').write(str(n))\n"
    "    os.replace(count_path + '.tmp', count_path)\n"
)
#: The stand-in endpoint of the rounds with metrics off: the same scrapes, answered by another
#: process with a body of the exposition's size, so that the scraper's load is on both conditions.
STAND_IN = (
    "import sys, http.server\n"
    "body, port_path = b'#' * int(sys.argv[1]), sys.argv[2]\n"
    "class H(http.server.BaseHTTPRequestHandler):\n"
    "    def do_GET(self):\n"
    "        self.send_response(200)\n"
    "        self.send_header('Content-Length', str(len(body)))\n"
    "        self.end_headers()\n"
    "        self.wfile.write(body)\n"
    "    def log_message(self, *a):\n"
    "        pass\n"
    "s = http.server.HTTPServer(('127.0.0.1', 0), H)\n"
    "open(port_path + '.tmp', 'w').write(str(s.server_address[1]))\n"
    "import os; os.replace(port_path + '.tmp', port_path)\n"
    "s.serve_forever()\n"
)
#: Bytes of the stand-in's answer (about the size of the daemon's exposition).
STAND_IN_BYTES = 17000


def worker(mode: str, on: bool, duration_s: float, out: Path, scrape_s: float = SCRAPE_S) -> None:
    """One round in its own interpreter (``--worker``): writes ``out`` (npz)."""
    from arsc_rt.config import load_job
    from arsc_rt.runtime.engine import Job
    from arsc_rt.runtime.realtime import RealtimeRunner
    from arsc_rt.service.logs import configure_logging
    from arsc_rt.service.metrics import start_metrics

    overrides = [f"timing.sampler={mode}"]
    if on:
        overrides += [
            "metrics.enabled=true",
            "metrics.port=0",
            f"metrics.textfile={out.with_suffix('.prom')}",
            "metrics.textfile_every_s=1",
        ]
    cfg, raw = load_job(JOB, overrides)
    configure_logging("json")
    job = Job(cfg, raw, out.parent / f"record-{out.stem}")
    runner = RealtimeRunner(job, duration_s=duration_s)
    metrics = start_metrics(job, runner)
    helpers: list[subprocess.Popen[bytes]] = []
    count_path = out.with_suffix(".scrapes")
    if scrape_s > 0:
        port = metrics.port if metrics is not None else _stand_in(out.with_suffix(".port"), helpers)
        helpers.append(
            subprocess.Popen(
                [sys.executable, "-c", SCRAPER, f"http://127.0.0.1:{port}/metrics", str(count_path), str(scrape_s)],
                stdin=subprocess.DEVNULL,
            )
        )
    t0 = time.monotonic()
    try:
        summary = runner.run()
    finally:
        for helper in helpers:
            helper.kill()
            helper.wait()
        if metrics is not None:
            metrics.close()
    wall_s = time.monotonic() - t0
    late_us = np.frombuffer(runner.loop.stats.late_us, dtype=np.float64).copy()
    deadlines = deadlines_from_lateness(late_us, job.period_s, job.sampler.last_tick_s)
    scrapes = int(count_path.read_text()) if count_path.exists() else 0
    info = {
        "overruns": summary["sample_overruns"],
        "final_state": summary["final_state"],
        "scrapes": scrapes,
        "textfile": out.with_suffix(".prom").exists() if on else None,
        "wall_s": wall_s,
        "cpu_s": dict(metrics.cpu_s) if metrics is not None else {},
    }
    np.savez(out, deadlines_s=deadlines, late_us=late_us, info=json.dumps(info))


def _stand_in(port_path: Path, helpers: list[subprocess.Popen[bytes]]) -> int:
    helpers.append(
        subprocess.Popen(
            [sys.executable, "-c", STAND_IN, str(STAND_IN_BYTES), str(port_path)], stdin=subprocess.DEVNULL
        )
    )
    deadline = time.monotonic() + 30.0
    while not port_path.exists():
        if time.monotonic() > deadline:
            raise RuntimeError("the stand-in endpoint did not start")
        time.sleep(0.05)
    return int(port_path.read_text())


def _round(
    mode: str, on: bool, duration_s: float, tag: str, tmp: Path, children: Children, c_exe: Path | None, scrape_s: float
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """One round with its host-stall monitor: lateness (µs), host-stall mask, info."""
    monitor_proc = None
    if c_exe is not None:
        monitor_proc = children.start(
            [str(c_exe), str(duration_s + 120.0), str(MONITOR_HZ), str(MONITOR_PRIORITY), str(tmp / f"{tag}.monitor")],
            log=tmp / f"{tag}.monitor.log",
        )
    out = tmp / f"{tag}.npz"
    try:
        argv = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--worker",
            mode,
            "on" if on else "off",
            "--duration-s",
            str(duration_s),
            "--out",
            str(out),
            "--scrape-s",
            str(scrape_s),
        ]
        proc = children.start(argv, log=tmp / f"{tag}.log")
        try:
            code = proc.wait(duration_s * 3 + 60.0)
        except subprocess.TimeoutExpired:
            code = None
        children.end(proc)
        if code != 0:
            tail = (tmp / f"{tag}.log").read_text(errors="replace")[-600:]
            raise RuntimeError(f"round {tag} failed (exit {code}): {tail}")
    finally:
        if monitor_proc is not None:
            children.end(monitor_proc)
    data = np.load(out)
    late_us = data["late_us"]
    if c_exe is not None:
        drop = in_stalls(data["deadlines_s"], stall_windows(_c_records(tmp / f"{tag}.monitor")))
    else:
        drop = np.zeros(late_us.shape, dtype=bool)
    return late_us, drop, json.loads(str(data["info"]))


def _stats(late: list[np.ndarray], drop: list[np.ndarray]) -> dict[str, float]:
    a, d = np.concatenate(late), np.concatenate(drop)
    kept = a[~d]
    return {
        "ticks": int(a.size),
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "p99_nostall_us": float(np.percentile(kept, 99)) if kept.size else float("nan"),
        "stall_pct": float(d.mean() * 100.0),
    }


def run(
    quick: bool = False,
    rounds: int | None = None,
    duration_s: float | None = None,
    scrape_s: float = SCRAPE_S,
    modes: tuple[str, ...] = MODES,
) -> list[dict[str, Any]]:
    """Both modes, ``rounds`` rounds each (half on, half off, ABBA); one row per mode and condition."""
    n = int(rounds if rounds is not None else (4 if quick else 24))
    duration = float(duration_s if duration_s is not None else (2.5 if quick else 3.0))
    order = [(i % 4) in (1, 2) for i in range(n)]  # off, on, on, off, …
    children = Children()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench_metrics_") as tmp_name:
        tmp = Path(tmp_name)
        try:
            c_exe, c_note = _build_c(tmp)
            if c_note:
                print(f"note: {c_note}; p99* is the p99", flush=True)
            for mode in modes:
                acc: dict[bool, dict[str, list[Any]]] = {c: {"late": [], "drop": [], "info": []} for c in (False, True)}
                for i, on in enumerate(order):
                    late, drop, info = _round(mode, on, duration, f"{mode}{i}", tmp, children, c_exe, scrape_s)
                    acc[on]["late"].append(late)
                    acc[on]["drop"].append(drop)
                    info["p99_us"] = float(np.percentile(late, 99))
                    acc[on]["info"].append(info)
                    print(
                        f"  {mode} round {i}: metrics {'on ' if on else 'off'} ticks={late.size} "
                        f"p99={np.percentile(late, 99):.0f}µs scrapes={info['scrapes']}",
                        flush=True,
                    )
                figures = {on: _stats(acc[on]["late"], acc[on]["drop"]) for on in (False, True)}
                for on in (False, True):
                    infos = acc[on]["info"]
                    rows.append(
                        {
                            "name": f"{mode}, metrics {'on' if on else 'off'}",
                            "median_us": figures[on]["p50_us"],
                            **figures[on],
                            "rounds": len(infos),
                            "overruns": sum(x["overruns"] for x in infos),
                            "scrapes": sum(x["scrapes"] for x in infos),
                            "round_p99_median_us": float(np.median([x["p99_us"] for x in infos])),
                            "metrics_cpu_ms_per_s": 1e3
                            * sum(sum(x["cpu_s"].values()) for x in infos)
                            / sum(x["wall_s"] for x in infos),
                        }
                    )
                off, on_ = figures[False], figures[True]
                rows[-1]["p99_ratio"] = on_["p99_us"] / off["p99_us"]
                rows[-1]["p99_nostall_ratio"] = on_["p99_nostall_us"] / off["p99_nostall_us"]
                rows[-1]["round_p99_median_ratio"] = rows[-1]["round_p99_median_us"] / rows[-2]["round_p99_median_us"]
        finally:
            children.kill_all()
    return rows


def record_cost_ns(n: int = 200_000) -> dict[str, float]:
    """What the hot loop pays per cycle: one ``LoopRecorder.record`` (in-process and shared)."""
    import timeit

    from arsc_rt.runtime.loopstats import LoopRecorder

    out = {}
    for name, rec in (("local", LoopRecorder("sampler")), ("shared", LoopRecorder.shared("sampler"))):
        out[name] = timeit.timeit(lambda rec=rec: rec.record(1.0, 2e-5, 1e-5), number=n) / n * 1e9
        rec.close()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--rounds", type=int, default=None, help="rounds per mode (half on, half off)")
    parser.add_argument("--duration-s", type=float, default=None, help="seconds per round")
    parser.add_argument("--scrape-s", type=float, default=SCRAPE_S, help="seconds between scrapes (0: none)")
    parser.add_argument("--mode", choices=MODES, action="append", default=None, help="only this sampler mode")
    parser.add_argument("--worker", nargs=2, metavar=("MODE", "ON"), help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker[0], args.worker[1] == "on", float(args.duration_s), Path(args.out), args.scrape_s)
        return 0
    t0 = time.monotonic()
    rows = run(args.quick, args.rounds, args.duration_s, args.scrape_s, tuple(args.mode or MODES))
    print(
        f"\n{'row':<22} {'rounds':>6} {'ticks':>6} {'p50 µs':>8} {'p99 µs':>8} {'p99* µs':>8} {'stall %':>7} "
        f"{'overruns':>8} {'scrapes':>7}"
    )
    for r in rows:
        print(
            f"{r['name']:<22} {r['rounds']:>6} {r['ticks']:>6} {r['p50_us']:>8.0f} {r['p99_us']:>8.0f} "
            f"{r['p99_nostall_us']:>8.0f} {r['stall_pct']:>7.2f} {r['overruns']:>8} {r['scrapes']:>7}"
        )
    ok = True
    for r in rows:
        if "p99_ratio" in r:
            mode = r["name"].split(",")[0]
            met = r["p99_nostall_ratio"] <= GOAL_RATIO
            ok &= met
            print(
                f"{mode}: the metrics' own CPU time: {r['metrics_cpu_ms_per_s']:.2f} ms per s "
                f"(exporter thread and HTTP answers)"
            )
            print(
                f"{mode}: p99 on/off = {r['p99_ratio']:.3f}, p99* on/off = {r['p99_nostall_ratio']:.3f}, "
                f"median of the rounds' p99 on/off = {r['round_p99_median_ratio']:.3f} "
                f"(goal ≤ {GOAL_RATIO}: {'met' if met else 'NOT met'})"
            )
    cost = record_cost_ns()
    print(
        f"hot-loop cost of the recorder: {cost['local']:.0f} ns per cycle in process memory, "
        f"{cost['shared']:.0f} ns in shared memory (the sampler's period: {1e9 / 400:.0f} ns)"
    )
    print(f"({time.monotonic() - t0:.0f} s)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
