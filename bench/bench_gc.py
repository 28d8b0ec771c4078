"""What ``timing.realtime.gc_freeze`` buys: a full garbage collection of the daemon's heap, frozen or not.

Run as ``python bench/bench_gc.py`` (``--rounds N``, default 40; ``--quick``: 10).

A fresh interpreter (a child process, so that the heap is the daemon's, not the bench's)
imports what ``arsc-rt run`` imports and builds the :class:`~arsc_rt.runtime.engine.Job` of
``configs/end_milling_al2024.yaml``: the heap a running daemon has when the backend goes live.
Then, alternating in every round (so a drift of the host falls on both alike), it times one
full collection (``gc.collect()``, which holds the GIL throughout) with the heap as it is, and
one after :func:`arsc_rt.runtime.scheduling.freeze_heap`, each with the same 2 000 live
containers (4 000 objects, what a run holds meanwhile) allocated after the freeze;
``gc.unfreeze()`` ends the round. Printed: median and p99 of both, their ratio, the number of objects frozen, and the
sample period they are compared with (2.5 ms at 400 Hz).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
JOB = ROOT / "configs" / "end_milling_al2024.yaml"

CHILD = r"""
import gc, json, sys, time
sys.path.insert(0, sys.argv[1])
import arsc_rt.cli  # noqa: F401 - what `arsc-rt run` imports
from arsc_rt.config import load_job
from arsc_rt.runtime.engine import Job
from arsc_rt.runtime.realtime import RealtimeRunner  # noqa: F401
from arsc_rt.runtime.scheduling import freeze_heap

cfg, raw = load_job(sys.argv[2])
job = Job(cfg, raw, None)
rounds = int(sys.argv[3])
plain, frozen, counts = [], [], []

def churn():
    return [{"t": i, "v": [float(i)]} for i in range(2000)]

def timed():
    alive = churn()  # what a run holds meanwhile (its rows, events): walked by every collection
    t = time.perf_counter()
    gc.collect()
    dt = time.perf_counter() - t
    del alive
    return dt

for _ in range(rounds):
    plain.append(timed())
    _, why = freeze_heap()
    counts.append(gc.get_freeze_count())
    frozen.append(timed())
    gc.unfreeze()
print(json.dumps({"plain": plain, "frozen": frozen, "objects": counts}))
"""


def measure(rounds: int) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(ROOT), str(JOB), str(rounds)],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(quick: bool = False, rounds: int | None = None) -> list[dict]:
    n = rounds or (10 if quick else 40)
    data = measure(n)
    plain_us = np.array(data["plain"]) * 1e6
    frozen_us = np.array(data["frozen"]) * 1e6
    objects = int(np.median(data["objects"]))
    rows = []
    for name, v in (("full collection, heap as set up", plain_us), ("full collection, set-up heap frozen", frozen_us)):
        rows.append(
            {
                "name": name,
                "median_us": float(np.median(v)),
                "p99_us": float(np.percentile(v, 99)),
                "max_us": float(v.max()),
                "sample_periods_p99": float(np.percentile(v, 99) / 2500.0),
            }
        )
    rows[1]["ratio_median_plain_over_frozen"] = float(np.median(plain_us) / np.median(frozen_us))
    rows[1]["objects_frozen"] = objects
    rows[1]["rounds"] = n
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, default=None)
    args = p.parse_args()
    for r in run(args.quick, args.rounds):
        extra = ", ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in r.items()
            if k not in ("name", "median_us", "p99_us")
        )
        print(f"{r['name']:<38} median {r['median_us']:9.1f} µs  p99 {r['p99_us']:9.1f} µs  {extra}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
