"""What start-up needs beyond a valid config, checked before anything starts.

``arsc-rt check`` runs all of it, so that a job ``check`` accepts also starts: every pole
case that carries settings of its own is validated as if selected, the initial design is
computed by the very function the runtime uses, the backend is created (and a simulated one
builds its plant), and the run directory must lie inside ``record.dir`` on a file system that
takes writes.
"""

from __future__ import annotations

import errno
import os
import tempfile
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from arsc_rt.config.loader import apply_case_settings, read_yaml, validate
from arsc_rt.config.schema import JobConfig
from arsc_rt.errors import ConfigError

#: Bytes written (and fsync'ed) by the probe of the record folder: a full file system refuses them.
PROBE_BYTES = 64 << 10


def check_cases(data: Mapping[str, Any], overrides: Iterable[str] = (), *, selected: Any = None) -> None:
    """Validate the job once per pole case that has settings of its own, as if that case were selected.

    A case's ``set`` may move the set point or other safety values; ``--set control.pole_case=N``
    and a reload can select it, so ``check`` validates it now. ``selected`` (already validated)
    is skipped.
    """
    control = data.get("control")
    if not isinstance(control, dict) or control.get("poles") is not None:
        return
    cases = control.get("pole_cases")
    if not isinstance(cases, dict):
        return
    overrides = list(overrides)
    for case, entry in cases.items():
        if not isinstance(entry, dict) or not entry.get("set") or case == selected:
            continue
        try:
            validate(apply_case_settings(dict(data), [*overrides, f"control.pole_case={case}"]))
        except ConfigError as err:
            raise ConfigError(f"control.pole_cases[{case}].set: with pole case {case} selected: {err}") from None


def initial_design(cfg: JobConfig) -> None:
    """Compute the first gains exactly as the runtime's job does (:func:`arsc_rt.runtime.build.build_law`).

    A design the acceptance policy rejects is not an error (the fallback law starts and the
    gains follow the estimates); anything that raises is.
    """
    from arsc_rt.runtime import build

    # Overflow warnings of a failing design would add lines to the one-line error.
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        try:
            build.build_law(cfg, "arsc")
        except Exception as err:  # noqa: BLE001 - any failure of the design is reported as one line
            failure = err
        else:
            return
    raise ConfigError(
        f"control: got an initial design at model.theta0 that fails ({type(failure).__name__}: {failure}); "
        f"expected gains that can be computed from model.theta0 and the poles"
    ) from None


def backend_checks(cfg: JobConfig) -> None:
    """Create the backend as start-up does (its own section checks); a simulated one also builds its plant.

    A network backend is only created: opening its port or bus is the run's business.
    """
    from arsc_rt.backends import create_backend
    from arsc_rt.runtime import build
    from hal import HalError

    try:
        backend = create_backend(
            cfg.backend.name, build.backend_section(cfg), sample_period_s=1.0 / cfg.timing.sample_rate_hz
        )
        if backend.offline_configure:
            try:
                backend.configure()
            finally:
                backend.close()
    except HalError as err:
        raise ConfigError(
            str(err).splitlines()[0] if str(err) else f"backend.{cfg.backend.name}: {type(err).__name__}"
        ) from None
    except (ValueError, TypeError, ArithmeticError) as err:
        raise ConfigError(
            f"backend.{cfg.backend.name}: got a section the backend cannot be built from ({type(err).__name__}: {err}); "
            f"expected a {cfg.backend.name} section start-up accepts"
        ) from None


def run_dir(cfg: JobConfig, suffix: str = "") -> Path:
    """``record.dir/<job.name><suffix>``, refused unless it lies inside record.dir (symbolic links resolved)."""
    base = Path(cfg.record.dir)
    name = f"{cfg.job.name}{suffix}"
    target = base / name
    inside = target.resolve().is_relative_to(base.resolve()) and target.resolve() != base.resolve()
    if Path(name).name != name or not inside:
        raise ConfigError(
            f"job.name: got {name!r}, which leads to {target.resolve()}; expected a run directory inside "
            f"record.dir ({base.resolve()})"
        )
    return target


def probe_writable(directory: Path, key: str = "record.dir") -> None:
    """Refuse a run directory that cannot be written: create, fill, fsync and remove a probe file.

    The probe goes to ``directory`` or, where it does not exist yet, to its nearest existing
    parent (the run creates the rest): ``check`` leaves nothing behind.
    """
    existing = Path(os.path.abspath(directory))
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{key}: got {str(directory)!r}; expected a directory ({existing} is not one)")
    try:
        fd, probe = tempfile.mkstemp(prefix=".arsc-rt-probe-", dir=existing)
    except OSError as err:
        raise ConfigError(
            f"{key}: got {str(directory)!r}, where {existing} takes no new files ({err.strerror}); "
            f"expected a writable record folder"
        ) from None
    try:
        try:
            os.write(fd, b"\0" * PROBE_BYTES)
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as err:
        why = "full" if err.errno in (errno.ENOSPC, errno.EDQUOT) else "not writable"
        raise ConfigError(
            f"{key}: got {str(directory)!r}, where {existing} is {why} ({err.strerror}); "
            f"expected a record folder with room for the record"
        ) from None
    finally:
        try:
            os.unlink(probe)
        except OSError:
            pass


def load_checked(path: str | Path, overrides: Iterable[str] = ()) -> tuple[JobConfig, dict[str, Any]]:
    """:func:`arsc_rt.config.load_job` plus every check of start-up that does not touch the record folder.

    ``check`` and a reload use it: what it accepts, start-up accepts.
    """
    overrides = list(overrides)
    written = read_yaml(path)
    from arsc_rt.config.tools import apply_tool_model, attach_table

    data = apply_tool_model(apply_case_settings(written, overrides), path)
    cfg = validate(data)
    attach_table(cfg, path)
    check_cases(written, overrides, selected=cfg.control.pole_case)
    initial_design(cfg)
    backend_checks(cfg)
    return cfg, data


def preflight(cfg: JobConfig, out: Path | None = None, *, suffix: str = "") -> Path:
    """The run directory start-up will write (``out``, else inside record.dir), checked writable."""
    target = Path(out) if out is not None else run_dir(cfg, suffix)
    probe_writable(target, "--out" if out is not None else "record.dir")
    return target
