"""What a user sees: the console log, figures, summaries without unexplained NaN, --version, daq-sim's exit."""

from __future__ import annotations

import io
import json
import math
import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest
import structlog

from arsc_rt.service.logs import configure_logging, emit_warning_summary, get_logger
from tests.conftest import CONFIGS, CUTTING, ROBOT, ROOT

SHORT = ("--set", "run.duration_s=3")


def _nan_keys(summary: dict) -> list[str]:
    return [k for k, v in summary.items() if isinstance(v, float) and math.isnan(v)]


def _explained(summary: dict, key: str) -> bool:
    return any(key in note.split(":", 1)[0].split(", ") for note in summary["notes"])


# -- --version, --fast ------------------------------------------------------------------------------
def test_version_and_the_old_fast_flag(cli, tmp_path: Path) -> None:
    proc = cli("--version")
    assert proc.returncode == 0 and re.fullmatch(r"arsc-rt \d+\.\d+\.\d+\S*\n", proc.stdout), proc.stdout
    help_text = cli("simulate", "--help").stdout
    assert "--fast" not in help_text and "--log" in help_text  # --fast is the default: accepted, not offered
    proc = cli("simulate", str(CUTTING), "--fast", *SHORT, "--no-figures", "--out", str(tmp_path / "r"))
    assert proc.returncode == 0, proc.stderr


# -- the console log -------------------------------------------------------------------------------
@pytest.fixture
def _restore_logging():
    yield
    structlog.reset_defaults()


@pytest.mark.usefixtures("_restore_logging")
@pytest.mark.parametrize("n", [1, 3, 4, 50])
def test_console_shows_a_repeated_warning_three_times_and_counts_it_at_the_end(n: int) -> None:
    out = io.StringIO()
    configure_logging("console", stream=out)
    log = get_logger("t")
    log.info("state_change", old="INACTIVE", new="ACTIVE")
    for i in range(n):
        log.warning("overrun", missed=i)
    log.error("fault", reason="nan_sensor")
    emit_warning_summary()
    lines = out.getvalue().splitlines()
    assert re.fullmatch(r"\d\d:\d\d:\d\d state_change old=INACTIVE new=ACTIVE", lines[0]), lines[0]
    assert sum("overrun" in line for line in lines[:-1]) == min(n, 3)
    shown = " (3 shown)" if n > 3 else ""
    assert lines[-1] == f"warnings: overrun ×{n}{shown}; errors: fault ×1"


@pytest.mark.usefixtures("_restore_logging")
def test_json_mode_drops_no_repeat_and_prints_no_summary() -> None:
    out = io.StringIO()
    configure_logging("json", stream=out)
    for i in range(10):
        get_logger("t").warning("overrun", missed=i)
    emit_warning_summary()
    assert [json.loads(line)["missed"] for line in out.getvalue().splitlines()] == list(range(10))


def _stderr_on_a_terminal(*args: str) -> tuple[int, str]:
    """Run the CLI with stderr on a pseudo-terminal; its exit code and what the terminal showed."""
    master, slave = pty.openpty()
    env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "JOURNAL_STREAM")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "arsc_rt", *args], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=slave
    )
    os.close(slave)
    chunks = []
    while True:
        ready, _, _ = select.select([master], [], [], 60)
        if not ready:
            proc.kill()
            break
        try:
            data = os.read(master, 4096)
        except OSError:  # EIO: the child closed its end
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    return proc.wait(timeout=30), b"".join(chunks).decode()


def test_a_terminal_gets_short_lines_and_a_pipe_or_log_json_gets_json(cli, tmp_path: Path) -> None:
    args = ("simulate", str(CUTTING), *SHORT, "--no-figures", "--set", "backend.sim.faults=[{kind: nan, at_s: 2}]")
    rc, text = _stderr_on_a_terminal(*args, "--out", str(tmp_path / "tty"))
    lines = [line.strip("\r\x1b[K") for line in text.splitlines() if line.strip() and "%" not in line]
    assert rc == 3
    assert lines and not any(line.lstrip().startswith("{") for line in lines), text
    assert any(re.match(r"\d\d:\d\d:\d\d error fault reason=nan_sensor", line) for line in lines), text
    assert lines[-1].startswith("errors: fault ×1"), lines[-1]
    # Every event starts on a cleared line, never after the progress bar's text on the same row.
    events = list(re.finditer(r"\d\d:\d\d:\d\d (error |warning )?[a-z_]+ ", text))
    assert len(events) >= 5 and all(text[m.start() - 4 : m.start()] == "\r\x1b[K" for m in events), text
    rc, text = _stderr_on_a_terminal(*args, "--log", "json", "--out", str(tmp_path / "json"))
    events = [json.loads(line) for line in text.splitlines() if line.startswith("{")]
    assert rc == 3 and any(e["event"] == "fault" for e in events)
    proc = cli(*args, "--out", str(tmp_path / "pipe"))  # not a terminal: JSON lines
    assert proc.returncode == 3
    assert proc.stderr and all(json.loads(line)["event"] for line in proc.stderr.splitlines())


def test_the_service_unit_asks_for_json() -> None:
    unit = (ROOT / "systemd" / "arsc-rt@.service").read_text()
    assert re.search(r"^ExecStart=.* run .*--log json", unit, re.M)


# -- summaries: every NaN has a reason ------------------------------------------------------------
@pytest.mark.parametrize(
    ("config", "sets"),
    [
        (CUTTING, ["run.duration_s=3"]),  # shorter than settle_s
        (CUTTING, ["run.duration_s=5", "backend.sim.faults=[{kind: nan, at_s: 2}]"]),  # a fault
        (CUTTING, ["run.duration_s=0.2"]),  # ends before the closed loop starts
        (ROBOT, ["run.duration_s=3"]),
    ],
    ids=["short", "fault", "no-closed-loop", "robot"],
)
def test_every_nan_in_a_summary_carries_a_reason(cli, tmp_path: Path, config: Path, sets: list[str]) -> None:
    proc = cli(
        "simulate", str(config), *(a for s in sets for a in ("--set", s)), "--no-figures", "--out", str(tmp_path)
    )
    assert proc.returncode in (0, 3), proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert _nan_keys(summary), "each case has NaN figures to explain"
    for key in _nan_keys(summary):
        assert _explained(summary, key), (key, summary["notes"])
    assert "nan" not in proc.stdout or all(
        _explained(summary, line.split(":")[0].strip()) for line in proc.stdout.splitlines() if line.endswith(": nan")
    )
    for note in summary["notes"]:
        assert f"{'note':>24}: {note}" in proc.stdout
    if config == ROBOT:
        assert "machining_time_s" not in summary and summary["run_time_s"] == pytest.approx(3.0, abs=0.2)
        assert "machining_time_s" not in proc.stdout and "run_time_s" in proc.stdout
    else:
        assert summary["machining_time_s"] == summary["run_time_s"]


def test_a_fault_summary_says_which_fault(cli, tmp_path: Path) -> None:
    proc = cli(
        "simulate",
        str(CUTTING),
        "--set",
        "run.duration_s=5",
        "--set",
        "backend.sim.faults=[{kind: nan, at_s: 2}]",
        "--no-figures",
        "--out",
        str(tmp_path),
    )
    assert proc.returncode == 3
    assert re.search(r"^ +final_state: FAULT$", proc.stdout, re.M)
    assert re.search(r"^ +fault: nan_sensor \(.*t_s=2\.0", proc.stdout, re.M), proc.stdout


def test_compare_prints_no_log_and_no_bare_nan(cli) -> None:
    # 20 s: the fixed-gain servo hits the hard force limit before 20 s; the others end by duration.
    proc = cli("compare", str(CUTTING), "--set", "run.duration_s=20")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[1].split()[:3] == ["controller", "err", "max"]
    assert "nan" not in proc.stdout.lower().replace("nan_", "")
    fault_row = next(line for line in lines if line.startswith("robust servo"))
    assert fault_row.endswith("FAULT (hard_force_limit)") and " — " in fault_row
    notes = lines[lines.index("notes (— in the table):") + 1 :]
    # The note names the fault and when it stopped (the time depends on the preset's gains).
    pattern = re.compile(
        r"robust servo, gains at θ0: time_saved_pct: the run stopped at \d+\.\d s in FAULT \(hard_force_limit\)"
    )
    assert any(pattern.match(n.strip()) for n in notes), notes
    rows = json.loads(cli("compare", str(ROBOT), "--set", "run.duration_s=3", "--json").stdout)["rows"]
    for row in rows:
        assert math.isnan(row["machining_time_s"]) and row["run_time_s"] == pytest.approx(3.0, abs=0.2)
        for key in ("time_saved_pct", "error_max_pct", "entry_peak_pct"):
            assert any(note.startswith(key) or f", {key}" in note.split(":")[0] for note in row["notes"]), (key, row)


# -- figures ---------------------------------------------------------------------------------------
def test_parameter_and_gain_names_read_like_the_seeds() -> None:
    from arsc_rt.report import estimate_label, gain_label

    outs = ("force", "feed")
    assert estimate_label("theta0_mA1_0_1", outs) == "−a1[force,feed]"
    assert estimate_label("theta1_mA2_1_0", outs) == "−a2[feed,force]"
    assert estimate_label("theta0_B0_0_0", outs) == "b0[force,u]"
    assert estimate_label("theta1_B1_1_1", outs) == "b1[feed,u1]"
    assert estimate_label("something_else", outs) == "something_else"
    assert [gain_label(g) for g in ("k", "g01", "k12", "g3")] == ["$k$", r"$\gamma_{01}$", "$k_{12}$", r"$\gamma_{3}$"]


@pytest.mark.parametrize(
    ("config", "output_label", "n_thetas"),
    [(CUTTING, "peak cutting force [N]", 8), (ROBOT, "angle [rad]", 3)],
    ids=["cutting", "robot"],
)
def test_figures_have_units_titles_and_legends_beside_the_data(cli, tmp_path: Path, config, output_label, n_thetas):
    from arsc_rt.report import load_run, overview_figure, panel_figure, pyplot

    proc = cli("simulate", str(config), *SHORT, "--no-figures", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    plt = pyplot()
    info, t, rows, panels = load_run(tmp_path)
    assert info.title == f"{config.stem}: ARSC, pole case 1"
    by_name = {p.name: p for p in panels}
    assert by_name["output"].ylabel == output_label
    assert by_name["input"].ylabel == "drive input [V]"
    labels = [label for _, label in by_name["estimates"].series]
    assert len(labels) == n_thetas and not any("_" in label for label in labels), labels
    for panel in panels:
        fig = panel_figure(plt, panel, t, rows, info)
        fig.canvas.draw()
        ax = fig.axes[0]
        assert ax.get_title() == info.title and ax.get_ylabel() and ax.get_xlabel() == "time [s]"
        legend = ax.get_legend()
        if panel.name in ("gains", "estimates"):
            box, area = legend.get_window_extent(), ax.get_window_extent()
            assert box.x0 >= area.x1 - 1, (panel.name, box, area)  # beside the axes: covers no data
            assert [txt.get_text() for txt in legend.get_texts()] == [label for _, label in panel.series]
        plt.close(fig)
    fig = overview_figure(plt, panels, t, rows, info)
    fig.canvas.draw()
    assert fig.get_suptitle() == info.title
    for ax, panel in zip(fig.axes, panels):
        if panel.name in ("gains", "estimates"):
            assert (
                ax.get_legend() is not None and ax.get_legend().get_window_extent().x0 >= ax.get_window_extent().x1 - 1
            )
    plt.close(fig)


def test_run_on_the_sim_backend_writes_the_same_figures_as_simulate(cli, tmp_path: Path) -> None:
    sim_dir, run_dir = tmp_path / "simulate", tmp_path / "run"
    proc = cli("simulate", str(CUTTING), "--set", "run.duration_s=2", "--out", str(sim_dir))
    assert proc.returncode == 0, proc.stderr
    proc = cli("run", str(CUTTING), "--duration-s", "2", "--out", str(run_dir), timeout=60)
    assert proc.returncode == 0, proc.stderr
    pngs = {p.name for p in sim_dir.glob("*.png")}
    assert pngs >= {
        "fig_output.png",
        "fig_feed.png",
        "fig_input.png",
        "fig_gains.png",
        "fig_estimates.png",
        "fig_overview.png",
    }
    assert {p.name for p in run_dir.glob("*.png")} == pngs
    assert all((run_dir / name).stat().st_size > 5_000 for name in pngs)
    proc = cli("run", str(CUTTING), "--duration-s", "1", "--no-figures", "--out", str(tmp_path / "bare"), timeout=60)
    assert proc.returncode == 0 and not list((tmp_path / "bare").glob("*.png"))


# -- matplotlib is optional -------------------------------------------------------------------------
def test_without_matplotlib_the_daemon_runs_and_skips_the_figures_with_one_warning(cli, tmp_path: Path) -> None:
    blocker = tmp_path / "site"
    (blocker / "matplotlib").mkdir(parents=True)
    (blocker / "matplotlib" / "__init__.py").write_text("raise ImportError('matplotlib is blocked in this test')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(blocker), str(ROOT)])}
    out = tmp_path / "run"
    proc = cli("simulate", str(CUTTING), *SHORT, "--out", str(out), env=env)
    assert proc.returncode == 0, proc.stderr
    skipped = [json.loads(line) for line in proc.stderr.splitlines() if "figures_skipped" in line]
    assert len(skipped) == 1 and "arsc-rt[plot]" in skipped[0]["reason"]
    assert (out / "summary.json").is_file() and not list(out.glob("*.png"))
    proc = cli("report", str(out), env=env)
    assert proc.returncode == 2 and proc.stderr.splitlines() == [
        "arsc-rt: report: matplotlib is not installed; install the plot extra: pip install 'arsc-rt[plot]'"
    ]


def test_matplotlib_is_an_extra_that_make_run_and_the_tests_install() -> None:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(dep.startswith("matplotlib") for dep in project["dependencies"])
    assert any(dep.startswith("matplotlib") for dep in project["optional-dependencies"]["plot"])
    assert any(r.startswith("arsc-rt[") and "plot" in r for r in project["optional-dependencies"]["test"])
    assert project["license"] == "MIT"  # an SPDX string: no setuptools deprecation warning
    dry = subprocess.run(["make", "-n", "-B", "run"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert re.search(r"pip install .*-e '\.\[[a-z,]*plot[a-z,]*\]'", dry), dry


# -- daq-sim exits when its peer has gone ----------------------------------------------------------
def test_daq_sim_stops_when_the_host_has_stopped_commanding() -> None:
    from arsc_rt.daqsim import PlantSpec, SerialDaqSim
    from arsc_rt.runtime.clock import VirtualClock
    from hal.protocol import encode_command

    for timeout_s in (0.25, 1.0):
        sim = SerialDaqSim(PlantSpec.default(), duration_s=5.0, clock=VirtualClock(), peer_timeout_s=timeout_s)
        sim.open()
        fd = os.open(sim.port, os.O_RDWR | os.O_NOCTTY)
        os.write(fd, encode_command(1, [2.0]))  # one command, then the host goes silent
        assert sim.serve() == "peer gone"
        os.close(fd)
        sim.close_link()
        assert sim.commands_received == 1
        assert sim.plant.t_s == pytest.approx(timeout_s, abs=2 / 400)
    # A host that never commands (a reader) is served to the end.
    sim = SerialDaqSim(PlantSpec.default(), duration_s=2.0, clock=VirtualClock(), peer_timeout_s=0.25)
    assert sim.serve() == "duration"
    sim.close_link()


def test_daq_sim_process_exits_after_its_host_closed_the_port() -> None:
    from hal.protocol import encode_command

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "arsc_rt",
            "daq-sim",
            str(CONFIGS / "hil_serial.yaml"),
            "--serial",
            "--duration-s",
            "60",
            "--peer-timeout-s",
            "0.5",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        port = proc.stdout.readline().strip().removeprefix("port: ")
        fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
        for seq in range(1, 6):
            os.write(fd, encode_command(seq, [1.0]))
            time.sleep(0.05)  # a host's control period, shortened
        os.close(fd)  # the host exits
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0
    summary = out.splitlines()[-1]
    assert summary.startswith("daq-sim: peer gone;") and "commands_received=5" in summary, summary


def test_every_slow_entry_names_a_test_that_exists() -> None:
    from tests.conftest import SLOW

    for entry in SLOW:
        file, _, name = entry.partition("::")
        if entry.endswith("/"):
            continue  # a folder another part of the suite may not have yet
        text = (ROOT / file).read_text()
        assert not name or re.search(rf"^def {re.escape(name)}\(", text, re.M), entry


def test_building_the_package_gives_no_setuptools_warning(tmp_path: Path) -> None:
    # The same build as `pip install .` (isolated, with the build-system requirements), into a wheel,
    # of a copy of the tree: setuptools writes build/ and the egg-info into the tree it builds,
    # which daemons of other tests, started from the repository, would read half-written.
    import shutil

    src = tmp_path / "src"
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "build", "*.egg-info", "runs", "__pycache__", ".mypy_cache", ".ruff_cache", ".pytest_cache"
        ),
    )
    wheels = tmp_path / "wheels"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-w", str(wheels), "-v"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = proc.stdout + proc.stderr
    assert "Running setup" in text or "build_wheel" in text or "Building wheel" in text  # the backend's output is shown
    for marker in ("Warning", "deprecated", "!!"):
        assert marker not in text.replace("WARNING: Location", ""), [
            line for line in text.splitlines() if marker in line
        ][:5]
    assert [p.name for p in wheels.glob("*.whl")] == ["arsc_rt-0.1.0-py3-none-any.whl"]


def test_figures_that_do_not_fit_on_the_disk_are_one_warning_and_leave_no_torn_png(cli, tmp_path: Path) -> None:
    import shutil

    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root and mount for a real small disk")
    disk = tmp_path / "disk"
    disk.mkdir()
    # Room for the record of a 3 s run (steps.csv, summary.json, config.yaml), not for its figures.
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("tmpfs cannot be mounted here")
    try:
        out = disk / "run"
        proc = cli("simulate", str(CUTTING), *SHORT, "--out", str(out))
        assert proc.returncode == 0, proc.stderr
        failed = [json.loads(line) for line in proc.stderr.splitlines() if "figures_failed" in line]
        assert len(failed) == 1 and "No space left on device" in failed[0]["error"], proc.stderr
        summary = json.loads((out / "summary.json").read_text())  # the record is whole
        assert summary["final_state"] == "FINALIZED"
        for png in out.iterdir():
            if png.suffix == ".png":  # a figure that was written is whole
                assert png.read_bytes().endswith(b"IEND\xaeB`\x82"), png
        assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
        assert "fig_overview.png" not in {p.name for p in out.iterdir()}
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)
