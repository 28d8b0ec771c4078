"""The one registry of hardware backends, selected by ``backend.name`` (as python-can's interfaces).

:data:`BACKENDS` maps a backend name to ``(module, class)``; the module is imported only
when that backend is used, so a driver library is needed only by the backend that uses it.
Third-party packages add backends without an edit here, through the entry-point group
``arsc_rt.backends`` (``name = "package.module:Class"``); a built-in name wins over an
entry point of the same name.

Adding a built-in backend is one new module (a :class:`hal.base.Backend` subclass, with its
config model) and one line in :data:`BACKENDS`; see ``docs/backends.md``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any

from hal.base import Backend, BackendUnavailable

#: Entry-point group through which installed packages register backends.
ENTRY_POINT_GROUP = "arsc_rt.backends"

#: Built-in backends: name -> (module, class).
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("arsc_rt.sim.backend", "SimBench"),
    "robot_sim": ("arsc_rt.sim.backend", "RobotSim"),
    "can": ("hal.can_bus", "CanBackend"),
    "serial": ("hal.serial_daq", "SerialBackend"),
    "linuxcnc": ("hal.linuxcnc", "LinuxcncBackend"),
}


def _entry_points() -> dict[str, tuple[str, str]]:
    found: dict[str, tuple[str, str]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        module, _, attr = ep.value.partition(":")
        found.setdefault(ep.name, (module.strip(), attr.strip()))
    return found


def registry() -> dict[str, tuple[str, str]]:
    """Every known backend: the built-ins, then the installed entry points."""
    return {**BACKENDS, **{k: v for k, v in _entry_points().items() if k not in BACKENDS}}


def names() -> list[str]:
    return sorted(registry())


def backend_class(name: str) -> type[Backend]:
    """Import and return the class of backend ``name``.

    Raises
    ------
    BackendUnavailable
        One line naming the backend: the name is unknown, its module cannot be imported
        (a missing driver library, say), or it does not name a :class:`Backend` subclass.
    """
    known = registry()
    try:
        module_name, class_name = known[name]
    except (KeyError, TypeError):
        raise BackendUnavailable(
            f"backend.name: unknown backend {name!r}; expected one of {', '.join(sorted(known))}"
        ) from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise BackendUnavailable(f"backend {name!r} is unavailable: cannot import {module_name} ({err})") from None
    try:
        return _backend_in(module, module_name, class_name)
    except BackendUnavailable as err:
        raise BackendUnavailable(f"backend {name!r} is unavailable: {err}") from None


def _backend_in(module: Any, module_name: str, class_name: str) -> type[Backend]:
    obj: Any = module
    for part in class_name.split("."):
        obj = getattr(obj, part, None)
    if not (isinstance(obj, type) and issubclass(obj, Backend)):
        raise BackendUnavailable(f"{module_name}:{class_name} is not a hal.base.Backend subclass")
    return obj


def import_backend_class(module_name: str, class_name: str) -> type[Backend]:
    """The backend class ``class_name`` (a dotted qualified name) of module ``module_name``."""
    return _backend_in(importlib.import_module(module_name), module_name, class_name)


def section_key(name: str) -> str:
    """The key of backend ``name``'s own section under ``backend:`` (usually its name)."""
    return backend_class(name).config_key or name


def create_backend(name: str, section: Mapping[str, Any], *, sample_period_s: float) -> Backend:
    """Create (but do not configure) backend ``name`` with its config ``section``."""
    return backend_class(name)(section, sample_period_s=sample_period_s)


def section_models() -> dict[str, Any]:
    """The config model of each backend section key, for the job schema (``None``: a free mapping).

    A registered backend that cannot be imported contributes no model here; selecting it
    still fails with its one-line :class:`BackendUnavailable`.
    """
    models: dict[str, Any] = {}
    for _, key, cls in available():
        model = cls.config_model()
        if key not in models or models[key] is None:
            models[key] = model
    return models


def available() -> list[tuple[str, str, type[Backend]]]:
    """(name, section key, class) of every registered backend that can be imported, by name."""
    out: list[tuple[str, str, type[Backend]]] = []
    for name in names():
        try:
            cls = backend_class(name)
        except BackendUnavailable:
            continue
        out.append((name, cls.config_key or name, cls))
    return out


__all__ = [
    "BACKENDS",
    "available",
    "ENTRY_POINT_GROUP",
    "backend_class",
    "create_backend",
    "names",
    "registry",
    "section_key",
    "section_models",
]
