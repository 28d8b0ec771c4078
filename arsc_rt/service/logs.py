"""Structured logging: JSON lines for the service, readable lines on a terminal.

Every event is a structlog event with key=value fields, e.g.
``log.warning("overrun", missed=3, period_s=0.0025)``. In ``json`` mode each event is one
JSON object on one line, with ``timestamp`` (ISO 8601, UTC), ``level``, ``event``,
``logger`` and the fields, so journald and log shippers can parse it. In ``console`` mode
the same event is one short line for a human, ``HH:MM:SS [level] event key=value …`` (the
level only when it is not ``info``); a warning that repeats is shown the first
:data:`SHOW_FIRST` times, and :func:`emit_warning_summary` (called by the CLI as it exits) gives
the count of every warning, e.g. ``warnings: overrun ×120 (3 shown)``. JSON mode drops
nothing: a log shipper counts for itself.

``auto`` picks ``json`` when running under systemd (``$INVOCATION_ID`` or
``$JOURNAL_STREAM`` is set) or when the output stream is not a terminal, and ``console``
otherwise. Records of the standard :mod:`logging` module (python-can, pyserial, …) are
rendered the same way, so the output stays one format.

:func:`configure_logging` may be called any number of times; the last call wins and no
handler is added twice. Tests assert on events with ``structlog.testing.capture_logs()``.
"""

from __future__ import annotations

import logging
import os
import sys
import typing
from collections.abc import Mapping, MutableMapping
from typing import Any, Literal, TextIO

import structlog

LogMode = Literal["auto", "json", "console"]

#: Level names accepted by :func:`configure_logging`.
LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
    "critical": logging.CRITICAL,
}

#: Marks the stdlib handler this module installs, so reconfiguring replaces it.
_HANDLER_MARK = "_arsc_rt_handler"

#: In console mode, how many times a repeated warning is shown before it is only counted.
SHOW_FIRST = 3


class WarningTally:
    """Counts warnings by event; in console mode, hides the repeats past ``show_first``.

    A structlog processor for structlog events and a :class:`logging.Filter` for the
    records of other libraries (keyed by logger name and message template).
    """

    def __init__(self, *, hide_repeats: bool, show_first: int = SHOW_FIRST) -> None:
        self.hide_repeats = hide_repeats
        self.show_first = show_first
        #: (level, event) → how many times it was logged, for warnings and above.
        self.counts: dict[tuple[str, str], int] = {}

    def _count(self, key: str, level_no: int) -> bool:
        """Count one event; True when it is to be shown."""
        if level_no < logging.WARNING:
            return True
        level = "warnings" if level_no == logging.WARNING else "errors"
        n = self.counts.get((level, key), 0) + 1
        self.counts[(level, key)] = n
        # Errors are always shown: each one matters.
        return not (self.hide_repeats and level_no == logging.WARNING and n > self.show_first)

    def __call__(self, _logger: Any, method: str, event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
        level_no = LEVELS.get(str(event_dict.get("level", method)).lower(), logging.INFO)
        if not self._count(str(event_dict.get("event", "")), level_no):
            raise structlog.DropEvent
        return event_dict

    def filter(self, record: logging.LogRecord) -> bool:
        return self._count(f"{record.name}: {record.msg}", record.levelno)

    def summary(self) -> str | None:
        """``warnings: overrun ×120 (3 shown), …; errors: fault ×1`` or None when there was none."""
        groups = []
        for level in ("warnings", "errors"):
            items = sorted(((k, n) for (lv, k), n in self.counts.items() if lv == level), key=lambda kv: -kv[1])
            parts = []
            for key, n in items:
                hidden = self.hide_repeats and level == "warnings" and n > self.show_first
                parts.append(f"{key} ×{n}" + (f" ({self.show_first} shown)" if hidden else ""))
            if parts:
                groups.append(f"{level}: " + ", ".join(parts))
        return "; ".join(groups) or None


_tally = WarningTally(hide_repeats=False)
_tally_stream: TextIO | None = None


def emit_warning_summary() -> None:
    """In console mode, write the count of every warning and error as the last line of the log (once)."""
    text = _tally.summary()
    if text and _tally.hide_repeats and _tally_stream is not None:
        _tally_stream.write(("\r\x1b[K" if _is_terminal(_tally_stream) else "") + text + "\n")
        _tally_stream.flush()
    _tally.counts.clear()


def under_systemd(environ: Mapping[str, str] | None = None) -> bool:
    """True when systemd started this process (it sets ``$INVOCATION_ID``; the journal ``$JOURNAL_STREAM``)."""
    env = os.environ if environ is None else environ
    return bool(env.get("INVOCATION_ID") or env.get("JOURNAL_STREAM"))


def resolve_mode(
    mode: LogMode = "auto", stream: TextIO | None = None, environ: Mapping[str, str] | None = None
) -> Literal["json", "console"]:
    """The concrete output format for ``mode`` (see the module docstring for ``auto``)."""
    if mode == "json" or mode == "console":
        return mode
    if mode != "auto":
        raise ValueError(f"log mode: got {mode!r}; expected one of 'auto', 'json', 'console'")
    out = sys.stderr if stream is None else stream
    return "json" if under_systemd(environ) or not _is_terminal(out) else "console"


def _is_terminal(stream: TextIO) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty()) if callable(isatty) else False
    except (OSError, ValueError):  # a closed or detached stream is not a terminal
        return False


class _NamedWriteLogger(structlog.WriteLogger):
    """A :class:`structlog.WriteLogger` that knows the name it was asked for."""

    def __init__(self, file: TextIO, name: str) -> None:
        super().__init__(file)
        self.name = name


class _NamedWriteLoggerFactory:
    """Makes :class:`_NamedWriteLogger`s; ``structlog.get_logger(name)`` passes ``name`` here."""

    def __init__(self, file: TextIO) -> None:
        self._file = file

    def __call__(self, *args: Any) -> _NamedWriteLogger:
        return _NamedWriteLogger(self._file, str(args[0]) if args else "arsc_rt")


def _add_logger_name(logger: Any, _method: str, event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
    """``logger``: the structlog logger's name, or the stdlib record's."""
    record = event_dict.get("_record")
    name = record.name if record is not None else getattr(logger, "name", None)
    if name is not None:
        event_dict.setdefault("logger", name)
    return event_dict


def _plain_values(_logger: Any, _method: str, event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
    """Turn numpy scalars into Python numbers, so JSON shows ``0.5`` rather than ``np.float64(0.5)``."""
    for key, value in event_dict.items():
        if type(value).__module__ == "numpy" and hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
            event_dict[key] = value.item()
    return event_dict


_FIRST_KEYS = ("timestamp", "level", "logger", "event")


def _json_order(_logger: Any, _method: str, event_dict: MutableMapping[str, Any]) -> dict[str, Any]:
    """Put timestamp, level, logger and event first, so a JSON line reads left to right."""
    ordered = {key: event_dict[key] for key in _FIRST_KEYS if key in event_dict}
    ordered.update((key, value) for key, value in event_dict.items() if key not in ordered)
    return ordered


def _shared_processors() -> list[Any]:
    return [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        _add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
        _plain_values,
    ]


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_short(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}={_short(v)}" for k, v in value.items()) + "}"
    return str(value)


def _console_line(_logger: Any, _method: str, event_dict: MutableMapping[str, Any]) -> str:
    """``HH:MM:SS [level] event key=value …``: one short line per event."""
    fields = dict(event_dict)
    stamp = str(fields.pop("timestamp", ""))
    level = str(fields.pop("level", "info"))
    event = str(fields.pop("event", ""))
    fields.pop("logger", None)
    exc = fields.pop("exception", None)
    head = [stamp[11:19]] if len(stamp) >= 19 else []
    if level != "info":
        head.append(level)
    line = " ".join([*head, event, *(f"{k}={_short(v)}" for k, v in fields.items())])
    return f"{line}\n{exc}" if exc else line


def _on_a_fresh_line(_logger: Any, _method: str, line: str) -> str:
    """On a terminal, a line starts at the left edge over a cleared line (a progress bar may be there)."""
    return "\r\x1b[K" + line


def _renderer(mode: Literal["json", "console"], stream: TextIO) -> list[Any]:
    if mode == "json":
        return [
            structlog.processors.format_exc_info,
            _json_order,
            structlog.processors.JSONRenderer(ensure_ascii=False),
        ]
    renderer = [structlog.processors.format_exc_info, _console_line]
    return [*renderer, _on_a_fresh_line] if _is_terminal(stream) else renderer


def configure_logging(mode: LogMode = "auto", level: str = "info", stream: TextIO | None = None) -> str:
    """Configure structlog (and route stdlib :mod:`logging` through it).

    Parameters
    ----------
    mode:
        ``json`` (one JSON object per line), ``console`` (for a terminal) or ``auto``.
    level:
        Lowest level emitted: ``debug``, ``info``, ``warning``, ``error`` or ``critical``.
    stream:
        Where the lines go (default: ``sys.stderr`` at the time of the call).

    Returns
    -------
    str
        The resolved mode, ``"json"`` or ``"console"``.
    """
    level_no = LEVELS.get(str(level).lower())
    if level_no is None:
        raise ValueError(f"log level: got {level!r}; expected one of {', '.join(LEVELS)}")
    out = sys.stderr if stream is None else stream
    resolved = resolve_mode(mode, out)
    global _tally, _tally_stream
    _tally = WarningTally(hide_repeats=resolved == "console")
    _tally_stream = out
    shared = _shared_processors()
    renderer = _renderer(resolved, out)
    structlog.configure(
        processors=[*shared, _tally, *renderer],
        wrapper_class=structlog.make_filtering_bound_logger(level_no),
        context_class=dict,
        logger_factory=_NamedWriteLoggerFactory(out),
        # Loggers created at import time must follow a later reconfiguration.
        cache_logger_on_first_use=False,
    )

    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=shared,
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, *renderer],
    )
    handler = logging.StreamHandler(out)
    handler.setFormatter(formatter)
    handler.addFilter(_tally)
    setattr(handler, _HANDLER_MARK, True)
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, _HANDLER_MARK, False)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level_no)
    return resolved


def get_logger(name: str) -> structlog.typing.FilteringBoundLogger:
    """A structlog logger whose events carry ``logger=name`` (once configured).

    Safe to call at import time: the logger follows whatever :func:`configure_logging`
    set up last.
    """
    return typing.cast(structlog.typing.FilteringBoundLogger, structlog.get_logger(name))
