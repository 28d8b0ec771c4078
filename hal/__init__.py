"""Hardware backends: the contract (:mod:`hal.base`) and the drivers that implement it.

``hal`` depends on nothing of the application above it: the registry that selects a
backend by its config name lives in :mod:`arsc_rt.backends`, and the simulated backends
live with the simulator (:mod:`arsc_rt.sim.backend`).
"""

from __future__ import annotations

from hal.base import (
    Backend,
    BackendUnavailable,
    HalConfigError,
    HalError,
    LifecycleState,
    Operation,
    Sample,
    StreamingBackend,
    parse_section,
)

__all__ = [
    "Backend",
    "BackendUnavailable",
    "HalConfigError",
    "HalError",
    "LifecycleState",
    "Operation",
    "Sample",
    "StreamingBackend",
    "parse_section",
]
