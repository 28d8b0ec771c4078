"""The cutting-job configuration, validated strictly with pydantic.

Every section forbids unknown keys. Units are physical and carried in the key names
(``_n``, ``_mm``, ``_mm_min``, ``_v``, ``_s``, ``_hz``, ``_rpm``); the controller works on
nondimensional signals obtained by dividing by ``measurement.outputs[*].scale`` and
``actuator.scale_v`` (the seeds' nondimensionalization).

Types are strict (``'150'`` is not a number, ``true`` is not a period) and every number is
finite. The checks that span sections, the safety values among them, are in
:mod:`arsc_rt.config.semantic`.
"""

from __future__ import annotations

import cmath
import math
import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, create_model, field_validator, model_validator

from hal.can_bus import CanSection, SignalSpec  # noqa: F401  (importable from here, as before the backends owned them)
from hal.config import FEED_STOP_V, NonNegFloat, Pair, PositiveFloat, Strict
from hal.serial_daq import SerialSection  # noqa: F401

GainEntry = float | str

#: What a job name may be: it names the run directory inside record.dir.
JOB_NAME = re.compile(r"\w(?:[\w .+-]*[\w.+-])?")
JOB_NAME_MAX = 100


# --------------------------------------------------------------------------- job
class JobSection(Strict):
    #: Names the run directory (record.dir/<name>): letters, digits, spaces, '.', '_', '+', '-'.
    name: str = "job"
    material: str = "Al2024"
    tool_diameter_mm: PositiveFloat = 9.525
    flutes: Annotated[int, Field(ge=1, le=16)] = 4
    spindle_rpm: PositiveFloat = 300.0
    path_length_mm: PositiveFloat = 1000.0

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if len(v) > JOB_NAME_MAX:
            raise ValueError(f"{len(v)} characters, more than {JOB_NAME_MAX}")
        if not JOB_NAME.fullmatch(v):
            raise ValueError("not a plain file name")
        return v


# ----------------------------------------------------------------- set point
class SetpointSection(Strict):
    """The servo reference of the regulated output, in its physical unit."""

    kind: Literal["constant", "sinusoid", "modes"] = "constant"
    value: float = 150.0
    amplitude: float = 0.0
    frequency_hz: NonNegFloat = 0.0
    #: For ``kind: modes``: monic polynomial μ^p + c1 μ^(p-1) + … + cp of the internal model,
    #: given as [c1, …, cp]; the reference is then ``value`` (a constant component).
    polynomial: list[float] = Field(default_factory=list)
    #: On entry into closed-loop control (start, and re-entry after an air cut) the reference
    #: ramps from the measured output to the set point over this time; 0 = a step.
    entry_ramp_s: NonNegFloat = 0.0

    @model_validator(mode="after")
    def _check(self) -> "SetpointSection":
        if self.kind == "sinusoid" and self.frequency_hz <= 0:
            raise ValueError("frequency_hz must be > 0 for a sinusoidal set point")
        if self.kind == "modes" and not self.polynomial:
            raise ValueError("polynomial must list the internal-model coefficients for kind 'modes'")
        return self


# ------------------------------------------------------------ measurement
class OutputSpec(Strict):
    kind: Literal["force_peak", "feed", "value"]
    channel: str
    scale: PositiveFloat


class MeasurementSection(Strict):
    outputs: list[OutputSpec] = Field(min_length=1)
    #: Window of the per-tooth peak average: the last control period or the last revolution.
    window: Literal["control_period", "revolution", "tooth"] = "control_period"


class ActuatorSection(Strict):
    min_v: float = 0.0
    max_v: float = 10.0
    scale_v: PositiveFloat = 2.0
    #: Largest change of the command per second (0 = unlimited).
    rate_v_per_s: NonNegFloat = 0.0
    #: The command applied before automatic control starts (open loop / manual).
    manual_v: float = 0.0
    #: The drive's nominal feed per volt at no load, (mm/min)/V: converts the idle and
    #: minimum feeds into commands.
    feed_per_volt_mm_min: PositiveFloat = 450.0

    @model_validator(mode="after")
    def _range(self) -> "ActuatorSection":
        if not self.max_v > self.min_v:
            raise ValueError(f"max_v ({self.max_v}) must be greater than min_v ({self.min_v})")
        return self


class LimitsSection(Strict):
    feed_min_mm_min: NonNegFloat = 0.0
    feed_max_mm_min: PositiveFloat = 6000.0
    #: How far, in %, a measured feed may read over ``feed_max_mm_min`` before the feed governor
    #: cuts the command. ``null``: the feed slope's own resolution, one sample at each end of
    #: the window (2 / samples per control period: 3.3 % at 400 Hz and 0.15 s).
    feed_max_tolerance_pct: Annotated[float, Field(ge=0.0, le=20.0)] | None = None

    @model_validator(mode="after")
    def _range(self) -> "LimitsSection":
        if not self.feed_max_mm_min > self.feed_min_mm_min:
            raise ValueError("feed_max_mm_min must be greater than feed_min_mm_min")
        return self


# ------------------------------------------------------------------ model
class ModelSection(Strict):
    n: Annotated[int, Field(ge=1, le=8)] = 2
    m: Annotated[int, Field(ge=0, le=8)] = 0
    d: Annotated[int, Field(ge=1, le=8)] = 1
    computational_delay: Annotated[int, Field(ge=0, le=4)] = 1
    inputs: Annotated[int, Field(ge=1, le=8)] = 1
    #: Indices (into measurement.outputs) of the regulated outputs.
    regulated: list[Annotated[int, Field(ge=0)]] = Field(default_factory=lambda: [0])
    #: Initial estimates: one row per output, [-A1 … -An, B0 … Bm] flattened (the notation of docs/arsc.md).
    theta0: list[list[float]]
    #: Per-parameter adaptation mask (same shape as theta0): true = adapted, false = fixed.
    adapt: list[list[bool]] | None = None
    #: Per output, optional directions (each a row of theta0's length) along which that
    #: output's parameters adapt: θ_i = θ0_i + Σ w_k d_k, e.g. the line along which the depth
    #: of cut moves the model. Where given it replaces the output's ``adapt`` row.
    directions: list[list[list[float]] | None] | None = None
    #: Parameters known a priori (same shape): kept at theta0 by the learning stage too
    #: (e.g. θ01 = 0: the force does not respond to the drive voltage within one period).
    known: list[list[bool]] | None = None


class EstimatorSection(Strict):
    dead_zone: NonNegFloat = 0.0
    #: Covariance reset to I/k0 every this many control steps (0 = never).
    reset_period: Annotated[int, Field(ge=0)] = 0
    k0: PositiveFloat = 1.0
    #: Forgetting factor: one number, or one per output, each in (0, 1].
    forgetting: float | list[float] = 1.0

    @field_validator("forgetting")
    @classmethod
    def _forgetting(cls, v: float | list[float]) -> float | list[float]:
        values = v if isinstance(v, list) else [v]
        for lam in values:
            if not 0 < lam <= 1:
                raise ValueError(f"forgetting factor {lam} is outside (0, 1]")
        return v


# -------------------------------------------------------------- control
class PoleSpec(Strict):
    """A real pole (``deg`` = 0) or a conjugate pair r∠±deg, repeated ``times``."""

    r: NonNegFloat
    deg: float = 0.0
    times: Annotated[int, Field(ge=1, le=32)] = 1

    def expand(self) -> list[complex]:
        if self.deg % 180 == 0:
            z = self.r * (1 if self.deg % 360 == 0 else -1)
            return [complex(z)] * self.times
        p = cmath.rect(self.r, math.radians(self.deg))
        return [p, p.conjugate()] * self.times


class PoleCase(Strict):
    """A pole case that needs more than its poles: ``set`` holds the other settings of its design.

    ``set`` maps dotted keys to values, exactly like ``--set``; the loader applies them when
    the case is selected, under any command-line ``--set``.
    """

    poles: list[PoleSpec] = Field(min_length=1)
    set: dict[str, Any] = Field(default_factory=dict)


class GainsSection(Strict):
    """Gain structure: each entry a fixed number or the name of a free gain."""

    G0: list[list[GainEntry]] = Field(default_factory=list)
    G1: list[list[GainEntry]] = Field(default_factory=list)
    G2: list[list[GainEntry]] = Field(default_factory=list)
    Ky: list[list[GainEntry]]
    Ke: list[list[GainEntry]] = Field(default_factory=list)
    Kn: list[list[GainEntry]]


class AcceptanceSection(Strict):
    max_residual: PositiveFloat = 1e-6
    max_condition: PositiveFloat = 1e8
    max_gain: PositiveFloat = 1e4
    max_spectral_radius: PositiveFloat = 0.999
    #: Largest spectral radius of the compensator's own matrix G0: above 1 it is unstable by
    #: itself, and a saturated drive turns that into a limit cycle.
    max_compensator_radius: PositiveFloat = 1.0
    #: The gain set must keep the loop stable when the true process gain is this fraction
    #: above or below the estimate (0 = no robustness check).
    robust_gain_margin: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.25


class ControlSection(Strict):
    period_s: PositiveFloat = 0.15
    poles: list[PoleSpec] | None = None
    pole_case: Annotated[int, Field(ge=1)] | None = None
    #: Each case is a list of poles, or a PoleCase (poles plus the settings its design needs).
    #: (The keys are read laxly, so that a JSON copy of the config, whose keys are strings, validates.)
    pole_cases: dict[Annotated[int, Field(strict=False)], list[PoleSpec] | PoleCase] = Field(default_factory=dict)
    structure: GainsSection
    initial_gains: dict[str, float] = Field(default_factory=dict)
    acceptance: AcceptanceSection = Field(default_factory=AcceptanceSection)
    #: Solve for new gains after every this many estimator updates.
    gain_update_every: Annotated[int, Field(ge=1)] = 1
    #: Control steps of open-loop (manual) input before switching to automatic.
    manual_steps: Annotated[int, Field(ge=0)] = 0

    @model_validator(mode="after")
    def _poles(self) -> "ControlSection":
        if self.poles is None and self.pole_case is None:
            raise ValueError("give either poles or pole_case")
        if self.poles is None and self.pole_case not in self.pole_cases:
            known = sorted(self.pole_cases)
            raise ValueError(f"pole_case {self.pole_case} is not in pole_cases {known}")
        return self

    def case_specs(self, case: int) -> list[PoleSpec]:
        entry = self.pole_cases[case]
        return entry.poles if isinstance(entry, PoleCase) else entry

    def pole_list(self) -> list[complex]:
        specs = self.poles if self.poles is not None else self.case_specs(self.pole_case or 0)
        out: list[complex] = []
        for spec in specs:
            out.extend(spec.expand())
        return out


# --------------------------------------------------------------- timing
class RealtimeSection(Strict):
    sched_fifo: bool = True
    sampler_priority: Annotated[int, Field(ge=1, le=99)] = 80
    estimator_priority: Annotated[int, Field(ge=1, le=99)] = 60
    gain_priority: Annotated[int, Field(ge=1, le=99)] = 40
    mlockall: bool = False
    #: Busy-wait this long before each sampler deadline (0 = sleep only).
    spin_us: NonNegFloat = 0.0
    #: sys.setswitchinterval while the sampler is a thread (the GIL hand-over period).
    switch_interval_s: PositiveFloat = 1e-4
    #: CPU to pin the sampler to (-1 = no pinning); Linux numbers CPUs below 8192.
    sampler_cpu: Annotated[int, Field(ge=-1, le=8191)] = -1
    #: Collect once and gc.freeze() the set-up heap before the backend goes live (in each process),
    #: so that a full garbage collection during the run (which holds the GIL) walks only what the
    #: run allocated.
    gc_freeze: bool = True


class TimingSection(Strict):
    sample_rate_hz: PositiveFloat = 400.0
    estimator_budget_s: PositiveFloat = 0.140
    gain_budget_s: PositiveFloat = 0.050
    #: How long the input task waits for the gains of the estimate it has just made, before it
    #: computes the period's input (the papers' order: estimate, gains, input). None = the gain
    #: budget (at most half the estimator's); 0 = no wait, the gains solved for this period's
    #: estimate act from the next period.
    gain_wait_s: NonNegFloat | None = None
    #: The sampler in its own process (the default, chosen by bench/bench_sampler.py: its wake-up
    #: lateness does not depend on the GIL) or as a thread of the daemon (needed for the
    #: in-process python-can virtual bus).
    sampler: Literal["thread", "process"] = "process"
    ring_samples: Annotated[int, Field(ge=64)] = 8192
    realtime: RealtimeSection = Field(default_factory=RealtimeSection)

    @model_validator(mode="after")
    def _check(self) -> "TimingSection":
        if self.gain_wait_s is not None and self.gain_wait_s >= self.estimator_budget_s:
            raise ValueError(
                f"gain_wait_s {self.gain_wait_s:g} must be below estimator_budget_s {self.estimator_budget_s:g} "
                "(the wait is spent inside the input task's period)"
            )
        return self


# --------------------------------------------------------------- safety
class SafetySection(Strict):
    hard_force_limit_n: PositiveFloat = 300.0
    #: Channel checked against the hard limit (per sample, in the sampler).
    force_channel: str = "force_n"
    stale_samples: Annotated[int, Field(ge=1)] = 8
    #: Feed commanded during an air cut, in mm/min (converted to volts open loop).
    idle_feed_mm_min: NonNegFloat = 600.0
    #: Measured peak below this force (N) while the controller expects cutting = air cut.
    air_cut_force_n: NonNegFloat = 10.0
    #: Relative force drop within one control period that signals tool breakage.
    breakage_drop_pct: Annotated[float, Field(gt=0, le=100)] = 70.0
    #: Force (N) above which the tool counts as engaged (for breakage detection).
    engaged_force_n: NonNegFloat = 40.0
    #: What to do when the gain solver keeps failing: keep last good gains, or use the PI law.
    degraded: Literal["hold_gains", "fixed_law"] = "hold_gains"
    #: Consecutive rejected gain updates that count as degraded health.
    degraded_after: Annotated[int, Field(ge=1)] = 20
    #: Conservative fixed PI law (nondimensional): u = u0 + kp e + ki Σe.
    fallback_kp: float = 0.3
    fallback_ki: float = 0.3


# -------------------------------------------------------------- backends
class FaultSpec(Strict):
    kind: Literal["nan", "stale", "spike", "disconnect", "breakage"]
    at_s: NonNegFloat
    duration_s: NonNegFloat = 0.0
    value: float = 0.0


class ServoSimSection(Strict):
    time_constant_s: PositiveFloat = 0.25
    #: Feed per volt at zero cutting force, (mm/min)/V.
    gain: PositiveFloat = 450.0
    #: Volts of drive input cancelled by each newton of cutting force (the force reaction).
    force_reaction_v_per_n: NonNegFloat = 2.0 / 150.0


class CuttingSimSection(Strict):
    time_constant_s: PositiveFloat = 0.20
    #: Steady peak force per (depth × feed): N / (mm · mm/min).
    coefficient: PositiveFloat = 0.25
    #: Tool wear: the coefficient rises by this fraction of itself per metre of cut
    #: (path travelled with a depth of cut > 0); 0 = no wear.
    wear_per_m: NonNegFloat = 0.0
    #: Length the tool has already cut at the start of the job, mm (carries the wear across jobs).
    initial_cut_length_mm: NonNegFloat = 0.0


class RobotSimSection(Strict):
    M_kg: PositiveFloat = 100.0
    Mc_kg: PositiveFloat = 125.0
    m_kg: PositiveFloat = 10.0
    L0_m: PositiveFloat = 0.8
    lc0_m: PositiveFloat = 0.4
    l0_m: PositiveFloat = 0.5
    dL_m: float = 0.2
    Fv: PositiveFloat = 100.0
    kt: PositiveFloat = 1200.0
    wa: NonNegFloat = 0.2
    #: The plant's own discrete period (the paper's T).
    period_s: PositiveFloat = 0.05


class SimSection(Strict):
    plant: Literal["cutting", "robot"] = "cutting"
    depth_profile: list[Pair] = Field(default_factory=lambda: [(0.0, 0.2), (500.0, 1.0), (1000.0, 0.2)])
    noise_pct: NonNegFloat = 1.0
    seed: Annotated[int, Field(ge=0)] = 1
    runout_pct: NonNegFloat = 0.0
    #: Fraction of each tooth period during which the tooth cuts (radial engagement).
    engagement: Annotated[float, Field(gt=0, le=1)] = 0.5
    servo: ServoSimSection = Field(default_factory=ServoSimSection)
    cutting: CuttingSimSection = Field(default_factory=CuttingSimSection)
    robot: RobotSimSection = Field(default_factory=RobotSimSection)
    faults: list[FaultSpec] = Field(default_factory=list)

    @field_validator("depth_profile")
    @classmethod
    def _profile(cls, pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if len(pts) < 1:
            raise ValueError("depth_profile needs at least one [x_mm, depth_mm] point")
        xs = [p[0] for p in pts]
        if any(b <= a for a, b in zip(xs, xs[1:])):
            raise ValueError(f"x_mm values must increase strictly; got {xs}")
        if any(p[1] < 0 for p in pts):
            raise ValueError("depth_mm values must be >= 0")
        return pts


class RecordSection(Strict):
    dir: str = "runs"
    flush_rows: Annotated[int, Field(ge=1)] = 20
    raw_samples: bool = False
    figures: bool = True


class ServiceSection(Strict):
    #: Seconds between WATCHDOG=1 pings when NOTIFY_SOCKET/WATCHDOG_USEC do not say.
    watchdog_s: PositiveFloat = 5.0
    status_every_s: PositiveFloat = 1.0


class MetricsLabels(Strict):
    """Labels on every exported metric, to tell the daemons of a fleet apart."""

    #: The machine this daemon runs on; None = the host name.
    machine: str | None = None
    #: The job; None = job.name.
    job: str | None = None

    @field_validator("machine", "job")
    @classmethod
    def _label(cls, v: str | None) -> str | None:
        if v is not None and (not v.strip() or len(v) > 128 or not v.isprintable()):
            raise ValueError("a label value must be 1 to 128 printable characters")
        return v


class MetricsSection(Strict):
    """Prometheus metrics of the daemon (``arsc-rt run``); needs the ``metrics`` extra."""

    enabled: bool = False
    #: The address the HTTP endpoint listens on (an IP address; 127.0.0.1 keeps it on the host).
    address: str = "127.0.0.1"
    #: The TCP port of the endpoint; 0 = any free port (the ``metrics_serving`` event names it).
    port: Annotated[int, Field(ge=0, le=65535)] = 9732
    #: Also write the metrics to this file for node_exporter's textfile collector (a ``.prom``
    #: file in an existing directory), every ``textfile_every_s`` and at stop; None = no file.
    textfile: str | None = None
    textfile_every_s: Annotated[float, Field(ge=0.1, le=3600.0)] = 10.0
    labels: MetricsLabels = Field(default_factory=MetricsLabels)

    @field_validator("address")
    @classmethod
    def _address(cls, v: str) -> str:
        import ipaddress

        try:
            ipaddress.ip_address(v)
        except ValueError:
            raise ValueError(f"{v!r} is not an IP address (e.g. 127.0.0.1, 0.0.0.0, ::1)") from None
        return v

    @field_validator("textfile")
    @classmethod
    def _textfile(cls, v: str | None) -> str | None:
        import os

        if v is None:
            return v
        if not v.endswith(".prom"):
            raise ValueError(f"{v!r} does not end in .prom (node_exporter's textfile collector reads only *.prom)")
        folder = os.path.dirname(v) or "."
        if not os.path.isdir(folder):
            raise ValueError(f"the directory {folder!r} does not exist")
        return v


class RunSection(Strict):
    #: Duration of the run in seconds; 0 = until the path is finished.
    duration_s: NonNegFloat = 0.0
    #: Closed-loop time after which the error statistics are measured.
    settle_s: NonNegFloat = 10.0
    #: Upper bound of simulated time (guards against a job that never finishes).
    max_time_s: PositiveFloat = 600.0


class SimulationModel(Strict):
    """A learned model of another structure than ``model`` (n, m, d), fitted to the first and the
    deepest learning cut: the plant of the automatic design's simulation checks."""

    n: Annotated[int, Field(ge=1, le=8)]
    m: Annotated[int, Field(ge=0, le=8)]
    d: Annotated[int, Field(ge=1, le=8)]
    thetas: list[list[list[float]]] = Field(min_length=2, max_length=2)


class CommissionSection(Strict):
    """The learning cut and the automatic robust design (``arsc-rt learn``, ``design --auto``, ``tune``)."""

    #: Depths of cut of the learning cuts, in mm. On the simulated bench each is a constant-depth
    #: cut; on a machine the operator sets each one up. Two or more depths give the adaptation
    #: direction from data; none = one cut on the job's own path.
    depths_mm: list[PositiveFloat] | None = None
    #: Declared depth range of the job (mm) for the robust design; default: the learning depths.
    depth_range_mm: list[PositiveFloat] | None = Field(default=None, min_length=2, max_length=2)
    #: Material uncertainty: the process gain may be this factor above or below the learned one.
    material_factor: Annotated[float, Field(ge=1.0, le=10.0)] = 1.5
    #: Relative uncertainty of the other (not adapted) parameters the design must tolerate.
    parameter_uncertainty: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.25
    #: Control periods of excitation per learning cut.
    steps: Annotated[int, Field(ge=40, le=5000)] = 180
    #: Seed of the excitation sequence.
    seed: int = 7
    #: The excitation keeps the force under this fraction of safety.hard_force_limit_n.
    force_fraction: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.75
    #: Force measurement noise per control period (N rms) the design assumes; ``arsc-rt learn``
    #: writes the learning cut's force residual here. None = 1 % of the set point.
    noise_n: NonNegFloat | None = None
    #: The full models fitted to the first and the deepest learning cut (written by ``arsc-rt
    #: learn``): the plant family the design's simulation checks run on. None = the model itself.
    learned_thetas: list[list[list[float]]] | None = None
    #: The learning cuts' model with the best hold-out error, when that is another structure than
    #: ``model`` (written by ``arsc-rt tune``): the design's simulation checks run on it, so that they
    #: see what the design model leaves out. None = ``learned_thetas``.
    simulation_model: SimulationModel | None = None


class JobConfig(Strict):
    job: JobSection = Field(default_factory=JobSection)
    setpoint: SetpointSection = Field(default_factory=SetpointSection)
    measurement: MeasurementSection
    actuator: ActuatorSection = Field(default_factory=ActuatorSection)
    limits: LimitsSection = Field(default_factory=LimitsSection)
    model: ModelSection
    estimator: EstimatorSection = Field(default_factory=EstimatorSection)
    control: ControlSection
    timing: TimingSection = Field(default_factory=TimingSection)
    safety: SafetySection = Field(default_factory=SafetySection)
    #: The backend's name and its own section; the model is built from the backend registry
    #: (see :func:`backend_section_model`).
    backend: "BackendSection" = Field(default_factory=lambda: BackendSection())
    record: RecordSection = Field(default_factory=RecordSection)
    service: ServiceSection = Field(default_factory=ServiceSection)
    run: RunSection = Field(default_factory=RunSection)
    commission: CommissionSection = Field(default_factory=CommissionSection)
    #: The shop-floor supervision (tool table, overload reactions, wear, history); see arsc_rt.config.tools.
    shop: "ShopSection | None" = None
    metrics: MetricsSection = Field(default_factory=MetricsSection)

    @property
    def safe_command_v(self) -> float:
        """The feed-hold command, in volts: the command that stops the feed (validated to lie in the actuator range)."""
        return FEED_STOP_V

    def samples_per_control(self) -> int:
        return max(1, round(self.control.period_s * self.timing.sample_rate_hz))


# -------------------------------------------------------------- backends
class _BackendSectionBase(Strict):
    """``backend:``: the backend's ``name`` and the sections of the registered backends.

    Each registered backend (:mod:`arsc_rt.backends`) brings its own section model under its
    section key; the selected backend's section must be present. Sections of other backends
    may be present too (a hardware-in-the-loop job keeps the simulated plant its DAQ
    simulator runs).
    """

    name: str = "sim"

    @field_validator("name")
    @classmethod
    def _known(cls, name: str) -> str:
        from arsc_rt.backends import names

        known = names()
        if name not in known:
            raise ValueError(f"unknown backend {name!r}; expected one of {', '.join(known)}")
        return name

    @model_validator(mode="after")
    def _has_section(self) -> "_BackendSectionBase":
        key = self.section_key()
        if getattr(self, key, None) is None:
            raise ValueError(f"backend {self.name!r} needs its own section backend.{key}")
        return self

    def section_key(self) -> str:
        """The key of the selected backend's own section."""
        from arsc_rt.backends import section_key

        return section_key(self.name)

    def sections(self) -> dict[str, dict[str, Any]]:
        """Every backend section present, by key, as plain mappings."""
        out: dict[str, dict[str, Any]] = {}
        for key in type(self).model_fields:
            value = getattr(self, key)
            if key != "name" and value is not None:
                out[key] = value.model_dump(mode="python") if isinstance(value, BaseModel) else dict(value)
        return out

    def own_section(self) -> dict[str, Any]:
        """The selected backend's own section, as a plain mapping."""
        own = getattr(self, self.section_key(), None)
        if isinstance(own, BaseModel):
            return own.model_dump(mode="python")
        return dict(own or {})


def backend_section_model() -> type[_BackendSectionBase]:
    """The ``backend:`` model: a name plus one optional section per registered backend."""
    from arsc_rt.backends import section_models

    fields: dict[str, Any] = {
        key: ((model if model is not None else dict[str, Any]) | None, None) for key, model in section_models().items()
    }
    return create_model("BackendSection", __base__=_BackendSectionBase, **fields)


BackendSection = backend_section_model()

from arsc_rt.config.tools import ShopSection  # noqa: E402 - the shop section builds on the types above

JobConfig.model_rebuild()
