"""Pydantic models for the OpenAPI document (request and response shapes, examples). Request bodies are
*parsed* by :mod:`closet.service.validation` (one numeric path for JSON, raw float32 and ``.npy``, and the
pose parser of ``closet.model.body.pose``); these models describe them."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

Vec = list[float]
Mat = list[list[float]]

# ---- errors ----------------------------------------------------------------------------------------


class ErrorDetail(BaseModel):
    code: str = Field(..., description="stable machine-readable code, e.g. invalid_input, overloaded",
                      examples=["invalid_input"])
    message: str = Field(..., description="what is wrong, naming the field", examples=[
        "vertices: contains NaN or infinite values (after conversion to float32; float32 ends at 3.4e38)"])
    field: str | None = Field(None, description="the request field concerned (null: the request as a whole)",
                              examples=["vertices"])


class ErrorBody(BaseModel):
    error: ErrorDetail


class V2Error(BaseModel):
    """The Open Inference Protocol's error shape, plus our code and field."""

    error: str
    code: str | None = None
    field: str | None = None


def errors(*codes: int, v2: bool = False) -> dict[int | str, dict]:
    """``responses=`` entries for the given error statuses."""
    text = {
        400: "Malformed request: bad JSON, empty body, byte length that does not match the declared shape",
        401: "Missing or unknown API key (only when the server has keys); see WWW-Authenticate",
        403: "The API key lacks this route's scope",
        404: "No such outfit (or route)",
        406: "None of the accepted response types can be produced (e.g. JSON for a large result, PLY for a batch)",
        413: "Request body larger than this route's limit",
        415: "Unsupported Content-Type",
        422: "Well-formed but invalid: wrong shape or dtype, NaN/inf (also after the float32 cast), out of range, "
             "unknown field, num_points out of range; vertices the joint transforms do not fit (code "
             "fit_residual_too_large), pose parameters whose posed body is non-finite or beyond the coordinate "
             "bound (pose_out_of_range), non-finite model output (non_finite_output)",
        429: "Queue full; retry after the Retry-After seconds",
        501: "output=mesh without the optional mesh extra (open3d) installed",
        503: "Not accepting work: shutting down",
        504: "Deadline (request_timeout_s) passed before the result was ready",
    }
    model = V2Error if v2 else ErrorBody
    return {c: {"model": model, "description": text[c]} for c in codes}


# ---- SMPL-X pose -----------------------------------------------------------------------------------


class PoseFields(BaseModel):
    """SMPL-X parameters, axis-angle in radians, AMASS/SMPL-X field names; omitted fields are zero. Each
    field may carry a leading batch dimension. AMASS's ``poses`` ((165,) SMPL-X or (156,) SMPL-H layout)
    and ``trans`` are accepted too."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"global_orient": [0.0, 0.0, 0.0], "body_pose": [[0.0, 0.0, 0.0]] * 21, "transl": [0.0, 0.0, 0.0]}]})
    global_orient: Vec | Mat | None = Field(None, description="(3,) root rotation")
    body_pose: Vec | Mat | list[Mat] | None = Field(None, description="(63,) or (21,3): joints 1-21")
    left_hand_pose: Vec | Mat | list[Mat] | None = Field(None, description="(45,) or (15,3)")
    right_hand_pose: Vec | Mat | list[Mat] | None = Field(None, description="(45,) or (15,3)")
    jaw_pose: Vec | Mat | None = Field(None, description="(3,); drives SMPL-X bodies; bodies without jaw and eye "
                                                         "joints (the default Anny body, SMPL-H, SMPL) take only zeros "
                                                         "and answer 422 otherwise")
    leye_pose: Vec | Mat | None = Field(None, description="(3,); as jaw_pose")
    reye_pose: Vec | Mat | None = Field(None, description="(3,); as jaw_pose")
    transl: Vec | Mat | None = Field(None, description="(3,) translation in metres")
    betas: Vec | Mat | None = Field(None, description="(S,) shape coefficients, where the body model has them")
    expression: Vec | Mat | None = Field(None, description="(E,) expression, where the body model has it")
    poses: Vec | Mat | None = Field(None, description="AMASS layout (165,) or (156,), instead of the fields above")
    trans: Vec | Mat | None = Field(None, description="AMASS name for transl")


class ClothePoseRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", title="ClothePoseRequest")
    pose: PoseFields


class ClothePosesRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", title="ClothePosesRequest")
    poses: list[PoseFields] = Field(..., min_length=1, description="a batch: one output per pose")


class ClotheVerticesRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", title="ClotheVerticesRequest")
    vertices: Mat | list[Mat] = Field(..., description="posed body vertices (V,3) or (B,V,3), metres, in the "
                                                       "outfit's body topology (see GET /v1/outfits/{name})")
    joint_transforms: list[Mat] | list[list[Mat]] | None = Field(
        None, description="optional (J,4,4) or (B,J,4,4) rest-to-posed joint transforms; without them they are "
                          "recovered from the vertices")


class ClotheJSONResponse(BaseModel):
    outfit: str
    num_points: int
    batch: int | None = Field(None, description="present when the request was batched; arrays then have a "
                                                "leading batch dimension")
    points: list = Field(..., description="(n,3) or (B,n,3) clothed points, metres")
    normals: list = Field(..., description="(n,3) or (B,n,3) unit normals")
    body_vertices: list | None = Field(None, description="the posed body used ((V,3) or (B,V,3)); with include_body")
    fit_residual_m: float | list[float] | None = Field(
        None, description="vertex inputs: per pose, the RMS distance in metres between the vertices and the outfit's "
                          "body skinned with the joint transforms (recovered or given); see docs/api.md")
    fit_residual_max_m: float | list[float] | None = Field(None, description="vertex inputs: the largest such "
                                                                              "distance per pose, metres")


# ---- metadata --------------------------------------------------------------------------------------


class OutfitSummary(BaseModel):
    name: str
    body: str = Field(..., description="body model id")
    num_vertices: int
    max_points: int
    version: str = Field(..., description="sha256 prefix of the clothe graph")
    url: str


class OutfitList(BaseModel):
    outfits: list[OutfitSummary]


class OutfitDetail(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    version: str
    body: dict[str, Any]
    query: dict[str, Any]
    limits: dict[str, Any]
    formats: dict[str, list[str]]
    units: str | None = None
    frame: str | None = None


class Health(BaseModel):
    status: str = "ok"


class Readiness(BaseModel):
    ready: bool
    reason: str | None = Field(None, description="why not ready: warming up, draining, warm-up failed")
    outfits: dict[str, bool] = Field(default_factory=dict)


# ---- KServe / Triton v2 ----------------------------------------------------------------------------


class V2ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class V2Live(BaseModel):
    live: bool


class V2Ready(BaseModel):
    ready: bool


class V2ModelReady(BaseModel):
    name: str
    ready: bool


class V2TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class V2ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[V2TensorMetadata]
    outputs: list[V2TensorMetadata]
    parameters: dict[str, Any] = Field(default_factory=dict)


class V2InferInput(BaseModel):
    name: str = Field(..., description="body_vertices [B,V,3] (optionally joint_transforms [B,J,4,4]), or SMPL-X "
                                       "pose fields (global_orient [B,3], body_pose [B,63], ...)")
    shape: list[int]
    datatype: str = Field(..., description="FP32 (FP16/FP64 are converted)")
    parameters: dict[str, Any] | None = Field(None, description="binary_data_size: bytes of this tensor in the "
                                                                "binary part (binary-data extension)")
    data: list | None = Field(None, description="row-major values, flat or nested; omitted with binary_data_size")


class V2RequestedOutput(BaseModel):
    name: str = Field(..., description="points, normals, body_vertices or (vertex inputs) fit_residual_m")
    parameters: dict[str, Any] | None = Field(None, description="binary_data: true to get this output as raw bytes")


class V2InferRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": "1", "parameters": {"num_points": 1000},
        "inputs": [{"name": "global_orient", "shape": [1, 3], "datatype": "FP32", "data": [0.0, 0.0, 0.0]}],
        "outputs": [{"name": "points"}, {"name": "normals"}]}]})
    id: str | None = None
    parameters: dict[str, Any] | None = Field(None, description="num_points (int); binary_data_output (bool)")
    inputs: list[V2InferInput]
    outputs: list[V2RequestedOutput] | None = None


class V2InferOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list | None = None


class V2InferResponse(BaseModel):
    model_name: str
    model_version: str | None = None
    id: str | None = None
    parameters: dict[str, Any] | None = Field(None, description="vertex inputs: fit_residual_m, the largest RMS fit "
                                                                "residual over the request's poses (metres)")
    outputs: list[V2InferOutput]


#: models only referenced from hand-written request bodies; added to the OpenAPI components
EXTRA_SCHEMAS = (ClotheVerticesRequest, ClothePoseRequest, ClothePosesRequest, ClotheJSONResponse, V2InferRequest,
                 V2InferResponse)
