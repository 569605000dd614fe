"""Logging for both daemons: ``--log-level`` and ``--log-format text|json``.

``json`` writes one JSON object per line (python-json-logger) with the same fields in both daemons:
``time`` (UTC, ISO 8601), ``level``, ``daemon`` (``livemap-edge`` or ``livemap-vehicle``), ``logger``,
``message``, and where a line concerns them ``vehicle_id``, ``frame_id``, ``event`` and ``reason``. A log call
names those with ``extra=fields(event=..., vehicle_id=..., ...)``; a line without them carries ``null``, so every
line has every key and a log shipper needs no per-line schema.

``text`` is the human format each daemon always had (its ``text_format``).
"""

from __future__ import annotations

import logging
import sys
from datetime import datetime, timezone

from pythonjsonlogger.json import JsonFormatter

LOG_FORMATS = ("text", "json")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
EVENT_FIELDS = ("vehicle_id", "frame_id", "event", "reason")


def fields(**values: object) -> dict:
    """``extra=`` for a log call: only the event fields (a typo fails here, not silently in the output)."""
    unknown = set(values) - set(EVENT_FIELDS)
    if unknown:
        raise TypeError(f"unknown log fields {sorted(unknown)}; known: {EVENT_FIELDS}")
    return values


class _EventJsonFormatter(JsonFormatter):
    def __init__(self, daemon: str, vehicle_id: str | None):
        super().__init__(timestamp=False)
        self.daemon, self.vehicle_id = daemon, vehicle_id

    def add_fields(self, log_record: dict, record: logging.LogRecord, message_dict: dict) -> None:
        log_record["time"] = datetime.fromtimestamp(record.created, timezone.utc).isoformat(timespec="milliseconds")
        log_record["level"] = record.levelname
        log_record["daemon"] = self.daemon
        log_record["logger"] = record.name
        log_record["message"] = record.getMessage()
        for key in EVENT_FIELDS:
            log_record[key] = getattr(record, key, None)
        if log_record["vehicle_id"] is None:
            log_record["vehicle_id"] = self.vehicle_id  # a vehicle daemon's own lines are about itself
        if record.exc_info:
            log_record["exc_info"] = self.formatException(record.exc_info)


def configure_logging(daemon: str, level: str = "INFO", log_format: str = "text", text_format: str | None = None,
                      vehicle_id: str | None = None) -> None:
    """Replace the root logger's handlers with one on stderr in the chosen format."""
    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format must be one of {LOG_FORMATS}, got {log_format!r}")
    handler = logging.StreamHandler(sys.stderr)
    if log_format == "json":
        handler.setFormatter(_EventJsonFormatter(daemon, vehicle_id))
    else:
        handler.setFormatter(logging.Formatter(text_format or "%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)


def add_logging_arguments(parser) -> None:
    parser.add_argument("--log-level", default="INFO", choices=LOG_LEVELS)
    parser.add_argument("--log-format", default="text", choices=LOG_FORMATS,
                        help="text (for people) or json (one object per line: time, level, daemon, logger, "
                             "message, vehicle_id, frame_id, event, reason)")
