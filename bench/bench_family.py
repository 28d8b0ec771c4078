"""A family of plants, each commissioned from a fresh learning cut: ARSC against the oracle.

For every member: ``arsc-rt tune`` (learning cuts on that plant, automatic robust design of
pole case 1), then the job with ARSC and with the frozen-time oracle (same structure and
poles, the true model). Prints one table; the acceptance columns are FINALIZED, the drive
saturated ≤ 5 % of closed-loop time (unless the oracle saturates too) and rms ≤ 2× the
oracle's. Run: ``.venv/bin/python bench/bench_family.py [--quick] [--seeds 1 2 5] [--only WORD…]
[--extra | --others]``.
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

#: (label, --set overrides). Depths declared for the learning cuts are the part's programmed ones.
MEMBERS: list[tuple[str, list[str]]] = [
    ("nominal (seed job)", []),
    ("coefficient 0.5x", ["sim.cutting.coefficient=0.125"]),
    ("coefficient 3x", ["sim.cutting.coefficient=0.75"]),
    ("servo + cutting time constants 2x", ["sim.servo.time_constant_s=0.5", "sim.cutting.time_constant_s=0.4"]),
    (
        "Tv 0.4 s, Tf 0.35 s (the chattering plant)",
        ["sim.servo.time_constant_s=0.4", "sim.cutting.time_constant_s=0.35"],
    ),
    ("spindle 150 rpm", ["job.spindle_rpm=150"]),
    ("spindle 600 rpm", ["job.spindle_rpm=600"]),
    ("noise 5 %", ["sim.noise_pct=5"]),
    (
        "depth 2x steps 0.4/0.8 mm",
        [
            "sim.depth_profile=[[0,0.4],[300,0.4],[300.5,0.8],[700,0.8],[700.5,0.4],[1000,0.4]]",
            "commission.depths_mm=[0.4,0.8]",
        ],
    ),
    (
        "depth 0.1 -> 2 -> 0.1 mm",
        ["sim.depth_profile=[[0,0.1],[500,2.0],[1000,0.1]]", "commission.depths_mm=[0.1,2.0]"],
    ),
    ("set point 250 N", ["setpoint.value=250"]),
    ("set point 100 N", ["setpoint.value=100"]),
    (
        "coefficient 2x, Tv 2x, 450 rpm, noise 3 %",
        ["sim.cutting.coefficient=0.5", "sim.servo.time_constant_s=0.5", "job.spindle_rpm=450", "sim.noise_pct=3"],
    ),
]

#: Members off the table above (other corners of the family), run with ``--extra``.
EXTRA: list[tuple[str, list[str]]] = [
    ("coefficient 2x, 300 rpm", ["sim.cutting.coefficient=0.5"]),
    (
        "noise 3 %, time constants 1.5x",
        ["sim.noise_pct=3", "sim.servo.time_constant_s=0.375", "sim.cutting.time_constant_s=0.3"],
    ),
    (
        "set point 200 N, depth 0.1 -> 1.5 mm",
        [
            "setpoint.value=200",
            "sim.depth_profile=[[0,0.1],[500,1.5],[1000,0.1]]",
            "commission.depths_mm=[0.1,1.5]",
        ],
    ),
]


#: Other members of the family, each at one noise seed (not a seed of the table), run with
#: ``--others``: what a reviewer would try next.
OTHERS: list[tuple[str, list[str], int]] = [
    ("coefficient 2x", ["sim.cutting.coefficient=0.5"], 3),
    ("coefficient 1.5x, noise 2 %", ["sim.cutting.coefficient=0.375", "sim.noise_pct=2"], 4),
    ("time constants 1.5x", ["sim.servo.time_constant_s=0.375", "sim.cutting.time_constant_s=0.3"], 3),
    ("spindle 450 rpm, noise 4 %", ["job.spindle_rpm=450", "sim.noise_pct=4"], 7),
    ("set point 200 N", ["setpoint.value=200"], 4),
    ("set point 120 N, coefficient 0.75x", ["setpoint.value=120", "sim.cutting.coefficient=0.1875"], 3),
    ("Tv 2x only", ["sim.servo.time_constant_s=0.5"], 6),
    (
        "depth 0.5/1.0 mm steps",
        [
            "sim.depth_profile=[[0,0.5],[400,0.5],[400.5,1.0],[800,1.0],[800.5,0.5],[1000,0.5]]",
            "commission.depths_mm=[0.5,1.0]",
        ],
        3,
    ),
]


def row(label: str, overrides: list[str], seed: int = 1) -> dict:
    from arsc_rt.commission import commission_and_run

    t0 = time.perf_counter()
    res = commission_and_run(SOURCE, [*overrides, f"sim.seed={seed}"], case=1)
    a, o = res["arsc"], res["oracle"]
    sat_ok = a["saturated_fraction"] <= 0.05 or o["saturated_fraction"] > 0.05
    # An oracle that faults where ARSC finishes has no rms to compare with: ARSC did better.
    rms_ok = a["error_rms_pct"] <= 2.0 * o["error_rms_pct"] or (
        o["final_state"] == "FAULT" and a["final_state"] == "FINALIZED"
    )
    return {
        "label": label,
        "seed": seed,
        "arsc": a,
        "oracle": o,
        "design": res["design"],
        "ok": a["final_state"] == "FINALIZED" and sat_ok and rms_ok,
        "wall_s": time.perf_counter() - t0,
    }


def fmt(r: dict) -> str:
    a, o = r["arsc"], r["oracle"]

    def cell(s: dict) -> str:
        state = "FIN" if s["final_state"] == "FINALIZED" else "FAULT"
        return (
            f"{s['error_max_pct']:6.1f} {s['error_rms_pct']:5.2f} {s['entry_peak_pct']:6.1f} "
            f"{s['saturated_fraction'] * 100:5.1f} {state:>5}"
        )

    moved = r["design"]["pole_scale"], r["design"]["angle_scale"]
    note = "" if moved == (1.0, 1.0) else f" poles x{moved[0]:g}"
    if not r["design"]["accepted"]:
        # No candidate met every check: the least bad one ran (`arsc-rt tune` exits 3 with the reason).
        note += " design refused"
    return (
        f"{r['label'][:44]:<44} {r['seed']:>2} | {cell(a)} | {cell(o)} | "
        f"{a['error_rms_pct'] / o['error_rms_pct']:5.2f} {'PASS' if r['ok'] else 'FAIL'}{note}"
    )


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="the first 8 members only")
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--only", nargs="+", default=None, help="members whose label contains one of these words")
    p.add_argument("--extra", action="store_true", help="the members off the table instead")
    p.add_argument("--others", action="store_true", help="other members, each at its own seed (--seeds ignored)")
    args = p.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL))
    members = EXTRA if args.extra else MEMBERS[:8] if args.quick else MEMBERS
    runs = [(label, ov, seed) for label, ov in members for seed in args.seeds]
    if args.others:
        runs = list(OTHERS)
    if args.only:
        runs = [r for r in runs if any(w in r[0] for w in args.only)]
    head = "max %  rms % entry%  sat%  state"
    print(f"{'member (pole case 1)':<44} sd | {'ARSC commissioned by learn':^33} | {'frozen-time oracle':^33} | ratio")
    print(f"{'':<44}    | {head} | {head} |  rms")
    passed = 0
    total = 0
    tuned = 0
    for label, ov, seed in runs:
        r = row(label, ov, seed)
        total += 1
        passed += r["ok"]
        tuned += r["design"]["accepted"]
        print(fmt(r), flush=True)
    print(f"{passed}/{total} members meet FINALIZED, saturation <= 5 % (or oracle saturates too), rms <= 2x oracle")
    print(f"{tuned}/{total} designs accepted (`arsc-rt tune` exits 0)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
