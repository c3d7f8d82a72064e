"""structlog set-up: JSON lines under systemd, a console renderer on a terminal.

Every line carries the run id (``run``), so one run can be picked out of a journal
that holds many. Standard-library loggers (python-can, canopen) go through the same
processors via :class:`structlog.stdlib.ProcessorFormatter`, so their lines are JSON
too. Nothing here runs at import: :func:`configure` is called once by the CLI.

The loop thread never logs per cycle: the axis queues its (rare) events and the
daemon's housekeeping thread turns them into log lines.
"""

from __future__ import annotations

import logging
import os
import sys
import uuid
from pathlib import Path
from typing import IO, Any

import structlog
from structlog.typing import EventDict, Processor

_handler: logging.Handler | None = None


def new_run_id() -> str:
    """A short id unique enough to tell runs apart in one journal."""
    return uuid.uuid4().hex[:12]


def _choose_format(requested: str, stream: IO[str]) -> str:
    if requested != "auto":
        return requested
    if os.environ.get("JOURNAL_STREAM") or not stream.isatty():
        return "json"
    return "console"


def configure(*, level: str = "info", fmt: str = "auto", run_id: str | None = None,
              stream: IO[str] | None = None, path: Path | None = None) -> str:
    """Route structlog and stdlib logging to ``path`` (or ``stream``, default stdout).

    Returns the run id bound to every line.
    """
    global _handler
    run = run_id or new_run_id()

    def add_run_id(logger: Any, method: str, event_dict: EventDict) -> EventDict:
        event_dict.setdefault("run", run)
        return event_dict

    shared: list[Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        add_run_id,
        structlog.processors.StackInfoRenderer(),
    ]
    out = stream or sys.stdout
    chosen = _choose_format(fmt, out)
    renderer: Processor
    if chosen == "json":
        renderer = structlog.processors.JSONRenderer(sort_keys=False)
        shared.append(structlog.processors.dict_tracebacks)
    else:
        renderer = structlog.dev.ConsoleRenderer(colors=out.isatty())
    structlog.configure(
        processors=[*shared, structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )
    formatter = structlog.stdlib.ProcessorFormatter(
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, renderer],
        foreign_pre_chain=shared,
    )
    handler: logging.Handler = (logging.FileHandler(path, encoding="utf-8") if path
                                else logging.StreamHandler(out))
    handler.setFormatter(formatter)
    root = logging.getLogger()
    if _handler is not None:
        root.removeHandler(_handler)
        _handler.close()
    root.addHandler(handler)
    root.setLevel(level.upper())
    # python-can and canopen are chatty at debug level; keep them at warning unless asked
    for name in ("can", "canopen"):
        logging.getLogger(name).setLevel(logging.DEBUG if level == "debug" else logging.WARNING)
    _handler = handler
    return run


def reopen() -> None:
    """Reopen a file log (SIGHUP, after logrotate moved it); a stream log is left alone."""
    handler = _handler
    if isinstance(handler, logging.FileHandler):
        handler.acquire()
        try:
            handler.close()
            handler.stream = handler._open()
        finally:
            handler.release()


def reset() -> None:
    """Undo :func:`configure` (tests; a process that hands logging back)."""
    global _handler
    if _handler is not None:
        logging.getLogger().removeHandler(_handler)
        _handler.close()
        _handler = None
    structlog.reset_defaults()
