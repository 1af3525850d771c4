"""Structured logging: JSON lines for journald, readable lines on a terminal.

Log on change (mode, veto, fault), never every control tick.
"""

from __future__ import annotations

import logging
import sys
import typing
from typing import Any, TextIO

import structlog

LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
}


class _CurrentStderr:
    """Writes to whatever ``sys.stderr`` is at the time (tests swap it)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return sys.stderr.isatty()


def configure(level: str = "info", *, stream: TextIO | None = None, json: bool | None = None) -> None:
    """Set up structlog once for the process.

    ``json=None`` picks JSON when ``stream`` is not a terminal (systemd, CI).
    Logs go to stderr so that stdout stays free for the status line and for
    output other tools read.
    """
    stream = stream if stream is not None else typing.cast(TextIO, _CurrentStderr())
    use_json = not stream.isatty() if json is None else json
    renderer: Any = (
        structlog.processors.JSONRenderer(sort_keys=True)
        if use_json
        else structlog.dev.ConsoleRenderer(colors=stream.isatty())
    )
    processors: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    # The console renderer formats tracebacks itself; JSON needs them as text.
    processors += [structlog.processors.format_exc_info, renderer] if use_json else [renderer]
    if not use_json and stream.isatty():
        # Clear the live status line first, so that a log line never lands in it.
        processors.append(lambda _logger, _name, line: "\r\x1b[K" + line)
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(LEVELS[level]),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )


def get_logger(name: str) -> Any:
    return structlog.get_logger(name)
