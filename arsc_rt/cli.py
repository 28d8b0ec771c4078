"""The ``arsc-rt`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from arsc_rt.errors import ConfigError

EXIT_OK = 0
EXIT_FAULT = 3  # the unit's RestartPreventExitStatus: a fault is not restarted blindly
EXIT_CONFIG = 2


#: The lowest level logged by commands whose result is a report on stdout (the others: info).
#: ``compare`` logs nothing below critical: the faults of its runs are rows of its table.
LOG_LEVELS = {
    "check": "warning",
    "design": "warning",
    "learn": "warning",
    "tune": "warning",
    "report": "warning",
    "compare": "critical",
}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("arsc-rt")
    except PackageNotFoundError:  # run from a source tree that is not installed
        from arsc_rt import __version__

        return __version__


def _log_options() -> argparse.ArgumentParser:
    """``--log``, shared by every command."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "--log",
        default="auto",
        choices=["auto", "json", "console"],
        help="log format on stderr: short lines on a terminal, JSON lines otherwise (auto; the service uses json)",
    )
    return p


def _add_job(p: argparse.ArgumentParser, *, overrides: bool = True) -> None:
    p.add_argument("job", help="the job YAML file")
    if overrides:
        p.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="override a config key, e.g. --set control.pole_case=3 (repeatable)",
        )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="arsc-rt",
        description="Adaptive Robust Servocontroller: cutting-force regulation by on-line feed adaptation.",
    )
    parser.add_argument("--version", action="version", version=f"arsc-rt {_version()}")
    parser.set_defaults(log="auto")  # a command added without the shared options logs as `--log auto`
    sub = parser.add_subparsers(dest="command", required=True)
    common = [_log_options()]

    p = sub.add_parser("check", parents=common, help="validate a job config and start nothing")
    _add_job(p)

    p = sub.add_parser("simulate", parents=common, help="run a job on the virtual clock and write a run record")
    _add_job(p)
    # The virtual clock always runs as fast as the CPU; --fast is accepted for old scripts.
    p.add_argument("--fast", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help="run directory (default: record.dir/<job name>)")
    p.add_argument(
        "--law",
        default="arsc",
        choices=["arsc", "fixed_servo", "pi", "constant_feed", "oracle"],
        help="control law (baselines for comparison)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")

    p = sub.add_parser(
        "design", parents=common, help="offline preparation: assumption checks, initial gains, closed-loop poles"
    )
    _add_job(p)
    p.add_argument("--json", action="store_true", help="print the design as JSON")
    p.add_argument(
        "--auto",
        action="store_true",
        help="automatic robust design of the fixed gains (and, if needed, the poles) from the job's model",
    )
    p.add_argument("--model", default=None, help="with --auto: a fragment written by `arsc-rt learn --out` to use")
    p.add_argument("--out", default=None, help="with --auto: write the designed job YAML to this file")

    p = sub.add_parser(
        "learn", parents=common, help="learning cut(s): bounded excitation at the entry feed, a fit of the model"
    )
    _add_job(p)
    p.add_argument("--steps", type=int, default=None, help="control periods of excitation per cut (commission.steps)")
    p.add_argument("--seed", type=int, default=None, help="seed of the excitation sequence (commission.seed)")
    p.add_argument("--out", default=None, help="write the model fragment (YAML) to this file")

    p = sub.add_parser(
        "tune",
        parents=common,
        help="commission a job: learning cut(s), then the automatic robust design of every pole case",
    )
    _add_job(p)
    p.add_argument("--out", required=True, help="write the commissioned job YAML to this file")
    p.add_argument(
        "--case",
        type=int,
        action="append",
        default=None,
        help="design only this pole case (repeatable; default: every case)",
    )
    p.add_argument("--json", action="store_true", help="print the learning and design reports as JSON")

    p = sub.add_parser("compare", parents=common, help="ARSC against the baselines on the simulated bench: one table")
    _add_job(p)
    p.add_argument("--json", action="store_true", help="print the rows as JSON")

    p = sub.add_parser("report", parents=common, help="write the figures of a run directory")
    p.add_argument("run_dir", help="a run directory holding steps.csv")

    p = sub.add_parser(
        "daq-sim", parents=common, help="DAQ emulator: the simulated bench behind the serial or CAN protocol"
    )
    from arsc_rt import daqsim

    daqsim.add_arguments(p)

    p = sub.add_parser(
        "history", parents=common, help="the savings and wear history of a record folder: a table, a PNG plot"
    )
    from arsc_rt.shop import cli as shop_cli

    shop_cli.add_arguments(p)

    p = sub.add_parser("run", parents=common, help="run the daemon in real time on the configured backend")
    _add_job(p)
    p.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop after this many seconds of wall time from the start of sampling",
    )
    p.add_argument("--out", default=None, help="run directory (default: record.dir/<job name>-<UTC time>)")
    p.add_argument(
        "--law",
        default="arsc",
        choices=["arsc", "fixed_servo", "pi", "constant_feed", "oracle"],
        help=argparse.SUPPRESS,
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures (record.figures)")
    return parser


def cmd_check(args: argparse.Namespace) -> int:
    """Everything start-up checks: the config, every pole case with settings, the initial design, the record folder."""
    from arsc_rt.config import load_checked, preflight

    cfg, _ = load_checked(args.job, args.overrides)
    preflight(cfg)
    print(f"{args.job}: ok ({cfg.job.name}, backend {cfg.backend.name})")
    return EXIT_OK


def _fault_text(fault: dict) -> str:
    """``nan_sensor (t_s=2.02, sample=808, …)``: the fault's reason, then what it recorded."""
    fields = {k: v for k, v in fault.items() if k != "reason"}
    detail = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items())
    return f"{fault.get('reason', 'fault')} ({detail})" if detail else str(fault.get("reason", "fault"))


def _print_summary(summary: dict) -> None:
    keys = [
        "job",
        "law",
        "pole_case",
        "error_max_pct",
        "error_rms_pct",
        "error_rms_all_pct",
        "entry_peak_pct",
        "saturated_fraction",
        "machining_time_s" if "machining_time_s" in summary else "run_time_s",
        "gain_updates_accepted",
        "gain_updates_rejected",
        "final_state",
        "realtime_factor",
    ]
    for key in keys:
        if key in summary:
            value = summary[key]
            text = f"{value:.4g}" if isinstance(value, float) else str(value)
            print(f"{key:>24}: {text}")
    if summary.get("fault"):
        print(f"{'fault':>24}: {_fault_text(summary['fault'])}")
    for note in summary.get("notes", []):
        print(f"{'note':>24}: {note}")


def _draw_figures(out: object) -> None:
    """The run's figures; without matplotlib (the ``plot`` extra) or room for them, one warning line."""
    from arsc_rt.report import FiguresUnavailable, write_figures
    from arsc_rt.service.logs import get_logger

    try:
        write_figures(out)  # type: ignore[arg-type]
    except FiguresUnavailable as err:
        get_logger("arsc_rt.cli").warning("figures_skipped", reason=str(err))
    except OSError as err:  # a full disk, say: the record is complete; only the figures are missing
        get_logger("arsc_rt.cli").warning("figures_failed", error=f"{err.strerror or err}", run_dir=str(out))


def _progress_bar(job: object) -> object:
    """A one-line progress bar on stderr, for long jobs on a terminal.

    The fraction done is the time over ``run.duration_s`` when one is set, else the distance
    fed (the measured feed integrated over the recorded control periods) over the path length.
    """
    import time

    cfg = job.cfg  # type: ignore[attr-defined]
    rows = job.rows  # type: ignore[attr-defined]
    state = {"last": 0.0, "seen": 0, "t_s": 0.0, "fed_mm": 0.0}

    def fraction(t_s: float) -> float:
        if cfg.run.duration_s > 0:
            return t_s / cfg.run.duration_s
        for row in rows[state["seen"] :]:
            if row.feed_mm_min == row.feed_mm_min:  # a NaN feed (a dead sensor) adds nothing
                state["fed_mm"] += max(row.feed_mm_min, 0.0) / 60.0 * (row.t_s - state["t_s"])
            state["t_s"] = row.t_s
        state["seen"] = len(rows)
        return state["fed_mm"] / cfg.job.path_length_mm

    def show(t_s: float) -> None:
        now = time.monotonic()
        if now - state["last"] < 0.1:
            return
        state["last"] = now
        f = min(max(fraction(t_s), 0.0), 1.0)
        bar = "#" * int(f * 40)
        sys.stderr.write(f"\r[{bar:<40}] {f * 100:5.1f} %  t = {t_s:7.2f} s")
        if f >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def cmd_simulate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from arsc_rt.config import load_checked, preflight
    from arsc_rt.runtime.engine import Job

    cfg, raw = load_checked(args.job, args.overrides)
    out = preflight(cfg, Path(args.out) if args.out else None)
    job = Job(cfg, raw, out, law=args.law)
    summary = job.run_virtual(progress=_progress_bar(job) if sys.stderr.isatty() else None)
    if sys.stderr.isatty():
        sys.stderr.write("\n")
    if cfg.record.figures and not args.no_figures:
        _draw_figures(out)
    _print_summary(summary)
    print(f"{'record':>24}: {out}")
    return EXIT_OK if summary["final_state"] != "FAULT" else EXIT_FAULT


def cmd_run(args: argparse.Namespace) -> int:
    import signal
    import threading
    import time
    from pathlib import Path

    import structlog

    from arsc_rt.config import load_checked, preflight
    from arsc_rt.runtime.engine import Job
    from arsc_rt.runtime.realtime import RealtimeRunner
    from arsc_rt.service.notify import SdNotifier

    # A stop asked for during start-up is honoured as soon as the job runs (never a traceback).
    stop = threading.Event()
    reload_requested = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGHUP, lambda *_: reload_requested.set())
    cfg, raw = load_checked(args.job, args.overrides)
    log = structlog.get_logger("arsc_rt.cli")
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out = preflight(cfg, Path(args.out) if args.out else None, suffix=f"-{stamp}")
    job = Job(cfg, raw, out, law=args.law)
    runner: RealtimeRunner | None = None
    try:
        notifier = SdNotifier.from_env()
        timeout = notifier.watchdog_interval_s()
        period = timeout / 2 if timeout else (cfg.service.watchdog_s / 2 if notifier.enabled else None)

        def reload() -> None:
            try:
                new_cfg, _ = load_checked(args.job, args.overrides)
            except ConfigError as err:
                log.error(
                    "reload_refused", reason="invalid config", error=str(err), note="the running job keeps its config"
                )
                return
            applied, fields = job.reload(new_cfg)
            if applied:
                log.info("reload", **fields)
            else:
                log.warning("reload_refused", **fields, note="the running job keeps its config")

        runner = RealtimeRunner(
            job,
            duration_s=args.duration_s,
            notifier=notifier,
            watchdog_period_s=period,
            status_every_s=cfg.service.status_every_s,
            stop=stop,
            on_reload=reload,
            reload_requested=reload_requested,
        )
        from arsc_rt.service.metrics import LawProvider, ShopAttributes, start_metrics

        provider = ShopAttributes(job.shop, LawProvider(job)) if job.shop is not None else None
        metrics = start_metrics(job, runner, provider=provider)  # None unless metrics.enabled
        try:
            summary = runner.run()
        finally:
            if metrics is not None:
                metrics.close()  # the final drain and text file hold every cycle of the run
    except BaseException:
        if runner is None or not runner.started:
            job.discard_record()  # a run that never started leaves no run folder
        raise
    if cfg.record.figures and not args.no_figures and (out / "steps.csv").is_file():
        _draw_figures(out)
    _print_summary(summary)
    print(f"{'record':>24}: {out}")
    # A fault after a clean stop (the record failing to close, say) is still a runtime fault.
    return EXIT_FAULT if summary["final_state"] == "FAULT" or summary.get("fault") else EXIT_OK


def cmd_design(args: argparse.Namespace) -> int:
    import json

    from arsc_rt.config import load_job
    from arsc_rt.design import design, format_design

    if not args.auto:
        if args.model or args.out:
            raise ConfigError("--model and --out: got them without --auto; expected `arsc-rt design JOB --auto ...`")
        cfg, _ = load_job(args.job, args.overrides)
        rep = design(cfg)
        print(json.dumps(rep, indent=2) if args.json else format_design(rep))
        return EXIT_OK if rep["verdict"]["accepted"] else EXIT_FAULT
    from arsc_rt.commission import auto_job

    rep, text = auto_job(args.job, args.overrides, model_fragment=args.model)
    if args.out:
        from arsc_rt.commission import write_atomic

        write_atomic(args.out, text)
    print(json.dumps(rep, indent=2, default=str) if args.json else rep["text"])
    return EXIT_OK if rep["accepted"] else EXIT_FAULT


def cmd_learn(args: argparse.Namespace) -> int:
    from arsc_rt.config import load_job
    from arsc_rt.runtime.learn import LearningError, run_learning, write_snippet

    cfg, _ = load_job(args.job, args.overrides)
    try:
        result = run_learning(cfg, steps=args.steps, seed=args.seed)
    except LearningError as err:
        print(f"arsc-rt: learning cut failed: {err}", file=sys.stderr)
        return EXIT_FAULT
    print(write_snippet(result, cfg, args.out), end="")
    return EXIT_OK


def cmd_tune(args: argparse.Namespace) -> int:
    import json

    from arsc_rt.commission import tune_job, write_atomic
    from arsc_rt.runtime.learn import LearningError

    try:
        rep, text = tune_job(args.job, args.overrides, cases=args.case)
    except LearningError as err:
        print(f"arsc-rt: learning cut failed: {err}", file=sys.stderr)
        return EXIT_FAULT
    write_atomic(args.out, text)
    print(json.dumps(rep, indent=2, default=str) if args.json else rep["text"])
    print(f"{'commissioned job':>24}: {args.out}")
    return EXIT_OK if rep["accepted"] else EXIT_FAULT


def cmd_compare(args: argparse.Namespace) -> int:
    import json

    from arsc_rt.compare import compare, format_table
    from arsc_rt.config import load_job

    cfg, _ = load_job(args.job, args.overrides)
    rows, params = compare(cfg)
    print(json.dumps({"rows": rows, "baseline": params}, indent=2) if args.json else format_table(cfg, rows, params))
    return EXIT_OK


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from arsc_rt.report import FiguresUnavailable, write_figures

    steps = Path(args.run_dir) / "steps.csv"
    if not steps.is_file() or steps.stat().st_size == 0:
        what = "does not exist" if not Path(args.run_dir).is_dir() else "holds no steps.csv"
        what = "holds an empty steps.csv" if steps.is_file() else what
        print(
            f"arsc-rt: report: {args.run_dir!r} {what}; expected a run directory written by "
            "`arsc-rt simulate` or `arsc-rt run`",
            file=sys.stderr,
        )
        return EXIT_CONFIG
    try:
        paths = write_figures(args.run_dir)
    except FiguresUnavailable as err:
        print(f"arsc-rt: report: {err}", file=sys.stderr)
        return EXIT_CONFIG
    except OSError as err:  # a read-only or full run directory
        print(f"arsc-rt: report: cannot write the figures in {args.run_dir!r} ({err.strerror or err})", file=sys.stderr)
        return EXIT_CONFIG
    for path in paths:
        print(path)
    return EXIT_OK


def cmd_history(args: argparse.Namespace) -> int:
    from arsc_rt.shop import cli as shop_cli

    return shop_cli.run(args)


def cmd_daq_sim(args: argparse.Namespace) -> int:
    from arsc_rt import daqsim

    return daqsim.run(args)


COMMANDS = {
    "check": cmd_check,
    "simulate": cmd_simulate,
    "run": cmd_run,
    "design": cmd_design,
    "learn": cmd_learn,
    "tune": cmd_tune,
    "compare": cmd_compare,
    "report": cmd_report,
    "daq-sim": cmd_daq_sim,
    "history": cmd_history,
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from arsc_rt.service.logs import configure_logging, emit_warning_summary

    # Logs go to stderr (JSON lines under systemd or when piped), results to stdout.
    configure_logging(args.log, level=LOG_LEVELS.get(args.command, "info"))
    try:
        return _dispatch(args)
    except BrokenPipeError:
        # The reader of stdout has gone (`| head`): it has what it wanted; no traceback at exit.
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    finally:
        emit_warning_summary()


def _dispatch(args: argparse.Namespace) -> int:
    from arsc_rt.errors import RuntimeFault
    from hal.base import BackendUnavailable, HalConfigError, HalError

    try:
        return COMMANDS[args.command](args)
    except ConfigError as err:
        print(f"arsc-rt: config error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    except (HalConfigError, BackendUnavailable) as err:
        # The configured device does not exist or cannot be driven: bad input.
        print(f"arsc-rt: config error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    except (RuntimeFault, HalError) as err:
        print(f"arsc-rt: fault: {err}", file=sys.stderr)
        return EXIT_FAULT
