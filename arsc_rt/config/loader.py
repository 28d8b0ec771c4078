"""Load a job YAML, apply ``--set`` overrides, validate it once, up front.

Every failure becomes one :class:`ConfigError` whose one-line message names the key,
the value and what was expected, e.g.::

    control.period_s: got -0.15; expected a number greater than 0
"""

from __future__ import annotations

import copy
import difflib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from arsc_rt.config.bounded import MAX_FILE_BYTES, check_numbers, load_text
from arsc_rt.config.bounded import dotted as _dotted
from arsc_rt.config.schema import JobConfig
from arsc_rt.errors import ConfigError


def _short(value: Any, limit: int = 60) -> str:
    """``repr`` cut to ``limit`` characters, for one-line messages."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_union(annotation: Any) -> bool:
    """True for a union of two or more non-None types: pydantic tags its errors by member."""
    if typing.get_origin(annotation) not in (typing.Union, types.UnionType):
        return False
    return len([a for a in typing.get_args(annotation) if a is not type(None)]) > 1


def _descend(annotation: Any, key: Any) -> Any:
    """The annotation one ``loc`` step below ``annotation`` (None when unknown)."""
    while typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        field = annotation.model_fields.get(key) if isinstance(key, str) else None
        return field.annotation if field is not None else None
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in args if a is not type(None)]
        return _descend(members[0], key) if len(members) == 1 else None
    if origin is list and args:
        return args[0]
    if origin is tuple and args and isinstance(key, int):
        return args[0] if args[-1] is Ellipsis else args[min(key, len(args) - 1)]
    if origin is dict and len(args) == 2:
        return args[1]
    return None


def _clean_loc(loc: Iterable[Any]) -> tuple[Any, ...]:
    """Drop pydantic's union-member tags and validator names from an error location."""
    out: list[Any] = []
    annotation: Any = JobConfig
    skip_tag = False
    for item in loc:
        if skip_tag:
            skip_tag, annotation = False, None
            continue
        if isinstance(item, str) and item.startswith(("function-", "tagged-union")):
            continue
        out.append(item)
        annotation = _descend(annotation, item) if annotation is not None else None
        skip_tag = _is_union(annotation)
    return tuple(out)


def _model_at(loc: Iterable[Any]) -> type[BaseModel] | None:
    """The pydantic model that validates the mapping at ``loc`` (None when not a model)."""
    annotation: Any = JobConfig
    for item in loc:
        annotation = _descend(annotation, item)
    while typing.get_origin(annotation) in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        annotation = members[0] if len(members) == 1 else None
    return annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None


_EXPECT = {
    "greater_than": "a number greater than {gt}",
    "greater_than_equal": "a number >= {ge}",
    "less_than": "a number less than {lt}",
    "less_than_equal": "a number <= {le}",
    "float_parsing": "a number",
    "float_type": "a number",
    "int_parsing": "a whole number",
    "int_type": "a whole number",
    "int_from_float": "a whole number",
    "bool_parsing": "true or false",
    "bool_type": "true or false",
    "string_type": "a string",
    "list_type": "a list",
    "tuple_type": "a list",
    "dict_type": "a mapping",
    "model_type": "a mapping",
    "model_attributes_type": "a mapping",
    "missing": "this required key",
    "too_short": "at least {min_length} item(s)",
    "too_long": "at most {max_length} item(s)",
}

#: What a field-level validator expects, by location (list indices and mapping keys left out).
_FIELD_EXPECT = {
    ("estimator", "forgetting"): "a forgetting factor in (0, 1], or a list of them (one per output)",
    ("job", "name"): (
        "a plain file name (letters, digits, spaces, '.', '_', '+', '-'; starting with a letter or digit; at most "
        "100 characters): "
        "it names the run directory inside record.dir"
    ),
}


def _backend_hint(loc: tuple[str, ...]) -> str | None:
    """What a backend's own field validator expects (its ``config_hints``), for ``backend.KEY.field``."""
    if len(loc) != 3 or loc[0] != "backend":
        return None
    from arsc_rt.backends import available

    for _, key, cls in available():
        if key == loc[1]:
            hint = dict(cls.config_hints).get(loc[2])
            if hint is not None:
                return hint
    return None


def _value_at(section: Mapping[str, Any], loc: tuple[Any, ...], key: str) -> Any:
    """The value of ``key`` in ``section`` as written, else the schema default."""
    if key in section:
        return section[key]
    model = _model_at(loc)
    field = model.model_fields.get(key) if model is not None else None
    return field.get_default(call_default_factory=True) if field is not None and not field.is_required() else None


def _section_message(loc: tuple[Any, ...], section: Any, error: str, data: Any) -> str | None:
    """One-liners for the cross-field checks of a section, naming the key and its value."""
    where = _dotted(loc)
    if not loc and isinstance(data, Mapping) and "backend" not in data:
        return "backend: missing; expected a backend section with backend.name and its own section (e.g. backend.sim)"
    if not isinstance(section, Mapping):
        return None

    def get(key: str) -> Any:
        return _value_at(section, loc, key)

    name = loc[-1] if loc else None
    if name == "backend" and "needs its own section" in error:
        backend = get("name")
        from arsc_rt.backends import section_key

        own = section_key(str(backend))
        return f"{where}.{own}: missing; expected a {where}.{own} section for {where}.name {backend!r}"
    if name == "actuator" and "max_v" in error:
        return f"{where}.max_v: got {_short(get('max_v'))}; expected a number greater than {where}.min_v ({_short(get('min_v'))})"
    if name == "limits" and "feed_max_mm_min" in error:
        return (
            f"{where}.feed_max_mm_min: got {_short(get('feed_max_mm_min'))}; expected a number greater than "
            f"{where}.feed_min_mm_min ({_short(get('feed_min_mm_min'))})"
        )
    if name == "control" and "give either" in error:
        return f"{where}.pole_case: got none (and no {where}.poles); expected {where}.poles or {where}.pole_case"
    if name == "control" and "is not in pole_cases" in error:
        known = sorted(get("pole_cases") or {}, key=str)
        return (
            f"{where}.pole_case: got {_short(get('pole_case'))}; expected one of the keys of {where}.pole_cases {known}"
        )
    if name == "setpoint" and "frequency_hz" in error:
        return f"{where}.frequency_hz: got {_short(get('frequency_hz'))}; expected a number greater than 0 for kind 'sinusoid'"
    if name == "setpoint" and "polynomial" in error:
        return (
            f"{where}.polynomial: got {_short(get('polynomial'))}; expected the internal-model coefficients "
            f"[c1, ..., cp] for kind 'modes'"
        )
    return f"{where}: {error}; expected a consistent {where} section (got {_short(section)})"


def _unknown_key(loc: tuple[Any, ...], value: Any) -> str:
    """Name the unknown key, list the keys its section accepts, and suggest the closest."""
    parent = loc[:-1]
    model = _model_at(parent)
    allowed = list(model.model_fields) if model is not None else []
    scope = f"the keys of {_dotted(parent)}" if parent else "the top-level sections"
    hint = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
    return f"{_dotted(loc)}: unknown key (value {_short(value)}); expected one of {scope}: {', '.join(allowed)}" + (
        f" (did you mean {hint[0]}?)" if hint else ""
    )


def _expected(err: Mapping[str, Any]) -> str:
    """What a per-field pydantic error expected, in words."""
    kind = err.get("type", "")
    ctx = err.get("ctx") or {}
    if kind == "literal_error":
        return f"one of {ctx.get('expected')}"
    template = _EXPECT.get(kind)
    if template is None:
        return str(err.get("msg", "a valid value")).lower()
    try:
        return template.format(**ctx)
    except (KeyError, IndexError):
        return template


def _format_error(err: Mapping[str, Any], data: Any, alternatives: Iterable[str] = ()) -> str:
    """One line ``key: got value; expected ...`` for a pydantic error (``alternatives``: other union members)."""
    raw_loc = tuple(err.get("loc", ()))
    loc = _clean_loc(raw_loc)
    kind = err.get("type", "")
    ctx = err.get("ctx") or {}
    value = err.get("input")
    if raw_loc[-1:] == ("[key]",):
        # A mapping key of the wrong type: pydantic reports (..., key, "[key]").
        return f"{_dotted(_clean_loc(raw_loc[:-2]))}: got the key {_short(value)}; expected {_expected(err)} as a key"
    if kind == "extra_forbidden":
        return _unknown_key(loc, value)
    if kind == "missing":
        return f"{_dotted(loc)}: missing; expected this required key"
    if kind == "value_error":
        msg = str(ctx.get("error", err.get("msg", "")))
        if isinstance(value, Mapping) or not loc:
            section = _section_message(loc, value, msg, data)
            if section is not None:
                return section
        generic = tuple(item for item in loc if isinstance(item, str))
        expected = _FIELD_EXPECT.get(generic) or _backend_hint(generic) or "a valid value"
        return f"{_dotted(loc)}: got {_short(value)}; expected {expected} ({msg})"
    expected = " or ".join(dict.fromkeys([_expected(err), *alternatives]))
    return f"{_dotted(loc)}: got {_short(value)}; expected {expected}"


def _yaml_problem(err: yaml.YAMLError) -> str:
    """The one-line reason of a YAML error (its full text spans several lines)."""
    problem = getattr(err, "problem", None)
    return str(problem) if problem else (str(err).splitlines() or ["invalid YAML"])[0]


def parse_override(item: str) -> tuple[list[str], Any]:
    """Parse ``dotted.key=value``; the value is read as YAML (numbers, lists, …)."""
    if "=" not in item:
        raise ConfigError(f"--set {item}: got {item!r} (no '='); expected dotted.key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {item}: got the key {key!r} with an empty part; expected dotted.key=value")
    path = key.split(".")
    if len(raw.encode("utf-8", "surrogateescape")) > MAX_FILE_BYTES:
        raise ConfigError(
            f"--set {key}: got a value of {len(raw):,} characters; expected at most {MAX_FILE_BYTES:,} bytes"
        )
    try:
        value = load_text(raw, "--set ", tuple(path)) if raw.strip() else ""
    except yaml.YAMLError as err:
        raise ConfigError(f"--set {key}: got {_short(raw)}; expected a YAML value ({_yaml_problem(err)})") from None
    check_numbers(value, tuple(path), "--set ")
    return path, value


def _aliases() -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    """Short spellings accepted by ``--set``: the first matching prefix is expanded.

    ``KEY.…`` is short for ``backend.KEY.…`` for every backend section key, and
    ``backend.K`` for ``backend.SECTION.K`` for each key a backend declares in its
    ``section_aliases``.
    """
    from arsc_rt.backends import available

    out: list[tuple[tuple[str, ...], tuple[str, ...]]] = []
    for _, key, cls in available():
        if key not in JobConfig.model_fields and ((key,), ("backend", key)) not in out:
            out.append(((key,), ("backend", key)))
        out.extend((("backend", alias), ("backend", key, alias)) for alias in cls.section_aliases)
    return out


def _expand_alias(path: list[str]) -> list[str]:
    for short, full in _aliases():
        if tuple(path[: len(short)]) == short:
            return [*full, *path[len(short) :]]
    return path


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with every ``dotted.key=value`` applied.

    ``sim.…`` is short for ``backend.sim.…``; ``backend.port``/``backend.baudrate`` for the
    serial section's, ``backend.channel``/``backend.interface`` for the CAN section's.
    """
    return _apply(data, ((*parse_override(item), "--set ") for item in overrides))


def _apply(data: dict[str, Any], settings: Iterable[tuple[list[str], Any, str]]) -> dict[str, Any]:
    """A copy of ``data`` with each ``(path, value, label)`` set; ``label`` prefixes errors."""
    out = copy.deepcopy(data)
    for path, value, label in settings:
        path = _expand_alias(path)
        node: Any = out
        part: Any
        dotted = ".".join(path)
        for depth, part in enumerate(path):
            parent = ".".join(path[:depth]) or "(top level)"
            last = depth == len(path) - 1
            if isinstance(node, list):
                try:
                    index = int(part)
                    if index < 0:
                        raise IndexError(index)  # Python would count from the end: refused
                    if last:
                        node[index] = value
                    else:
                        node = node[index]
                except (ValueError, IndexError):
                    raise ConfigError(
                        f"{label}{dotted}: got index {part!r} into the list {parent}; "
                        + (
                            f"expected an index from 0 to {len(node) - 1}"
                            if node
                            else "expected no index (it is empty)"
                        )
                    ) from None
            elif isinstance(node, dict):
                if part.lstrip("-").isdigit() and int(part) in node:
                    part = int(part)  # YAML mappings with integer keys (control.pole_cases.2)
                if last:
                    node[part] = value
                else:
                    if node.get(part) is None:
                        node[part] = {}
                    node = node[part]
            else:
                raise ConfigError(
                    f"{label}{dotted}: got {parent} = {_short(node)}; expected a section or a list at {parent}"
                )
    return out


def _case_settings(data: Mapping[str, Any]) -> tuple[Any, dict[str, Any]] | None:
    """The selected pole case and its ``set`` mapping, if the case carries one."""
    control = data.get("control")
    if not isinstance(control, dict) or control.get("poles") is not None:
        return None
    case, cases = control.get("pole_case"), control.get("pole_cases")
    if isinstance(case, (dict, list)):
        return None  # not a case number: validation names it
    entry = cases.get(case) if isinstance(cases, dict) else None
    if not isinstance(entry, dict) or entry.get("set") is None:
        return None
    settings = entry["set"]
    if not isinstance(settings, dict):
        raise ConfigError(
            f"control.pole_cases[{case}].set: got {_short(settings)}; expected a mapping of dotted.key: value"
        )
    return case, settings


def apply_case_settings(data: dict[str, Any], overrides: Iterable[str] = ()) -> dict[str, Any]:
    """``data`` with the command-line overrides, and the selected pole case's own settings under them.

    A pole case may carry ``set: {dotted.key: value}``: what its design needs beyond the
    poles (another model structure, other fixed gains). They apply when the case is selected
    (in the file or by ``--set control.pole_case=N``); a ``--set`` of the same key still wins.
    """
    overrides = list(overrides)
    first = apply_overrides(data, overrides)
    selected = _case_settings(first)
    if selected is None:
        return first
    case, settings = selected
    label = f"control.pole_cases[{case}].set."
    for key in settings:
        if not isinstance(key, str) or not key or any(not part for part in key.split(".")):
            raise ConfigError(f"{label}: got the key {_short(key)}; expected dotted.key: value")
    merged = _apply(first, ((key.split("."), value, label) for key, value in settings.items()))
    return apply_overrides(merged, overrides)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; syntax errors and empty files become ConfigError."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            blob = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{p}: got no such file; expected a job YAML file") from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot read ({err.strerror}); expected a readable job YAML file") from None
    if len(blob) > MAX_FILE_BYTES:
        raise ConfigError(f"{p}: got a file larger than {MAX_FILE_BYTES:,} bytes; expected a job file of at most 1 MiB")
    try:
        text = blob.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{p}: got bytes that are not UTF-8 text (byte 0x{blob[err.start]:02x} at offset {err.start}); "
            f"expected a UTF-8 YAML file"
        ) from None
    try:
        data = load_text(text, f"{p}: ")
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        context, context_mark = getattr(err, "context", None), getattr(err, "context_mark", None)
        why = _yaml_problem(err)
        if context and context_mark is not None:
            why += f", {context} started at line {context_mark.line + 1}"
        where, got = "", ""
        if mark is not None:
            where = f" at line {mark.line + 1}, column {mark.column + 1}"
            lines = text.splitlines()
            # Keep leading tabs: YAML forbids them, and the message should show them.
            source = lines[mark.line].rstrip().lstrip(" ") if mark.line < len(lines) else None
            got = f"got {_short(source)} " if source is not None else "got the end of the file "
        raise ConfigError(f"{p}: YAML syntax error{where}: {got}({why}); expected valid YAML") from None
    if data is None:
        raise ConfigError(
            f"{p}: got an empty file; expected a job mapping with at least the measurement, model, "
            f"control and backend sections"
        )
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: got a {type(data).__name__} at the top level; expected a mapping of sections")
    return data


def validate(data: Mapping[str, Any]) -> JobConfig:
    """Validate a raw mapping into a JobConfig, including cross-section and safety checks."""
    check_numbers(data)
    try:
        cfg = JobConfig.model_validate(data)
    except ValidationError as err:
        errors = err.errors()
        # A union reports one error per member at the same place: merge them into one.
        where = _clean_loc(errors[0].get("loc", ()))
        same = [
            e for e in errors[1:] if _clean_loc(e.get("loc", ())) == where and e.get("input") is errors[0].get("input")
        ]
        first = _format_error(errors[0], data, [_expected(e) for e in same])
        rest = len(errors) - 1 - len(same)
        more = f" (+{rest} more)" if rest else ""
        raise ConfigError(first + more) from None
    from arsc_rt.config.semantic import check_semantics

    check_semantics(cfg)
    return cfg


def load_job(path: str | Path, overrides: Iterable[str] = ()) -> tuple[JobConfig, dict[str, Any]]:
    """Read, override and validate a job file. Returns the config and the raw mapping used.

    The selected pole case's own settings (``control.pole_cases[N].set``) are applied under
    the command-line overrides.
    """
    from arsc_rt.config.tools import apply_tool_model, attach_table

    data = apply_tool_model(apply_case_settings(read_yaml(path), overrides), path)
    cfg = validate(data)
    attach_table(cfg, path)
    return cfg, data
