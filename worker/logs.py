"""The one logging configuration: JSON lines for the services, plain lines for the command line.

Every module logs through ``logging.getLogger(__name__)`` and never configures handlers; the
entry points call :func:`configure` once. Services (the Celery worker, the HTTP API, the
sweeper) write one JSON object per line to stderr, which log collectors parse without rules;
the ``capfit`` command writes plain ``level name: message`` lines, for people. The level comes
from ``CAPFIT_LOG_LEVEL`` (see :mod:`worker.config`) unless the caller gives one.

Fields passed with ``extra=`` (``job_id``, ``state``, ``task_id``...) become keys of the JSON
object, so a job's history is one ``grep`` or one query away.
"""

from __future__ import annotations

import json
import logging
import sys
from datetime import UTC, datetime
from typing import IO, Any, Literal

__all__ = ["JsonLinesFormatter", "Style", "configure"]

Style = Literal["json", "plain"]

# Attributes every LogRecord has; anything else on a record came from ``extra=``.
_RECORD_FIELDS = frozenset(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {
    "message", "asctime", "taskName"}

_HANDLER_NAME = "capfit"


class JsonLinesFormatter(logging.Formatter):
    """One JSON object per record: time (UTC, ISO 8601), level, logger, message, the
    ``extra=`` fields, and ``exception`` (the formatted traceback) when there is one."""

    def format(self, record: logging.LogRecord) -> str:
        """The record as one line of JSON."""
        doc: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _RECORD_FIELDS and not key.startswith("_"):
                doc[key] = value
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        if record.stack_info:
            doc["stack"] = self.formatStack(record.stack_info)
        return json.dumps(doc, default=str, ensure_ascii=False)


def _level(level: str | int | None, style: Style) -> int:
    if level is None:
        from worker.config import log_level  # the settings module reads CAPFIT_LOG_LEVEL

        level = log_level(default="INFO" if style == "json" else "WARNING")
    if isinstance(level, int):
        return level
    named = logging.getLevelName(level.strip().upper())
    if not isinstance(named, int):
        raise ValueError(f"not a logging level: {level!r} (use DEBUG, INFO, WARNING or ERROR)")
    return named


def configure(style: Style, level: str | int | None = None, stream: IO[str] | None = None) -> None:
    """Send every record at ``level`` and above to ``stream`` (stderr) in ``style``.

    Idempotent: calling it again replaces capfit's handler on the root logger instead of adding
    a second one, so a worker that reconfigures after fork does not print each line twice.

    Parameters
    ----------
    style : {"json", "plain"}
        JSON lines for services, ``level name: message`` for the command line.
    level : str or int, optional
        A logging level; default ``CAPFIT_LOG_LEVEL``, else INFO for services and WARNING for
        the command line.
    stream : text stream, optional
        Where lines go; default ``sys.stderr``.
    """
    handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    handler.set_name(_HANDLER_NAME)
    if style == "json":
        handler.setFormatter(JsonLinesFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == _HANDLER_NAME]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(_level(level, style))
