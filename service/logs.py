"""Structured logs: one JSON object per line on stderr (or plain text with PLANSHIFT_LOG_FORMAT=text)."""
from __future__ import annotations

import json
import logging
import time
from typing import Any

import orjson

from service.metrics import log_extra

#: numpy scalars and arrays as numbers; a key that is not a string as its text (as ``json.dumps`` does)
_ORJSON = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 3),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        out.update(log_extra(record))
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        # orjson: an access-log line was ~20 us of the stdlib's encoder, on every request (issue 13)
        try:
            return orjson.dumps(out, default=str, option=_ORJSON).decode()
        except (TypeError, orjson.JSONEncodeError):  # e.g. an int beyond 64 bits: the stdlib writes it
            return json.dumps(out, default=str)


def config(level: str = "INFO", fmt: str = "json") -> dict[str, Any]:
    """A logging dictConfig for the service and uvicorn (uvicorn's own access log is replaced by ours)."""
    formatter = {"()": JsonFormatter} if fmt == "json" else {"format": "%(asctime)s %(levelname)s %(name)s %(message)s"}
    handler = {"class": "logging.StreamHandler", "formatter": "default", "stream": "ext://sys.stderr"}
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"default": formatter},
        "handlers": {"default": handler},
        "loggers": {
            "planshift": {"handlers": ["default"], "level": level, "propagate": False},
            "uvicorn": {"handlers": ["default"], "level": level, "propagate": False},
            "uvicorn.error": {"level": level},
            "uvicorn.access": {"handlers": [], "level": "WARNING", "propagate": False},
        },
    }
