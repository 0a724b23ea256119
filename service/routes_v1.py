"""The native API: outfits, their metadata and template, and ``clothe``."""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from fastapi import APIRouter, Depends, Header, Path, Query, Request
from fastapi.responses import Response

from . import codecs, meshing
from .auth import require
from .body import decode_off_loop, read_body
from .deps import get_state
from .errors import ApiError
from .outfit import Outfit
from .schemas import OutfitDetail, OutfitList, errors
from .state import ServiceState
from .validation import check_num_points, parse_clothe_body
from .work import ClotheResult

POINT_FORMATS = ["npz", "ply", "glb", "json"]
MESH_FORMATS = ["ply", "glb", "obj", "npz"]
MIN_MESH_POINTS = 100


def _name():
    return Path(..., description="outfit name, as listed by GET /v1/outfits", max_length=200)


_binary = {"schema": {"type": "string", "format": "binary"}}
CLOTHE_200 = {
    "description": "Clothed points with normals (or a mesh with output=mesh), in the negotiated format. Headers: "
                   "X-Model-Version, X-Point-Count, X-Batch-Size, Server-Timing (queue, infer, mesh, encode in ms); "
                   f"for vertex inputs {codecs.FIT_HEADER}: per pose, how well linear blend skinning of the outfit's body "
                   "with the joint transforms (recovered or given) reproduces the vertices (RMS, metres).",
    "content": {
        "application/x-npz": {**_binary, "description": "points, normals, body_vertices: (n,3) arrays, or (B,n,3) "
                                                        "for a batched request (mesh: vertices, faces, vertex_normals); "
                                                        "vertex inputs add fit_residual_m and fit_residual_max_m "
                                                        "(scalars, or (B,))"},
        "application/x-ply": {**_binary, "description": "binary little-endian PLY: x y z nx ny nz (mesh: with faces)"},
        "model/gltf-binary": {**_binary, "description": "GLB: one POINTS primitive per pose with POSITION and NORMAL "
                                                       "(mesh: TRIANGLES)"},
        "model/obj": {"schema": {"type": "string"}, "description": "OBJ with vn (output=mesh only)"},
        "application/json": {"schema": {"$ref": "#/components/schemas/ClotheJSONResponse"},
                             "description": "small results only (json_max_points)"},
    },
}
_POSE_EXAMPLE = {"pose": {"global_orient": [0.0, 0.0, 0.0], "body_pose": [[0.0, 0.0, 0.0]] * 15 + [
    [0.0, 0.0, -1.3], [0.0, 0.0, 1.3]] + [[0.0, 0.0, 0.0]] * 4, "transl": [0.0, 0.0, 0.0]}}
CLOTHE_BODY = {
    "required": True,
    "description": "Posed body vertices (JSON, raw float32 or .npy) or SMPL-X pose parameters (JSON).",
    "content": {
        "application/json": {
            "schema": {"oneOf": [{"$ref": "#/components/schemas/ClothePoseRequest"},
                                 {"$ref": "#/components/schemas/ClothePosesRequest"},
                                 {"$ref": "#/components/schemas/ClotheVerticesRequest"}]},
            "examples": {
                "pose": {"summary": "one SMPL-X pose (arms down)", "value": _POSE_EXAMPLE},
                "poses": {"summary": "a batch of two poses", "value": {"poses": [{}, {"transl": [0.0, 0.1, 0.0]}]}},
                "vertices": {"summary": "posed vertices (V,3) of the outfit's body (shortened here)",
                             "value": {"vertices": [[0.0, 1.0, 0.0], [0.01, 1.0, 0.0]]}},
            },
        },
        "application/octet-stream": {**_binary, "description": "raw little-endian float32 (V,3), or (B,V,3) with "
                                                              "?batch=B or an X-Shape: B,V,3 header"},
        "application/x-npy": {**_binary, "description": ".npy of shape (V,3) or (B,V,3), float32 (float16/64 converted)"},
    },
}


def _server_timing(**ms: float) -> str:
    """The ``Server-Timing`` header from durations in seconds (``None``: left out)."""
    return ", ".join(f"{k};dur={v * 1000:.2f}" for k, v in ms.items() if v is not None)


def _mesh_output_check(batch: int, n: int, max_points: int, depth: int, max_depth: int) -> None:
    """What ``output=mesh`` needs of a request: one pose, enough points, a depth this server allows, and the
    mesh extra (501 without it)."""
    if batch != 1:
        raise ApiError(422, f"output=mesh takes one pose per request, got {batch}", field="output")
    if n < min(MIN_MESH_POINTS, max_points):
        raise ApiError(422, f"output=mesh needs at least {MIN_MESH_POINTS} points", field="num_points")
    if depth > max_depth:
        raise ApiError(422, f"depth must be at most {max_depth} on this server", field="depth")
    meshing.require()


def _point_output_check(fmt: str, batch: int, n: int, V: int, include_body: bool, cap: int, body_cap: int) -> None:
    """What the negotiated point format can hold: PLY one pose, JSON at most ``cap`` points (and, with
    ``include_body``, ``body_cap`` body vertices)."""
    if fmt == "ply" and batch > 1:
        raise ApiError(406, f"application/x-ply holds one point cloud; for a batch of {batch} ask for "
                            "application/x-npz or model/gltf-binary", field="accept")
    if fmt == "json":
        count = batch * n
        if count > cap:
            raise ApiError(406, f"application/json is limited to {cap} output points per request ({count} "
                                "requested); ask for application/x-npz, application/x-ply or model/gltf-binary, or "
                                "fewer points (?num_points=)", field="accept")
        if include_body and batch * V > body_cap:  # the body has its own limit: one full body is 13,718 vertices
            raise ApiError(406, f"application/json with include_body is limited to {body_cap} body vertices per "
                                f"request ({batch} x {V} requested); ask for application/x-npz (it always holds "
                                "body_vertices) or send fewer poses", field="include_body")


def fit_arrays(res: ClotheResult, batched: bool) -> dict[str, np.ndarray]:
    """Vertex inputs: ``fit_residual_m`` (RMS) and ``fit_residual_max_m`` per pose, float64 ((B,), or 0-d)."""
    if res.fit is None:
        return {}
    rms, mx = np.asarray(res.fit.rms, np.float64), np.asarray(res.fit.max, np.float64)
    return {"fit_residual_m": rms if batched else rms[0], "fit_residual_max_m": mx if batched else mx[0]}


def encode_points(fmt: str, outfit: Outfit, res: ClotheResult, batched: bool, include_body: bool) -> bytes:
    """A point result as the response body in ``fmt``: arrays ``(n,3)``, or ``(B,n,3)`` for a batched request."""
    pts, nrm, body = res.points, res.normals, res.body_vertices
    if not batched:
        pts, nrm, body = pts[0], nrm[0], body[0]
    if fmt == "npz":
        return codecs.encode_npz({"points": pts, "normals": nrm, "body_vertices": body, **fit_arrays(res, batched)})
    if fmt == "ply":
        return codecs.encode_ply_points(res.points[0], res.normals[0])
    if fmt == "glb":
        return codecs.encode_glb([{"positions": p, "normals": q, "name": f"{outfit.name}-{k}"}
                                  for k, (p, q) in enumerate(zip(res.points, res.normals))])
    obj = {"outfit": outfit.name, "num_points": int(res.points.shape[1])}
    if batched:
        obj["batch"] = int(res.points.shape[0])
    obj.update(points=pts, normals=nrm)
    if include_body:
        obj["body_vertices"] = body
    obj.update({k: v.tolist() for k, v in fit_arrays(res, batched).items()})  # plain floats: not rounded
    return codecs.encode_json(obj)


def _disposition(name: str, fmt: str) -> dict[str, str]:
    return {} if fmt == "json" else {"Content-Disposition": f'attachment; filename="{name}.{codecs.EXTENSIONS[fmt]}"'}


def make_router(settings) -> APIRouter:
    router = APIRouter(prefix="/v1", tags=["outfits"])
    clothe_limit = settings.body_limit("clothe")

    @router.get("/outfits", response_model=OutfitList, summary="List the served outfits",
                dependencies=[Depends(require("read"))], responses=errors(401, 403))
    async def list_outfits(state: ServiceState = Depends(get_state)) -> dict:
        return {"outfits": [o.summary() for o in state.outfits.values()]}

    @router.get("/outfits/{name}", response_model=OutfitDetail, summary="Outfit metadata (from the bundle manifest)",
                dependencies=[Depends(require("read"))], responses=errors(401, 403, 404))
    async def get_outfit(name: str = _name(), state: ServiceState = Depends(get_state)) -> dict:
        return state.outfit(name).detail()

    @router.get("/outfits/{name}/template", summary="The garment template (rest space) with normals",
                dependencies=[Depends(require("read"))], response_class=Response,
                responses={200: {"description": "template points and normals",
                                 "content": {k: v for k, v in CLOTHE_200["content"].items() if k != "model/obj"}},
                           **errors(401, 403, 404, 406, 422)})
    async def get_template(request: Request, name: str = _name(),
                           format: Literal["npz", "ply", "glb", "json"] | None = Query(
                               None, description="override the Accept header: npz (application/x-npz), ply "
                                                 "(application/x-ply), glb (model/gltf-binary) or json"),
                           state: ServiceState = Depends(get_state)) -> Response:
        outfit = state.outfit(name)
        fmt = codecs.negotiate(request.headers.get("accept"), format, POINT_FORMATS, "npz")
        pts, nrm = outfit.bundle.template()
        if nrm is None:
            nrm = np.zeros_like(pts)
        if fmt == "json" and len(pts) > settings.json_max_points:
            raise ApiError(406, f"the template has {len(pts)} points; application/json is limited to "
                                f"{settings.json_max_points}", field="accept")
        if fmt == "npz":
            blob = codecs.encode_npz({"points": pts, "normals": nrm})
        elif fmt == "ply":
            blob = codecs.encode_ply_points(pts, nrm)
        elif fmt == "glb":
            blob = codecs.encode_glb([{"positions": pts, "normals": nrm, "name": f"{name}-template"}])
        else:
            blob = codecs.encode_json({"outfit": outfit.name, "num_points": int(len(pts)), "points": pts,
                                       "normals": nrm})
        return Response(blob, media_type=codecs.FORMATS[fmt],
                        headers={"X-Model-Version": outfit.version, "X-Point-Count": str(len(pts)),
                                 **_disposition(f"{name}-template", fmt)})

    @router.post("/outfits/{name}/clothe", summary="Clothe a posed body",
                 description=(
                     "Input: posed body vertices (JSON `vertices`, raw little-endian float32, or `.npy`) or SMPL-X "
                     "pose parameters (JSON `pose`, or `poses` for a batch). Output by `Accept` (or `?format=`): "
                     "`application/x-npz` (default), `application/x-ply`, `model/gltf-binary`, `application/json` "
                     f"(at most json_max_points = {settings.json_max_points} points). `output=mesh` runs Poisson "
                     "reconstruction on the predicted oriented points and returns PLY (default), GLB, OBJ or npz. "
                     "Concurrent requests are micro-batched. Everything is validated before it is queued."),
                 dependencies=[Depends(require("infer"))], response_class=Response,
                 responses={200: CLOTHE_200, **errors(400, 401, 403, 404, 406, 413, 415, 422, 429, 501, 503, 504)},
                 openapi_extra={"requestBody": CLOTHE_BODY})
    async def clothe(
        request: Request,
        name: str = _name(),
        num_points: int | None = Query(None, ge=1, le=100_000_000,
                                       description="points per pose, at most the outfit's max_points (default)"),
        output: Literal["points", "mesh"] = Query("points", description="points, or a Poisson mesh of them"),
        format: Literal["npz", "ply", "glb", "json", "obj"] | None = Query(
            None, description="override the Accept header: npz (application/x-npz), ply (application/x-ply), glb "
                              "(model/gltf-binary), json (application/json, small results) for points; ply, glb, obj "
                              "(model/obj) or npz for output=mesh"),
        depth: int | None = Query(None, ge=meshing.MIN_DEPTH, le=meshing.MAX_DEPTH,
                                  description=f"Poisson octree depth (mesh only; default {settings.poisson_depth})"),
        trim: float = Query(0.0, ge=0.0, le=0.5, description="mesh only: drop vertices below this density quantile "
                                                             "(0: off; ~0.02 removes hallucinated caps over holes)"),
        include_body: bool = Query(False, description="JSON only: add body_vertices (npz always has them)"),
        batch: int | None = Query(None, ge=1, le=100_000, description="octet-stream only: B of a (B,V,3) body"),
        x_shape: str | None = Header(None, alias="X-Shape", max_length=64,
                                     description="octet-stream only: 'B,V,3' or 'V,3'"),
        state: ServiceState = Depends(get_state),
    ) -> Response:
        outfit = state.outfit(name)
        mesh = output == "mesh"
        fmt = codecs.negotiate(request.headers.get("accept"), format, MESH_FORMATS if mesh else POINT_FORMATS,
                               "ply" if mesh else "npz")
        media = codecs.media_type(request.headers.get("content-type"))
        d = settings.poisson_depth if depth is None else depth
        deadline = state.deadline()
        with outfit.batcher.arrival() as arrival:
            raw = await read_body(request, clothe_limit)
            inp = await decode_off_loop(len(raw), parse_clothe_body, media, raw, outfit.body, outfit.limits, batch,
                                        x_shape)
            n = check_num_points(num_points, outfit.max_points)
            if mesh:
                _mesh_output_check(inp.batch, n, outfit.max_points, d, settings.poisson_max_depth)
            else:
                _point_output_check(fmt, inp.batch, n, outfit.body.num_vertices, include_body,
                                    settings.json_max_points, settings.json_max_body_vertices)
            res = await state.clothe(outfit, state.admit(inp, n), deadline, arrival)
        t = res.timings
        headers = {"X-Model-Version": outfit.version, "X-Batch-Size": str(t.batch_size), **codecs.fit_header(res.fit)}
        if mesh:
            extra = {"body_vertices": res.body_vertices[0], **fit_arrays(res, False)}
            m = await state.mesh_stage.run(res.points[0], res.normals[0], d, trim, deadline, fmt, extra)
            state.metrics.mesh.observe(m.reconstruct_s)
            blob, enc_s = m.blob, m.encode_s
            headers.update({"X-Vertex-Count": str(m.num_vertices), "X-Face-Count": str(m.num_faces)})
            timing = _server_timing(queue=t.queue_s, infer=t.compute_s, mesh=m.reconstruct_s, encode=enc_s)
        else:
            t0 = time.perf_counter()
            blob = encode_points(fmt, outfit, res, inp.batched, include_body)
            enc_s = time.perf_counter() - t0
            headers["X-Point-Count"] = str(res.points.shape[1])
            timing = _server_timing(queue=t.queue_s, infer=t.compute_s, encode=enc_s)
        state.metrics.encode.labels(fmt).observe(enc_s)
        headers["Server-Timing"] = timing
        headers.update(_disposition(f"{outfit.name}-{output}", fmt))
        return Response(blob, media_type=codecs.FORMATS[fmt], headers=headers)

    return router
