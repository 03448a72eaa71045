"""Structured logs: one JSON object per line on stderr, one line per event.

Every line carries the component and, where they apply, the job and unit ids, so a
grep for a job id tells the whole story of that job across all daemons.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from typing import Any, TextIO

__all__ = ["Log"]


class Log:
    """A tiny structured logger bound to one component (``coordinator``, ``worker``...)."""

    def __init__(self, component: str, *, stream: TextIO | None = None, **context: Any) -> None:
        self.component = component
        self.stream = stream
        self.context = {"pid": os.getpid(), **context}
        self._lock = threading.Lock()

    def bind(self, **context: Any) -> Log:
        child = Log(self.component, stream=self.stream, **{**self.context, **context})
        child._lock = self._lock
        return child

    def event(self, event: str, level: str = "info", **fields: Any) -> None:
        record = {
            "ts": round(time.time(), 3),
            "level": level,
            "component": self.component,
            "event": event,
            **self.context,
            **{k: v for k, v in fields.items() if v is not None},
        }
        line = json.dumps(record, default=str, ensure_ascii=False)
        stream = self.stream if self.stream is not None else sys.stderr
        with self._lock:
            try:
                stream.write(line + "\n")
                stream.flush()
            except (OSError, ValueError):
                pass  # a closed stderr must never take a daemon down

    def info(self, event: str, **fields: Any) -> None:
        self.event(event, "info", **fields)

    def warning(self, event: str, **fields: Any) -> None:
        self.event(event, "warning", **fields)

    def error(self, event: str, **fields: Any) -> None:
        self.event(event, "error", **fields)
