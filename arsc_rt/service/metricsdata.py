"""What the metrics are made of: the per-task histograms, the process-gain estimate, the shop's view.

:class:`TaskStats` aggregates one task's :class:`~arsc_rt.runtime.loopstats.LoopRecorder`
into histogram buckets (numpy, in bulk, off the hot path). :class:`ShopProvider` is what
the shop-floor supervision (tool table, overload reactions, wear) tells the metrics;
:class:`LawProvider`, the default, gives the process gain from the law's model alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from arsc_rt.runtime.loopstats import LoopReader, LoopRecorder

EXEC_BUCKETS_S = (1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
LATENESS_BUCKETS_S = (1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 0.01, 0.025, 0.1)
#: Period buckets, as multiples of the task's nominal period.
PERIOD_FACTORS = (0.5, 0.8, 0.9, 0.95, 0.98, 0.99, 1.01, 1.02, 1.05, 1.1, 1.2, 1.5, 2.0, 5.0, 10.0)


class ShopProvider(Protocol):
    """What the shop-floor supervision tells the metrics; any value may be absent (None/{})."""

    def reaction_counts(self) -> Mapping[str, int]: ...
    def process_gain(self) -> float | None: ...
    def wear_fraction(self) -> float | None: ...
    def tool(self) -> int | None: ...


def static_process_gain(theta: Any, cfg: Any) -> float | None:
    """The model's steady-state force per feed, in N per (mm/min), from its θ.

    θ row i is ``[-A1[i,:], …, -An[i,:], B0[i,:], …, Bm[i,:]]`` (nondimensional); the steady
    state is ``y = (I − Σ −Ak)⁻¹ (Σ Bj) u``. With a feed output the gain is the ratio of the
    force's to the feed's steady-state response; without one, the force per commanded feed
    (``actuator.feed_per_volt_mm_min`` per volt). None when the model has no finite gain.
    """
    outs = cfg.measurement.outputs
    alpha, n, beta = len(outs), cfg.model.n, cfg.model.inputs
    th = np.asarray(theta, dtype=float)
    if th.size != alpha * (alpha * n + beta * (cfg.model.m + 1)):
        return None
    th = th.reshape(alpha, -1)
    p = sum(th[:, k * alpha : (k + 1) * alpha] for k in range(n))
    b = sum(th[:, alpha * n + j * beta : alpha * n + (j + 1) * beta] for j in range(cfg.model.m + 1))
    try:
        g = np.linalg.solve(np.eye(alpha) - p, b)[:, 0]
    except np.linalg.LinAlgError:
        return None
    reg = cfg.model.regulated[0]
    force = g[reg] * outs[reg].scale
    feed = [i for i, o in enumerate(outs) if o.kind == "feed"]
    per = g[feed[0]] * outs[feed[0]].scale if feed else cfg.actuator.scale_v * cfg.actuator.feed_per_volt_mm_min
    value = float(force / per) if per != 0 else math.nan
    return value if math.isfinite(value) else None


class LawProvider:
    """The default provider: the process gain from the law's θ; no reactions, wear or tool."""

    def __init__(self, job: Any) -> None:
        self.job = job

    def reaction_counts(self) -> Mapping[str, int]:
        return {}

    def process_gain(self) -> float | None:
        theta = self.job.law.theta()
        return static_process_gain(theta, self.job.cfg) if theta else None

    def wear_fraction(self) -> float | None:
        return None

    def tool(self) -> int | None:
        return None


def _finite(value: float | None) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


class ShopAttributes:
    """A provider that reads the shop-floor supervisor's newest values.

    ``shop`` has the attributes ``reaction_counts`` (kind → count), ``process_gain``
    (N per mm/min), ``wear_fraction`` and ``tool``; NaN (or None) means not known yet, and
    then the process gain is taken from ``fallback`` (the law's model) where one is given.
    """

    def __init__(self, shop: Any, fallback: ShopProvider | None = None) -> None:
        self.shop = shop
        self.fallback = fallback

    def reaction_counts(self) -> Mapping[str, int]:
        return dict(self.shop.reaction_counts)

    def process_gain(self) -> float | None:
        value = _finite(self.shop.process_gain)
        if value is None and self.fallback is not None:
            return self.fallback.process_gain()
        return value

    def wear_fraction(self) -> float | None:
        return _finite(self.shop.wear_fraction)

    def tool(self) -> int | None:
        tool = self.shop.tool
        return int(tool) if tool is not None else None


class Histogram:
    """Bucket counts of one histogram, added to in bulk (numpy) by the drain."""

    def __init__(self, bounds: tuple[float, ...]) -> None:
        self.bounds = np.asarray(bounds, dtype=float)
        self.counts = np.zeros(len(bounds) + 1, dtype=np.int64)
        self.sum = 0.0
        self._les = [repr(float(b)) for b in bounds] + ["+Inf"]

    def add(self, values: np.ndarray) -> None:
        if values.size:
            idx = np.searchsorted(self.bounds, values, side="left")  # le: value <= bound
            self.counts += np.bincount(idx, minlength=self.counts.size)
            self.sum += float(values.sum())

    def buckets(self) -> list[tuple[str, float]]:
        return list(zip(self._les, np.cumsum(self.counts).astype(float).tolist()))


class TaskStats:
    def __init__(self, name: str, rec: LoopRecorder, period_s: float) -> None:
        self.name = name
        self.rec = rec
        self.reader: LoopReader = rec.reader()
        self.period_s = period_s
        self.exec = Histogram(EXEC_BUCKETS_S)
        self.period = Histogram(tuple(f * period_s for f in PERIOD_FACTORS))
        self.late = Histogram(LATENESS_BUCKETS_S)
        self.skipped = 0  # whole periods skipped after late wakes (the sampler's overruns)

    def drain(self) -> None:
        periods, exec_s, late, _ = self.reader.drain()
        self.exec.add(exec_s)
        self.period.add(periods)
        if self.name == "sampler":
            self.late.add(late)
            over = late[late >= self.period_s]
            self.skipped += int((over // self.period_s).sum())
