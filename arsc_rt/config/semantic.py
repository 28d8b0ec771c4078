"""Cross-section checks that a per-field schema cannot express.

Dimensions must agree (outputs, θ rows, gain matrices, pole count), poles must lie
strictly inside the unit circle, and the backend must provide the measured channels.
"""

from __future__ import annotations

import math

from arsc_rt.config.schema import FEED_STOP_V, JobConfig, PoleCase
from arsc_rt.errors import ConfigError


def backend_channels(cfg: JobConfig) -> tuple[str, ...]:
    """The selected backend's input channels, after its own cross-checks against the job."""
    from arsc_rt.backends import backend_class
    from hal.base import HalError

    try:
        cls = backend_class(cfg.backend.name)
        own = cfg.backend.own_section()
        cls.check_job(own, cfg.model_dump(mode="python"))
        return cls.section_channels(own)
    except HalError as err:
        raise ConfigError(str(err).splitlines()[0]) from None


def internal_model_order(cfg: JobConfig) -> int:
    """p: order of the internal model of one regulated output."""
    kind = cfg.setpoint.kind
    if kind == "constant":
        return 1
    if kind == "sinusoid":
        return 2
    return len(cfg.setpoint.polynomial)


def closed_loop_order(cfg: JobConfig) -> tuple[int, str]:
    """M = α·N + p·r + s, and the sum written out for error messages."""
    alpha = len(cfg.measurement.outputs)
    m = cfg.model
    d_total = m.d + m.computational_delay
    big_n = max(m.n, d_total + m.m)
    p = internal_model_order(cfg)
    r = len(m.regulated)
    s = len(cfg.control.structure.G0)
    total = alpha * big_n + p * r + s
    return total, f"α·N + p·r + s = {alpha}·{big_n} + {p}·{r} + {s}"


def _short(value: object, limit: int = 60) -> str:
    """``repr`` cut to ``limit`` characters, for one-line error messages."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _shape(rows: list[list[object]]) -> tuple[int, int]:
    if not rows:
        return (0, 0)
    return (len(rows), len(rows[0]))


def check_semantics(cfg: JobConfig) -> None:
    """Every cross-section check, in this order; the first that fails is the one error."""
    _check_model(cfg)
    _check_structure(cfg)
    _check_poles(cfg)
    _check_timing(cfg)
    check_safety(cfg, _check_channels(cfg))


def _check_model(cfg: JobConfig) -> None:
    """model.*: regulated outputs, θ0 and the shapes that follow it; estimator.forgetting."""
    alpha = len(cfg.measurement.outputs)
    beta = cfg.model.inputs
    model = cfg.model

    for i, r in enumerate(model.regulated):
        if r >= alpha:
            raise ConfigError(f"model.regulated[{i}]: got {r}; expected an index below the {alpha} measured outputs")
    if len(set(model.regulated)) != len(model.regulated):
        raise ConfigError(f"model.regulated: got {model.regulated}; expected distinct output indices")

    n_params = alpha * model.n + beta * (model.m + 1)
    if len(model.theta0) != alpha:
        raise ConfigError(f"model.theta0: got {len(model.theta0)} rows; expected one per measured output (α={alpha})")
    for i, row in enumerate(model.theta0):
        if len(row) != n_params:
            raise ConfigError(
                f"model.theta0[{i}]: got {_short(row)} ({len(row)} values); expected α·n + β·(m+1) = "
                f"{alpha}·{model.n} + {beta}·{model.m + 1} = {n_params}"
            )
    if model.adapt is not None and (len(model.adapt) != alpha or any(len(r) != n_params for r in model.adapt)):
        raise ConfigError(
            f"model.adapt: got {_short(model.adapt)} (shape {len(model.adapt)}×"
            f"{len(model.adapt[0]) if model.adapt else 0}); "
            f"expected the shape of model.theta0, {alpha}×{n_params}"
        )

    _check_directions(cfg, n_params)
    if model.known is not None and (len(model.known) != alpha or any(len(r) != n_params for r in model.known)):
        raise ConfigError(
            f"model.known: got shape {len(model.known)}×{len(model.known[0]) if model.known else 0}; "
            f"expected the shape of model.theta0, {alpha}×{n_params}"
        )

    forgetting = cfg.estimator.forgetting
    if isinstance(forgetting, list) and len(forgetting) != alpha:
        raise ConfigError(
            f"estimator.forgetting: got {len(forgetting)} values; expected one number or one per output ({alpha})"
        )


def _check_directions(cfg: JobConfig, n_params: int) -> None:
    """model.directions: one entry per output, each null or finite non-zero rows of θ0's length."""
    alpha = len(cfg.measurement.outputs)
    model = cfg.model
    if model.directions is not None:
        if len(model.directions) != alpha:
            raise ConfigError(
                f"model.directions: got {len(model.directions)} entries; expected one per measured output (α={alpha}),"
                " each null or a list of direction rows"
            )
        for i, dirs in enumerate(model.directions):
            for k, d in enumerate(dirs or []):
                if len(d) != n_params:
                    raise ConfigError(
                        f"model.directions[{i}][{k}]: got {_short(d)} ({len(d)} values); expected a row of"
                        f" model.theta0's length, {n_params}"
                    )
                if not any(v != 0 for v in d) or not all(math.isfinite(v) for v in d):
                    raise ConfigError(
                        f"model.directions[{i}][{k}]: got {_short(d)}; expected a finite, non-zero direction"
                    )
            if dirs is not None and not dirs:
                raise ConfigError(f"model.directions[{i}]: got []; expected null or at least one direction row")


def _check_structure(cfg: JobConfig) -> None:
    """control.structure: the matrix shapes, the free gain names; control.initial_gains."""
    alpha = len(cfg.measurement.outputs)
    beta = cfg.model.inputs
    model = cfg.model
    p = internal_model_order(cfg)
    r = len(model.regulated)
    s = len(cfg.control.structure.G0)
    g = cfg.control.structure
    expected = {
        "G0": (s, s),
        "G1": (s, alpha),
        "G2": (s, p * r),
        "Ky": (beta, alpha),
        "Ke": (beta, s),
        "Kn": (beta, p * r),
    }
    names: list[str] = []
    for key, (rows, cols) in expected.items():
        mat = getattr(g, key)
        if rows == 0 or cols == 0:
            if any(len(row) for row in mat):
                raise ConfigError(
                    f"control.structure.{key}: got {_short(mat)} (shape {_shape(mat)[0]}×{_shape(mat)[1]}); "
                    f"expected empty ({rows}×{cols})"
                )
            continue
        if len(mat) != rows or any(len(row) != cols for row in mat):
            got_cols = sorted({len(row) for row in mat}) if mat else [0]
            raise ConfigError(
                f"control.structure.{key}: got {_short(mat)} (shape {len(mat)}×{'/'.join(map(str, got_cols))}); "
                f"expected {rows}×{cols} (s={s}, α={alpha}, β={beta}, p·r={p * r})"
            )
        for row in mat:
            names.extend(e for e in row if isinstance(e, str))
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"control.structure: got the free gain name(s) {dup} more than once; expected each name once")
    if not names:
        raise ConfigError("control.structure: got no free gains; expected at least one named free gain")
    unknown = sorted(set(cfg.control.initial_gains) - set(names))
    if unknown:
        raise ConfigError(
            f"control.initial_gains: got unknown gain(s) {unknown}; expected names from control.structure {sorted(names)}"
        )


def _check_poles(cfg: JobConfig) -> None:
    """The selected poles and every pole case: the closed loop's order, inside the unit circle."""
    poles = cfg.control.pole_list()
    where = "control.poles" if cfg.control.poles is not None else f"control.pole_cases[{cfg.control.pole_case}]"
    big_m, formula = closed_loop_order(cfg)
    if len(poles) != big_m:
        raise ConfigError(f"{where}: got {len(poles)} poles; expected {big_m} for this structure ({formula})")
    for z in poles:
        if abs(z) >= 1.0:
            raise ConfigError(
                f"{where}: got pole {z:.4g} with |z| = {abs(z):.4g}; expected |z| < 1 (inside the unit circle)"
            )
    cases = cfg.control.pole_cases
    selected = cases.get(cfg.control.pole_case) if cfg.control.poles is None else None
    own_settings = isinstance(selected, PoleCase) and bool(selected.set)
    for case, entry in cases.items():
        specs = cfg.control.case_specs(case)
        count = sum(len(sp.expand()) for sp in specs)
        # A case with settings of its own may have another structure: it is checked against
        # that structure when it is selected (arsc-rt check --set control.pole_case=N); while
        # it is selected, the other cases belong to the file's structure, not to this one.
        has_own = isinstance(entry, PoleCase) and bool(entry.set)
        checkable = case == cfg.control.pole_case or (not has_own and not own_settings)
        if count != big_m and checkable:
            raise ConfigError(f"control.pole_cases[{case}]: got {count} poles; expected {big_m} ({formula})")
        for sp in specs:
            if sp.r >= 1.0:
                raise ConfigError(
                    f"control.pole_cases[{case}]: got pole radius r = {sp.r:.4g}; expected r < 1 (inside the unit circle)"
                )


def _check_timing(cfg: JobConfig) -> None:
    """The set point's frequency, the control period in whole samples, the ring's length."""
    if cfg.setpoint.kind == "sinusoid":
        nyquist = 0.5 / cfg.control.period_s
        if cfg.setpoint.frequency_hz >= nyquist:
            raise ConfigError(
                f"setpoint.frequency_hz: got {cfg.setpoint.frequency_hz}; expected below the control Nyquist "
                f"frequency {nyquist:.4g} Hz"
            )

    spc = cfg.control.period_s * cfg.timing.sample_rate_hz
    if abs(spc - round(spc)) > 1e-6 or round(spc) < 1:
        raise ConfigError(
            f"control.period_s: got {cfg.control.period_s}; expected a whole number of sample periods "
            f"(1/{cfg.timing.sample_rate_hz} s)"
        )
    if cfg.timing.ring_samples < 4 * round(spc):
        raise ConfigError(
            f"timing.ring_samples: got {cfg.timing.ring_samples}; expected at least 4 control periods ({4 * round(spc)})"
        )


def _check_channels(cfg: JobConfig) -> tuple[str, ...]:
    """Every measured output reads a channel the backend provides; returns those channels."""
    name = cfg.backend.name
    available = backend_channels(cfg)
    for i, out in enumerate(cfg.measurement.outputs):
        if out.channel not in available:
            raise ConfigError(
                f"measurement.outputs[{i}].channel: got {out.channel!r}; expected one of the "
                f"{name} backend's channels {list(available)}"
            )
    return available


#: The hard force limit must exceed the largest force set point by this fraction of it: the
#: servo's entry transient and the tooth-to-tooth spread of the peaks must stay below the
#: limit in normal cutting, and a limit at (or below) the set point is a typo, not a choice.
HARD_LIMIT_MARGIN = 0.2
#: Largest sample ring (it is preallocated, in shared memory when the sampler is a process).
RING_MAX_BYTES = 64 << 20


def setpoint_peak(cfg: JobConfig) -> float:
    """The largest magnitude the reference reaches, in the regulated output's unit.

    A sinusoid reaches ``|value| + |amplitude|``; the other kinds hold ``value``. The entry
    ramp runs from the measured output to this reference, so it never goes beyond it.
    """
    sp = cfg.setpoint
    return abs(sp.value) + (abs(sp.amplitude) if sp.kind == "sinusoid" else 0.0)


def check_safety(cfg: JobConfig, available: tuple[str, ...]) -> None:
    """The safety values as safety values: feed hold stops the feed, the hard limit is a limit."""
    a = cfg.actuator
    stop = f"the feed-hold command {FEED_STOP_V} V (the command that stops the feed) must lie in [min_v, max_v]"
    if a.min_v > FEED_STOP_V:
        raise ConfigError(f"actuator.min_v: got {a.min_v}; expected a number <= {FEED_STOP_V}: {stop}")
    if a.max_v <= FEED_STOP_V:
        raise ConfigError(f"actuator.max_v: got {a.max_v}; expected a number > {FEED_STOP_V}: {stop}")
    if not a.min_v <= a.manual_v <= a.max_v:
        raise ConfigError(
            f"actuator.manual_v: got {a.manual_v}; expected a command within [actuator.min_v, actuator.max_v] = "
            f"[{a.min_v}, {a.max_v}]"
        )
    for key, section in cfg.backend.sections().items():
        safe = section.get("safe_command_v", FEED_STOP_V)
        if safe != FEED_STOP_V:
            raise ConfigError(
                f"backend.{key}.safe_command_v: got {safe}; expected {FEED_STOP_V}, the command "
                f"that stops the feed (feed = actuator.feed_per_volt_mm_min × command): feed hold always writes it"
            )

    outputs = cfg.measurement.outputs
    s = cfg.safety
    if any(o.kind == "force_peak" for o in outputs) and s.force_channel not in available:
        raise ConfigError(
            f"safety.force_channel: got {s.force_channel!r}; expected one of the {cfg.backend.name} backend's "
            f"channels {list(available)}: with a force_peak output the hard force limit must watch a real channel"
        )
    force_regulated = [
        i for i in cfg.model.regulated if outputs[i].kind == "force_peak" and outputs[i].channel == s.force_channel
    ]
    if force_regulated:
        peak = setpoint_peak(cfg)
        floor = (1.0 + HARD_LIMIT_MARGIN) * peak
        if s.hard_force_limit_n < floor:
            sp = cfg.setpoint
            what = f"setpoint.value {sp.value}" + (f" + amplitude {sp.amplitude}" if sp.kind == "sinusoid" else "")
            raise ConfigError(
                f"safety.hard_force_limit_n: got {s.hard_force_limit_n}; expected at least {floor:.6g} N, "
                f"{HARD_LIMIT_MARGIN:.0%} above the force set point ({what})"
            )

    width = 2 + len(available)
    ring_bytes = (cfg.timing.ring_samples * width + 1) * 8
    if ring_bytes > RING_MAX_BYTES:
        raise ConfigError(
            f"timing.ring_samples: got {cfg.timing.ring_samples} ({ring_bytes / 2**20:,.0f} MiB for {width} columns "
            f"of float64); expected at most {(RING_MAX_BYTES // 8 - 1) // width:,} samples ({RING_MAX_BYTES >> 20} MiB)"
        )
