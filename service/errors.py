"""One error shape for every failure: ``{"error": {"code", "message", "field"}}`` (the v2 routes answer
``{"error": message, "code", "field"}``, the Open Inference Protocol's shape). Nothing a client sent is
echoed back, so a rejected NaN can never turn a 422 into a 500."""

from __future__ import annotations

import asyncio
import json
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("closet.service")

STATUS_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    413: "body_too_large",
    415: "unsupported_media_type",
    422: "invalid_input",
    429: "overloaded",
    500: "internal_error",
    501: "not_implemented",
    503: "unavailable",
    504: "deadline_exceeded",
}


class ApiError(Exception):
    """An answer other than 2xx: status, a stable machine-readable code, a message naming the problem and
    the request field it concerns (``None`` when it is the request as a whole)."""

    def __init__(self, status: int, message: str, field: str | None = None, code: str | None = None,
                 headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status = status
        self.message = message
        self.field = field
        self.code = code or STATUS_CODES.get(status, "error")
        self.headers = headers or {}


#: the most characters of a message (and of a field name) an error body carries: whatever a message quotes
#: from the request (a path, a name) stays bounded
MAX_MESSAGE_CHARS = 1000
MAX_FIELD_CHARS = 128


def clip(text: str, limit: int = 100) -> str:
    """``text`` cut to ``limit`` characters (with an ellipsis): for quoting request parts in messages."""
    text = str(text)
    return text if len(text) <= limit else text[: max(0, limit - 1)] + "\u2026"


def error_body(path: str, status: int, code: str, message: str, field: str | None) -> bytes:
    message = clip(message, MAX_MESSAGE_CHARS)
    field = None if field is None else clip(field, MAX_FIELD_CHARS)
    if path.startswith("/v2"):
        obj = {"error": message, "code": code, "field": field}
    else:
        obj = {"error": {"code": code, "message": message, "field": field}}
    return json.dumps(obj, allow_nan=False).encode()


def error_response(request: Request | None, exc: ApiError) -> Response:
    path = request.url.path if request is not None else ""
    return Response(error_body(path, exc.status, exc.code, exc.message, exc.field), status_code=exc.status,
                    media_type="application/json", headers=exc.headers)


def _loc(loc) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")] or [str(p) for p in loc]
    return ".".join(parts)


async def _api_error(request: Request, exc: ApiError) -> Response:
    return error_response(request, exc)


async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
    # pydantic's messages describe the constraint, not the value; the offending input is never included
    errs = exc.errors()
    first = errs[0] if errs else {"loc": (), "msg": "invalid request"}
    field = _loc(first.get("loc", ()))
    msgs = [f"{_loc(e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in errs[:5]]
    return error_response(request, ApiError(422, "; ".join(msgs) or "invalid request", field=field or None,
                                            code="invalid_parameter"))


def _documented_methods(request: Request) -> list[str]:
    """The methods the OpenAPI document lists for the request's path (templates matched segment by segment)."""
    try:
        paths = request.app.openapi().get("paths", {})
    except Exception:  # pragma: no cover - the document itself is broken: keep Starlette's header
        return []
    parts = request.url.path.rstrip("/").split("/")
    out: set[str] = set()
    for template, ops in paths.items():
        tparts = template.rstrip("/").split("/")
        if len(tparts) == len(parts) and all(t == p or (t.startswith("{") and t.endswith("}") and p)
                                             for t, p in zip(tparts, parts)):
            out.update(m.upper() for m in ops if m in ("get", "put", "post", "delete", "patch", "head", "options"))
    return sorted(out)


async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
    detail = exc.detail if isinstance(exc.detail, str) else STATUS_CODES.get(exc.status_code, "error")
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"no route {clip(request.method, 20)} {clip(request.url.path)}"
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        detail = f"method {clip(request.method, 20)} not allowed on {clip(request.url.path)}"
        # every documented method of the path: Starlette names only the first route that matched it, so a
        # path served by several routes (GET and POST of one collection) got an incomplete Allow header
        allow = _documented_methods(request)
        if allow:
            headers["Allow"] = ", ".join(allow)
    return error_response(request, ApiError(exc.status_code, detail, headers=headers))


def _raw_error(scope: Scope, status: int, message: str, headers: dict[str, str] | None = None) -> tuple[dict, dict]:
    body = error_body(scope.get("path", ""), status, STATUS_CODES.get(status, "error"), message, None)
    hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    hdrs += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in (headers or {}).items()]
    return ({"type": "http.response.start", "status": status, "headers": hdrs},
            {"type": "http.response.body", "body": body})


class GuardMiddleware:
    """Middleware around the routes (inside the metrics middleware, which counts its answers): what escapes every
    handler still gets a JSON answer.

    * An unexpected exception before the response started is logged and answered with the JSON 500, and
      *not* re-raised: Starlette's own ``ServerErrorMiddleware`` re-raises after answering, and uvicorn
      then drops the keep-alive connection without ``Connection: close``, so a client's next request on
      it fails with a connection reset. Here the connection stays usable.
    * A request cancelled by the server before its response started (uvicorn cancels the requests still
      running when the graceful-shutdown timeout ends) is answered with the JSON 503 rather than
      uvicorn's plain-text 500.
    """

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_wrapper(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except asyncio.CancelledError:
            if started:
                raise
            log.warning("%s %s cancelled at shutdown: answered 503", scope.get("method"), clip(scope.get("path", "")))
            for m in _raw_error(scope, 503, "shutting down: the request did not finish within the shutdown timeout; "
                                           "retry on another instance", {"Retry-After": "1", "Connection": "close"}):
                await send(m)
            raise  # the answer is sent; the task still ends cancelled, as its canceller expects
        except Exception:
            if started:
                raise
            log.exception("unhandled error on %s %s", scope.get("method"), clip(scope.get("path", "")))
            for m in _raw_error(scope, 500, "internal error (logged on the server)"):
                await send(m)


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
