"""Timing of one ARSC control cycle for the seeds' cutting structure.

Run as ``python bench/bench_control.py`` (add ``--quick`` for a short run).

What is timed
-------------
* ``full cycle``: :meth:`AdaptiveServo.control_step` (regressor, RLS update of
  both outputs, next input) followed by :meth:`AdaptiveServo.update_gains`
  (snapshot, warm-started gain solve with M = 7, acceptance policy, atomic
  swap), every cycle.  The model is the seeds' ARV(2) structure (000 eq. 1)
  with the eq. 29 estimates and the eq. 32 fixed gains, CASE 1 poles (seven
  at 0.21).  The loop is closed around an exact ARV(2) plant whose parameters
  differ from eq. 29 by up to ±10 % and a small input dither, so the estimate
  moves every cycle and every solve does real Newton steps.
* the same cycle split into its parts, re-run in isolation on the same data:
  ``RLS`` (both outputs), ``input`` (servo law), ``solve`` (warm start),
  ``solve cold`` (from zero gains), ``accept+swap``.
* ``scipy place_poles``: :func:`scipy.signal.place_poles` on a 7-state
  problem (A = Φ̂ of the cutting structure with zero free gains, seeded random
  B).  scipy cannot place CASE 1 (seven poles at 0.21: the multiplicity must
  be ≤ rank B), so it is timed with seven distinct poles 0.18 … 0.24, with
  1 input (direct formula) and with 2 inputs (method YT, whose robustness
  iteration runs to its maxiter=30 on such clustered poles).  It solves a
  different (full state feedback) problem and is only a reference of cost.
* the seeds' figure: 190 ms per cycle on an 8 MHz 8086 + 8087 (000 §4), of
  which 140 ms estimation + input and 50 ms gain update; the full cycle is
  also split that way (``control_step`` / ``update_gains``, timed inside the
  same cycles) so that each part can be set against the seeds' part.

Numbers depend on the machine; the script prints what it measured, with the
speed-up over the seeds' figure for each comparable row.
"""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arsc_rt.control import (  # noqa: E402
    AcceptancePolicy,
    AdaptiveServo,
    ClosedLoop,
    GainStructure,
    InternalModel,
    ModelStructure,
    desired_coefficients,
    place_poles_theta,
    realize,
    split_theta,
)

SEED_CYCLE_US = 190_000.0
SEED_ESTIMATION_INPUT_US = 140_000.0
SEED_GAIN_UPDATE_US = 50_000.0
GOAL_US = 300.0  # the acceptance goal for the full-cycle median (docs/arsc.md §10)
PHI1 = np.array([[-0.12, -0.16], [0.07, -0.28]])
PHI2 = np.array([[-0.03, -0.17], [0.1, -0.06]])
THETA_EQ29 = np.hstack([-PHI1, -PHI2, [[0.0], [0.5]]])
CASE1 = [0.21] * 7


def _setup() -> tuple[ModelStructure, InternalModel, GainStructure]:
    structure = ModelStructure(n_outputs=2, n_inputs=1, n=2, m=0, d=1, regulated=(0,))
    gains = GainStructure(
        G0=[["g01", 0.5], [0.0, 0.1]],
        G1=[["g11", 1.0], [0.0, "g13"]],
        G2=[[1.0], ["g22"]],
        Ky=[["g31", "g32"]],
        Ke=[[1.0, 1.0]],
        Kn=[["k"]],
    )
    return structure, InternalModel.constant(), gains


def _row(name: str, samples_ns: list[int], note: str = "", seeds_us: float | None = None) -> dict[str, Any]:
    us = np.asarray(samples_ns, dtype=float) / 1e3
    row = {
        "name": name,
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "n": int(us.size),
        "note": note,
    }
    if seeds_us is not None:
        row["seeds_us"] = seeds_us
        row["speedup_vs_seeds"] = seeds_us / row["median_us"]
    return row


def _seed_row(name: str, us: float, note: str) -> dict[str, Any]:
    return {"name": name, "median_us": us, "p99_us": us, "n": 0, "note": note}


def _time(fn: Callable[[], Any], reps: int) -> list[int]:
    out = []
    clock = time.perf_counter_ns
    for _ in range(reps):
        t0 = clock()
        fn()
        out.append(clock() - t0)
    return out


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run the benchmark; rows ``{"name", "median_us", "p99_us", "n", "note"}``.

    Rows that have a counterpart in the seeds' figures also carry ``seeds_us``
    and ``speedup_vs_seeds``.
    """
    n_cycles = 300 if quick else 3000
    warmup = 50
    structure, im, gains = _setup()
    rng = np.random.default_rng(0)
    theta_true = THETA_EQ29 * (1 + rng.uniform(-0.1, 0.1, size=THETA_EQ29.shape))
    A, B = split_theta(structure, theta_true)
    servo = AdaptiveServo(structure, im, gains, THETA_EQ29, CASE1, u_min=-10, u_max=10, y_ref=1.0, k0=1.0)

    y_hist = [np.zeros(2), np.zeros(2)]
    ua_prev = np.zeros(1)
    u_next = np.zeros(1)
    dither = 0.02 * rng.normal(size=n_cycles + warmup)
    noise = 1e-3 * rng.normal(size=(n_cycles + warmup, 2))
    log: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (y, applied u, theta before solve)
    full: list[int] = []
    first: list[int] = []
    second: list[int] = []
    clock = time.perf_counter_ns
    for t in range(n_cycles + warmup):
        y = -A[0] @ y_hist[-1] - A[1] @ y_hist[-2] + B[0] @ ua_prev + noise[t]
        ua = u_next + dither[t]
        servo.input_applied(ua)
        t0 = clock()
        step = servo.control_step(y)
        t1 = clock()
        servo.update_gains()
        t2 = clock()
        if t >= warmup:
            full.append(t2 - t0)
            first.append(t1 - t0)
            second.append(t2 - t1)
        log.append((y, ua, servo.theta))
        u_next = step.u
        y_hist.append(y)
        ua_prev = ua

    rows = [
        _row("full cycle (RLS + input + solve + accept)", full, f"accepted {servo.n_accepted}", SEED_CYCLE_US),
        _row("  estimation + input (control_step)", first, "same cycles", SEED_ESTIMATION_INPUT_US),
        _row("  gain update (update_gains)", second, "same cycles", SEED_GAIN_UPDATE_US),
    ]
    # Parts, replayed on the same data with fresh objects in the same order.
    rows += _parts(structure, im, gains, log, warmup)
    rows += _scipy_rows(structure, im, gains, 60 if quick else 400)
    rows.append(_seed_row("seeds: 8086+8087, 8 MHz (000 §4)", SEED_CYCLE_US, "full cycle"))
    rows.append(_seed_row("  seeds: estimation + input", SEED_ESTIMATION_INPUT_US, "000 §4"))
    rows.append(_seed_row("  seeds: gain update", SEED_GAIN_UPDATE_US, "000 §4"))
    return rows


def _parts(
    structure: ModelStructure,
    im: InternalModel,
    gains: GainStructure,
    log: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    warmup: int,
) -> list[dict[str, Any]]:
    servo = AdaptiveServo(structure, im, gains, THETA_EQ29, CASE1, u_min=-10, u_max=10, y_ref=1.0, k0=1.0)
    est, reg, ctrl, cl = servo.estimator, servo.regressor, servo.controller, servo.closed_loop
    policy = AcceptancePolicy()
    desired = desired_coefficients(CASE1)
    t_rls, t_in, t_solve, t_cold, t_acc, iters = [], [], [], [], [], []
    clock = time.perf_counter_ns
    warm = np.array(servo.gains)
    for t, (y, ua, _) in enumerate(log):
        t0 = clock()
        if reg.ready:
            est.update(reg.phi(), y)
        reg.push(y, ua)
        t1 = clock()
        ctrl.step(y, 1.0)
        t2 = clock()
        theta = est.theta
        result = place_poles_theta(cl, theta, desired, warm)
        t3 = clock()
        if policy.judge(result).accepted and ctrl.set_gains(result.gains):
            warm = np.array(result.gains)
        t4 = clock()
        place_poles_theta(cl, theta, desired)
        t5 = clock()
        if t >= warmup:
            t_rls.append(t1 - t0)
            t_in.append(t2 - t1)
            t_solve.append(t3 - t2)
            t_acc.append(t4 - t3)
            t_cold.append(t5 - t4)
            iters.append(result.iterations)
    it = np.asarray(iters)
    return [
        _row("  RLS update (2 outputs) + regressor", t_rls),
        _row("  next input (servo law)", t_in),
        _row("  gain solve, warm start", t_solve, f"Newton steps mean {it.mean():.2f}, max {it.max()}"),
        _row("  accept + swap", t_acc),
        _row("  gain solve, cold start (reference)", t_cold, "not part of the cycle"),
    ]


def _scipy_rows(structure: ModelStructure, im: InternalModel, gains: GainStructure, reps: int) -> list[dict[str, Any]]:
    try:
        from scipy.signal import place_poles as scipy_place
    except ImportError:  # pragma: no cover - bench without scipy
        return [
            {
                "name": "scipy place_poles",
                "median_us": float("nan"),
                "p99_us": float("nan"),
                "n": 0,
                "note": "scipy not installed",
            }
        ]
    cl = ClosedLoop(structure, im, gains)
    Phi, Gamma, _ = realize(structure, THETA_EQ29)
    A = cl.assemble(Phi, Gamma, np.zeros(cl.n_free))
    distinct = list(np.linspace(0.18, 0.24, 7))
    b_rng = np.random.default_rng(1)
    b1 = b_rng.normal(size=(7, 1))
    b2 = b_rng.normal(size=(7, 2))
    rows = [
        _row(
            "scipy.signal.place_poles, 7 states, 1 input",
            _time(lambda: scipy_place(A, b1, distinct), reps),
            "state feedback, 7 distinct poles 0.18..0.24 (direct)",
        ),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # YT warns that its robustness iteration hit maxiter
        rows.append(
            _row(
                "scipy.signal.place_poles, 7 states, 2 inputs (YT)",
                _time(lambda: scipy_place(A, b2, distinct), max(5, reps // 20)),
                "same poles; iterates to maxiter=30 on clustered poles",
            )
        )
    return rows


def _print(rows: list[dict[str, Any]]) -> None:
    width = max(len(r["name"]) for r in rows)
    print(f"{'what':<{width}}  {'median µs':>11}  {'p99 µs':>11}  {'n':>5}  {'vs seeds':>9}  note")
    for r in rows:
        speed = f"{r['speedup_vs_seeds']:>8.0f}×" if "speedup_vs_seeds" in r else " " * 9
        print(f"{r['name']:<{width}}  {r['median_us']:>11.1f}  {r['p99_us']:>11.1f}  {r['n']:>5}  {speed}  {r['note']}")
    full = next(r for r in rows if r["name"].startswith("full cycle"))
    scipy_rows = [r for r in rows if r["name"].startswith("scipy") and np.isfinite(r["median_us"])]
    solve = next(r for r in rows if "warm start" in r["name"])
    verdict = "met" if full["median_us"] <= GOAL_US else "NOT met"
    print(
        f"\nfull cycle median {full['median_us']:.1f} µs: {SEED_CYCLE_US / full['median_us']:.0f}× faster than the "
        f"seeds' 190 ms; goal ≤ {GOAL_US:.0f} µs {verdict} on this machine."
    )
    if scipy_rows:
        print(
            f"warm-started gain solve {solve['median_us']:.1f} µs vs scipy.signal.place_poles "
            f"{scipy_rows[0]['median_us']:.1f} µs (1 input, a different problem: reference of cost only)."
        )


if __name__ == "__main__":
    _print(run(quick="--quick" in sys.argv[1:]))
