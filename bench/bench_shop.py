"""Shop-floor supervision on the simulated bench: wear tracking, overload reactions, savings.

    python bench/bench_shop.py [--seeds 1 2 3] [--jobs 7] [--png docs/shop_wear.png]

Prints, per noise seed, a series of jobs with the same tool and the bench's wear model: per job
the bench's true cutting coefficient, the history's estimate and its error, the wear events;
the job of the true wear-limit crossing against the job in which ``wear_limit`` fired. Then
the overload reaction of each kind at a hidden hard spot (events per run), and the savings
figures of the two-tool job. ``--png`` draws the first seed's history with ``arsc-rt history --plot``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from tests.shop.helpers import run, tool_table, wear_series, write_job  # noqa: E402
from tests.shop.test_reactions import HARD_SPOT, bench_job  # noqa: E402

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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--jobs", type=int, default=7)
    p.add_argument("--png", type=Path, default=None)
    args = p.parse_args()
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL))
    wear(args.seeds, args.jobs, args.png)
    reactions(args.seeds)
    savings()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
