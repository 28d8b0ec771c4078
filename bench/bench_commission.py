"""Wall time of commissioning one job: learning cuts → automatic robust design (≤ 10 s).

Runs ``arsc-rt tune``'s pipeline in process for the seed job's pole case 1 (the default case of
the preset), then for every pole case, and prints the wall times (best of ``--repeat``). Then,
once each, two plants whose design takes longer paths: one of the family met only by a looser
form of the checks (``LOOSER``), and one beyond the family that no design meets (``REFUSED``:
every form is searched, then the next structures by hold-out error, before ``tune`` exits 3).
Run: ``.venv/bin/python bench/bench_commission.py``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import structlog

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SOURCE = ROOT / "configs" / "sources" / "end_milling_al2024.yaml"
BUDGET_S = 10.0
#: Set point 250 N, seed 2: met with the 2× depth step judged against the exact model's.
LOOSER = ["setpoint.value=250", "sim.seed=2"]
#: Servo and cutting time constants 3x (beyond the family's 2x), seed 2: refused (no robust margin).
REFUSED = ["sim.servo.time_constant_s=0.75", "sim.cutting.time_constant_s=0.6", "sim.seed=2"]


def measure_paths() -> tuple[float, float]:
    """Wall times of learn -> design for the ``LOOSER`` and the ``REFUSED`` plant (pole case 1)."""
    from arsc_rt.config.loader import apply_overrides, read_yaml
    from arsc_rt.design import tune

    out = []
    for overrides, accepted in ((LOOSER, True), (REFUSED, False)):
        raw = apply_overrides(read_yaml(SOURCE), [*overrides, "control.pole_case=1"])
        t0 = time.perf_counter()
        _, rep = tune(raw, cases=[1])
        out.append(time.perf_counter() - t0)
        assert rep["designs"][1]["accepted"] is accepted, (overrides, rep["designs"][1]["reason"])
    return out[0], out[1]


def measure(repeat: int) -> tuple[float, float, float]:
    """Best-of-``repeat`` wall times: learning cuts, learn → design of case 1, all four cases."""
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL))
    from arsc_rt.config import validate
    from arsc_rt.config.loader import read_yaml
    from arsc_rt.design import tune
    from arsc_rt.runtime.learn import run_learning

    raw = read_yaml(SOURCE)
    cfg = validate(raw)
    learn_s, one_s, all_s = [], [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        run_learning(cfg)
        learn_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        _, rep = tune(raw, cases=[1])
        one_s.append(time.perf_counter() - t0)
        assert rep["designs"][1]["accepted"], rep["designs"][1]["reason"]
    t0 = time.perf_counter()
    tune(raw)
    all_s.append(time.perf_counter() - t0)
    return min(learn_s), min(one_s), min(all_s)


def run(quick: bool = False) -> list[dict]:
    """For bench/run_all.py: the commissioning wall times (µs columns hold the wall time)."""
    learn, one, every = measure(1 if quick else 2)
    return [
        {"name": "learning cuts", "median_us": learn * 1e6, "p99_us": learn * 1e6},
        {
            "name": "learn -> design, one job",
            "median_us": one * 1e6,
            "p99_us": one * 1e6,
            "budget_s": BUDGET_S,
            "ok": one <= BUDGET_S,
        },
        {"name": "learn -> design, 4 cases", "median_us": every * 1e6, "p99_us": every * 1e6},
        *(
            {"name": f"learn -> design, {what}", "median_us": t * 1e6, "p99_us": t * 1e6}
            for what, t in zip(("looser form", "refused"), measure_paths(), strict=True)
        ),
    ]


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--repeat", type=int, default=2)
    args = p.parse_args()
    learn, one, every = measure(args.repeat)
    learn_s, one_s, all_s = [learn], [one], [every]
    print(f"{'learning cuts (2 depths, 180 periods each)':<52} {min(learn_s):7.2f} s")
    print(
        f"{'learn -> automatic design, pole case 1 (one job)':<52} {min(one_s):7.2f} s"
        f"   budget {BUDGET_S:.0f} s: {'PASS' if min(one_s) <= BUDGET_S else 'FAIL'}"
    )
    print(f"{'learn -> automatic design, all four pole cases':<52} {min(all_s):7.2f} s")
    looser, refused = measure_paths()
    print(f"{'learn -> design met by a looser form (250 N, seed 2)':<52} {looser:7.2f} s")
    print(f"{'learn -> design refused (time constants 3x, seed 2)':<52} {refused:7.2f} s")
    return 0 if min(one_s) <= BUDGET_S else 1


if __name__ == "__main__":
    raise SystemExit(main())
