"""Bounded YAML loading: a job file cannot exhaust the machine or hide a duplicate key.

Before anything is built, the event stream of the (C) YAML parser is scanned once, and the
document is refused when

- it nests deeper than :data:`MAX_DEPTH` (the composer recurses: 20,000 levels would end in
  ``RecursionError``),
- it would expand to more than :data:`MAX_NODES` nodes counting every alias as a copy of its
  anchor (a "billion laughs" alias bomb is nine anchors of nine aliases each: 9^9 nodes for
  a file of a few hundred bytes; the validation, not the parser, would then expand it),
- a mapping repeats a key at any level (a second ``safety:`` section would silently replace
  the first one, resetting its keys to their defaults), or a key is not a plain scalar.

Files are limited to :data:`MAX_FILE_BYTES` and must be UTF-8. After loading, every number is
checked: no NaN or infinity anywhere, and whole numbers within a 64-bit range.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from typing import Any

import yaml

from arsc_rt.errors import ConfigError

#: Largest job file (and ``--set`` value) read, in bytes.
MAX_FILE_BYTES = 1 << 20
#: Deepest nesting of mappings and lists (the reference job nests 6 levels deep).
MAX_DEPTH = 32
#: Most nodes a document may expand to, aliases counted as copies (the reference job has ~700).
MAX_NODES = 100_000
#: Largest magnitude of a whole number in a config.
MAX_INT = 2**63 - 1


class _Resolver(yaml.resolver.Resolver):
    """YAML 1.1 tags, but ``1e8`` and ``1.0e8`` are numbers, as in YAML 1.2 (YAML 1.1 wants ``1.0e+8``)."""


_Resolver.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)?(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)

if yaml.__with_libyaml__:
    from yaml.cyaml import CParser

    class _Loader(CParser, yaml.constructor.SafeConstructor, _Resolver):  # type: ignore[misc]
        def __init__(self, stream: Any) -> None:
            CParser.__init__(self, stream)
            yaml.constructor.SafeConstructor.__init__(self)
            _Resolver.__init__(self)
else:  # pragma: no cover - PyYAML without libyaml

    class _Loader(
        yaml.reader.Reader,
        yaml.scanner.Scanner,
        yaml.parser.Parser,
        yaml.composer.Composer,  # type: ignore[no-redef]
        yaml.constructor.SafeConstructor,
        _Resolver,
    ):
        def __init__(self, stream: Any) -> None:
            yaml.SafeLoader.__init__(self, stream)  # type: ignore[arg-type]


_LOADER: type = _Loader
_RESOLVER = _Resolver()


def dotted(loc: Iterable[Any]) -> str:
    """``("control", "pole_cases", 1, 0, "r")`` → ``control.pole_cases[1][0].r``."""
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            if str(item).startswith(("function-", "tagged-union")):
                continue
            parts.append(("." if parts else "") + str(item))
    return "".join(parts) or "(top level)"


def _key_value(event: yaml.ScalarEvent) -> Any:
    """A mapping key as the loader will build it (``2`` an int, ``"2"`` and ``a`` strings)."""
    tag = event.tag
    if tag is None or tag == "!":
        tag = _RESOLVER.resolve(yaml.ScalarNode, event.value, event.implicit)
    if tag == "tag:yaml.org,2002:int":
        try:
            return int(event.value.replace("_", ""), 0)
        except ValueError:
            return event.value
    if tag == "tag:yaml.org,2002:null":
        return None
    return event.value


class _Frame:
    __slots__ = ("kind", "loc", "size", "anchor", "index", "key", "keys")

    def __init__(self, kind: str, loc: tuple[Any, ...], anchor: str | None) -> None:
        self.kind = kind
        self.loc = loc
        self.size = 1
        self.anchor = anchor
        self.index = 0  # next item of a sequence, or position (key/value) in a mapping
        self.key: Any = None
        self.keys: set[Any] = set()


def _scan(text: str, where: str, base: tuple[Any, ...]) -> None:
    """Walk the event stream; raise ConfigError on depth, expansion, duplicate or complex keys."""
    stack: list[_Frame] = []
    sizes: dict[str, int] = {}
    open_anchors: set[str] = set()
    total = 0

    def child_loc() -> tuple[Any, ...] | None:
        """The location of the next node, or None when it is a mapping key."""
        top = stack[-1]
        if top.kind == "root":
            return base
        if top.kind == "seq":
            return (*top.loc, top.index)
        return None if top.index % 2 == 0 else (*top.loc, top.key)

    def count(new: int) -> None:
        """``new`` more nodes in the expanded document."""
        nonlocal total
        total += new
        if total > MAX_NODES:
            raise ConfigError(
                f"{where}{dotted(stack[-1].loc if stack else base)}: got more than {MAX_NODES:,} values (aliases counted as "
                f"copies); expected a job of at most {MAX_NODES:,} values"
            )

    def finished(size: int) -> None:
        """A node of expanded ``size`` is complete: it counts toward its parent."""
        if stack:
            top = stack[-1]
            top.size += size
            top.index += 1

    for event in yaml.parse(text, Loader=_LOADER):
        if isinstance(event, (yaml.StreamStartEvent, yaml.StreamEndEvent, yaml.DocumentEndEvent)):
            continue
        if isinstance(event, yaml.DocumentStartEvent):
            stack = [_Frame("root", base, None)]
            continue
        if isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            frame = stack.pop()
            if frame.anchor:
                open_anchors.discard(frame.anchor)
                sizes[frame.anchor] = frame.size
            finished(frame.size)
            continue
        is_key = bool(stack) and stack[-1].kind == "map" and stack[-1].index % 2 == 0
        if is_key:
            top = stack[-1]
            if not isinstance(event, yaml.ScalarEvent):
                raise ConfigError(
                    f"{where}{dotted(top.loc)}: got a key that is a {type(event).__name__[:-5].lower()} "
                    f"(line {event.start_mark.line + 1}); expected plain keys"
                )
            key = _key_value(event)
            if key in top.keys and key != "<<":
                raise ConfigError(
                    f"{where}{dotted((*top.loc, key))}: got the key twice (again at line {event.start_mark.line + 1}); "
                    f"expected each key once (a repeated section replaces the first one)"
                )
            top.keys.add(key)
            top.key = key
            top.index += 1
            continue
        loc = child_loc()
        assert loc is not None
        if isinstance(event, yaml.AliasEvent):
            if event.anchor in open_anchors:
                raise ConfigError(f"{where}{dotted(loc)}: got a recursive alias *{event.anchor}; expected a tree")
            if event.anchor not in sizes:
                raise ConfigError(
                    f"{where}{dotted(loc)}: got the undefined alias *{event.anchor}; expected an anchor first"
                )
            count(sizes[event.anchor])
            finished(sizes[event.anchor])
        elif isinstance(event, yaml.ScalarEvent):
            if event.anchor:
                sizes[event.anchor] = 1
            count(1)
            finished(1)
        elif isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            if len(stack) > MAX_DEPTH:
                shown = dotted(loc[:8]) + (f"... ({len(loc)} levels)" if len(loc) > 8 else "")
                raise ConfigError(
                    f"{where}{shown}: got nesting deeper than {MAX_DEPTH} levels "
                    f"(line {event.start_mark.line + 1}); expected at most {MAX_DEPTH}"
                )
            count(1)
            kind = "map" if isinstance(event, yaml.MappingStartEvent) else "seq"
            stack.append(_Frame(kind, loc, event.anchor))
            if event.anchor:
                open_anchors.add(event.anchor)


def load_text(text: str, where: str = "", base: tuple[Any, ...] = ()) -> Any:
    """Parse YAML ``text`` within the limits.

    Error lines name the key, as ``where`` + the dotted location; ``base`` is the location of
    the document itself (``("control", "period_s")`` for ``--set control.period_s=...``).

    YAML syntax errors propagate as :class:`yaml.YAMLError` for the caller to word.
    """
    _scan(text, where, base)
    return yaml.load(text, Loader=_LOADER)  # noqa: S506 - a safe loader


def check_numbers(data: Any, loc: tuple[Any, ...] = (), where: str = "") -> None:
    """Refuse NaN, infinities and out-of-range whole numbers anywhere in ``data``."""
    stack: list[tuple[tuple[Any, ...], Any]] = [(loc, data)]
    while stack:
        here, node = stack.pop()
        if isinstance(node, bool):
            continue
        if isinstance(node, float) and not math.isfinite(node):
            raise ConfigError(f"{where}{dotted(here)}: got {node!r}; expected a finite number (no NaN or infinity)")
        if isinstance(node, int) and abs(node) > MAX_INT:
            raise ConfigError(
                f"{where}{dotted(here)}: got a {len(str(abs(node)))}-digit number; expected a whole number "
                f"within ±(2^63 - 1)"
            )
        if isinstance(node, dict):
            stack.extend(((*here, k), v) for k, v in node.items())
        elif isinstance(node, (list, tuple)):
            stack.extend(((*here, i), v) for i, v in enumerate(node))
