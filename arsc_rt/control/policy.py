"""Acceptance of newly computed gains.

A gain set goes to the controller only if the solve was well posed and the
result is safe: finite and bounded gains, full expected rank, a moderate
Jacobian condition number, a small coefficient residual and a stable designed
closed loop.  With the model at hand (:meth:`AcceptancePolicy.judge_loop`) it must
also have a stable compensator (an unstable one runs away whenever the drive
saturates: a 0 V / full-scale limit cycle) and keep the loop stable under a
declared process-gain error.  Otherwise the controller keeps its last good gains
(000 CASE 2 would otherwise apply 1e11-sized gains at the structurally singular
point γ01 = γ02 + γ03).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InvalidParameterError
from .solver import PlacementResult

__all__ = ["AcceptancePolicy", "Verdict"]


@dataclass(frozen=True)
class Verdict:
    """Decision on one placement result.

    Attributes
    ----------
    accepted : bool
        True if the gains may be applied.
    reason : str
        ``"ok"`` or the first failed check, e.g. ``"condition 3.2e+12 > 1e+08"``.
    """

    accepted: bool
    reason: str


@dataclass(frozen=True)
class AcceptancePolicy:
    """Bounds a placement result must satisfy.

    Parameters
    ----------
    max_residual : float, default 1e-6
        Largest max-abs coefficient error.
    max_condition : float, default 1e8
        Largest Jacobian condition number (over its numerical rank).
    max_gain : float, default 1e4
        Largest absolute gain.
    max_spectral_radius : float, default 0.999
        Largest spectral radius of the designed closed loop.
    max_compensator_radius : float, default inf
        Largest spectral radius of the compensator's own matrix G0 (checked by
        :meth:`judge_loop`): an unstable compensator runs away whenever the drive saturates.
    robust_gain_margin : float, default 0
        The loop must stay stable (radius < 1) with the true process gain this fraction
        above or below the estimate (checked by :meth:`judge_loop`; 0 = not checked).
    """

    max_residual: float = 1e-6
    max_condition: float = 1e8
    max_gain: float = 1e4
    max_spectral_radius: float = 0.999
    max_compensator_radius: float = math.inf
    robust_gain_margin: float = 0.0

    @property
    def checks_loop(self) -> bool:
        """True if :meth:`judge_loop` has anything to check."""
        return math.isfinite(self.max_compensator_radius) or self.robust_gain_margin > 0.0

    def judge_loop(self, closed_loop: Any, theta: Any, gains: Any) -> Verdict:
        """The checks that need the model: compensator stability and robust margin."""
        from .checks import compensator_radius, robust_radius

        if math.isfinite(self.max_compensator_radius):
            rc = compensator_radius(closed_loop, gains)
            if not rc <= self.max_compensator_radius:
                return Verdict(
                    False, f"compensator unstable: spectral radius of G0 {rc:.4g} > {self.max_compensator_radius:.4g}"
                )
        if self.robust_gain_margin > 0.0:
            rr = robust_radius(closed_loop, theta, gains, gain_range=self.robust_gain_margin)
            if not rr < 1.0:
                return Verdict(
                    False,
                    f"no robust margin: a ±{self.robust_gain_margin:.0%} process-gain error "
                    f"gives closed-loop radius {rr:.4g} >= 1",
                )
        return _OK

    def __post_init__(self) -> None:
        if not (0.0 <= self.robust_gain_margin < 1.0):
            raise InvalidParameterError(f"robust_gain_margin must be in [0, 1); got {self.robust_gain_margin!r}")
        for name in ("max_residual", "max_condition", "max_gain", "max_spectral_radius", "max_compensator_radius"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or math.isnan(value):
                raise InvalidParameterError(f"{name} must be a positive number; got {value!r}")

    def judge(self, result: PlacementResult) -> Verdict:
        """Accept or reject a placement result, giving the first failed check."""
        gains = result.gains
        gl = (gains if type(gains) is np.ndarray else np.asarray(gains, dtype=float)).ravel().tolist()
        if not math.isfinite(sum(gl)):
            bad = [n for n, g in zip(result.names, gl, strict=True) if not math.isfinite(g)]
            return Verdict(False, f"non-finite gains {', '.join(bad) or '(overflow)'}")
        if gl and max(map(abs, gl)) > self.max_gain:
            magnitudes = list(map(abs, gl))
            worst = magnitudes.index(max(magnitudes))
            return Verdict(False, f"gain {result.names[worst]} = {gl[worst]:.3g}; |gain| > {self.max_gain:.3g}")
        if result.rank < result.expected_rank:
            return Verdict(False, f"rank {result.rank} < expected {result.expected_rank} (singular gain equations)")
        if not result.condition <= self.max_condition:
            return Verdict(False, f"condition {result.condition:.3g} > {self.max_condition:.3g}")
        if not result.residual <= self.max_residual:
            return Verdict(False, f"residual {result.residual:.3g} > {self.max_residual:.3g}")
        if not result.spectral_radius <= self.max_spectral_radius:
            return Verdict(False, f"spectral radius {result.spectral_radius:.4g} > {self.max_spectral_radius:.4g}")
        return _OK


_OK = Verdict(True, "ok")  # immutable, shared by every accepted result
