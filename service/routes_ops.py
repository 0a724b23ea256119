"""Operations: liveness, readiness, Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, Response

from .auth import require
from .deps import get_state
from .schemas import Health, Readiness, errors
from .state import ServiceState


def add_head_probes(router: APIRouter, live: str, ready: str) -> None:
    """HEAD on the liveness and readiness probes (load balancers use it): the GET's status, no body; not in
    the OpenAPI document, where it would repeat the GET operations."""

    @router.head(live, include_in_schema=False)
    async def live_head() -> Response:
        return Response(status_code=200, media_type="application/json")

    @router.head(ready, include_in_schema=False)
    async def ready_head(state: ServiceState = Depends(get_state)) -> Response:
        return Response(status_code=200 if state.ready else 503, media_type="application/json")


def make_router(settings) -> APIRouter:
    router = APIRouter(tags=["operations"])
    metrics_deps = [] if settings.public_metrics else [Depends(require("metrics"))]

    @router.get("/healthz", response_model=Health, summary="Liveness: the process serves HTTP (HEAD too)")
    async def healthz() -> dict:
        return {"status": "ok"}

    @router.get("/readyz", response_model=Readiness,
                summary="Readiness: false (503) until warm-up is done, and again while draining (HEAD too)",
                responses={503: {"model": Readiness, "description": "not ready (warming up, draining, warm-up failed)"}})
    async def readyz(state: ServiceState = Depends(get_state)):
        body = {"ready": state.ready, "reason": state.not_ready_reason(),
                "outfits": {n: o.warm for n, o in state.outfits.items()}}
        return JSONResponse(body, status_code=200 if state.ready else 503)

    add_head_probes(router, "/healthz", "/readyz")

    @router.get("/metrics", summary="Prometheus metrics", response_class=Response,
                dependencies=metrics_deps,
                responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                                 "description": "Prometheus text exposition format"}, **errors(401, 403)})
    async def metrics(state: ServiceState = Depends(get_state)) -> Response:
        body, ctype = state.metrics.render()
        return Response(body, media_type=ctype)

    return router
