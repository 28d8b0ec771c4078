"""Shared fixtures (the shipped configs, loaded and overridden; the CLI in a subprocess) and the slow marker.

``pytest -m "not slow"`` is the quick loop (under a minute): it leaves out the tests listed in
:data:`SLOW`, each of which takes seconds (an end-to-end run in real time, a learning cut and
design, a compare of six controllers, …). Measured with ``pytest --durations``; a test file or
folder named there is slow as a whole, a ``file::test`` entry only that test (every parameter).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
CUTTING = CONFIGS / "end_milling_al2024.yaml"
ROBOT = CONFIGS / "robot_arm_tracking.yaml"
SEEDS = CONFIGS / "end_milling_al2024_seeds.yaml"


#: Folders, files and tests (``file::name``, every parametrization) that the quick loop leaves out.
SLOW = (
    # Real time, real processes, real pseudo-terminals: every test takes seconds.
    "tests/faults/",
    "tests/hil/",
    "tests/linuxcnc/",
    "tests/runtime/test_daemon.py",
    "tests/runtime/test_procsampler.py",
    # Learning cuts and the automatic design, end to end.
    "tests/sim/test_commission.py",
    "tests/test_cli.py::test_learn_writes_a_model_fragment_with_the_fit_report",
    # Full 60 s simulated jobs of the shipped presets (several seeds and cases each), and compares of six.
    "tests/sim/test_presets.py",
    "tests/test_cli.py::test_compare_prints_one_table",
    "tests/test_user_surface.py::test_compare_prints_no_log_and_no_bare_nan",
    # The README's full default job, and a job in real time next to its simulation.
    "tests/test_readme.py::test_the_run_command_simulates_the_default_job_and_prints_the_summary",
    "tests/test_user_surface.py::test_run_on_the_sim_backend_writes_the_same_figures_as_simulate",
    # One CLI process per bad config (the acceptance test runs every case in one process, also slow).
    "tests/config/test_bad_configs.py::test_bad_config_is_rejected_with_one_clear_line",
    "tests/config/test_bad_configs.py::test_acceptance_every_bad_config_exits_2_with_one_line_within_bounds",
    "tests/config/test_paths.py::test_job_name_cannot_write_outside_record_dir",
    # Over a second each on an idle machine (several CLI processes, figures, or seconds of real time).
    "tests/test_cli.py::test_a_job_check_accepts_starts",
    "tests/test_cli.py::test_report_redraws_figures",
    "tests/test_cli.py::test_config_errors_are_one_line_and_exit_2_for_every_command",
    "tests/test_cli.py::test_design_json_reports_gains_coefficients_residual_and_verdict",
    "tests/test_user_surface.py::test_a_terminal_gets_short_lines_and_a_pipe_or_log_json_gets_json",
    "tests/test_user_surface.py::test_figures_have_units_titles_and_legends_beside_the_data",
    "tests/test_user_surface.py::test_version_and_the_old_fast_flag",
    "tests/test_user_surface.py::test_without_matplotlib_the_daemon_runs_and_skips_the_figures_with_one_warning",
    "tests/test_user_surface.py::test_daq_sim_process_exits_after_its_host_closed_the_port",
    "tests/test_user_surface.py::test_building_the_package_gives_no_setuptools_warning",
    "tests/test_errors_cli.py::test_an_unwritable_record_folder_is_one_line_and_exit_2",
    "tests/test_errors_cli.py::test_report_on_a_folder_without_a_record_is_one_line_and_exit_2",
    "tests/test_errors_cli.py::test_a_can_interface_that_does_not_exist_is_one_line_and_exit_2",
    "tests/runtime/test_supervisor.py::test_sched_fifo_refused_falls_back_with_one_warning",
    "tests/hal/test_serial_backend.py::test_hil_sanity_two_seconds_at_400_hz_without_crc_errors_or_lost_frames",
)


def _listed(nodeid: str, entries: tuple[str, ...]) -> bool:
    """Whether a test is in ``entries``: a folder ("tests/x/"), a file, or "file::test" (all its parameters)."""
    path, _, name = nodeid.partition("::")
    test = name.split("[", 1)[0]
    for entry in entries:
        if entry.endswith("/") and path.startswith(entry):
            return True
        file, _, listed_test = entry.partition("::")
        if path == file and (not listed_test or listed_test == test):
            return True
    return False


def _is_slow(nodeid: str) -> bool:
    return _listed(nodeid, SLOW)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _is_slow(item.nodeid):
            item.add_marker(pytest.mark.slow)


def edited(text: str, edit) -> str:
    """A job file's text after ``edit(doc)`` changed its parsed YAML in place (for reload tests)."""
    import yaml

    doc = yaml.safe_load(text)
    edit(doc)
    return yaml.safe_dump(doc, sort_keys=False)


def scale_running_poles(doc: dict, factor: float = 1.2) -> None:
    """New poles for the running pole case: its radii × ``factor`` (a reloadable change; another
    case may bring its own fixed structure, which takes effect only at start)."""
    for pole in doc["control"]["pole_cases"][doc["control"]["pole_case"]]["poles"]:
        pole["r"] = round(factor * pole["r"], 6)


def load(path: Path, *overrides: str):
    from arsc_rt.config import load_job

    return load_job(path, list(overrides))


@pytest.fixture
def cli():
    """Run ``python -m arsc_rt ARGS`` in a subprocess; returns CompletedProcess."""
    import subprocess

    def run(*args: str, timeout: float = 120, **kw):
        return subprocess.run(
            [sys.executable, "-m", "arsc_rt", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=kw.pop("cwd", ROOT),
            **kw,
        )

    return run


#: Tests that run real processes in real time (daemons at SCHED_FIFO where permitted, DAQ emulators
#: on pseudo-terminals and CAN, LinuxCNC). Under pytest-xdist they share the group ``realtime``:
#: one worker runs them one after another, as a single run does, so two of them never compete for
#: the two cores (two such runs side by side overran their sample periods). The same
#: ``folder/``, ``file`` or ``file::test`` entries as :data:`SLOW`.
REALTIME = (
    "tests/faults/",
    "tests/hil/",
    "tests/linuxcnc/",
    "tests/runtime/test_daemon.py",
    "tests/runtime/test_procsampler.py",
    "tests/runtime/test_operation.py",
    "tests/runtime/test_supervisor.py::test_sched_fifo_refused_falls_back_with_one_warning",
    "tests/service/test_metrics.py",
    "tests/hal/test_serial_backend.py",
    "tests/hal/test_contract.py",
    "tests/hal/test_backend_registry.py::test_sigterm_from_the_host_of_a_host_stopped_backend_is_an_orderly_stop",
    "tests/shop/test_realtime.py",
    "tests/test_user_surface.py::test_run_on_the_sim_backend_writes_the_same_figures_as_simulate",
    "tests/test_user_surface.py::test_daq_sim_process_exits_after_its_host_closed_the_port",
)


def _in_realtime(nodeid: str) -> bool:
    return _listed(nodeid, REALTIME)


def _xdist_group(item: pytest.Item) -> str | None:
    """The pytest-xdist group of a test under ``--dist loadgroup`` (``make test``), or None.

    The real-time tests (:data:`REALTIME`, the LinuxCNC tests among them: only one LinuxCNC runs
    per host) share one group, so they run one after another on a single worker. A test that uses
    a module- or class-scoped fixture of its own module stays with the other users of that
    fixture, which is then computed once, not once per worker; every other test goes to whichever
    worker is free.
    """
    if _in_realtime(item.nodeid):
        return "realtime"
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return None
    module = item.nodeid.partition("::")[0]
    for defs in info.name2fixturedefs.values():
        for fixturedef in defs:
            if fixturedef.scope in ("module", "class") and fixturedef.baseid == module:
                return module
    return None


def pytest_itemcollected(item: pytest.Item) -> None:
    # During collection, before pytest-xdist reads the groups in its own collection hook.
    if item.config.pluginmanager.hasplugin("xdist"):
        group = _xdist_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
