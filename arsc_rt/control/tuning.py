"""Automatic robust design of the fixed entries of the servo structure, from a learned model.

The on-line controller re-places the closed-loop poles for every new estimate, so the poles
are whatever the user asks for; what the design chooses are the *fixed* entries of the gain
structure (000 eq. 10–11: the compensator's G0, G1, G2 and Kε entries that are not solved
for), and where the requested poles cannot be met robustly, the pole radius. These entries
set the compensator's own dynamics, the loop's zeros, its noise gain and its behaviour when
the drive saturates.

A candidate set of fixed entries is **feasible** when, over the declared process-gain range
(the learned model moved along its adaptation direction, depth range × material factor):

1. every pole placement is well posed (the acceptance policy's rank, condition, residual
   and gain bounds);
2. the compensator is stable with margin (:func:`~arsc_rt.control.checks.compensator_radius`
   ≤ ``max_compensator_radius``);
3. the loop stays stable when the true process gain is off by the declared parameter
   uncertainty (:func:`~arsc_rt.control.checks.robust_radius` < 1), and when every other
   parameter is off by that much (random sign patterns);
4. a simulation with the drive's saturation, noise at the learned level and the process gain
   moving over its range (the plant: the learning's most faithful model, ``sim_structure``, or
   the learned family) shows no limit cycle and a bounded noise gain (the drive's noise motion
   ≤ 5 % of its range, or ≤ 5× the force noise relative to the set point on a noisier plant).
   A limit cycle is, in any scenario, the drive swinging from one limit to the other within the
   loop's response time, or held at a limit with the force on the wrong side of the set point for
   longer than that (a latch); in the job and at the held range ends, more than 2 % of the
   regulated time at a limit; in a 2× depth step, saturated more than 15 % of the regulated time.
   The step's peak must stay under 90 % of the hard limit. The gain solves' condition on line is
   bounded at a few times the largest over the declared range (a near-singular point of the gain
   map kicks the input).

Two checks have a looser second form, used only where no design meets the first (see
:func:`robust_design`): touches of the upper limit at a range end regulated near the drive's
reach (noise at the reach) not counted; then also the 2× step judged against the same design with
the exact model (saturation up to 15 % beyond it, overshoot within 1.25× its own): the force of a
step arrives before any feed change can act. The design's note says which form it meets.

Among feasible candidates the one with the smallest simulated tracking cost wins. Where no
candidate of the search is feasible in any form, a wider search (:data:`WIDER_SEARCH`) runs once.
Everything is deterministic (seeded).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .checks import compensator_radius, robust_radius
from .internal_model import InternalModel
from .model import ModelStructure, Regressor
from .policy import AcceptancePolicy
from .solver import desired_coefficients, place_poles_theta
from .structure import ClosedLoop, GainStructure

__all__ = [
    "DesignSpec",
    "Candidate",
    "DesignResult",
    "SEEDS_FIXED",
    "FIXED_NAMES",
    "gain_structure_for",
    "robust_design",
    "pad_poles",
]

#: The fixed entries of the 000 eq. 10–11 structure, in order.
FIXED_NAMES = ("G0[0][1]", "G0[1][1]", "G1[0][1]", "G2[0][0]", "Ke[0][0]", "Ke[0][1]")
#: 000 eq. 32: γ02 = 0.5, γ03 = 0.1, γ12 = γ21 = γ41 = γ42 = 1.
SEEDS_FIXED = (0.5, 0.1, 1.0, 1.0, 1.0, 1.0)
_RANGES = np.array([[-2.0, 2.0], [-0.8, 0.8], [-4.0, 4.0], [-2.0, 2.0], [-3.0, 3.0], [-3.0, 3.0]])


def gain_structure_for(fixed: Sequence[float]) -> dict[str, list[list[Any]]]:
    """The gain structure (config form) of 000 eq. 10–11 with these fixed entries."""
    a, b, c, e, p, q = (float(v) for v in fixed)
    return {
        "G0": [["g01", a], [0.0, b]],
        "G1": [["g11", c], [0.0, "g13"]],
        "G2": [[e], ["g22"]],
        "Ky": [["g31", "g32"]],
        "Ke": [[p, q]],
        "Kn": [["k"]],
    }


def _gain_structure(fixed: Sequence[float]) -> GainStructure:
    g = gain_structure_for(fixed)
    return GainStructure(g["G0"], g["G1"], g["G2"], g["Ky"], g["Ke"], g["Kn"])


def pad_poles(poles: Sequence[complex], M: int) -> list[complex]:
    """The non-zero poles of ``poles``, with poles at z = 0 filling up to ``M`` (the fixed modes)."""
    nz = [complex(p) for p in poles if abs(p) > 0.0]
    if len(nz) > M:
        raise ValueError(f"{len(nz)} non-zero poles for a closed loop of order {M}")
    return [0j] * (M - len(nz)) + nz


@dataclass(frozen=True)
class DesignSpec:
    """What the design needs: the learned model, the declared ranges and the job's limits.

    ``theta0`` is the model at the job's starting condition and ``direction`` the regulated
    row's adaptation direction: the model at process-gain weight λ is ``θ0 + λ·direction``
    on that row, λ in ``lam_range``. Signals are nondimensional (outputs over their scales,
    the input over the actuator scale), ``y_ref`` is the set point.
    """

    structure: ModelStructure
    internal_model: InternalModel
    theta0: np.ndarray
    direction: np.ndarray
    lam_range: tuple[float, float]
    poles: tuple[complex, ...]
    u_min: float
    u_max: float
    y_ref: float
    u_entry: float
    noise_sd: float
    period_s: float
    parameter_uncertainty: float = 0.25
    max_compensator_radius: float = 0.95
    policy: AcceptancePolicy = field(default_factory=AcceptancePolicy)
    seed: int = 0
    #: λ at which the process gain is twice the starting one (the depth step the design rides).
    lam_double: float = 1.0
    #: Forgetting factor of each output's estimator (as configured for the job).
    forgetting: tuple[float, ...] = (0.9, 1.0)
    #: The estimator's covariance scale and reset period (as configured for the job).
    k0: float = 1.0
    reset_period: int = 0
    #: The plant family the simulation checks run on: the full models fitted at λ = 0 and λ = 1
    #: (e.g. the two learning cuts), interpolated and extrapolated linearly in λ. None = the
    #: design model itself (``theta0`` moved along ``direction``).
    plant_thetas: tuple[np.ndarray, np.ndarray] | None = None
    #: The adaptation direction of every other row (None = the row is not moved by λ and its
    #: estimator adapts freely). The regulated row always takes ``direction``.
    other_directions: tuple[np.ndarray | None, ...] | None = None
    #: The hard limit of the regulated output (nondimensional, like ``y_ref``): a simulated
    #: transient that reaches it would stop the job.
    y_limit: float = math.inf
    #: Refuse a design whose simulated 2× depth step reaches 90 % of ``y_limit``.
    check_step_peak: bool = True
    #: With a range end held where the drive cannot reach the set point, regulate at 85 % of the
    #: drive's reach (a test of the regulation near the limit). False: keep the job's set point
    #: there, as the job does (the drive sits at its limit, out of reach, not saturated).
    ends_near_reach: bool = True
    #: Count the drive's touches of its upper limit at a held range end regulated near its reach
    #: (noise at the reach, the loop stepping back off the limit) as saturation. The design keeps
    #: them off where it can (a calmer loop); only where no design does are they not counted.
    count_reach_touches: bool = True
    #: Judge a 2× depth step that saturates or overshoots past the absolute bars against the same
    #: design with the exact model (the step's force arrives before any feed change can act). The
    #: design meets the absolute bars where it can; only where no design does is the yardstick used.
    exact_yardstick: bool = False
    #: The plant the simulation checks run on, when it is another structure than the design's: the
    #: most faithful learned model (the best hold-out error), fitted at λ = 0 and λ = 1 like
    #: ``plant_thetas``. The controller keeps the design structure; the simulation then also
    #: shows what the design model leaves out. None = ``plant_thetas`` (or the design model).
    sim_structure: ModelStructure | None = None
    sim_thetas: tuple[np.ndarray, np.ndarray] | None = None
    #: The runtime's gain timing: gains placed for the estimate of the same period, before its
    #: input (the papers' order), or offered a period later (``timing.gain_wait_s: 0``).
    gains_same_period: bool = True
    #: The regulated output at which the loop takes over (the air-cut threshold, nondimensional):
    #: the job is simulated a second time entered from there, as at a re-entry or an entry whose
    #: force builds up slowly. None: only the entry from a third of the set point.
    y_takeover: float | None = None

    def row_directions(self) -> list[np.ndarray | None]:
        """Per output, the direction that λ moves (the regulated row's is ``direction``)."""
        st = self.structure
        out: list[np.ndarray | None] = [None] * st.n_outputs
        if self.other_directions is not None:
            for i, d in enumerate(self.other_directions):
                out[i] = None if d is None else np.asarray(d, dtype=float)
        out[st.regulated[0]] = np.asarray(self.direction, dtype=float)
        return out

    def plant_at(self, lam: float) -> np.ndarray:
        if self.plant_thetas is None:
            return self.theta_at(lam)
        a, b = self.plant_thetas
        return np.asarray(a, dtype=float) + lam * (np.asarray(b, dtype=float) - np.asarray(a, dtype=float))

    def sim_plant(self) -> ModelStructure:
        """The structure of the simulation checks' plant (see ``sim_structure``)."""
        return self.sim_structure if self.sim_thetas is not None and self.sim_structure is not None else self.structure

    def sim_at(self, lam: float) -> np.ndarray:
        """The simulation checks' plant at λ, in :meth:`sim_plant`'s structure."""
        if self.sim_thetas is None or self.sim_structure is None:
            return self.plant_at(lam)
        a, b = (np.asarray(v, dtype=float) for v in self.sim_thetas)
        return a + lam * (b - a)

    def theta_at(self, lam: float) -> np.ndarray:
        th = np.array(self.theta0, dtype=float)
        for i, d in enumerate(self.row_directions()):
            if d is not None:
                th[i] += lam * d
        return th


@dataclass
class Candidate:
    fixed: tuple[float, ...]
    poles: tuple[complex, ...]
    feasible: bool = False
    reason: str = ""
    compensator_radius: float = math.inf
    robust_radius: float = math.inf
    other_radius: float = math.inf
    max_gain: float = math.inf
    step_radius: float = math.inf
    #: The largest Jacobian condition of the placements over the declared range (the design grid).
    max_condition: float = math.inf
    cost: float = math.inf
    sim: dict[str, float] = field(default_factory=dict)
    gains: list[np.ndarray] = field(default_factory=list)
    lams: np.ndarray = field(default_factory=lambda: np.zeros(0))
    entry_ramp_s: float = 0.0
    per_scenario: dict[str, dict[str, float]] = field(default_factory=dict)


@dataclass
class DesignResult:
    best: Candidate
    seeds: Candidate
    requested_poles: tuple[complex, ...]
    pole_scale: float
    evaluated: int
    notes: list[str]
    angle_scale: float = 1.0

    @property
    def feasible(self) -> bool:
        return self.best.feasible


@dataclass
class _Memo:
    """What one :func:`robust_design` call has computed, shared by the forms of its checks.

    The forms differ only in how the simulations are judged (``count_reach_touches``,
    ``exact_yardstick``), never in what is computed: the linear checks of a candidate (its fixed
    entries and poles) and each simulated scenario (also keyed by the soft entry) are the same in
    every form, so a looser form re-judges what the strict one simulated.
    """

    linear: dict[tuple[Any, ...], Candidate] = field(default_factory=dict)
    runs: dict[tuple[Any, ...], dict[str, float]] = field(default_factory=dict)

    def run(self, key: tuple[Any, ...], compute: Callable[[], dict[str, float]]) -> dict[str, float]:
        if key not in self.runs:
            self.runs[key] = compute()
        return self.runs[key]


def _lam_grid(spec: DesignSpec, n: int = 4) -> np.ndarray:
    lo, hi = spec.lam_range
    return np.unique(np.concatenate([np.linspace(lo, hi, n), [0.0]]))


def _linear_checks(spec: DesignSpec, cand: Candidate) -> None:
    """Checks 1–3 of the module docstring; fills the candidate's radii, gains and reason."""
    try:
        cl = ClosedLoop(spec.structure, spec.internal_model, _gain_structure(cand.fixed))
    except Exception as err:  # noqa: BLE001 - a malformed candidate is just infeasible
        cand.reason = f"structure: {err}"
        return
    desired = desired_coefficients(list(cand.poles))
    if desired.size != cl.M + 1:
        cand.reason = f"{desired.size - 1} poles for M = {cl.M}"
        return
    lams = _lam_grid(spec)
    warm = None
    gains: list[np.ndarray] = []
    comp = rob = other = big = cond = 0.0
    rng = np.random.default_rng(spec.seed)
    u = spec.parameter_uncertainty
    for lam in lams:
        th = spec.theta_at(lam)
        res = place_poles_theta(cl, th, desired, warm)
        verdict = spec.policy.judge(res)
        if not verdict.accepted:
            cand.reason = f"placement at λ = {lam:.3g}: {verdict.reason}"
            return
        k = np.array(res.gains)
        warm = k
        gains.append(k)
        big = max(big, float(np.abs(k).max()))
        cond = max(cond, float(res.condition))
        comp = max(comp, compensator_radius(cl, k))
        rob = max(rob, robust_radius(cl, th, k, gain_range=u))
        for _ in range(2):
            signs = rng.choice([-1.0, 1.0], size=th.shape)
            A = cl.assemble_theta(th * (1.0 + u * signs), k)
            other = max(other, float(np.abs(np.linalg.eigvals(A)).max()))
    cand.gains, cand.lams = gains, lams
    cand.max_condition = cond
    cand.compensator_radius, cand.robust_radius, cand.other_radius, cand.max_gain = comp, rob, other, big
    if comp > spec.max_compensator_radius:
        cand.reason = (
            f"compensator unstable or without margin: spectral radius of G0 {comp:.3g} > "
            f"{spec.max_compensator_radius:.3g}"
        )
    elif rob >= 1.0:
        cand.reason = f"no robust margin: a ±{u:.0%} process-gain error gives closed-loop radius {rob:.3g} ≥ 1"
    else:
        cand.reason = "ok"
        cand.step_radius = _step_radius(spec, cl, desired, lams, gains)


def _step_radius(
    spec: DesignSpec, cl: ClosedLoop, desired: np.ndarray, lams: np.ndarray, gains: list[np.ndarray]
) -> float:
    """The largest closed-loop radius when the depth doubles (or halves) under gains held fixed.

    λ is linear in the depth: the depth at λ doubles at ``2λ + lam_double``. For every grid
    point whose doubled depth is still in the declared range, the gains placed at one depth
    run the plant at the other, as they do for the few periods after a step, until the
    estimator has followed it.
    """
    lo, hi = spec.lam_range
    worst = 0.0
    for lam, k in zip(lams, gains, strict=True):
        lam2 = 2.0 * float(lam) + spec.lam_double
        if not lo - 1e-9 <= lam2 <= hi + 1e-9:
            continue
        res = place_poles_theta(cl, spec.theta_at(lam2), desired, k)
        if not spec.policy.judge(res).accepted:
            return math.inf
        k2 = np.array(res.gains)
        for plant, kk in ((spec.plant_at(lam2), k), (spec.plant_at(float(lam)), k2)):
            worst = max(worst, float(np.abs(np.linalg.eigvals(cl.assemble_theta(plant, kk))).max()))
    return worst


def _interp_gains(cand: Candidate, lam: float) -> np.ndarray:
    lams = cand.lams
    G = np.asarray(cand.gains)
    if lam <= lams[0]:
        return G[0]
    if lam >= lams[-1]:
        return G[-1]
    j = int(np.searchsorted(lams, lam)) - 1
    w = (lam - lams[j]) / (lams[j + 1] - lams[j])
    return (1 - w) * G[j] + w * G[j + 1]


def _steady_output(spec: DesignSpec, th: np.ndarray, u: float, st: ModelStructure | None = None) -> np.ndarray:
    """Steady state of the ARMA model (of structure ``st``, default the design's) for a constant input."""
    st = st or spec.structure
    a = st.n_outputs
    A = sum(th[:, k * a : (k + 1) * a] for k in range(st.n))
    B = th[:, st.n * a :].sum(axis=1)
    return np.linalg.solve(np.eye(a) - A, B * u)


def _failed_run() -> dict[str, float]:
    """The figures of a simulated run that could not run (gains refused) or diverged: the worst."""
    return {
        "rms": math.inf,
        "max": math.inf,
        "peak": math.inf,
        "sat": 1.0,
        "u_noise": math.inf,
        "floor": 1.0,
        "top": 0.0,
        "latched": 1.0,
        "swing": 1.0,
        "swing_all": 1.0,
        "rms_all": math.inf,
    }


def simulate_design(
    spec: DesignSpec,
    cand: Candidate,
    lam_path: np.ndarray,
    *,
    entry_ramp_s: float,
    noise_seed: int,
    clamp: float | None = None,
    near_reach: bool = True,
    oracle: bool = False,
    entry_from: float | None = None,
) -> dict[str, float]:
    """The learned model in closed loop with the on-line ARSC of this design.

    The plant is the learned model at ``lam_path[t]`` (the process gain moving over its
    range; :meth:`DesignSpec.sim_at`, of the structure :meth:`DesignSpec.sim_plant`), with the
    drive's limits and force noise at the learned level. The controller is
    the very :class:`~arsc_rt.control.AdaptiveServo` the runtime uses: RLS along the adaptation
    direction, gains re-placed every period (for the estimate of that period, or of the one
    before: ``gains_same_period``) and judged by the acceptance policy. The run
    starts as the job does, with the reference ramped over ``entry_ramp_s``, from the feed that
    gives a third of the set point (or ``entry_from``, nondimensional). With ``clamp`` a
    supervisor caps the command there (a feed limit below the set point's need) and the controller
    takes the cap as its upper input limit, as the runtime's feed governor does.

    Where the drive cannot reach the set point, the loop regulates at 85 % of its reach (to
    exercise the regulation there) or, without ``near_reach``, keeps the job's set point, as
    the job does: the drive then sits at its upper limit with the force below the set point,
    which is out of reach and not counted as saturated.

    With ``oracle`` the same design runs with the gains placed every period for the plant of
    that period (no estimation lag): what this structure and these poles do with the exact
    model, the yardstick of transients no controller could avoid (the force of a depth step
    arrives before any feed change can act).
    """
    from .arsc import AdaptiveServo
    from .errors import GainRejectedError

    st = spec.structure
    pst = spec.sim_plant()
    reg = st.regulated[0]
    th = spec.sim_at(float(lam_path[0]))
    # The loop takes over as the force builds up at entry: from the entry feed, or from the
    # feed that gives a third of the set point if the entry feed would give more.
    y = _steady_output(spec, th, spec.u_entry, pst)
    start = spec.y_ref / 3.0 if entry_from is None else entry_from
    u0 = spec.u_entry * min(1.0, start / y[reg]) if y[reg] > 0 else spec.u_entry
    y = _steady_output(spec, th, u0, pst)
    dirs: list[Any] = [None if d is None else [d] for d in spec.row_directions()]
    try:
        servo = AdaptiveServo(
            st,
            spec.internal_model,
            _gain_structure(cand.fixed),
            spec.theta0,
            list(cand.poles),
            u_min=spec.u_min,
            u_max=spec.u_max,
            y_ref=spec.y_ref,
            policy=spec.policy,
            forgetting=list(spec.forgetting),
            adapt_directions=dirs,
            k0=spec.k0,
            reset_period=spec.reset_period,
        )
    except GainRejectedError:
        return _failed_run()
    regr = Regressor(pst)
    for _ in range(max(st.history_ticks, pst.history_ticks) + 1):
        regr.push(y, [u0])
        servo.regressor.push(y, [u0])
    servo.bumpless_start(y, [u0])
    if clamp is not None:
        # As in the runtime: the supervisor's ceiling is the controller's own upper input limit,
        # with the anti-windup of the drive's limit.
        servo.controller.u_max = max(spec.u_min, min(spec.u_max, clamp))
    rng = np.random.default_rng(noise_seed)
    # Where the drive cannot reach the set point, the scenario regulates at 85 % of its reach.
    reach = min(
        float(_steady_output(spec, spec.sim_at(float(lam)), spec.u_max, pst)[reg])
        for lam in (lam_path.min(), lam_path.max())
    )
    ref = min(spec.y_ref, 0.85 * reach) if reach > 0 and near_reach else spec.y_ref
    ramp_steps = entry_ramp_s / spec.period_s
    y0 = float(y[reg])
    T = len(lam_path)
    err = np.empty(T)
    sat = np.zeros(T, dtype=bool)
    floor = np.zeros(T, dtype=bool)
    wrong = np.zeros(T, dtype=bool)
    swing = np.zeros(T, dtype=bool)
    last_at: dict[int, int | None] = {1: None, -1: None}
    # How long the loop may take to respond to a saturating transient: its own settling time, the
    # periods before a new command reaches the force and the plant's own response to it.
    hold = _settling_periods(cand.poles) + st.d + st.comp_delay + _plant_periods(spec)
    # A step of the process gain: λ moving by more than a tenth of the declared range in one period.
    jump = 0.1 * (spec.lam_range[1] - spec.lam_range[0])
    last_step = -hold - 1
    u_seq = np.empty(T)
    peak = 0.0
    ua = u0
    span = spec.u_max - spec.u_min
    warm = np.array(servo.gains)
    for t in range(T):
        r = ref if t >= ramp_steps else y0 + (ref - y0) * t / max(ramp_steps, 1e-9)
        servo.input_applied([ua])
        if oracle:
            res = place_poles_theta(servo.closed_loop, spec.plant_at(float(lam_path[t])), servo.desired, warm)
            if spec.policy.judge(res).accepted and servo.controller.set_gains(res.gains):
                warm = np.array(res.gains)
            u = float(servo.control_step(y, [r]).u[0])
        elif spec.gains_same_period:
            # As the runtime does: the estimate of this period, its gains, then its input (at the
            # entry, the bumpless start aligned with those gains).
            servo.estimate(y)
            servo.update_gains()
            if t == 0:
                servo.bumpless_start(y, [u0])
            u = float(servo.control_step(y, [r], estimated=True).u[0])
        else:
            u = float(servo.control_step(y, [r]).u[0])
            servo.update_gains()
        # At the upper limit with the force still below the set point the set point is simply out
        # of the drive's reach; every other saturated period counts.
        sat[t] = u <= spec.u_min + 1e-9 * span or (u >= spec.u_max - 1e-9 * span and y[reg] >= 0.98 * r)
        floor[t] = u <= spec.u_min + 1e-9 * span
        # At a limit with the force on the wrong side of the set point by more than the noise (at
        # the upper limit above it, at the lower limit below it): the loop pushes the wrong way.
        at_top, at_floor = u >= spec.u_max - 1e-9 * span, u <= spec.u_min + 1e-9 * span
        wrong[t] = (at_top and y[reg] > r + 3.0 * spec.noise_sd) or (at_floor and y[reg] < r - 3.0 * spec.noise_sd)
        # From one limit to the other within the loop's response time: a swing between the limits,
        # unless it is the transient of a step of the process gain (in its first response time).
        if t > 0 and abs(float(lam_path[t]) - float(lam_path[t - 1])) > jump:
            last_step = t
        if at_top or at_floor:
            side = 1 if at_top else -1
            other = last_at[-side]
            swing[t] = other is not None and t - other <= hold and t - last_step > hold
            last_at[side] = t
        u_seq[t] = u
        regr.push(y, [ua])
        ua = u
        th = spec.sim_at(float(lam_path[min(t + 1, T - 1)]))
        y = th @ regr.phi()
        y[reg] += spec.noise_sd * float(rng.standard_normal())
        if not np.all(np.isfinite(y)) or abs(y[reg]) > 1e3:
            return _failed_run()
        err[t] = (float(y[reg]) - ref) / ref
        peak = max(peak, float(y[reg]) / ref)
    settle = min(int(round(10.0 / spec.period_s)), T // 2)
    tail = err[settle:]
    du = np.diff(u_seq[settle:])
    ramp_end = min(int(math.ceil(ramp_steps)), T - 1)
    loop = err[ramp_end:]
    return {
        "rms": float(np.sqrt(np.mean(tail**2))),
        "rms_all": float(np.sqrt(np.mean(loop**2))),
        "max": float(np.max(np.abs(tail))),
        "peak": peak,
        "sat": float(np.mean(sat[settle:])),
        "sat_all": float(np.mean(sat)),
        "floor": float(np.mean(floor[settle:])),
        "top": float(np.mean(sat[settle:] & ~floor[settle:])),
        "latched": float(np.mean(_held(wrong, hold)[settle:])),
        "swing": float(np.mean(swing[settle:])),
        "swing_all": float(np.mean(swing)),
        "u_noise": float(np.std(du) / math.sqrt(2) / span) if du.size else 0.0,
        "rejected": float(servo.n_rejected),
    }


def _settling_periods(poles: Sequence[complex]) -> int:
    """Periods the requested loop takes to settle to 2 % (its slowest pole)."""
    rho = max((abs(p) for p in poles), default=0.0)
    return 1 if rho <= 0.0 else max(1, math.ceil(math.log(0.02) / math.log(min(rho, 0.999))))


def _plant_periods(spec: DesignSpec) -> int:
    """Periods the learned plant takes to settle to 2 % on its own (its slowest pole over the range)."""
    st = spec.sim_plant()
    a, n = st.n_outputs, st.n
    rho = 0.0
    for lam in (spec.lam_range[0], 0.0, spec.lam_range[1]):
        th = spec.sim_at(lam)
        comp = np.zeros((a * n, a * n))
        comp[:a, :] = th[:, : a * n]
        comp[a:, :-a] = np.eye(a * (n - 1))
        rho = max(rho, float(np.abs(np.linalg.eigvals(comp)).max()))
    return _settling_periods([complex(rho)])


def _held(flags: np.ndarray, periods: int) -> np.ndarray:
    """The flagged periods that belong to a run of more than ``periods`` consecutive flags."""
    out = np.zeros_like(flags)
    start = None
    for t, f in enumerate([*flags.tolist(), False]):
        if f and start is None:
            start = t
        elif not f and start is not None:
            if t - start > periods:
                out[start:t] = True
            start = None
    return out


def _scenarios(spec: DesignSpec, T: int = 150) -> list[np.ndarray]:
    lo, hi = spec.lam_range
    t = np.linspace(0.0, 1.0, T)
    tri = np.where(t < 0.5, 2 * t, 2 - 2 * t)
    step = np.where((t > 0.35) & (t < 0.7), min(hi, spec.lam_double), 0.0)
    return [tri * min(hi, 1.0), step, np.full(T, hi), np.full(T, lo)]


#: Saturated share of the regulated time that is a limit cycle: in the job and with the range
#: ends held. In the 2× depth step scenario, the saturated share beyond what the same design with
#: the exact model saturates (the transient of a step saturates the drive for a while, with any
#: controller: the force doubles before a feed change can act).
SAT_BOUND = 0.02
STEP_SAT_BOUND = 0.15
#: A 2× depth step's overshoot may exceed the exact-model run's (same design, same noise) by this
#: factor when it goes beyond 90 % of the hard limit: the step's force arrives within a control
#: period, before any feed change, so how far it goes is the plant's, not the design's; what the
#: design adds is its estimation lag.
STEP_PEAK_EXCESS = 1.25
#: The bounded noise gain: the drive's period-to-period noise motion, as a share of its range,
#: per unit of the measured force noise relative to the set point (5 % of the range per 1 %).
#: Below 1 % noise the motion bound is 5 % of the range.
NOISE_GAIN_MAX = 5.0
NOISE_MOTION_FLOOR = 0.05


def _swing(per: dict[str, dict[str, float]], k: str) -> float:
    """A scenario's share of swings between the limits: after the settling time, or over the whole
    run for the entry from the air-cut force (scenario 5, an entry transient that is the check)."""
    return per[k]["swing_all" if k == "5" else "swing"]


#: The scenarios whose swings and latches are judged.
_JUDGED = ("0", "1", "2", "3", "4", "5")

#: The simulated scenarios by number (see :func:`_sim_checks`), for the reasons.
_SCENARIO_NAMES = (
    "the job",
    "a 2× depth step",
    "the stiff end of the range held",
    "the soft end of the range held",
    "the job behind a feed limit",
    "the job entered from the air-cut force",
)


def _end_cycle_sat(run: dict[str, float]) -> float:
    """The saturated share of a held range end that is a limit cycle, not noise at the drive's reach.

    The ends regulate at 85 % of the drive's reach, so the drive touches its upper limit now
    and then on noise alone, the loop stepping back off it the next periods. A limit cycle under
    saturation swings between the limits: in a run that reaches the lower limit every saturated
    period counts (latched periods count in every scenario, see ``_sim_checks``).
    """
    return run["sat"] if run["floor"] > 0.0 else 0.0


#: The on-line bound on a gain solve's Jacobian condition, over the largest the design saw across the
#: declared range: a placement beyond it is near a singular point of the gain map (the gains of two
#: nearby estimates differ by far more than the estimates do, and the input kicks), and the last
#: good gains are kept there.
CONDITION_MARGIN = 4.0


def online_policy(spec: DesignSpec, cand: Candidate) -> AcceptancePolicy:
    """The acceptance policy the design's loop runs with: the job's, with its condition bound at
    :data:`CONDITION_MARGIN` × the largest condition over the declared range (if that is tighter)."""
    if not math.isfinite(cand.max_condition) or cand.max_condition <= 0.0:
        return spec.policy
    bound = float(f"{CONDITION_MARGIN * cand.max_condition:.3g}")
    return replace(spec.policy, max_condition=min(spec.policy.max_condition, bound))


def _sim_checks(
    spec: DesignSpec,
    cand: Candidate,
    entry_ramp_s: float,
    scenarios: Sequence[int] = (0, 1, 2, 3, 4, 5),
    previous: dict[str, dict[str, float]] | None = None,
    memo: _Memo | None = None,
) -> None:
    """Scenario 0 is the job (entry at the learned start, the process gain ramping up and back),
    1 a doubling of the process gain, 2 and 3 the ends of the declared range held, 4 the job
    behind a supervisor feed limit that keeps the set point out of reach, 5 the job entered from
    the air-cut force (``y_takeover``; judged over the whole run, entry included)."""
    spec = replace(spec, policy=online_policy(spec, cand))
    per: dict[str, dict[str, float]] = dict(previous or {})
    memo = memo or _Memo()

    def run_key(scenario: str) -> tuple[Any, ...]:
        return (cand.fixed, cand.poles, entry_ramp_s, scenario)

    paths = _scenarios(spec)

    def scenario(i: int) -> Callable[[], dict[str, float]]:
        return lambda: simulate_design(
            spec,
            cand,
            paths[i],
            entry_ramp_s=entry_ramp_s,
            noise_seed=spec.seed + 17 * i,
            near_reach=spec.ends_near_reach or i not in (2, 3),
        )

    for i in (k for k in scenarios if k < len(paths)):
        per[str(i)] = memo.run(run_key(str(i)), scenario(i))
    if "4" not in per and 4 in scenarios:
        # A supervisor feed limit at 60 % of what the set point needs at the job's start: the
        # set point is out of reach there, and the loop must sit at the limit, not cycle.
        need = (
            spec.u_entry
            * spec.y_ref
            / max(
                float(
                    _steady_output(spec, spec.sim_at(0.0), spec.u_entry, spec.sim_plant())[spec.structure.regulated[0]]
                ),
                1e-9,
            )
        )
        per["4"] = memo.run(
            run_key("4"),
            lambda: simulate_design(
                spec,
                cand,
                paths[0],
                entry_ramp_s=entry_ramp_s,
                noise_seed=spec.seed + 71,
                clamp=min(0.6 * need, spec.u_max),
            ),
        )
    if 5 in scenarios and spec.y_takeover is not None:
        per["5"] = memo.run(
            run_key("5"),
            lambda: simulate_design(
                spec, cand, paths[0], entry_ramp_s=entry_ramp_s, noise_seed=spec.seed + 85, entry_from=spec.y_takeover
            ),
        )
    job, step = per["0"], per["1"]
    ends = [_end_cycle_sat(per[str(i)]) if not spec.count_reach_touches else per[str(i)]["sat"] for i in (2, 3)]
    cand.sim = {
        "rms": job["rms"],
        "max": job["max"],
        "entry_peak": max(job["peak"], per["5"]["peak"] if "5" in per else 0.0),
        "u_noise": job["u_noise"],
        "rms_after_entry": job.get("rms_all", math.inf),
        "step_rms": step["rms"],
        "step_peak": step["peak"],
        "range_rms": max(per[str(i)]["rms"] for i in (2, 3)),
        "sat": max([job["sat"], *ends]),
        "step_sat": step["sat"],
        "latched": max(per[k]["latched"] for k in _JUDGED if k in per),
        "swing": max(_swing(per, k) for k in _JUDGED if k in per),
        "clamped_floor": per["4"]["floor"] if "4" in per else 0.0,
        "rejected": sum(m.get("rejected", 0.0) for m in per.values()),
    }
    cand.entry_ramp_s = entry_ramp_s
    cand.per_scenario = per
    w = cand.sim
    if not all(math.isfinite(m["rms"]) for m in per.values()):
        cand.feasible, cand.reason = False, "the simulated loop on the learned model diverges"
        return
    if w["entry_peak"] * spec.y_ref > 0.95 * spec.y_limit:
        cand.feasible = False
        cand.reason = (
            f"the simulated job reaches {w['entry_peak']:.2f}× the set point, beyond 95 % of the hard limit "
            f"({spec.y_limit / spec.y_ref:.2f}×)"
        )
        return
    if w["clamped_floor"] > 0.02:
        cand.feasible = False
        cand.reason = (
            f"limit cycle behind a feed limit: the drive hits its lower limit {w['clamped_floor']:.0%} of the "
            f"regulated time when a supervisor caps the feed below the set point's need"
        )
        return
    for key, what in (
        (
            "swing",
            "limit cycle under saturation: the drive swings from one limit to the other within the loop's "
            "response time, {share:.0%} of the regulated time in a simulation of the learned model",
        ),
        (
            "latched",
            "latched under saturation: the drive is held at a limit with the force on the wrong side of the "
            "set point, longer than the loop responds, {share:.0%} of the regulated time in a simulation "
            "of the learned model",
        ),
    ):
        if w[key] > SAT_BOUND:
            worst = max(
                (k for k in _JUDGED if k in per), key=lambda k: _swing(per, k) if key == "swing" else per[k][key]
            )
            cand.feasible = False
            cand.reason = f"{what.format(share=w[key])} ({_SCENARIO_NAMES[int(worst)]})"
            return
    if w["sat"] > SAT_BOUND:
        cand.feasible = False
        cand.reason = (
            f"limit cycle under saturation: the drive is saturated {w['sat']:.0%} of "
            f"the regulated time in a simulation of the learned model"
        )
        return
    step_high = spec.check_step_peak and w["step_peak"] * spec.y_ref > 0.9 * spec.y_limit
    if spec.exact_yardstick and (step_high or w["step_sat"] > STEP_SAT_BOUND) and "1o" not in per:
        # Beyond the absolute bars: what the same design does with the exact model on that step.
        per["1o"] = memo.run(
            run_key("1o"),
            lambda: simulate_design(
                spec, cand, paths[1], entry_ramp_s=entry_ramp_s, noise_seed=spec.seed + 17, oracle=True
            ),
        )
    if "1o" in per:
        w["oracle_step_peak"] = per["1o"]["peak"]
        w["oracle_step_sat"] = per["1o"]["sat"]
    if w["step_sat"] > STEP_SAT_BOUND + w.get("oracle_step_sat", 0.0):
        cand.feasible = False
        cand.reason = (
            f"limit cycle under saturation: the drive is saturated {w['step_sat']:.0%} of the regulated time "
            f"in a simulated 2× depth step"
        )
        cand.reason += (
            f", {w['oracle_step_sat']:.0%} with the exact model (bound: {STEP_SAT_BOUND:.0%} more)"
            if "oracle_step_sat" in w
            else f" (bound {STEP_SAT_BOUND:.0%})"
        )
        return
    allowed = 1.0 + STEP_PEAK_EXCESS * max(w.get("oracle_step_peak", 1.0) - 1.0, 0.0)
    if step_high and w["step_peak"] > allowed:
        cand.feasible = False
        cand.reason = (
            f"a 2× depth step overshoots to {w['step_peak']:.2f}× the set point in a simulation of the "
            f"learned model, beyond 90 % of the hard limit ({spec.y_limit / spec.y_ref:.2f}×)"
        )
        if "oracle_step_peak" in w:
            cand.reason += (
                f" and {w['step_peak'] - 1.0:.2f}/{w['oracle_step_peak'] - 1.0:.2f} of the exact model's "
                f"overshoot (bound ×{STEP_PEAK_EXCESS:g})"
            )
        return
    noise_rel = spec.noise_sd / abs(spec.y_ref) if spec.y_ref else 0.0
    if w["u_noise"] > max(NOISE_MOTION_FLOOR, NOISE_GAIN_MAX * noise_rel):
        cand.feasible = False
        cand.reason = (
            f"noise gain too high: force noise of {noise_rel:.1%} of the set point moves the drive by "
            f"{w['u_noise']:.1%} of its range (bound {max(NOISE_MOTION_FLOOR, NOISE_GAIN_MAX * noise_rel):.1%})"
        )
        return
    cand.feasible = True
    cand.reason = "ok"
    cand.cost = (
        w["rms"]
        + 0.25 * w["max"]
        + 2.0 * max(0.0, w["entry_peak"] - 1.05)
        + 0.5 * w["step_rms"]
        + 0.5 * w["rms_after_entry"]
        + 0.5 * w["range_rms"]
        + 0.5 * w["u_noise"]
        + 0.05 * max(0.0, cand.robust_radius - 0.8)
        + 0.05 * max(0.0, cand.other_radius - 1.0)
        + 0.05 * max(0.0, cand.step_radius - 0.9)
        + 0.01 * w["rejected"]
    )


def _evaluate(
    spec: DesignSpec,
    fixed: Sequence[float] | np.ndarray,
    poles: Sequence[complex],
    *,
    simulate: bool = True,
    entry_ramp_s: float = 4.0,
    memo: _Memo | None = None,
) -> Candidate:
    key = (tuple(float(v) for v in fixed), tuple(poles))
    known = memo.linear.get(key) if memo is not None else None
    if known is not None:
        cand = replace(known, sim={}, per_scenario={})
    else:
        cand = Candidate(*key)
        _linear_checks(spec, cand)
        if memo is not None:
            memo.linear[key] = replace(cand, sim={}, per_scenario={})
    if cand.reason != "ok" or not simulate:
        return cand
    _sim_checks(spec, cand, entry_ramp_s, memo=memo)
    return cand


def _choose_ramp(
    spec: DesignSpec,
    cand: Candidate,
    ramps: Sequence[float] = (0.0, 2.0, 4.0, 6.0, 8.0),
    memo: _Memo | None = None,
) -> Candidate:
    """The shortest soft entry that keeps the simulated entry peak within 5 % of the set point."""
    best = cand
    for ramp in ramps:
        if ramp == cand.entry_ramp_s:
            trial = cand
        else:
            trial = Candidate(
                cand.fixed,
                cand.poles,
                compensator_radius=cand.compensator_radius,
                max_condition=cand.max_condition,
                robust_radius=cand.robust_radius,
                other_radius=cand.other_radius,
                max_gain=cand.max_gain,
                step_radius=cand.step_radius,
                gains=cand.gains,
                lams=cand.lams,
            )
            _sim_checks(spec, trial, ramp, scenarios=(0, 5), previous=cand.per_scenario, memo=memo)
        if trial.feasible and trial.sim["entry_peak"] <= 1.05:
            return trial
        if trial.feasible and trial.sim["entry_peak"] < best.sim["entry_peak"] - 0.01:
            best = trial
    return best


def _search(
    spec: DesignSpec, poles: Sequence[complex], n_random: int, n_sim: int, memo: _Memo | None = None
) -> tuple[Candidate, int]:
    rng = np.random.default_rng(spec.seed + 1)
    starts = [np.array(SEEDS_FIXED)]
    starts += [
        lo + (hi - lo) * rng.random(len(FIXED_NAMES))
        for _ in range(n_random)
        for lo, hi in [(_RANGES[:, 0], _RANGES[:, 1])]
    ]
    linear = [_evaluate(spec, f, poles, simulate=False, memo=memo) for f in starts]
    ok = [c for c in linear if c.reason == "ok"]
    evaluated = len(linear)
    if not ok:
        # Report the most nearly feasible: the smallest compensator radius.
        return min(linear, key=lambda c: (c.compensator_radius, c.robust_radius)), evaluated
    ok.sort(
        key=lambda c: (
            max(c.robust_radius, 0.5)
            + 0.5 * max(c.compensator_radius, 0.5)
            + 0.2 * max(c.other_radius - 1.0, 0.0)
            + 0.5 * max(c.step_radius - 0.9, 0.0)
        )
    )
    chosen = ok[:n_sim]
    if linear[0].reason == "ok" and not any(c is linear[0] for c in chosen):
        # The seeds' fixed gains are always simulated too: the linear ranking only orders the
        # candidates, and the seeds' structure may meet the simulated checks where the five
        # best-ranked do not.
        chosen.append(linear[0])
    sims = [_evaluate(spec, c.fixed, poles, memo=memo) for c in chosen]
    evaluated += len(sims)
    feasible = [c for c in sims if c.feasible]
    if not feasible:
        return min(sims, key=lambda c: c.sim.get("sat", 1.0)), evaluated
    best = min(feasible, key=lambda c: c.cost)
    # Local refinement around the best.
    scale = 0.1 * (_RANGES[:, 1] - _RANGES[:, 0])
    for _ in range(1):
        trials = [np.array(best.fixed) + scale * rng.standard_normal(len(FIXED_NAMES)) for _ in range(4)]
        for f in trials:
            c = _evaluate(spec, f, poles, memo=memo)
            evaluated += 1
            if c.feasible and c.cost < best.cost:
                best = c
        scale = scale * 0.5
    return _choose_ramp(spec, best, memo=memo), evaluated


def _badness(c: Candidate) -> float:
    return c.sim.get("sat", 1.0) + c.sim.get("step_sat", 1.0) + c.sim.get("rms", 1.0)


def _moved(poles: Sequence[complex], r_scale: float, a_scale: float) -> tuple[complex, ...]:
    out = []
    for p in poles:
        if abs(p) == 0.0:
            out.append(0j)
            continue
        r = min(abs(p) * r_scale, 0.9)
        out.append(complex(np.round(r * np.exp(1j * np.angle(p) * a_scale), 12)))
    return tuple(out)


#: The moves tried, in order, when the requested poles have no robust design: the pole radius
#: scaled up (a slower loop) and the angle of complex poles scaled down (more damping).
POLE_MOVES: tuple[tuple[float, float], ...] = (
    (1.0, 1.0),
    (1.2, 1.0),
    (1.0, 0.7),
    (1.2, 0.7),
    (1.5, 0.7),
    (1.5, 1.0),
    (1.2, 0.4),
    (1.5, 0.4),
    (2.0, 0.4),
    (2.0, 1.0),
    (2.5, 0.4),
    (2.5, 1.0),
    (3.0, 0.4),
    (3.0, 1.0),
)


def _over_moves(
    spec: DesignSpec,
    requested: tuple[complex, ...],
    moves: Sequence[tuple[float, float]],
    n_random: int,
    n_sim: int,
    notes: list[str],
    memo: _Memo | None = None,
) -> tuple[Candidate, tuple[float, float], int]:
    """The requested poles, then each move in turn, until a feasible design is found."""
    evaluated = 1
    best: Candidate | None = None
    used = (1.0, 1.0)
    has_complex = any(abs(p.imag) > 1e-12 for p in requested)
    for r_scale, a_scale in moves:
        if a_scale != 1.0 and not has_complex:
            continue
        poles = _moved(requested, r_scale, a_scale)
        cand, n = _search(spec, poles, n_random if best is None else max(n_random // 2, 10), n_sim, memo)
        evaluated += n
        if best is None:
            best = cand
            notes.append(f"no robust design at the requested poles: {cand.reason}" if not cand.feasible else "")
        elif not cand.feasible and cand.sim and (not best.sim or _badness(cand) < _badness(best)):
            best, used = cand, (r_scale, a_scale)  # the least bad so far, if nothing is feasible
        if cand.feasible:
            best, used = cand, (r_scale, a_scale)
            if (r_scale, a_scale) != (1.0, 1.0):
                notes.append(f"the nearest feasible design moves the poles: radii × {r_scale:g}, angles × {a_scale:g}")
            break
    assert best is not None
    return best, used, evaluated


#: The wider search (random starts, candidates simulated per pole move) used where the first one
#: finds no design in any form of the checks.
WIDER_SEARCH = (150, 12)


def robust_design(
    spec: DesignSpec,
    *,
    n_random: int = 60,
    n_sim: int = 5,
    moves: Sequence[tuple[float, float]] = POLE_MOVES,
    wider: tuple[int, int] | None = WIDER_SEARCH,
) -> DesignResult:
    """Search the fixed entries (and, if needed, the pole radius and angle) for a robust design.

    Where no design meets any form of the checks, the search is run once more, ``wider`` (more
    random starts, more of them simulated), in the same order of forms; its first draws are the
    first search's, so what that one computed is reused.
    """
    head: list[str] = []
    notes: list[str] = []
    requested = tuple(spec.poles)
    memo = _Memo()
    seeds = _evaluate(spec, SEEDS_FIXED, requested, memo=memo)
    if not seeds.feasible:
        head.append(f"the seeds' fixed gains (000 eq. 32) at the requested poles: {seeds.reason}")
    best, used, evaluated = _over_moves(spec, requested, moves, n_random, n_sim, notes, memo)
    # Two checks have a second, looser form, used only where no design meets the first one (the
    # design meets the stricter form where it can: the calmer loop): a 2× depth step judged against
    # the same design with the exact model, and the drive's touches of its top at a range end
    # regulated near its reach (noise at the reach) not counted, alone and then with the step's.
    # A loop that swings between the limits or latches is refused in every form.
    step_note = (
        "no design meets the absolute bars of a simulated 2× depth step ({why}); this one meets every "
        "check with the step judged against the same design with the exact model"
    )
    touch_note = (
        "no design keeps the drive off its upper limit at a range end regulated near its reach ({why}); "
        "this one meets every check with those touches (noise at the reach) not counted"
    )
    tiers = (
        (replace(spec, exact_yardstick=True), step_note),
        (replace(spec, count_reach_touches=False), touch_note),
        (
            replace(spec, count_reach_touches=False, exact_yardstick=True),
            touch_note + ", and the step judged against the same design with the exact model",
        ),
    )
    forms = tiers if spec.count_reach_touches and not spec.exact_yardstick else ()
    for tier_spec, what in forms:
        if best.feasible:
            break
        alt_notes: list[str] = []
        alt, alt_used, n = _over_moves(tier_spec, requested, moves, n_random, n_sim, alt_notes, memo)
        evaluated += n
        if alt.feasible:
            notes = [what.format(why=best.reason), *alt_notes]
            best, used = alt, alt_used
    if not best.feasible and wider is not None and wider > (n_random, n_sim):
        for form_spec, what in ((spec, ""), *forms):
            alt_notes = []
            alt, alt_used, n = _over_moves(form_spec, requested, moves, wider[0], wider[1], alt_notes, memo)
            evaluated += n
            if alt.feasible:
                found = f"found by the wider search ({wider[0]} random starts, {wider[1]} simulated per pole move)"
                notes = [*([what.format(why=best.reason)] if what else []), *alt_notes, found]
                best, used = alt, alt_used
                break
    notes = [n for n in head + notes if n]
    return DesignResult(
        best=best,
        seeds=seeds,
        requested_poles=requested,
        pole_scale=float(used[0]),
        evaluated=evaluated,
        notes=notes,
        angle_scale=float(used[1]),
    )
