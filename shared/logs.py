"""The services' log on stderr, configured in one place: ``--log-level`` and ``--log-format``.

``text`` (the default) is one line per message, ``etpo ROLE: message``, for a terminal.
``json`` is one JSON object per line, ``{"ts", "level", "service", "plant", "message"}`` (``ts`` in
UTC, ISO 8601, milliseconds), for a fleet's log collector. Every etpo logger (``etpo.*``) goes
through it, and so does the error that ends a JSON-logging service (:func:`log_fatal`, called by
``etpo/cli.py``): with ``--log-format json`` every line etpo writes to stderr is JSON. Zenoh's own
log stays with ``RUST_LOG`` (Rust writes it to stderr directly).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import NoReturn, TextIO

__all__ = [
    "LOG_FORMATS",
    "LOG_LEVELS",
    "JsonFormatter",
    "add_log_arguments",
    "json_requested",
    "log_fatal",
    "set_plant",
    "setup_logging",
]

LOG_LEVELS = ("debug", "info", "warning", "error")
LOG_FORMATS = ("text", "json")

#: The logger every etpo module's logger descends from (``etpo.sensor``, ``etpo.zenoh``, ...).
_ROOT = "etpo"


class _Context(logging.Filter):
    """Stamps every record with the service and the plant it serves (a record's own ``plant`` wins)."""

    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service
        self.plant: str | None = None

    def filter(self, record: logging.LogRecord) -> bool:
        record.service = self.service
        # Warnings and errors read ``etpo ROLE: warning: ...`` so a reader (``etpo demo``) can pick them out.
        record.level_prefix = f"{record.levelname.lower()}: " if record.levelno >= logging.WARNING else ""
        if not hasattr(record, "plant"):
            record.plant = self.plant
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per record: ``ts``, ``level``, ``service``, ``plant``, ``message`` (and ``error``)."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            "level": record.levelname.lower(),
            "service": getattr(record, "service", None),
            "plant": getattr(record, "plant", None),
            "message": record.getMessage(),
        }
        if record.exc_info:
            entry["error"] = self.formatException(record.exc_info)
        return json.dumps(entry, ensure_ascii=False, default=str)


_context: _Context | None = None
#: The format :func:`setup_logging` last installed (``None`` before the first call).
_format: str | None = None


def add_log_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--log-level`` and ``--log-format`` to ``parser``."""
    g = parser.add_argument_group("log")
    g.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        default="info",
        help="least severe message written to stderr (default info; debug adds Zenoh's raw error texts)",
    )
    g.add_argument(
        "--log-format",
        choices=LOG_FORMATS,
        default="text",
        help="text: 'etpo ROLE: message' lines (default); json: one object per line with ts, level, service, "
        "plant, message",
    )


def setup_logging(service: str, level: str = "info", fmt: str = "text", stream: TextIO | None = None) -> None:
    """Send the ``etpo`` loggers at ``level`` and above to ``stream`` (stderr) in format ``fmt``.

    Parameters
    ----------
    service : str
        The role named in every line (``sensor``, ``observer``, ``router``).
    level : {"debug", "info", "warning", "error"}
    fmt : {"text", "json"}
    stream : file, optional
        Default: ``sys.stderr`` at the time of the call.

    Calling it again replaces the previous configuration.
    """
    global _context, _format
    if level not in LOG_LEVELS or fmt not in LOG_FORMATS:
        raise ValueError(f"unknown log level {level!r} or format {fmt!r}")
    handler = logging.StreamHandler(sys.stderr if stream is None else stream)
    handler.setFormatter(
        JsonFormatter() if fmt == "json" else logging.Formatter(f"etpo {service}: %(level_prefix)s%(message)s")
    )
    _context = _Context(service)
    handler.addFilter(_context)
    root = logging.getLogger(_ROOT)
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    _format = fmt


def set_plant(plant: str | None) -> None:
    """Name the plant (id or pattern) in every following record of :func:`setup_logging`'s log."""
    if _context is not None:
        _context.plant = plant


class _RaisingParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise argparse.ArgumentError(None, message)


def json_requested(argv: Sequence[str]) -> bool:
    """Whether ``argv`` asks for ``--log-format json`` (read before the full parse, so that even a
    usage error of the command can be a JSON record); ``False`` if the log flags themselves are wrong."""
    pre = _RaisingParser(add_help=False)
    add_log_arguments(pre)
    try:
        known, _ = pre.parse_known_args(list(argv))
    except argparse.ArgumentError:
        return False
    return bool(known.log_format == "json")


def log_fatal(service: str, message: str) -> None:
    """Write the error that ends ``service`` as the last record of its JSON log on stderr.

    The log :func:`setup_logging` installed is used when it is the JSON one (its plant included);
    otherwise (the error came before it, a usage error say) a JSON log at level error is set up first.
    """
    if _format != "json" or _context is None or _context.service != service:
        setup_logging(service, "error", "json")
    logging.getLogger(f"{_ROOT}.cli").error(message)
