"""``arsc-rt history``: the savings and wear history of a record folder, as a table and a plot."""

from __future__ import annotations

import argparse
from pathlib import Path

from arsc_rt.errors import ConfigError

EXIT_OK = 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "folder",
        nargs="?",
        default="runs",
        help="the record folder (record.dir) holding history.sqlite, or the database itself (default: runs)",
    )
    p.add_argument("--tool", type=int, default=None, help="only this tool")
    p.add_argument("--plot", default=None, metavar="PNG", help="also draw the wear trend per tool into this PNG file")
    p.add_argument(
        "--tools",
        default=None,
        metavar="TOOLS_YAML",
        help="a tool table: its learned (teach-in) set points are printed, and the plot draws each "
        "tool's wear warning and limit",
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON")


def run(args: argparse.Namespace) -> int:
    from arsc_rt.shop.history import DB_NAME, History, dumps, format_table, limits_from_table, plot

    path = Path(args.folder)
    db = path if path.is_file() else path / DB_NAME
    if not db.is_file():
        raise ConfigError(
            f"{path}: got no {DB_NAME}; expected a record folder in which a job with a shop: section has finished"
        )
    rows = History(db).rows(args.tool)
    print(dumps(rows) if args.json else format_table(rows))
    if args.tools and not args.json:
        from arsc_rt.config.tools import load_table
        from arsc_rt.shop.teachin import format_learned

        table = load_table(args.tools)
        factors = {
            n: e.learned_setpoint.factor
            for n, e in table.tools.items()
            if e.learned_setpoint is not None and (args.tool is None or n == args.tool)
        }
        if factors:
            print(format_learned(args.tools, factors))
    if args.plot:
        limits = limits_from_table(args.tools) if args.tools else None
        if not rows:
            raise ConfigError(
                f"--plot: got no rows in {db}" + (f" for tool {args.tool}" if args.tool is not None else "")
            )
        print(plot(rows, args.plot, limits))
    return EXIT_OK
