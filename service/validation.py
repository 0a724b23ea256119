"""Request validation, all of it before anything is queued: content type, shape, byte length, dtype,
finiteness after the float32 cast, plausible range, batch size, pose fields (through the one pose parser,
``closet.model.body.pose``) and the point count."""

from __future__ import annotations

import re
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np

from ..export.bundle import BodyInfo, InputError
from ..export.bundle import check_num_points as bundle_num_points
from ..model.body.pose import POSE_FIELDS, PoseError, SMPLXPose, parse_pose, parse_pose_batch
from .codecs import JSON_TYPES, NPY_TYPES, RAW_TYPES, decode_json, decode_npy, decode_raw_float32
from .errors import ApiError

INPUT_TYPES = JSON_TYPES + RAW_TYPES + NPY_TYPES
JSON_KEYS = ("vertices", "joint_transforms", "pose", "poses")


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class ClotheInput:
    """A validated body to clothe: posed vertices ``(B,V,3)`` float32 (optionally with their joint transforms
    ``(B,J,4,4)``) or SMPL-X parameters of ``B`` poses, and the request fields they came from, which every
    later error names.

    ``field`` is the vertex field (``vertices`` in JSON, ``body`` for raw and ``.npy`` bodies,
    ``inputs.body_vertices`` on v2) or the prefix of the pose fields (``pose``; ``poses`` for a batch, whose
    fields are ``poses.<k>.<name>``; ``inputs`` on v2); ``transforms_field`` names given joint transforms.
    ``batched``: the request had a batch dimension, which the outputs keep."""

    kind: str  # "vertices" | "pose"
    batched: bool
    field: str
    vertices: np.ndarray | None = None
    joint_transforms: np.ndarray | None = None
    pose: SMPLXPose | None = None
    transforms_field: str = "joint_transforms"

    @classmethod
    def of_vertices(cls, vertices: np.ndarray, batched: bool, field: str = "vertices",
                    joint_transforms: np.ndarray | None = None,
                    transforms_field: str = "joint_transforms") -> ClotheInput:
        return cls("vertices", batched, field, vertices=vertices, joint_transforms=joint_transforms,
                   transforms_field=transforms_field)

    @classmethod
    def of_pose(cls, pose: SMPLXPose, batched: bool, field: str | None = None) -> ClotheInput:
        """Pose parameters; ``field`` defaults to ``poses`` for a batched input and ``pose`` otherwise."""
        return cls("pose", batched, field or ("poses" if batched else "pose"), pose=pose)

    @property
    def batch(self) -> int:
        """``B``, the poses of the input."""
        return int(self.vertices.shape[0]) if self.kind == "vertices" else self.pose.batch_size

    def rows(self, a: int, b: int) -> ClotheInput:
        """Poses ``a:b`` as an input of their own, with the same fields."""
        cut = None if self.joint_transforms is None else self.joint_transforms[a:b]
        return replace(self, vertices=None if self.vertices is None else self.vertices[a:b], joint_transforms=cut,
                       pose=None if self.pose is None else self.pose[a:b])


@dataclass
class Limits:
    max_request_batch: int = 32
    max_abs_coordinate: float = 10.0


def to_float32(arr, field: str) -> np.ndarray:
    """Numbers -> float32, refusing non-numeric/ragged data and anything not finite *after* the cast
    (float64 beyond float32's range becomes inf)."""
    if isinstance(arr, np.ndarray):
        if arr.dtype.kind not in "fiu" or arr.dtype.hasobject:
            raise ApiError(422, f"{field}: dtype must be float32, got {arr.dtype.str}", field=field)
        a = arr
    else:
        try:
            a = np.asarray(arr)
        except (TypeError, ValueError, OverflowError):
            raise ApiError(422, f"{field}: must be a rectangular array of numbers", field=field) from None
        if a.dtype.kind not in "fiub":
            raise ApiError(422, f"{field}: must be a rectangular array of numbers", field=field)
    with np.errstate(over="ignore", invalid="ignore"):
        out = a.astype(np.float32)
    if not np.isfinite(out).all():
        raise ApiError(422, f"{field}: contains NaN or infinite values (after conversion to float32; "
                            "float32 ends at 3.4e38)", field=field)
    return out


@contextmanager
def _as_422(field: str | None = None):
    """A bundle's :class:`~closet.export.bundle.InputError` raised inside as the service's 422, on ``field``
    (default: the error's own)."""
    try:
        yield
    except InputError as exc:
        raise ApiError(422, str(exc), field=field or exc.field) from None


def check_vertices(arr, body: BodyInfo, limits: Limits, field: str = "vertices") -> tuple[np.ndarray, bool]:
    """``(V,3)`` or ``(B,V,3)`` numbers -> float32 ``(B,V,3)`` and whether the input was batched: the dtype,
    finiteness, shape, batch size and coordinate range, each checked here once."""
    v = to_float32(arr, field)
    with _as_422():
        body.check_vertex_shape(v.shape, field, single=True)
    batched = v.ndim == 3
    v = v if batched else v[None]
    check_batch(v.shape[0], limits, field)
    return check_coordinates(v, limits, field), batched


def check_coordinates(v: np.ndarray, limits: Limits, field: str) -> np.ndarray:
    """Finite float32 vertices ``(B,V,3)`` within ``max_abs_coordinate`` of the origin, made contiguous."""
    m = float(np.abs(v).max()) if v.size else 0.0
    if m > limits.max_abs_coordinate:
        raise ApiError(422, f"{field}: coordinates up to {m:.3g} m; posed bodies must lie within "
                            f"{limits.max_abs_coordinate:g} m of the origin (units are metres)", field=field)
    return np.ascontiguousarray(v)


def check_batch(B: int, limits: Limits, field: str) -> None:
    if B < 1:
        raise ApiError(422, f"{field}: empty batch", field=field)
    if B > limits.max_request_batch:
        raise ApiError(422, f"{field}: batch of {B}; at most {limits.max_request_batch} poses per request",
                       field=field)


def check_transforms(arr, batch: int, body: BodyInfo, field: str = "joint_transforms") -> np.ndarray:
    t = to_float32(arr, field)
    J = body.num_joints
    if t.ndim == 3:
        t = t[None]
    if t.shape != (batch, J, 4, 4):
        raise ApiError(422, f"{field}: expected shape ({batch},{J},4,4) (or ({J},4,4) for one pose), got "
                            f"{list(np.shape(arr))}", field=field)
    if not np.allclose(t[..., 3, :], np.array([0, 0, 0, 1], np.float32), atol=1e-4):
        raise ApiError(422, f"{field}: the last row of every transform must be [0,0,0,1]", field=field)
    return np.ascontiguousarray(t)


def _pose_field(prefix: str, exc: PoseError, index: int | None = None) -> str:
    """The request field a :class:`PoseError` concerns: ``prefix`` (``pose`` or ``poses``), the item of a list of
    poses, and the pose field (``pose.body_pose``, ``poses.2.betas``), from the error's own ``index`` and ``field``."""
    idx = exc.index if index is None else index
    base = f"{prefix}.{idx}" if idx is not None else prefix
    name = exc.field
    return f"{base}.{name}" if name in POSE_FIELDS or name in ("poses", "trans") else base


def check_pose_for_body(pose: SMPLXPose, body: BodyInfo, field: str) -> None:
    """What ``Bundle.pose_to_body`` would refuse (:meth:`BodyInfo.check_pose`), refused up front as a 422 that
    names the field (and, for a ``poses`` list, the item)."""
    rows = range(pose.batch_size) if field == "poses" and pose.batch_size > 1 else [None]
    for i in rows:
        try:
            body.check_pose(pose if i is None else pose[i])
        except PoseError as exc:
            msg = f"{field}: {exc}" if i is None else f"poses[{i}]: {exc}"
            raise ApiError(422, msg, field=_pose_field(field, exc, i)) from None


def parse_pose_json(obj, body: BodyInfo, limits: Limits, many: bool, field: str | None = None) -> SMPLXPose:
    """Pose fields (one object, or a list of them where ``many``) parsed for ``body``; every 422 names the
    request field under ``field``: ``pose`` / ``poses`` by default, ``inputs`` for the v2 tensors."""
    field = field or ("poses" if many else "pose")
    try:
        pose = parse_pose_batch(obj, body_joints=body.body_joints) if many else \
            parse_pose(obj, body_joints=body.body_joints)
    except PoseError as exc:
        raise ApiError(422, f"{field}: {exc}", field=_pose_field(field, exc)) from None
    check_batch(pose.batch_size, limits, field)
    check_pose_for_body(pose, body, field)
    return pose


def parse_json_request(obj, body: BodyInfo, limits: Limits) -> ClotheInput:
    if not isinstance(obj, dict):
        raise ApiError(422, "body must be a JSON object with one of 'vertices', 'pose' or 'poses'", field="body")
    unknown = sorted(set(obj) - set(JSON_KEYS))
    if unknown:
        names = [str(k)[:64] for k in unknown[:5]]  # client-chosen keys: quoted only in part
        raise ApiError(422, f"unknown field(s) {names}; known: {list(JSON_KEYS)}", field=names[0])
    given = [k for k in ("vertices", "pose", "poses") if k in obj]
    if len(given) != 1:
        raise ApiError(422, "give exactly one of 'vertices', 'pose' or 'poses'", field="body")
    if "joint_transforms" in obj and given[0] != "vertices":
        raise ApiError(422, "joint_transforms goes with 'vertices' only", field="joint_transforms")
    if given[0] == "vertices":
        v, batched = check_vertices(obj["vertices"], body, limits)
        t = None
        if obj.get("joint_transforms") is not None:
            t = check_transforms(obj["joint_transforms"], v.shape[0], body)
        return ClotheInput.of_vertices(v, batched, "vertices", joint_transforms=t)
    many = given[0] == "poses"
    if many and not isinstance(obj["poses"], list):
        raise ApiError(422, "poses must be a list of pose objects", field="poses")
    pose = parse_pose_json(obj[given[0]], body, limits, many)
    return ClotheInput.of_pose(pose, many or pose.batch_size > 1)


def parse_shape_header(value: str, body: BodyInfo) -> tuple[int, ...]:
    try:
        dims = tuple(int(x) for x in re.split(r"[,x ]+", value.strip().strip("()[]")) if x)
    except ValueError:
        raise ApiError(400, f"X-Shape must be 'B,{body.num_vertices},3' or '{body.num_vertices},3'", field="x-shape") from None
    with _as_422("x-shape"):
        body.check_vertex_shape(dims, "X-Shape", single=True)
    if min(dims) < 1:
        raise ApiError(422, f"X-Shape {list(dims)}: a batch of no poses", field="x-shape")
    return dims


def parse_clothe_body(media: str | None, raw: bytes, body: BodyInfo, limits: Limits, batch: int | None = None,
                      shape_header: str | None = None) -> ClotheInput:
    """Decode and validate a ``clothe`` request body of any accepted content type."""
    if media is None:
        raise ApiError(415, "Content-Type is required: application/json, application/octet-stream or "
                            "application/x-npy", field="content-type")
    if media in JSON_TYPES or media.endswith("+json"):
        return parse_json_request(decode_json(raw), body, limits)
    if media in RAW_TYPES:  # the declared shape is checked (once) before the bytes are decoded into it
        if shape_header:
            shape = parse_shape_header(shape_header, body)
            if batch is not None and (len(shape) != 3 or shape[0] != batch):
                raise ApiError(422, "?batch= and X-Shape disagree", field="batch")
        elif batch is not None:
            shape = (batch, body.num_vertices, 3)
        else:
            shape = (body.num_vertices, 3)
        batched = len(shape) == 3
        check_batch(shape[0] if batched else 1, limits, "body")
        if not raw:
            raise ApiError(400, "empty request body", field="body")
        v = to_float32(decode_raw_float32(raw, shape), "body")
        return ClotheInput.of_vertices(check_coordinates(v if batched else v[None], limits, "body"), batched, "body")
    if media in NPY_TYPES:
        v, batched = check_vertices(decode_npy(raw), body, limits, field="body")
        return ClotheInput.of_vertices(v, batched, "body")
    raise ApiError(415, f"unsupported Content-Type {media[:100]!r}; use application/json, application/octet-stream "
                        "(little-endian float32) or application/x-npy", field="content-type")


def check_num_points(n: int | None, max_points: int, outfit: str | None = None) -> int:
    """``n`` points per pose (None: ``max_points``), the bundle's range check
    (:func:`closet.export.bundle.check_num_points`) as a 422 on ``num_points``."""
    if n is None:
        return max_points
    with _as_422():
        return bundle_num_points(n, max_points, outfit)
