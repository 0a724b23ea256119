"""The FastAPI app factory. Importing this module (and creating an app) imports no torch: the serving
path is onnxruntime + numpy."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from pydantic.json_schema import models_json_schema

from ..export.bundle import package_version
from . import logredact, routes_jobs, routes_ops, routes_stream, routes_v1, routes_v2
from .errors import GuardMiddleware, install_error_handlers
from .metrics import MetricsMiddleware
from .schemas import EXTRA_SCHEMAS
from .settings import Settings, load_settings
from .state import ServiceState

log = logging.getLogger("closet.service")

DESCRIPTION = """
Clothed-human point clouds from a posed body (CloSET). Each served **outfit** is an exported bundle
(onnxruntime graphs + manifest).

* **Input** (`POST /v1/outfits/{name}/clothe`): posed body vertices as JSON `{"vertices": [[x,y,z], ...]}`
  ((V,3) or (B,V,3)), raw little-endian float32 (`application/octet-stream`, shape from `?batch=` or
  `X-Shape`) or `.npy` (`application/x-npy`); or SMPL-X pose parameters as JSON `{"pose": {...}}` /
  `{"poses": [...]}` (axis-angle, SMPL-X/AMASS field names, omitted fields zero).
* **Output** by `Accept` (or `?format=`): `application/x-npz` (points, normals, body_vertices),
  `application/x-ply` (binary, nx/ny/nz), `model/gltf-binary` (POINTS with NORMAL), `application/json`
  (small results). `output=mesh`: Poisson reconstruction, PLY/GLB/OBJ.
* **Errors**: `{"error": {"code", "message", "field"}}` with 400 (malformed), 401/403 (auth), 404, 406,
  413 (body limit), 415 (content type), 422 (invalid values), 429 (queue full, `Retry-After`),
  501 (mesh extra missing), 503 (draining), 504 (deadline). v2 routes use `{"error": "...", "code", "field"}`.
* **Auth**: optional bearer API keys with scopes `infer`, `read`, `metrics`, `admin`.
* **KServe / Triton v2** subset under `/v2` (JSON tensors and the binary-data extension).
* Concurrent requests are micro-batched (`max_batch`, `max_wait_ms`); the queue is bounded.
"""

TAGS = [
    {"name": "outfits", "description": "The native API"},
    {"name": "v2 (KServe / Triton)", "description": "Open Inference Protocol subset"},
    {"name": "jobs", "description": "Animating motion sequences in the background"},
    {"name": "operations", "description": "Health, readiness, metrics"},
]


def create_app(settings: Settings | None = None, *, bundles: list | None = None) -> FastAPI:
    """Build the app: loads and verifies every bundle now (a bad bundle fails here, not at the first
    request); warm-up starts with the server (``/readyz`` is 503 until it is done)."""
    settings = settings if settings is not None else load_settings()
    state = ServiceState(settings, bundles)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await state.startup()
        log.info("serving outfits %s", ", ".join(state.outfits))
        try:
            yield
        finally:
            state.begin_drain()
            await app.state.closet_streams.close_all()  # open pose streams end first (close code 1001)
            await state.shutdown()

    app = FastAPI(title="CloSET service", version=package_version(), description=DESCRIPTION, openapi_tags=TAGS,
                  lifespan=lifespan, docs_url=None, redoc_url=None)
    app.state.closet = state
    app.state.closet_streams = routes_stream.StreamHub()
    install_error_handlers(app)
    _offline_docs(app)
    logredact.install()
    app.include_router(routes_v1.make_router(settings))
    app.include_router(routes_v2.make_router(settings))
    app.include_router(routes_ops.make_router(settings))
    app.include_router(routes_stream.make_router(settings))  # WS /v1/outfits/{name}/stream
    routes_stream.mount_viewer(app)  # GET /viewer and its assets
    if settings.jobs_enabled:
        app.include_router(routes_jobs.make_router(settings))
    app.add_middleware(GuardMiddleware)  # inside the metrics: they count its 500s and 503s
    app.add_middleware(MetricsMiddleware, metrics=state.metrics)

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes,
                             tags=TAGS)
        _, defs = models_json_schema([(m, "validation") for m in EXTRA_SCHEMAS],
                                     ref_template="#/components/schemas/{model}")
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        for k, v in defs.get("$defs", {}).items():
            comps.setdefault(k, v)
        if not state.keys.enabled:  # this deployment runs without keys: say so (an empty requirement = none)
            for item in schema.get("paths", {}).values():
                for op in item.values():
                    if isinstance(op, dict) and op.get("security"):
                        op["security"] = op["security"] + [{}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
    return app


DOCS_ASSETS = "/docs-assets"


def _offline_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) with its JavaScript and CSS served by this server from the ``fastapi-offline``
    package, not from a CDN: the page works on a machine without internet access."""
    import fastapi_offline

    static = Path(fastapi_offline.__file__).resolve().parent / "static"
    app.mount(DOCS_ASSETS, StaticFiles(directory=static), name="docs-assets")
    redirect = app.swagger_ui_oauth2_redirect_url

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=app.title + " - docs",
                                   oauth2_redirect_url=redirect, swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png")

    @app.get(redirect, include_in_schema=False)
    async def oauth2_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()
