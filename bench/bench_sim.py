"""Simulation speed: the 60 s seed cutting job at full 400 Hz sampling on the virtual clock.

Runs the whole runtime (sampler tick per sample, measurement chain, estimator/input task and
gain task every control period) exactly as ``arsc-rt simulate --fast`` does, without writing
figures, and prints the wall time and the real-time factor. Goal: at most 1 s of wall time.

    python bench/bench_sim.py [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run(quick: bool = False) -> list[dict]:
    from arsc_rt.config import load_job
    from arsc_rt.runtime.engine import Job
    from arsc_rt.service.logs import configure_logging

    configure_logging("json", level="warning")
    cfg, raw = load_job(ROOT / "configs" / "end_milling_al2024.yaml")
    walls, sim_s, samples = [], 0.0, 0
    for _ in range(1 if quick else 5):
        with tempfile.TemporaryDirectory() as out:
            job = Job(cfg, raw, out)
            t0 = time.perf_counter()
            summary = job.run_virtual()
            walls.append(time.perf_counter() - t0)
            sim_s, samples = summary["machining_time_s"], job.sampler.n
    wall = statistics.median(walls)
    return [
        {
            "name": f"seed cutting job, {sim_s:.1f} s simulated, {samples} samples at 400 Hz (with steps.csv)",
            "median_us": wall * 1e6,
            "p99_us": max(walls) * 1e6,
            "wall_s": wall,
            "realtime_factor": sim_s / wall,
            "goal": "<= 1 s wall",
            "met": wall <= 1.0,
        }
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    rows = run(parser.parse_args().quick)
    for r in rows:
        print(
            f"{r['name']}: wall {r['wall_s']:.3f} s (worst {r['p99_us'] / 1e6:.3f} s), "
            f"real-time factor {r['realtime_factor']:.1f}x, goal {r['goal']}: {'met' if r['met'] else 'NOT met'}"
        )


if __name__ == "__main__":
    main()
