"""Access-log hygiene: query-string values that may be secrets never reach the log.

Clients send API keys as ``?api_key=...`` although the service only reads ``Authorization: Bearer``;
uvicorn's access log writes the full request target, so the key would be stored in plain text (and then
shipped to wherever logs go). Only the values of the API's own query parameters are kept; every other
value is replaced by ``[redacted]``. The ``Authorization`` header is never logged."""

from __future__ import annotations

import logging
from urllib.parse import parse_qsl, quote, urlsplit

#: query parameters of the API: their values are logged as sent
KNOWN_QUERY_PARAMS = frozenset({"num_points", "output", "format", "depth", "trim", "include_body", "batch"})
REDACTED = "[redacted]"
MAX_TARGET_CHARS = 512


def redact_target(target: str) -> str:
    """``/p?num_points=5&api_key=s3cr3t`` -> ``/p?num_points=5&api_key=[redacted]`` (and at most
    :data:`MAX_TARGET_CHARS` characters)."""
    if "?" in target:
        parts = urlsplit(target)
        pairs = parse_qsl(parts.query, keep_blank_values=True)
        query = "&".join(f"{quote(k[:64], safe='')}={v if k in KNOWN_QUERY_PARAMS else REDACTED}" for k, v in pairs)
        target = f"{parts.path}?{query}"
    return target if len(target) <= MAX_TARGET_CHARS else target[: MAX_TARGET_CHARS - 3] + "..."


class RedactQueryFilter(logging.Filter):
    """On ``uvicorn.access``: rewrites the request target argument of each record (see :func:`redact_target`)."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if isinstance(args, tuple) and len(args) >= 3 and isinstance(args[2], str):
            record.args = args[:2] + (redact_target(args[2]),) + args[3:]
        return True


def install() -> None:
    """Attach the filter to uvicorn's access logger (once per process)."""
    logger = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, RedactQueryFilter) for f in logger.filters):
        logger.addFilter(RedactQueryFilter())
