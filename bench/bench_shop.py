"""Shop-floor supervision on the simulated bench: wear tracking, overload reactions, savings.

    python bench/bench_shop.py [--seeds 1 2 3] [--jobs 7] [--png docs/shop_wear.png] [--parts ...]

Prints, per noise seed, a series of jobs with the same tool and the bench's wear model: per job
the bench's true cutting coefficient, the history's estimate and its error, the wear events;
the job of the true wear-limit crossing against the job in which ``wear_limit`` fired. Then
the overload reaction of each kind at a hidden hard spot (events per run), and the savings
figures of the two-tool job. ``--png`` draws the first seed's history with ``arsc-rt history --plot``.
Then the teach-in of a learned set point (a teach-in job, then a controlled job at the learned
set point) and a tool's learned model at a mid-job tool change, against the same job without it.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from tests.shop.helpers import (  # noqa: E402
    learn_tool_models,
    run,
    tool_table,
    two_model_job,
    wear_series,
    write_job,
)
from tests.shop.test_reactions import HARD_SPOT, bench_job  # noqa: E402
from tests.shop.test_teachin import FACTOR, PROGRAMMED, teach_then_control  # noqa: E402
from tests.shop.test_tool_models import _windows  # noqa: E402

WEAR_PER_M, REF, WARNING, LIMIT = 0.12, 0.25, 1.3, 1.5


def wear(seeds: list[int], jobs: int, png: Path | None) -> None:
    print(
        f"wear series: {jobs} jobs of 1000 mm at 0.5 mm, wear_per_m {WEAR_PER_M}, reference {REF}, "
        f"warning {WARNING}x, limit {LIMIT}x"
    )
    for seed in seeds:
        tmp = Path(tempfile.mkdtemp(prefix=f"bench_shop_{seed}_"))
        series = wear_series(
            tmp,
            jobs=jobs,
            seed=seed,
            wear_per_m=WEAR_PER_M,
            tool={"wear": {"reference_coefficient": REF, "warning": WARNING, "limit": LIMIT}},
        )
        print(f"  seed {seed}:  job  true Kc   est Kc   err %   est sd   events")
        worst = 0.0
        for i, j in enumerate(series):
            t = j["summary"]["shop"]["tools"][0]
            err = (t["coefficient"] - j["true_median"]) / j["true_median"] * 100
            worst = max(worst, abs(err))
            events = ",".join(e["event"] for e in j["summary"]["shop"]["events"]) or "-"
            print(
                f"          {i:>4}  {j['true_median']:.4f}  {t['coefficient']:.4f}  {err:+6.2f}  "
                f"{t['coefficient_std']:.4f}   {events}"
            )
        true_limit = next(i for i, j in enumerate(series) if j["true_end"] >= LIMIT * REF)
        fired = next(
            (
                i
                for i, j in enumerate(series)
                if any(e["event"] == "wear_limit" for e in j["summary"]["shop"]["events"])
            ),
            None,
        )
        print(
            f"          worst estimate error {worst:.2f} %; true limit crossing in job {true_limit}, "
            f"wear_limit fired in job {fired}"
        )
        if png is not None and seed == seeds[0]:
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "arsc_rt",
                    "history",
                    str(tmp / "runs"),
                    "--plot",
                    str(png),
                    "--tools",
                    str(tmp / "tools.yaml"),
                ],
                check=True,
                stdout=subprocess.DEVNULL,
            )
            print(f"          plot: {png}")


def reactions(seeds: list[int]) -> None:
    print("overload reactions at a hidden hard spot (0.5 -> 4 mm), feed floor 1200 mm/min, set point 150 N:")
    for kind in ("alarm", "feed_hold", "feed_hold_stop"):
        for seed in seeds:
            tmp = Path(tempfile.mkdtemp(prefix="bench_shop_r_"))
            _, s = run(bench_job(tmp, kind, seed, HARD_SPOT))
            ev = [e for e in s["shop"]["events"] if e["event"] == "overload_reaction"]
            print(
                f"  {kind:<15} seed {seed}: events {len(ev)}, at t = {ev[0]['t_s'] if ev else '-'} s, "
                f"force {ev[0]['force_n'] if ev else '-'} N, end {s['finished_reason']} / {s['final_state']}, "
                f"peak {s['peak_output']:.1f} N"
            )


def savings() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_shop_s_"))
    _, s = run(write_job(tmp, tool_table()))
    print("savings of the two-tool job (configs/tools_job.yaml), conservative feed = the lowest reached:")
    for t in s["shop"]["tools"]:
        print(
            f"  tool {t['tool']}: time {t['machining_time_s']:.1f} s, under control {t['control_time_s']:.1f} s, "
            f"saved {t['time_saved_s']:.1f} s vs {t['conservative_feed_mm_min']:.0f} mm/min, "
            f"force peak {t['force_peak_n']:.1f} N mean {t['force_mean_n']:.1f} N, feed min "
            f"{t['feed_min_mm_min']:.0f} mm/min"
        )


def teach_in(seeds: list[int]) -> None:
    print(
        f"teach-in of tool 1 (0.5 mm, Kc 0.25) at the programmed feed {PROGRAMMED:.0f} mm/min, then a controlled "
        f"job at {FACTOR} x the learned reference; tool 2 at its own 100 N:"
    )
    for seed in seeds:
        tmp = Path(tempfile.mkdtemp(prefix="bench_shop_t_"))
        teach, st, job, s = teach_then_control(tmp, seed)
        t1 = next(e["t_s"] for e in st["shop"]["events"] if e["event"] == "tool_change")
        t2 = next(e["t_s"] for e in s["shop"]["events"] if e["event"] == "tool_change")
        rec = st["shop"]["teach_in"]["1"]
        engaged = [r for r in teach.rows if 2.0 < r.t_s < t1 - 1e-6]
        true = sorted(0.25 * 0.5 * r.feed_mm_min for r in engaged)[len(engaged) // 2]
        sp = FACTOR * rec["reference_n"]
        settled = [r.output for r in job.rows if r.mode == "AUTO" and 10.0 < r.t_s < t2 - 1e-6]
        tool2 = {r.reference for j, t in ((teach, t1), (job, t2)) for r in j.rows if r.t_s > t + 1 and r.mode == "AUTO"}
        print(
            f"  seed {seed}: reference {rec['reference_n']:.2f} N over {rec['periods']} periods (bench force "
            f"{true:.2f} N, {100 * (rec['reference_n'] - true) / true:+.2f} %); controlled job: set point "
            f"{sp:.2f} N, settled mean {sum(settled) / len(settled):.2f} N; tool 2 set points {sorted(tool2)}"
        )


def tool_models(seeds: list[int]) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_shop_m_"))
    models, control = learn_tool_models(tmp)
    print(
        "learned model per tool at a mid-job change (tool 1 learned at Kc 0.25, tool 2 at Kc 0.5; tool 2 cuts 1 mm "
        "after the change): force error max / rms % per window"
    )
    for seed in seeds:
        for with2 in (True, False):
            d = tmp / f"s{seed}_{int(with2)}"
            d.mkdir()
            job, s = run(two_model_job(d, models, control, seed=seed, tool2_model=with2), record=False)
            w = _windows(job, s)
            cells = "  ".join(f"{k} {v[0]:6.2f} / {v[1]:5.2f}" for k, v in w.items())
            label = "tool 2's model " if with2 else "tool 1's model "
            print(f"  seed {seed} {label}: {cells}   ({s['final_state']})")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--jobs", type=int, default=7)
    p.add_argument("--png", type=Path, default=None)
    parts = ("wear", "reactions", "savings", "teach_in", "tool_models")
    p.add_argument("--parts", nargs="+", choices=parts, default=list(parts))
    args = p.parse_args()
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL))
    if "wear" in args.parts:
        wear(args.seeds, args.jobs, args.png)
    if "reactions" in args.parts:
        reactions(args.seeds)
    if "savings" in args.parts:
        savings()
    if "teach_in" in args.parts:
        teach_in(args.seeds)
    if "tool_models" in args.parts:
        tool_models(args.seeds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
