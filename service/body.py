"""Reading a request body within a byte limit, with every refusal in the service's JSON error shape, and
decoding it off the event loop when it is large."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TypeVar

from fastapi import Request

from .errors import ApiError

T = TypeVar("T")
#: request bodies larger than this are decoded in a worker thread, not on the event loop
OFFLOAD_BYTES = 256 * 1024


def check_declared_length(request: Request, limit: int) -> None:
    """A JSON 400 for a ``Content-Length`` that is not an integer, a 413 for one above ``limit``: before a
    byte of the body is read."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise ApiError(400, "Content-Length is not an integer", field="content-length") from None
        if n > limit:
            raise ApiError(413, f"request body of {n} bytes exceeds this route's limit of {limit} bytes",
                           field="body")


async def read_body(request: Request, limit: int) -> bytes:
    """The request body, refused with a JSON 413 when ``Content-Length`` exceeds ``limit`` (before reading
    anything) or when the streamed bytes do (missing or lying ``Content-Length``, chunked uploads).

    Starlette >= 1.6 has a per-route ``max_body_size``, but its 413 is ``text/plain`` and replaces the
    application's own response whenever the declared length is too large; counting here keeps every error
    in the one JSON shape."""
    check_declared_length(request, limit)
    chunks: list[bytes] = []
    total = 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > limit:
            raise ApiError(413, f"request body exceeds this route's limit of {limit} bytes", field="body")
        chunks.append(chunk)
    return b"".join(chunks)


async def decode_off_loop(nbytes: int, decode: Callable[..., T], *args) -> T:
    """``decode(*args)`` for a body of ``nbytes``: in a worker thread above :data:`OFFLOAD_BYTES` (so that
    probes and other requests keep being answered meanwhile), on the event loop for a small body."""
    if nbytes > OFFLOAD_BYTES:
        return await asyncio.to_thread(decode, *args)
    return decode(*args)
