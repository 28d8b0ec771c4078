"""Run every benchmark in bench/ and print one table of every speed figure.

    python bench/run_all.py [--quick]

Each bench module exposes ``run(quick: bool) -> list[dict]`` with at least ``name``,
``median_us`` and ``p99_us``; timing figures come from here, never from unit tests (this
machine is a noisy 2-vCPU VM: read the ratios each bench prints next to its floors).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

MODULES = [
    "bench_control",
    "bench_sim",
    "bench_pty_latency",
    "bench_sampler",
    "bench_hil",
    "bench_commission",
    "bench_metrics",
    "bench_gc",
]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (less precise)")
    args = parser.parse_args()
    rows: list[tuple[str, dict]] = []
    failed = 0
    for name in MODULES:
        if not (HERE / f"{name}.py").exists():
            continue
        print(f"== {name}", flush=True)
        try:
            module = importlib.import_module(name)
            for row in module.run(quick=args.quick):
                rows.append((name, row))
        except Exception:  # noqa: BLE001 - one broken bench must not hide the others' figures
            failed += 1
            traceback.print_exc()
    width = max((len(r["name"]) for _, r in rows), default=20)
    print()
    print(f"{'bench':<18} {'figure':<{width}} {'median µs':>12} {'p99 µs':>12}  extra")
    for bench, r in rows:
        extra = {k: v for k, v in r.items() if k not in ("name", "median_us", "p99_us")}
        text = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in extra.items())
        med = r.get("median_us", float("nan"))
        p99 = r.get("p99_us", float("nan"))
        print(f"{bench:<18} {r['name']:<{width}} {med:>12.1f} {p99:>12.1f}  {text}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
