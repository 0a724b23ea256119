"""A subset of the KServe / Triton v2 (Open Inference Protocol) REST API, so that ``tritonclient[http]`` and
KServe clients work: server/model health and metadata and ``infer`` with JSON tensors and Triton's
binary-data extension (``Inference-Header-Content-Length``). One model per outfit, version ``1``.

Inputs: ``body_vertices`` FP32 ``[B,V,3]`` (optionally ``joint_transforms`` FP32 ``[B,J,4,4]``), or SMPL-X
pose fields as tensors (``global_orient [B,3]``, ``body_pose [B,63]``, ``left_hand_pose``/``right_hand_pose
[B,45]``, ``transl [B,3]``, ``betas [B,S]``). Outputs: ``points``, ``normals`` (``[B,n,3]``) and, on request,
``body_vertices`` and (vertex inputs only) ``fit_residual_m`` ``[B]``: how well linear blend skinning of the
outfit's body with the joint transforms reproduces the vertices (RMS, metres). A vertex input's response also
carries that as the response parameter ``fit_residual_m`` (the largest over its poses) and in the
``X-Closet-Fit-Residual-M`` header. Request parameter ``num_points`` picks ``n``."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import JSONResponse, Response

from ..export.bundle import package_version
from ..model.body.pose import POSE_FIELDS
from .auth import require
from .body import decode_off_loop, read_body
from .codecs import JSON_DECIMALS, decode_json, fit_header, json_list
from .deps import get_state
from .errors import ApiError
from .outfit import Outfit
from .routes_ops import add_head_probes
from .schemas import (
    V2Live,
    V2ModelMetadata,
    V2ModelReady,
    V2Ready,
    V2ServerMetadata,
    errors,
)
from .state import ServiceState
from .validation import ClotheInput, check_num_points, check_transforms, check_vertices, parse_pose_json, to_float32

MODEL_VERSION = "1"
DTYPES = {"FP16": "<f2", "FP32": "<f4", "FP64": "<f8"}
OUTPUTS = ("points", "normals", "body_vertices", "fit_residual_m")
POINT_OUTPUTS = ("points", "normals", "body_vertices")
HEADER_LEN = "inference-header-content-length"

_binary = {"schema": {"type": "string", "format": "binary"}}
INFER_BODY = {
    "required": True,
    "description": "A v2 inference request as JSON, or (binary-data extension) the JSON header followed by the raw "
                   "little-endian tensors, with header Inference-Header-Content-Length: <JSON bytes>.",
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/V2InferRequest"}},
        "application/octet-stream": {**_binary, "description": "JSON header + binary tensors"},
    },
}
INFER_200 = {
    "description": "v2 inference response (JSON; with binary outputs: the JSON header followed by the raw "
                   "tensors, header Inference-Header-Content-Length).",
    "content": {"application/json": {"schema": {"$ref": "#/components/schemas/V2InferResponse"}},
                "application/octet-stream": _binary},
}


def _model_name():
    return Path(..., description="model name = outfit name", max_length=200)


def _version():
    return Path(..., description="model version (always 1)", max_length=32)


def model_metadata(o: Outfit) -> dict:
    b = o.body
    return {
        "name": o.name,
        "versions": [MODEL_VERSION],
        "platform": "onnxruntime_onnx",
        "inputs": [{"name": "body_vertices", "datatype": "FP32", "shape": [-1, b.num_vertices, 3]},
                   {"name": "joint_transforms", "datatype": "FP32", "shape": [-1, b.num_joints, 4, 4]}],
        "outputs": [{"name": "points", "datatype": "FP32", "shape": [-1, -1, 3]},
                    {"name": "normals", "datatype": "FP32", "shape": [-1, -1, 3]},
                    {"name": "body_vertices", "datatype": "FP32", "shape": [-1, b.num_vertices, 3]},
                    {"name": "fit_residual_m", "datatype": "FP32", "shape": [-1]}],
        "parameters": {"max_points": o.max_points, "model_version_sha": o.version,
                       "pose_inputs": [k for k in POSE_FIELDS if k != "expression"],
                       "max_fit_residual_m": o.settings.max_fit_residual_m,
                       "note": "inputs: body_vertices (+ optional joint_transforms) or SMPL-X pose fields; "
                               "request parameter num_points; output fit_residual_m for body_vertices inputs"},
    }


def _params(obj: dict, field: str) -> dict:
    """``parameters`` of a request, input or output: an object, or absent/null."""
    p = obj.get("parameters")
    if p is None:
        return {}
    if not isinstance(p, dict):
        raise ApiError(400, f"{field} must be an object", field=field)
    return p


def _flag(params: dict, key: str, default: bool, field: str) -> bool:
    v = params.get(key, default)
    if not isinstance(v, bool):
        raise ApiError(400, f"{field} must be true or false", field=field)
    return v


def _int_list(v, field: str) -> list[int]:
    if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 1 << 31 for x in v):
        raise ApiError(400, f"{field}: shape must be a list of non-negative integers", field=field)
    if len(v) > 8:
        raise ApiError(400, f"{field}: too many dimensions", field=field)
    return v


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class InferRequest:
    """A decoded v2 inference request: its JSON object (``parameters``, ``outputs``, ``id``) and its input
    tensors by name, float32 in their declared shapes."""

    body: dict
    tensors: dict[str, np.ndarray]


@dataclass(frozen=True)
class RequestedOutput:
    """An output the request asks for, and whether it goes back as binary data (the extension) or JSON."""

    name: str
    binary: bool


def parse_infer(raw: bytes, header_len: str | None) -> InferRequest:
    """Decode a v2 request body: JSON, or (binary-data extension, ``header_len`` given) a JSON header of
    ``header_len`` bytes followed by the raw tensors. Every 400 of the protocol's structure is here."""
    if header_len is not None:
        try:
            hlen = int(header_len)
        except ValueError:
            raise ApiError(400, "Inference-Header-Content-Length is not an integer", field="inference-header-content-length") from None
        if not 0 < hlen <= len(raw):
            raise ApiError(400, f"Inference-Header-Content-Length {hlen} outside the {len(raw)}-byte body",
                           field="inference-header-content-length")
        header, blob = raw[:hlen], memoryview(raw)[hlen:]
    else:
        header, blob = raw, memoryview(b"")
    req = decode_json(header)
    if not isinstance(req, dict):
        raise ApiError(400, "the inference request must be a JSON object", field="body")
    _params(req, "parameters")
    if req.get("id") is not None and not isinstance(req["id"], str):
        raise ApiError(400, "id must be a string", field="id")
    inputs = req.get("inputs")
    if not isinstance(inputs, list) or not inputs:
        raise ApiError(400, "inputs must be a non-empty list", field="inputs")
    if len(inputs) > 32:
        raise ApiError(400, "too many inputs", field="inputs")
    tensors: dict[str, np.ndarray] = {}
    offset = 0
    for k, t in enumerate(inputs):
        field = f"inputs.{k}"
        if not isinstance(t, dict) or not isinstance(t.get("name"), str):
            raise ApiError(400, f"{field}: each input needs a name, shape and datatype", field=field)
        name = t["name"]
        field = f"inputs.{name[:64]}"
        if name in tensors:
            raise ApiError(400, f"{field}: given twice", field=field)
        if name not in ("body_vertices", "joint_transforms") and name not in POSE_FIELDS:
            raise ApiError(400, f"unknown input {name[:64]!r}; known: body_vertices, joint_transforms, "
                                f"{', '.join(POSE_FIELDS)}", field=field)
        shape = _int_list(t.get("shape"), field + ".shape")
        dt = t.get("datatype")
        if dt not in DTYPES:
            raise ApiError(400, f"{field}: datatype must be FP32 (FP16/FP64 accepted), got {str(dt)[:16]!r}",
                           field=field + ".datatype")
        count = math.prod(shape)  # Python ints: a shape whose product overflows int64 must not wrap to 0
        params = _params(t, field + ".parameters")
        if "binary_data_size" in params:
            size = params["binary_data_size"]
            if not isinstance(size, int) or isinstance(size, bool) or size < 0:
                raise ApiError(400, f"{field}: binary_data_size must be a non-negative integer", field=field)
            need = count * np.dtype(DTYPES[dt]).itemsize
            if size != need:
                raise ApiError(400, f"{field}: binary_data_size {size} does not match shape {shape} {dt} ({need} bytes)",
                               field=field)
            if offset + size > len(blob):
                raise ApiError(400, f"{field}: binary data runs past the end of the body", field=field)
            arr = np.frombuffer(blob[offset:offset + size], dtype=DTYPES[dt]).reshape(shape)
            offset += size
            arr = to_float32(arr, field)
        else:
            if "data" not in t:
                raise ApiError(400, f"{field}: no data (and no binary_data_size)", field=field)
            arr = to_float32(t["data"], field)
            if arr.size != count:
                raise ApiError(400, f"{field}: {arr.size} values for shape {shape} ({count})", field=field)
            arr = arr.reshape(shape)
        tensors[name] = arr
    if offset != len(blob):
        raise ApiError(400, f"{len(blob) - offset} bytes of binary data not claimed by any input", field="body")
    return InferRequest(req, tensors)


def to_clothe_input(tensors: dict[str, np.ndarray], o: Outfit) -> ClotheInput:
    """The input tensors as the body to clothe: ``body_vertices`` (with optional ``joint_transforms``), or the
    SMPL-X pose fields (always batched: v2 tensors have a batch dimension)."""
    if "body_vertices" in tensors:
        extra = sorted(set(tensors) - {"body_vertices", "joint_transforms"})
        if extra:
            raise ApiError(400, f"give body_vertices or pose fields, not both ({extra[0]})", field=f"inputs.{extra[0]}")
        v, batched = check_vertices(tensors["body_vertices"], o.body, o.limits, field="inputs.body_vertices")
        t = None
        if "joint_transforms" in tensors:
            t = check_transforms(tensors["joint_transforms"], v.shape[0], o.body, field="inputs.joint_transforms")
        return ClotheInput.of_vertices(v, batched, "inputs.body_vertices", joint_transforms=t,
                                       transforms_field="inputs.joint_transforms")
    if "joint_transforms" in tensors:
        raise ApiError(400, "joint_transforms needs body_vertices", field="inputs.joint_transforms")
    pose = parse_pose_json(dict(tensors), o.body, o.limits, many=False, field="inputs")  # v2 errors: inputs.<name>
    return ClotheInput.of_pose(pose, True, "inputs")


def _requested_outputs(req: dict) -> list[RequestedOutput]:
    """The ``outputs`` asked for (default: points and normals), each once, binary or JSON."""
    params = _params(req, "parameters")
    default_binary = _flag(params, "binary_data_output", False, "parameters.binary_data_output")
    outs = req.get("outputs")
    if outs is None:
        return [RequestedOutput("points", default_binary), RequestedOutput("normals", default_binary)]
    if not isinstance(outs, list) or not outs:
        raise ApiError(400, "outputs must be a non-empty list", field="outputs")
    result = []
    for k, o in enumerate(outs):
        if not isinstance(o, dict) or o.get("name") not in OUTPUTS:
            raise ApiError(400, f"outputs.{k}: name must be one of {list(OUTPUTS)}", field=f"outputs.{k}")
        p = _params(o, f"outputs.{k}.parameters")
        result.append(RequestedOutput(o["name"], _flag(p, "binary_data", default_binary,
                                                       f"outputs.{k}.parameters.binary_data")))
    if len({r.name for r in result}) != len(result):
        raise ApiError(400, "an output is requested twice", field="outputs")
    return result


def _num_points(req: dict, o: Outfit) -> int:
    """``parameters.num_points``: an integer (400 otherwise) within the outfit's range (default its maximum)."""
    params = _params(req, "parameters")
    n = params.get("num_points")
    if n is not None and (not isinstance(n, int) or isinstance(n, bool)):
        raise ApiError(400, "parameters.num_points must be an integer", field="parameters.num_points")
    return check_num_points(n, o.max_points)


def _output_check(outs: list[RequestedOutput], inp: ClotheInput, n: int, json_max_points: int) -> None:
    """What the requested outputs can hold: ``fit_residual_m`` only for vertex inputs, JSON outputs at most
    2 x ``json_max_points`` points per request."""
    if inp.kind != "vertices" and any(out.name == "fit_residual_m" for out in outs):
        raise ApiError(400, "fit_residual_m is reported for body_vertices inputs only (pose inputs have no fit)",
                       field="outputs")
    json_points = sum(1 for out in outs if not out.binary and out.name in POINT_OUTPUTS) * inp.batch * n
    if json_points > 2 * json_max_points:
        raise ApiError(400, f"JSON outputs are limited to {json_max_points} points per request; request binary "
                            "outputs (parameters.binary_data: true) or fewer points (num_points)", field="outputs")


def make_router(settings) -> APIRouter:
    router = APIRouter(prefix="/v2", tags=["v2 (KServe / Triton)"])
    limit = settings.body_limit("v2_infer")

    @router.get("", response_model=V2ServerMetadata, summary="Server metadata")
    async def server_metadata() -> dict:
        return {"name": "closet", "version": package_version(), "extensions": ["binary_tensor_data"]}

    @router.get("/health/live", response_model=V2Live, summary="Server live")
    async def live() -> dict:
        return {"live": True}

    @router.get("/health/ready", response_model=V2Ready, summary="Server ready (503 while warming up or draining)",
                responses={503: {"model": V2Ready, "description": "not ready"}})
    async def ready(state: ServiceState = Depends(get_state)):
        return JSONResponse({"ready": state.ready}, status_code=200 if state.ready else 503)

    add_head_probes(router, "/health/live", "/health/ready")

    async def _metadata(name: str, state: ServiceState, version: str | None = None) -> dict:
        o = state.outfit(name)
        if version is not None and version != MODEL_VERSION:
            raise ApiError(404, f"model {name!r} has no version {version[:32]!r}; versions: [{MODEL_VERSION}]",
                           field="version")
        return model_metadata(o)

    async def _model_ready(name: str, state: ServiceState, version: str | None = None):
        await _metadata(name, state, version)
        ok = state.ready and state.outfits[name].warm
        return JSONResponse({"name": name, "ready": ok}, status_code=200 if ok else 503)

    meta_kw = dict(response_model=V2ModelMetadata, summary="Model metadata", dependencies=[Depends(require("read"))],
                   responses=errors(401, 403, 404, v2=True))
    ready_kw = dict(response_model=V2ModelReady, summary="Model ready (503 while warming up or draining)",
                    dependencies=[Depends(require("read"))],
                    responses={503: {"model": V2ModelReady, "description": "not ready"}, **errors(401, 403, 404, v2=True)})

    @router.get("/models/{model}", **meta_kw)
    async def metadata(model: str = _model_name(), state: ServiceState = Depends(get_state)) -> dict:
        return await _metadata(model, state)

    @router.get("/models/{model}/versions/{version}", **meta_kw)
    async def metadata_v(model: str = _model_name(), version: str = _version(),
                         state: ServiceState = Depends(get_state)) -> dict:
        return await _metadata(model, state, version)

    @router.get("/models/{model}/ready", **ready_kw)
    async def model_ready(model: str = _model_name(), state: ServiceState = Depends(get_state)):
        return await _model_ready(model, state)

    @router.get("/models/{model}/versions/{version}/ready", **ready_kw)
    async def model_ready_v(model: str = _model_name(), version: str = _version(),
                            state: ServiceState = Depends(get_state)):
        return await _model_ready(model, state, version)

    infer_kw = dict(summary="Inference (JSON tensors or the binary-data extension)", response_class=Response,
                    dependencies=[Depends(require("infer"))], openapi_extra={"requestBody": INFER_BODY},
                    responses={200: INFER_200, **errors(400, 401, 403, 404, 413, 422, 429, 503, 504, v2=True)})

    async def _infer(request: Request, name: str, state: ServiceState, version: str | None = None) -> Response:
        await _metadata(name, state, version)
        o = state.outfit(name)
        deadline = state.deadline()
        with o.batcher.arrival() as arrival:
            raw = await read_body(request, limit)
            infer = await decode_off_loop(len(raw), parse_infer, raw, request.headers.get(HEADER_LEN))
            inp = to_clothe_input(infer.tensors, o)
            n = _num_points(infer.body, o)
            outs = _requested_outputs(infer.body)
            _output_check(outs, inp, n, settings.json_max_points)
            res = await state.clothe(o, state.admit(inp, n), deadline, arrival)
        arrays = {"points": res.points, "normals": res.normals, "body_vertices": res.body_vertices}
        if not inp.batched:
            arrays = {k: v[0] for k, v in arrays.items()}
        if res.fit is not None:  # [B] even for an unbatched input: one value per pose
            arrays["fit_residual_m"] = np.atleast_1d(res.fit.rms)
        out_json, blobs = [], []
        for out in outs:
            a = np.ascontiguousarray(arrays[out.name], "<f4")
            entry = {"name": out.name, "datatype": "FP32", "shape": list(a.shape)}
            if out.binary:
                entry["parameters"] = {"binary_data_size": int(a.nbytes)}
                blobs.append(a.tobytes())
            else:  # coordinates in micrometres; residuals far below a micrometre are not rounded away
                entry["data"] = json_list(a.reshape(-1), JSON_DECIMALS if out.name in POINT_OUTPUTS else None)
            out_json.append(entry)
        body = {"model_name": o.name, "model_version": MODEL_VERSION, "outputs": out_json}
        if res.fit is not None:  # a parameter is a scalar in the protocol: the worst pose
            body["parameters"] = {"fit_residual_m": float(np.max(res.fit.rms))}
        if isinstance(infer.body.get("id"), str):
            body["id"] = infer.body["id"][:256]
        header = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
        t = res.timings
        timing = f"queue;dur={t.queue_s * 1000:.2f}, infer;dur={t.compute_s * 1000:.2f}"
        headers = {"Server-Timing": timing, "X-Model-Version": o.version, **fit_header(res.fit)}
        if blobs:
            headers["Inference-Header-Content-Length"] = str(len(header))
            return Response(header + b"".join(blobs), media_type="application/octet-stream", headers=headers)
        return Response(header, media_type="application/json", headers=headers)

    @router.post("/models/{model}/infer", **infer_kw)
    async def infer(request: Request, model: str = _model_name(), state: ServiceState = Depends(get_state)) -> Response:
        return await _infer(request, model, state)

    @router.post("/models/{model}/versions/{version}/infer", **infer_kw)
    async def infer_v(request: Request, model: str = _model_name(), version: str = _version(),
                      state: ServiceState = Depends(get_state)) -> Response:
        return await _infer(request, model, state, version)

    return router


