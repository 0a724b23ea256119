"""Wire formats: decoding request bodies into arrays (without trusting them) and encoding results.

Inputs: JSON (NaN/Infinity tokens refused), raw little-endian float32 (``application/octet-stream``) and
``.npy`` (``application/x-npy``; the header is checked before any data is read, pickles are never loaded).
Outputs: ``.npz``, binary PLY (points with ``nx ny nz``; meshes), GLB (``POINTS`` or ``TRIANGLES`` with
``POSITION`` and ``NORMAL``), OBJ (meshes) and JSON (small results only).
"""

from __future__ import annotations

import io
import json
import math
import struct

import numpy as np

from ..model.data.ply import write_ply_points
from .errors import ApiError

# ---- media types ---------------------------------------------------------------------------------

FORMATS = {
    "npz": "application/x-npz",
    "ply": "application/x-ply",
    "glb": "model/gltf-binary",
    "obj": "model/obj",
    "json": "application/json",
}
#: Accept values understood besides the canonical ones above
ACCEPT_ALIASES = {
    "application/npz": "npz",
    "application/octet-stream": "npz",
    "application/ply": "ply",
    "model/ply": "ply",
    "application/obj": "obj",
    "model/gltf+binary": "glb",
}
EXTENSIONS = {"npz": "npz", "ply": "ply", "glb": "glb", "obj": "obj", "json": "json"}

JSON_TYPES = ("application/json",)
RAW_TYPES = ("application/octet-stream",)
NPY_TYPES = ("application/x-npy", "application/npy")


def media_type(content_type: str | None) -> str | None:
    """``'Application/JSON; charset=utf-8'`` -> ``'application/json'``."""
    if not content_type:
        return None
    return content_type.split(";", 1)[0].strip().lower() or None


def _accept_entries(accept: str) -> list[tuple[str, float, int]]:
    out = []
    for i, part in enumerate(accept.split(",")):
        bits = [b.strip() for b in part.split(";")]
        mt = bits[0].lower()
        if not mt:
            continue
        q = 1.0
        for b in bits[1:]:
            if b.lower().startswith("q="):
                try:
                    q = float(b[2:])
                except ValueError:
                    q = 0.0
                if not 0.0 <= q <= 1.0 or q != q:
                    q = 0.0
        out.append((mt, q, i))
    return out


def negotiate(accept: str | None, format_override: str | None, offered: list[str], default: str) -> str:
    """Pick an output format (a key of :data:`FORMATS`) from ``?format=`` or the ``Accept`` header."""
    if format_override:
        f = format_override.lower()
        if f not in offered:
            raise ApiError(406, f"format {f!r} is not available here; choose one of {offered}", field="format")
        return f
    if not accept or not accept.strip():
        return default
    best: tuple[float, int, int] | None = None
    choice = None
    for mt, q, i in _accept_entries(accept):
        if q <= 0:
            continue
        if mt in ("*/*", "*"):
            cands = [default]
        elif mt.endswith("/*"):
            major = mt[:-2]
            cands = [f for f in [default] + offered if FORMATS[f].startswith(major + "/")][:1]
        else:
            f = next((k for k, v in FORMATS.items() if v == mt), None) or ACCEPT_ALIASES.get(mt)
            cands = [f] if f in offered else []
        for f in cands:
            specificity = 0 if mt in ("*/*", "*") else (1 if mt.endswith("/*") else 2)
            key = (q, specificity, -i)
            if best is None or key > best:
                best, choice = key, f
    if choice is None:
        types = ", ".join(FORMATS[f] for f in offered)
        raise ApiError(406, f"cannot produce any of the accepted types ({accept[:200]}); offered: {types} "
                            "(or ?format=" + "|".join(offered) + ")", field="accept")
    return choice


#: vertex inputs: per pose, the RMS distance (metres) between the vertices and the outfit's body skinned with
#: the joint transforms (recovered or given), comma-separated
FIT_HEADER = "X-Closet-Fit-Residual-M"


def fit_header(fit) -> dict[str, str]:
    """``{FIT_HEADER: "<pose 0 RMS>,<pose 1 RMS>,..."}`` (3 significant digits) for a
    :class:`~closet.model.ops.frames.FitResidual`; ``{}`` for None."""
    if fit is None:
        return {}
    return {FIT_HEADER: ",".join(f"{float(x):.3g}" for x in np.atleast_1d(fit.rms))}


# ---- decoding --------------------------------------------------------------------------------------


class _ConstantToken(ValueError):
    pass


def _refuse_constant(token: str):
    raise _ConstantToken(f"{token} is not allowed in JSON input (numbers must be finite)")


#: integer literals longer than this are read as floats: no integer the API takes is near it, and Python's
#: int() refuses more than 4,300 digits while float() of hundreds of digits overflows
_MAX_INT_DIGITS = 30


def _parse_int(text: str):
    # huge literals become inf (or a large float) and are refused later with the usual non-finite message
    return int(text) if len(text) <= _MAX_INT_DIGITS else float(text)


def decode_json(body: bytes):
    """Parse JSON strictly: NaN/Infinity tokens (422), invalid UTF-8, malformed JSON and pathological nesting
    (400). Integer literals of any length are read without error (very long ones as floats, see
    :func:`_parse_int`), so a 400-digit number is the same 422 as ``1e400``."""
    if not body.strip():
        raise ApiError(400, "empty request body", field="body")
    try:
        return json.loads(body, parse_constant=_refuse_constant, parse_int=_parse_int)
    except RecursionError:
        raise ApiError(400, "JSON nested too deeply", field="body") from None
    except UnicodeDecodeError:
        raise ApiError(400, "JSON body is not valid UTF-8", field="body") from None
    except json.JSONDecodeError as exc:
        raise ApiError(400, f"malformed JSON: {exc.msg} at line {exc.lineno} column {exc.colno}", field="body") from None
    except _ConstantToken as exc:
        raise ApiError(422, str(exc), field="body") from None
    except ValueError:  # pragma: no cover - nothing else in json.loads raises it; never echo its text
        raise ApiError(400, "malformed JSON", field="body") from None


def decode_npy(body: bytes, field: str = "body") -> np.ndarray:
    """A ``.npy`` body: header checked first (float dtype, shape, exact byte length), never unpickled."""
    if not body:
        raise ApiError(400, "empty request body", field=field)
    f = io.BytesIO(body)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError("unsupported .npy version")
    except Exception:  # numpy parses the header with ast/tokenize: ValueError, SyntaxError,
        # tokenize.TokenError, ... all mean a bad header; their text quotes the header, so it is not echoed
        raise ApiError(400, "not a valid .npy file (bad magic string or header; versions 1.0-3.0 are read)",
                       field=field) from None
    if dtype.hasobject or dtype.kind != "f" or dtype.itemsize not in (2, 4, 8) or dtype.fields is not None:
        raise ApiError(422, f"dtype must be float32 (float16/float64 are converted), got {dtype.str[:16]}", field=field)
    if len(shape) > 4:
        raise ApiError(400, f".npy array has {len(shape)} dimensions; (V,3) or (B,V,3) is expected", field=field)
    count = math.prod(int(s) for s in shape)  # Python ints: a product beyond int64 must not wrap around
    if count * dtype.itemsize != len(body) - f.tell():
        raise ApiError(400, f".npy data length {len(body) - f.tell()} bytes does not match its header "
                            f"(shape {list(shape)}, {dtype.str})", field=field)
    try:
        arr = np.load(io.BytesIO(body), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:  # pragma: no cover - header checks catch these
        raise ApiError(400, f"cannot read .npy ({exc})", field=field) from None
    return arr


def decode_raw_float32(body: bytes, shape: tuple[int, ...], field: str = "body") -> np.ndarray:
    """Raw little-endian float32, row-major; the byte length must equal ``prod(shape) * 4`` exactly."""
    need = math.prod(int(s) for s in shape) * 4  # Python ints: no int64 wrap-around
    if len(body) != need:
        dims = "x".join(str(s) for s in shape)
        raise ApiError(400, f"body is {len(body)} bytes; a {dims} little-endian float32 array is {need} bytes",
                       field=field)
    return np.frombuffer(body, dtype="<f4").reshape(shape)


# ---- encoding --------------------------------------------------------------------------------------


def encode_npz(arrays: dict[str, np.ndarray]) -> bytes:
    """An uncompressed ``.npz`` that ``np.load`` reads, with fixed zip timestamps, so that the same arrays
    always give the same bytes (``np.savez`` stamps the current time)."""
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for k, v in arrays.items():
            # ascontiguousarray would turn a 0-d array (a scalar field) into shape (1,)
            a = np.ascontiguousarray(v) if np.ndim(v) else np.asarray(v)
            member = io.BytesIO()
            np.lib.format.write_array(member, a, allow_pickle=False)
            info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o600 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def encode_ply_points(points: np.ndarray, normals: np.ndarray | None, labels: np.ndarray | None = None) -> bytes:
    return write_ply_points(None, points, normals, labels)


#: decimals of coordinates in JSON outputs: micrometres
JSON_DECIMALS = 6


def json_list(a: np.ndarray, decimals: int | None = JSON_DECIMALS):
    """An array as nested lists of Python floats for JSON, rounded to ``decimals`` (micrometres for
    coordinates; ``None``: not rounded, for values far below a micrometre such as fit residuals)."""
    a = np.asarray(a, np.float64)
    return (a if decimals is None else np.round(a, decimals)).tolist()


def encode_json(obj: dict) -> bytes:
    """JSON with numpy arrays as (rounded, micrometre) nested lists."""
    out = {k: (json_list(v) if isinstance(v, np.ndarray) else v) for k, v in obj.items()}
    return json.dumps(out, separators=(",", ":"), allow_nan=False).encode()


def _unit(n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, np.float32)
    ln = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(ln > 1e-12, n / np.maximum(ln, 1e-12), np.array([0.0, 0.0, 1.0], np.float32)).astype("<f4")


def encode_glb(primitives: list[dict]) -> bytes:
    """A binary glTF 2.0 file: one mesh and node per entry of ``primitives``; each entry has ``positions
    (n,3)``, optional ``normals (n,3)`` and optional ``faces (m,3)`` (``TRIANGLES``; without faces the
    primitive is ``POINTS``)."""
    blob = bytearray()
    views: list[dict] = []
    accessors: list[dict] = []

    def add(arr: np.ndarray, target: int, component: int, kind: str, bounds: bool = False) -> int:
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(arr)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": int(data.nbytes), "target": target})
        blob.extend(data.tobytes())
        acc = {"bufferView": len(views) - 1, "componentType": component, "count": int(data.shape[0]), "type": kind}
        if bounds:
            acc["min"] = [float(x) for x in data.min(0)] if len(data) else [0.0, 0.0, 0.0]
            acc["max"] = [float(x) for x in data.max(0)] if len(data) else [0.0, 0.0, 0.0]
        accessors.append(acc)
        return len(accessors) - 1

    meshes, nodes = [], []
    for k, prim in enumerate(primitives):
        pos = np.asarray(prim["positions"], "<f4").reshape(-1, 3)
        attrs = {"POSITION": add(pos, 34962, 5126, "VEC3", bounds=True)}
        if prim.get("normals") is not None:
            attrs["NORMAL"] = add(_unit(np.asarray(prim["normals"]).reshape(-1, 3)), 34962, 5126, "VEC3")
        p: dict = {"attributes": attrs, "mode": 0}
        if prim.get("faces") is not None:
            p["mode"] = 4
            p["indices"] = add(np.asarray(prim["faces"], "<u4").reshape(-1), 34963, 5125, "SCALAR")
        name = prim.get("name", f"item{k}")
        meshes.append({"name": name, "primitives": [p]})
        nodes.append({"name": name, "mesh": k})
    while len(blob) % 4:
        blob.append(0)
    gltf = {
        "asset": {"version": "2.0", "generator": "closet"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes)))}],
        "nodes": nodes,
        "meshes": meshes,
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    return glb_container(gltf, bytes(blob))


def glb_container(gltf: dict, blob: bytes) -> bytes:
    """The GLB container of a glTF document and its binary buffer: the header, the JSON chunk (padded with
    spaces) and the BIN chunk (padded with zeros), each 4-byte aligned; sets ``buffers[0].byteLength``."""
    blob = bytes(blob) + b"\x00" * (-len(blob) % 4)
    gltf = {**gltf, "buffers": [{"byteLength": len(blob)}]}
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return b"".join([struct.pack("<4sII", b"glTF", 2, total), struct.pack("<I4s", len(js), b"JSON"), js,
                     struct.pack("<I4s", len(blob), b"BIN\x00"), blob])


def _trimesh(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None):
    import trimesh

    return trimesh.Trimesh(vertices=np.asarray(vertices, np.float64), faces=np.asarray(faces, np.int64),
                           vertex_normals=None if normals is None else np.asarray(normals, np.float64), process=False)


def encode_mesh(fmt: str, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None,
                extra: dict[str, np.ndarray] | None = None) -> bytes:
    """A triangle mesh as ``ply`` (binary, with vertex normals), ``glb``, ``obj`` (with ``vn``) or ``npz``."""
    if fmt == "glb":
        return encode_glb([{"positions": vertices, "normals": normals, "faces": faces, "name": "mesh"}])
    if fmt == "npz":
        arrays = {"vertices": np.asarray(vertices, np.float32), "faces": np.asarray(faces, np.int32)}
        if normals is not None:
            arrays["vertex_normals"] = np.asarray(normals, np.float32)
        arrays.update(extra or {})
        return encode_npz(arrays)
    mesh = _trimesh(vertices, faces, normals)
    if fmt == "ply":
        return mesh.export(file_type="ply", encoding="binary", vertex_normal=normals is not None)
    if fmt == "obj":
        from trimesh.exchange.obj import export_obj

        return export_obj(mesh, include_normals=normals is not None, include_texture=False).encode()
    raise ValueError(f"unknown mesh format {fmt!r}")
