"""Structured logs of the gateway: one JSON object per line on stderr."""

from __future__ import annotations

import datetime as dt
import json
import logging
import sys

__all__ = ["use_json_logs"]


class _Json(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc = {"ts": dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(),
               "level": record.levelname, "logger": record.name, "msg": record.getMessage()}
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc)


def use_json_logs() -> None:
    """Replace the root logger's handlers by one JSON-lines handler on stderr (asyncua's
    own chatter at WARNING and above)."""
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(_Json())
    root.addHandler(h)
    logging.getLogger("asyncua").setLevel(logging.WARNING)
