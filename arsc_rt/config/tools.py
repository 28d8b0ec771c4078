"""The per-tool table (``tools:`` in a YAML file next to the jobs) and the job's ``shop:`` section.

A job names the tool it starts with (``shop.tool``) and the file of the tool table
(``shop.tools_file``, relative to the job file). Each entry of the table, keyed by tool
number, holds what applies while that tool is in the spindle:

- the force set point (``setpoint_n``; absent = the job's ``setpoint.value``);
- the feed limits: ``feed_min_mm_min`` (the overload floor), ``feed_max_mm_min``, the idle
  (air-cut) feed ``idle_feed_mm_min`` and the soft entry ``entry_ramp_s``; absent = the job's;
- the graded overload reaction (``overload``: ``alarm`` | ``feed_hold`` | ``feed_hold_stop``,
  with its margin above the set point and its time);
- the wear limits (``wear``: the process gain as a multiple of the fresh tool's);
- the tool's learned model (``learned_model``: a fragment written by ``arsc-rt learn --out``,
  relative to the tool file), applied to the job that starts with this tool.

The table is validated as strictly as the job: unknown keys, NaN or infinity, a string for a
number, a duplicate key are each one error line naming the key. The values of a tool apply
from the tool change on (the start of the job for its first tool).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, PrivateAttr, ValidationError, model_validator

from arsc_rt.config.schema import NonNegFloat, Pair, PositiveFloat, Strict
from arsc_rt.errors import ConfigError

ToolNumber = Annotated[int, Field(ge=0, le=99999)]

#: What the overload reaction does (see :mod:`arsc_rt.shop.reactions`).
REACTIONS = ("alarm", "feed_hold", "feed_hold_stop")


class OverloadSpec(Strict):
    """Force above the set point by ``margin_pct`` for longer than ``time_s`` with the feed at its floor."""

    reaction: Literal["alarm", "feed_hold", "feed_hold_stop"] = "alarm"
    margin_pct: Annotated[float, Field(gt=0, le=1000)] = 20.0
    time_s: NonNegFloat = 0.5


class WearSpec(Strict):
    """Wear limits on the process gain (force per feed per depth), as multiples of the fresh tool's."""

    #: The fresh tool's process gain, N/(mm · mm/min); absent = the first job of this tool
    #: in the history (its teach-in).
    reference_coefficient: PositiveFloat | None = None
    warning: Annotated[float, Field(gt=1.0, le=100.0)] = 1.3
    limit: Annotated[float, Field(gt=1.0, le=100.0)] = 1.5
    #: Wear estimates (control periods at the set point) of the tool in the job before its wear
    #: is judged: the running median of at least this many resists a local hard spot.
    min_periods: Annotated[int, Field(ge=1, le=100000)] = 100

    @model_validator(mode="after")
    def _order(self) -> "WearSpec":
        if not self.limit > self.warning:
            raise ValueError(f"limit ({self.limit}) must be greater than warning ({self.warning})")
        return self


class ToolEntry(Strict):
    description: str = ""
    setpoint_n: PositiveFloat | None = None
    feed_min_mm_min: NonNegFloat | None = None
    feed_max_mm_min: PositiveFloat | None = None
    idle_feed_mm_min: NonNegFloat | None = None
    entry_ramp_s: NonNegFloat | None = None
    #: The feed the program would run without adaptive control (the savings are counted
    #: against it); absent = the lowest feed the control reached at the set point.
    programmed_feed_mm_min: PositiveFloat | None = None
    overload: OverloadSpec = Field(default_factory=OverloadSpec)
    wear: WearSpec = Field(default_factory=WearSpec)
    #: A ``arsc-rt learn --out`` fragment (relative to the tool file): the model of a job
    #: that starts with this tool.
    learned_model: str | None = None

    @model_validator(mode="after")
    def _feeds(self) -> "ToolEntry":
        lo, hi = self.feed_min_mm_min, self.feed_max_mm_min
        if lo is not None and hi is not None and not hi > lo:
            raise ValueError(f"feed_max_mm_min ({hi}) must be greater than feed_min_mm_min ({lo})")
        return self


class ToolTable(Strict):
    tools: dict[ToolNumber, ToolEntry] = Field(min_length=1)


class ToolChange(Strict):
    """A tool change at a point of the path (the bench's schedule; a machine reports its tool)."""

    x_mm: NonNegFloat
    tool: ToolNumber


class ShopSection(Strict):
    """The job's shop-floor supervision: its tool, the tool table, wear and history."""

    tools_file: str
    #: The tool in the spindle at the start of the job.
    tool: ToolNumber
    #: Tool changes along the path (x measured by integrating the feed), x strictly increasing.
    tool_changes: list[ToolChange] = Field(default_factory=list)
    #: The declared depth of cut the wear estimate is normalised by: one depth (mm) or a
    #: piecewise-linear profile [[x_mm, depth_mm], ...] along the path. Absent = no wear estimate.
    engagement_mm: PositiveFloat | list[Pair] | None = None
    #: Append the job's savings and wear figures to the history database in record.dir.
    history: bool = True
    _table: ToolTable | None = PrivateAttr(default=None)
    _table_path: str | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _changes(self) -> "ShopSection":
        xs = [c.x_mm for c in self.tool_changes]
        if any(b <= a for a, b in zip(xs, xs[1:])):
            raise ValueError(f"tool_changes: x_mm values must increase strictly; got {xs}")
        if isinstance(self.engagement_mm, list):
            ex = [p[0] for p in self.engagement_mm]
            if not ex or any(b <= a for a, b in zip(ex, ex[1:])):
                raise ValueError(f"engagement_mm: x_mm values must increase strictly; got {ex}")
            if any(p[1] < 0 for p in self.engagement_mm):
                raise ValueError("engagement_mm: depths must be >= 0")
        return self

    @property
    def table(self) -> ToolTable:
        if self._table is None:
            raise ConfigError("shop.tools_file: the tool table was not loaded; expected a job read by load_job")
        return self._table

    def entry(self, tool: int) -> ToolEntry:
        return self.table.tools[tool]


def _validation_message(where: str, err: ValidationError, data: Any) -> str:
    from arsc_rt.config.loader import _format_error

    # An unknown (misspelt) key first: it usually explains the missing one.
    errors = sorted(err.errors(), key=lambda e: e.get("type") != "extra_forbidden")
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    first = errors[0]
    loc = first.get("loc", ())
    if first.get("type") == "extra_forbidden" and len(loc) == 1:
        return f"{where}{loc[0]}: unknown key; expected the one top-level key tools{more}"
    if first.get("type") == "extra_forbidden" and len(loc) >= 3 and loc[0] == "tools":
        model: Any = ToolEntry
        for name in loc[2:-1]:
            model = {"overload": OverloadSpec, "wear": WearSpec}.get(str(name), model)
        from arsc_rt.config.bounded import dotted

        keys = ", ".join(model.model_fields)
        return f"{where}{dotted(loc)}: unknown key; expected one of {keys}{more}"
    return f"{where}{_format_error(first, data)}{more}"


def load_table(path: str | Path) -> ToolTable:
    """Read and validate a tool table file (ConfigError naming the file and the key)."""
    from arsc_rt.config.bounded import check_numbers
    from arsc_rt.config.loader import read_yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError(
            f"shop.tools_file: got {str(p)!r}, which is not a file; expected a tool table "
            f"(tools: keyed by tool number), relative to the job file"
        )
    data = read_yaml(p)
    check_numbers(data, where=f"{p}: ")
    try:
        return ToolTable.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_validation_message(f"{p}: ", err, data)) from None


def _table_path(shop: dict[str, Any], job_path: str | Path) -> Path:
    p = Path(str(shop["tools_file"]))
    return p if p.is_absolute() else Path(job_path).parent / p


def apply_tool_model(data: dict[str, Any], job_path: str | Path) -> dict[str, Any]:
    """The job mapping with its first tool's learned model (``model:`` and ``commission:`` merged in).

    A job without a ``shop:`` section, or whose tool has no ``learned_model``, is returned as it is.
    Errors in the section itself are left to the job's validation.
    """
    shop = data.get("shop")
    if (
        not isinstance(shop, dict)
        or not isinstance(shop.get("tools_file"), str)
        or not isinstance(shop.get("tool"), int)
    ):
        return data
    path = _table_path(shop, job_path)
    table = load_table(path)
    entry = table.tools.get(shop["tool"])
    if entry is None or entry.learned_model is None:
        return data
    from arsc_rt.config.loader import read_yaml

    mpath = Path(entry.learned_model)
    mpath = mpath if mpath.is_absolute() else path.parent / mpath
    fragment = read_yaml(mpath)
    unknown = sorted(set(fragment) - {"model", "commission"})
    if unknown:
        raise ConfigError(
            f"{mpath}: {unknown[0]}: got an unknown section; expected the model and commission "
            f"sections written by `arsc-rt learn --out`"
        )
    out = dict(data)
    for section in ("model", "commission"):
        if isinstance(fragment.get(section), dict):
            out[section] = {**(out.get(section) or {}), **fragment[section]}
    return out


def attach_table(cfg: Any, job_path: str | Path) -> None:
    """Load the tool table a validated job names and check the job's tools are in it."""
    shop: ShopSection | None = getattr(cfg, "shop", None)
    if shop is None:
        return
    path = _table_path({"tools_file": shop.tools_file}, job_path)
    table = load_table(path)
    for key, tool in [("shop.tool", shop.tool)] + [
        (f"shop.tool_changes[{i}].tool", c.tool) for i, c in enumerate(shop.tool_changes)
    ]:
        if tool not in table.tools:
            raise ConfigError(f"{key}: got tool {tool}; expected a tool of {path} ({sorted(table.tools)})")
    hard = cfg.safety.hard_force_limit_n
    for number, entry in table.tools.items():
        if entry.setpoint_n is not None and entry.setpoint_n * 1.2 > hard:
            raise ConfigError(
                f"{path}: tools[{number}].setpoint_n: got {entry.setpoint_n:g}; expected at most "
                f"{hard / 1.2:g} (20 % under the job's safety.hard_force_limit_n {hard:g})"
            )
    shop._table = table
    shop._table_path = str(path)
