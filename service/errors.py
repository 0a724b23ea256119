"""One error shape for every failure: ``{"error": {"code", "message", "field"}}`` (the v2 routes answer
``{"error": message, "code", "field"}``, the Open Inference Protocol's shape). Nothing a client sent is
echoed back, so a rejected NaN can never turn a 422 into a 500."""

from __future__ import annotations

import json
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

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


def error_body(path: str, status: int, code: str, message: str, field: str | None) -> bytes:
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


async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
    detail = exc.detail if isinstance(exc.detail, str) else STATUS_CODES.get(exc.status_code, "error")
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"no route {request.method} {request.url.path}"
    elif exc.status_code == 405:
        detail = f"method {request.method} not allowed on {request.url.path}"
    return error_response(request, ApiError(exc.status_code, detail, headers=dict(exc.headers or {})))


async def _unexpected(request: Request, exc: Exception) -> Response:  # pragma: no cover - bugs only
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(request, ApiError(500, "internal error (logged on the server)"))


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
