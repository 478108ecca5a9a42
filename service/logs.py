"""Structured (JSON) logs of the service, one object per line, with the request id.

The request id comes from the ``X-Request-ID`` header (or gRPC ``x-request-id`` metadata)
when it is sane, else a fresh one; it is kept in a context variable so every log line of a
request carries it.  Nothing here ever formats headers or metadata: tokens are not logged.
"""

from __future__ import annotations

import atexit
import contextvars
import copy
import datetime as _dt
import json
import logging
import logging.handlers
import os
import queue
import re
import sys

__all__ = ["JsonFormatter", "configure_logging", "new_request_id", "request_id_var", "stop_logging"]

request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "koopline_request_id", default=None)

_SANE_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,64}$")
_STD_ATTRS = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime",
                                                                          "taskName"}


def new_request_id(offered: str | None = None) -> str:
    """`offered` if it is a sane id (letters, digits, ``._:-``, ≤ 64 chars), else a new one."""
    if offered and _SANE_ID.match(offered):
        return offered
    return os.urandom(16).hex()  # as random as uuid4().hex, 32 hex digits, a fifth of the cost


class JsonFormatter(logging.Formatter):
    """``{"ts", "level", "logger", "msg", "request_id", ...extra fields}`` per record."""

    def format(self, record: logging.LogRecord) -> str:
        doc = {
            "ts": _dt.datetime.fromtimestamp(record.created, _dt.UTC).isoformat(
                timespec="microseconds"),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        rid = getattr(record, "request_id", None) or request_id_var.get()
        if rid is not None:
            doc["request_id"] = rid
        for k, v in record.__dict__.items():
            if k not in _STD_ATTRS and k not in ("color_message", "request_id") \
                    and not k.startswith("_"):
                doc[k] = v
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        elif record.exc_text:
            doc["exc"] = record.exc_text
        return json.dumps(doc, default=str)


class _RequestIdFilter(logging.Filter):
    """Copy the request id onto the record in the thread that logs (the writer thread of
    the queue has no request context)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "request_id", None) is None:
            record.request_id = request_id_var.get()
        return True


class _QueueHandler(logging.handlers.QueueHandler):
    """Hands a picklable copy to the writer: message and traceback as text, extras kept."""

    def prepare(self, record: logging.LogRecord) -> logging.LogRecord:
        record = copy.copy(record)
        record.msg = record.getMessage()
        record.args = None
        if record.exc_info:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
            record.exc_info = None
        return record


_listener: logging.handlers.QueueListener | None = None


def configure_logging(level: str = "INFO") -> None:
    """Route every logger (ours, uvicorn's, grpc's) to stderr as JSON lines.

    Records go through a queue to one writer thread, so a slow stderr (a pipe, a busy
    disk) never stalls the event loop or a solve; :func:`stop_logging` flushes it.
    """
    global _listener
    stop_logging()
    out = logging.StreamHandler(sys.stderr)
    out.setFormatter(JsonFormatter())
    q: queue.SimpleQueue = queue.SimpleQueue()
    handler = _QueueHandler(q)
    handler.addFilter(_RequestIdFilter())
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers = []
        lg.propagate = True
    _listener = logging.handlers.QueueListener(q, out, respect_handler_level=False)
    _listener.start()
    atexit.register(stop_logging)


def stop_logging() -> None:
    """Write out every queued record and stop the writer thread (idempotent)."""
    global _listener
    if _listener is not None:
        _listener.stop()
        _listener = None
