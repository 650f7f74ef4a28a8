"""Log setup of `condo serve` / `condo worker`: plain text (default) or one JSON object per line
(``CONDO_LOG_FORMAT=json``), each line carrying the request id (while a request is served) and the worker id.

- **request id**: `RequestIdMiddleware` (pure ASGI, the outermost middleware of `server.api.app`) takes the
  request's ``X-Request-ID`` when it is a plain token (letters, digits, ``._:-``, at most 128) or makes one
  (32 hex digits), holds it in a `contextvars.ContextVar` while the request runs and echoes it in the
  response's ``X-Request-ID``. Context variables follow the request into `run_in_threadpool` and into
  uvicorn's access-log line, so every line logged while serving it carries it. A malformed header is
  replaced, never refused: tracing must not turn a good upload away (and no client text reaches the logs
  unchecked).
- **worker id**: `bind_worker(id)` (the `Worker` does it) names the process's worker; one worker runs per
  process, so it is process-wide (the lease-renewal thread's lines carry it too).

No dependency beyond the standard library: `JsonFormatter` is a `logging.Formatter`.
"""

from __future__ import annotations

import contextvars
import datetime as dt
import json
import logging
import random
import re
import sys

REQUEST_ID_HEADER = "X-Request-ID"
LOG_FORMATS = ("text", "json")
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("condo_request_id", default=None)
_worker_id: str | None = None
_VALID_ID = re.compile(r"[A-Za-z0-9._:-]{1,128}")


def bind_worker(worker_id: str | None) -> None:
    """Every later log line of this process carries ``worker_id``."""
    global _worker_id
    _worker_id = worker_id


class ContextFilter(logging.Filter):
    """Puts ``request_id`` and ``worker_id`` (None when there is none) on every record a handler emits."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id.get()
        record.worker_id = _worker_id
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts (UTC, ms), level, logger, message, request_id / worker_id when set,
    exc (the formatted traceback) when the record has one."""

    def format(self, record: logging.LogRecord) -> str:
        line = {"ts": dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(timespec="milliseconds"),
                "level": record.levelname, "logger": record.name, "message": record.getMessage()}
        for key in ("request_id", "worker_id"):
            if (value := getattr(record, key, None)) is not None:
                line[key] = value
        if record.exc_info:
            line["exc"] = self.formatException(record.exc_info)
        elif record.stack_info:
            line["exc"] = self.formatStack(record.stack_info)
        return json.dumps(line, ensure_ascii=False, default=str)


def configure(level: str = "info", fmt: str = "text") -> None:
    """Log to stderr at ``level`` in ``fmt`` (text | json), replacing the root logger's handlers."""
    if fmt not in LOG_FORMATS:
        raise ValueError(f"log format {fmt!r}: use one of {', '.join(LOG_FORMATS)}")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    handler.addFilter(ContextFilter())
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), handlers=[handler], force=True)


class RequestIdMiddleware:
    """Pure ASGI: the request's id in `request_id` while it runs, echoed as ``X-Request-ID``."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = next((v for k, v in scope["headers"] if k == b"x-request-id"), b"").decode("latin-1")
        # a made id needs to be unique, not secret: 128 bits of the process's PRNG (no system call per request)
        rid = given if given and _VALID_ID.fullmatch(given) else f"{random.getrandbits(128):032x}"
        token = request_id.set(rid)

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"]
                message = {**message, "headers": [*headers, (b"x-request-id", rid.encode())]}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            request_id.reset(token)
