"""Structured logging: one JSON object per line (or plain text for humans), and rate limiting for
messages that could flood the log (a malformed publisher at 30 Hz)."""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any

_RESERVED = set(vars(logging.makeLogRecord({}))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """``{"ts": ..., "level": ..., "service": ..., "logger": ..., "msg": ..., <extra fields>}``"""

    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "service": self.service,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for name, value in vars(record).items():
            if name not in _RESERVED and not name.startswith("_"):
                entry[name] = value if isinstance(value, (str, int, float, bool, type(None))) else repr(value)
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, ensure_ascii=False)


class TextFormatter(logging.Formatter):
    """``time level service logger: message key=value ...`` for humans."""

    def __init__(self, service: str) -> None:
        super().__init__(f"%(asctime)s %(levelname)s {service} %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        extra = [f"{k}={v}" for k, v in vars(record).items() if k not in _RESERVED and not k.startswith("_")]
        return f"{text} {' '.join(extra)}" if extra else text


def configure_logging(service: str, level: str = "info", fmt: str = "json") -> None:
    """Send every log record to stderr, as JSON lines (``fmt="json"``) or text."""
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(JsonFormatter(service))
    else:
        handler.setFormatter(TextFormatter(service))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


class RateLimitedLog:
    """Logs at most one record per ``period_s`` per topic, then says how many were suppressed."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0) -> None:
        self._logger = logger
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, topic: str, msg: str, **extra: Any) -> bool:
        """Log ``msg`` unless ``topic`` was logged less than ``period_s`` ago. True if logged."""
        now = time.monotonic()
        last = self._last.get(topic)
        if last is not None and now - last < self._period_s:
            self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
            return False
        suppressed = self._suppressed.pop(topic, 0)
        self._last[topic] = now
        self._logger.warning(msg, extra={**extra, "suppressed": suppressed})
        return True
