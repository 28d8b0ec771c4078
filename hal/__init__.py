"""Hardware backends, selected by a config string like python-can's interfaces.

``BACKENDS`` maps a backend name to ``(module, class)``; the module is imported only
when that backend is created, so ``python-can`` and ``pyserial`` are needed only by the
backends that use them.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from hal.base import (
    Backend,
    BackendUnavailable,
    HalConfigError,
    HalError,
    LifecycleState,
    Operation,
    Sample,
)

BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("hal.sim_bench", "SimBench"),
    "robot_sim": ("hal.sim_bench", "RobotSim"),
    "can": ("hal.can_bus", "CanBackend"),
    "serial": ("hal.serial_daq", "SerialBackend"),
    "linuxcnc": ("hal.linuxcnc", "LinuxcncBackend"),
}


def backend_class(name: str) -> type[Backend]:
    """Import and return the class of backend ``name``.

    Raises
    ------
    BackendUnavailable
        If the name is unknown or the backend's driver library is not installed.
    """
    try:
        module_name, class_name = BACKENDS[name]
    except KeyError:
        known = ", ".join(sorted(BACKENDS))
        raise BackendUnavailable(
            f"backend.name: unknown backend {name!r}; expected one of {known}"
        ) from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise BackendUnavailable(
            f"backend {name!r} is unavailable: cannot import {module_name} ({err})"
        ) from err
    return getattr(module, class_name)


def create_backend(
    name: str, section: Mapping[str, Any], *, sample_period_s: float
) -> Backend:
    """Create (but do not configure) backend ``name`` with its config ``section``."""
    return backend_class(name)(section, sample_period_s=sample_period_s)


__all__ = [
    "BACKENDS",
    "Backend",
    "BackendUnavailable",
    "HalConfigError",
    "HalError",
    "LifecycleState",
    "Operation",
    "Sample",
    "backend_class",
    "create_backend",
]
