"""The per-tool table (``tools:`` in a YAML file next to the jobs) and the job's ``shop:`` section.

A job names the tool it starts with (``shop.tool``) and the file of the tool table
(``shop.tools_file``, relative to the job file). Each entry of the table, keyed by tool
number, holds what applies while that tool is in the spindle:

- the force set point (``setpoint_n``; absent = the job's ``setpoint.value``), or the learned
  reference (``learned_setpoint``: the set point is ``factor`` × the reference force recorded
  in the tool's teach-in cut, stored next to the table, see :mod:`arsc_rt.shop.teachin`);
- the feed limits: ``feed_min_mm_min`` (the overload floor), ``feed_max_mm_min``, the idle
  (air-cut) feed ``idle_feed_mm_min`` and the soft entry ``entry_ramp_s``; absent = the job's;
- the graded overload reaction (``overload``: ``alarm`` | ``feed_hold`` | ``feed_hold_stop``,
  with its margin above the set point and its time);
- the wear limits (``wear``: the process gain as a multiple of the fresh tool's);
- the tool's learned model (``learned_model``: a fragment written by ``arsc-rt learn --out``,
  relative to the tool file): the model of a job that starts with this tool, and the model
  the estimator is re-seeded with at a tool change to it in the middle of a job.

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


class LearnedSetpoint(Strict):
    """The set point is learned: ``factor`` × the reference force of the tool's teach-in cut.

    The teach-in is a job that names the tool in ``shop.teach_in``: while the tool is in the
    spindle the control is off and the feed is the tool's ``programmed_feed_mm_min``; the
    reference is the median of the per-period peak force over the engaged periods (force at
    least ``safety.air_cut_force_n``), leaving out the first ``skip_s`` of each engagement.
    """

    #: The set point as a multiple of the learned reference (HEIDENHAIN AFC's percentages).
    factor: Annotated[float, Field(gt=0, le=10)] = 1.0
    #: The force's entry transient left out of the teach-in statistic, s from each engagement.
    skip_s: NonNegFloat = 1.0


class ToolEntry(Strict):
    description: str = ""
    setpoint_n: PositiveFloat | None = None
    #: The set point is learned in a teach-in cut (instead of ``setpoint_n``).
    learned_setpoint: LearnedSetpoint | None = None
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
    #: that starts with this tool, and the model that takes over at a change to it mid-job.
    learned_model: str | None = None

    @model_validator(mode="after")
    def _feeds(self) -> "ToolEntry":
        lo, hi = self.feed_min_mm_min, self.feed_max_mm_min
        if lo is not None and hi is not None and not hi > lo:
            raise ValueError(f"feed_max_mm_min ({hi}) must be greater than feed_min_mm_min ({lo})")
        if self.learned_setpoint is not None:
            if self.setpoint_n is not None:
                raise ValueError("learned_setpoint: got setpoint_n too; expected one of the two")
            if self.programmed_feed_mm_min is None:
                raise ValueError(
                    "learned_setpoint: got no programmed_feed_mm_min; expected the feed of the teach-in cut"
                )
            pf = self.programmed_feed_mm_min
            if (lo is not None and pf < lo) or (hi is not None and pf > hi):
                raise ValueError(
                    f"programmed_feed_mm_min: got {pf:g}; expected the feed of the teach-in cut within "
                    f"feed_min_mm_min and feed_max_mm_min ({lo}, {hi})"
                )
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
    #: Tools whose cut in this job is their teach-in (tools with ``learned_setpoint``): control
    #: off at the programmed feed while the tool is in the spindle, the reference recorded.
    teach_in: list[ToolNumber] = Field(default_factory=list)
    _table: ToolTable | None = PrivateAttr(default=None)
    _table_path: str | None = PrivateAttr(default=None)
    #: The learned references in force (tool → stored record), and the file they are kept in.
    _learned: dict[int, dict[str, Any]] = PrivateAttr(default_factory=dict)
    _learned_path: str | None = PrivateAttr(default=None)
    #: The validated job config with each tool's learned model merged in (the tools of the job
    #: that have one): the model the estimator is re-seeded with at a change to that tool.
    _tool_models: dict[int, Any] = PrivateAttr(default_factory=dict)
    #: Tools of the table outside the job's schedule whose model does not fit the job (why).
    _tool_model_errors: dict[int, str] = PrivateAttr(default_factory=dict)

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

    def tools(self) -> list[int]:
        """The job's tools: the first, then those of the scheduled changes (each once)."""
        return list(dict.fromkeys([self.tool] + [c.tool for c in self.tool_changes]))

    def learned_setpoint_n(self, tool: int) -> float | None:
        """The tool's learned set point (factor × stored reference), or None (none stored, not learned)."""
        spec = self.entry(tool).learned_setpoint
        rec = self._learned.get(tool)
        if spec is None or rec is None:
            return None
        return spec.factor * float(rec["reference_n"])

    def tool_model(self, tool: int) -> Any:
        """The job config with ``tool``'s learned model merged in, or None (the tool has none)."""
        return self._tool_models.get(tool)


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
            model = {"overload": OverloadSpec, "wear": WearSpec, "learned_setpoint": LearnedSetpoint}.get(
                str(name), model
            )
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


#: The sections of a ``arsc-rt learn --out`` fragment.
FRAGMENT_SECTIONS = ("model", "estimator", "commission")


def read_fragment(table_path: Path, entry: ToolEntry) -> tuple[Path, dict[str, Any]]:
    """The tool's ``learned_model`` fragment (path, mapping); ConfigError naming the file and section."""
    from arsc_rt.config.loader import read_yaml

    assert entry.learned_model is not None
    mpath = Path(entry.learned_model)
    mpath = mpath if mpath.is_absolute() else table_path.parent / mpath
    fragment = read_yaml(mpath)
    unknown = sorted(set(fragment) - set(FRAGMENT_SECTIONS))
    if unknown:
        raise ConfigError(
            f"{mpath}: {unknown[0]}: got an unknown section; expected the model, estimator and commission "
            f"sections written by `arsc-rt learn --out`"
        )
    return mpath, fragment


def merge_fragment(data: dict[str, Any], fragment: dict[str, Any]) -> dict[str, Any]:
    """``data`` with the fragment's sections merged over the job's own (key by key)."""
    out = dict(data)
    for section in FRAGMENT_SECTIONS:
        if isinstance(fragment.get(section), dict):
            out[section] = {**(out.get(section) or {}), **fragment[section]}
    return out


def apply_tool_model(data: dict[str, Any], job_path: str | Path) -> dict[str, Any]:
    """The job mapping with its first tool's learned model (``model:``, ``estimator:``, ``commission:`` merged in).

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
    return merge_fragment(data, read_fragment(path, entry)[1])


#: What a tool's model must share with the job's to take over in the middle of it (the
#: regressor, the gain structure and the records are built for it at the start).
STRUCTURE_KEYS = ("n", "m", "d", "computational_delay", "inputs", "regulated")


def _tool_model(cfg: Any, path: Path, number: int, entry: ToolEntry) -> Any:
    """The job config with the tool's learned model merged in, validated as the job's own."""
    from arsc_rt.config.loader import validate

    mpath, fragment = read_fragment(path, entry)
    where = f"{path}: tools[{number}].learned_model ({mpath})"
    model = fragment.get("model") if isinstance(fragment.get("model"), dict) else {}
    for key in STRUCTURE_KEYS:
        got, want = model.get(key, getattr(cfg.model, key)), getattr(cfg.model, key)
        if got != want:
            raise ConfigError(
                f"{where}: model.{key}: got {got}; expected the job's {want} (a tool's model takes over "
                f"in the middle of a job only with the job's model structure)"
            )
    data = merge_fragment(cfg.model_dump(exclude_unset=True), fragment)
    data.pop("shop", None)
    try:
        return validate(data)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None


def _attach_learned(cfg: Any, shop: "ShopSection", path: Path, table: ToolTable) -> None:
    """The stored learned references; a job tool that needs one and has none is refused."""
    from arsc_rt.shop.teachin import learned_path, load_learned

    store = learned_path(path)
    learned = load_learned(store)
    tools = shop.tools()
    for i, tool in enumerate(shop.teach_in):
        if tool not in table.tools:
            raise ConfigError(f"shop.teach_in[{i}]: got tool {tool}; expected a tool of {path} ({sorted(table.tools)})")
        if table.tools[tool].learned_setpoint is None:
            raise ConfigError(
                f"shop.teach_in[{i}]: got tool {tool}, whose entry in {path} has no learned_setpoint; "
                f"expected a tool whose set point is learned"
            )
    hard = cfg.safety.hard_force_limit_n
    for tool in tools:
        spec = table.tools[tool].learned_setpoint
        if spec is None or tool in shop.teach_in:
            continue
        rec = learned.get(tool)
        if rec is None:
            raise ConfigError(
                f"{path}: tools[{tool}].learned_setpoint: tool {tool} has no learned reference in {store}; "
                f"expected a teach-in first (shop.teach_in: [{tool}])"
            )
        sp = spec.factor * float(rec["reference_n"])
        if sp * 1.2 > hard:
            raise ConfigError(
                f"{path}: tools[{tool}].learned_setpoint: the learned set point {sp:g} N "
                f"({spec.factor:g} x {float(rec['reference_n']):g} N) is over {hard / 1.2:g} "
                f"(20 % under the job's safety.hard_force_limit_n {hard:g})"
            )
    # (every tool of the table: a machine may report one the job does not schedule)
    shop._learned = {t: learned[t] for t in table.tools if t in learned}
    shop._learned_path = str(store)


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
    _attach_learned(cfg, shop, path, table)
    # The job's own tools must have models that fit the job; another tool of the table (one a
    # machine may report) with a model that does not fit keeps the running model, with an event.
    shop._tool_models, shop._tool_model_errors = {}, {}
    for t, e in table.tools.items():
        if e.learned_model is None:
            continue
        try:
            shop._tool_models[t] = _tool_model(cfg, path, t, e)
        except ConfigError as err:
            if t in shop.tools():
                raise
            shop._tool_model_errors[t] = str(err)
    shop._table = table
    shop._table_path = str(path)
