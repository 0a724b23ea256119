"""The REST service end to end: a real uvicorn server on loopback (a thread of this process) serving a real
test bundle (the small network, briefly trained: ``bundle_fixtures``), spoken to over HTTP with httpx."""

from __future__ import annotations

import io
import json
import socket
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import uvicorn
from bundle_fixtures import OUTFIT, shared_bundle

from closet.export.bundle import load_bundle
from closet.model.body.pose import parse_pose, parse_pose_batch, preset_poses
from closet.model.ops.frames import lbs_residual
from closet.service import meshing
from closet.service.app import create_app
from closet.service.errors import ApiError
from closet.service.metrics import Metrics
from closet.service.outfit import Outfit
from closet.service.settings import ApiKey, Settings
from closet.service.validation import ClotheInput
from closet.service.work import ClotheRequest, ClotheResult

CLOTHE = f"/v1/outfits/{OUTFIT}/clothe"
KiB = 1024


def service_bundle_dir(tmp_path_factory):
    """The session's one test bundle (``bundle_fixtures``; shared by the service, export and canonical-frame
    test modules: it is exported once)."""
    return shared_bundle(tmp_path_factory).path


class LiveServer:
    """uvicorn in a thread on a free loopback port; ``with`` waits for readiness and stops it after."""

    def __init__(self, settings: Settings, bundles=None, wait_ready: bool = True, production: bool = False):
        self.app = create_app(settings, bundles=bundles)
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        if production:  # closet serve's own server: JSON parser errors, the shutdown sequence, log redaction
            from closet.service.server import build_server

            self.server = build_server(settings, self.app)
        else:
            self.server = uvicorn.Server(uvicorn.Config(self.app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)
        self.wait_ready = wait_ready

    @property
    def state(self):
        return self.app.state.closet

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=60, **kw)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        t0 = time.time()
        while time.time() - t0 < 60:
            try:
                r = httpx.get(self.url + ("/readyz" if self.wait_ready else "/healthz"), timeout=2)
                if r.status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        raise RuntimeError("server did not become ready")

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(30)


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory):
    return service_bundle_dir(tmp_path_factory)


@pytest.fixture(scope="session")
def bundle(bundle_dir):
    return load_bundle(bundle_dir)


def base_settings(bundle_dir, **kw) -> Settings:
    defaults = dict(bundles=[bundle_dir], max_wait_ms=20, max_request_batch=4,
                    max_body_bytes={"clothe": 512 * KiB, "v2_infer": 512 * KiB})
    defaults.update(kw)
    return Settings(**defaults)


@pytest.fixture(scope="module")
def srv(bundle_dir, bundle):
    with LiveServer(base_settings(bundle_dir), bundles=[bundle]) as s:
        yield s


@pytest.fixture(scope="module")
def http(srv):
    with srv.client() as c:
        yield c


def _npz(r: httpx.Response) -> dict[str, np.ndarray]:
    assert r.status_code == 200, r.text
    with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _npy(arr) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _random_pose_dict(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    base = preset_poses()["walk"]
    return {"global_orient": (rng.normal(size=3) * 0.3).tolist(),
            "body_pose": (base.body_pose[0] + rng.normal(size=(21, 3)) * 0.15).tolist(),
            "left_hand_pose": (rng.normal(size=45) * 0.2).tolist(), "transl": (rng.normal(size=3) * 0.1).tolist()}


def _error(r: httpx.Response) -> dict:
    assert r.headers["content-type"].startswith("application/json"), r.text
    body = r.json()
    err = body["error"]
    if isinstance(err, dict):
        assert set(err) == {"code", "message", "field"} and err["message"]
        return err
    return {"code": body["code"], "message": err, "field": body.get("field")}  # v2 shape


# ---- metadata and health ---------------------------------------------------------------------------


def test_health_metadata_and_openapi(http, bundle):
    assert http.get("/healthz").json() == {"status": "ok"}
    r = http.get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] is True
    outfits = http.get("/v1/outfits").json()["outfits"]
    assert [o["name"] for o in outfits] == [OUTFIT] and outfits[0]["max_points"] == bundle.max_points
    d = http.get(f"/v1/outfits/{OUTFIT}").json()
    assert d["body"]["num_vertices"] == bundle.body.num_vertices and d["limits"]["max_points"] == bundle.max_points
    assert "application/x-npz" in d["formats"]["points"] and d["version"] == outfits[0]["version"]
    assert http.get("/v1/outfits/nope").status_code == 404
    assert _error(http.get("/v1/outfits/nope"))["code"] == "not_found"
    spec = http.get("/openapi.json").json()
    paths = spec["paths"]
    for p in (CLOTHE.replace(OUTFIT, "{name}"), "/v1/outfits", "/v1/outfits/{name}", "/v1/outfits/{name}/template",
              "/healthz", "/readyz", "/metrics", "/v2/health/live", "/v2/health/ready", "/v2/models/{model}",
              "/v2/models/{model}/ready", "/v2/models/{model}/infer"):
        assert p in paths, p
    op = paths["/v1/outfits/{name}/clothe"]["post"]
    assert set(op["requestBody"]["content"]) == {"application/json", "application/octet-stream", "application/x-npy"}
    assert {"200", "400", "401", "403", "404", "406", "413", "415", "422", "429", "501", "503", "504"} <= set(op["responses"])
    assert op["security"] == [{"bearer": []}, {}]  # documented, optional: this server has no keys
    assert spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    schemas = spec["components"]["schemas"]
    for name in ("ClothePoseRequest", "ClotheVerticesRequest", "ClotheJSONResponse", "ErrorBody", "V2InferRequest"):
        assert name in schemas
    assert op["requestBody"]["content"]["application/json"]["examples"]["pose"]["value"]["pose"]
    assert http.get("/docs").status_code == 200


# ---- inputs ----------------------------------------------------------------------------------------


def test_sessions_use_service_options(srv, bundle):
    """The service creates the bundle's onnxruntime sessions itself: no spinning (the default)."""
    for graph in ("body", "encode", "decode"):
        sess = srv.state.outfits[OUTFIT].bundle.session(graph)
        assert sess.get_session_options().get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_pose_request_matches_bundle(http, bundle):
    pose = _random_pose_dict(1)
    r = http.post(CLOTHE, json={"pose": pose})
    z = _npz(r)
    assert r.headers["content-type"] == "application/x-npz" and r.headers["x-point-count"] == str(bundle.max_points)
    assert "infer;dur=" in r.headers["server-timing"] and r.headers["x-model-version"]
    # independent of the service's compute path: the body posed by the torch body model, and the two graphs
    # run in sessions of their own, on every point at once
    import onnxruntime as ort

    from closet.model.body import load_body_model

    out = load_body_model("anny-10pc").forward_pose(parse_pose(pose))
    v, t = out.vertices.detach().numpy(), out.joint_transforms.detach().numpy()
    enc, dec = (ort.InferenceSession(str(bundle.path / f"{g}.onnx"), providers=["CPUExecutionProvider"])
                for g in ("encode", "decode"))
    f, root = enc.run(None, {"body_vertices": v, "joint_transforms": t})
    p, n = dec.run(None, {"vertex_features": f, "root": root, "point_index": np.arange(bundle.max_points)})
    assert z["points"].shape == (bundle.max_points, 3) and z["body_vertices"].shape == (bundle.body.num_vertices, 3)
    np.testing.assert_allclose(z["body_vertices"], v[0], atol=1e-5)
    np.testing.assert_allclose(z["points"], p[0], atol=1e-4)
    np.testing.assert_allclose(z["normals"], n[0], atol=1e-3)


def test_vertex_inputs_agree_with_pose_parameters(http, bundle):
    """The same pose sent as parameters and as posed vertices (every encoding) gives the same points."""
    ref = _npz(http.post(CLOTHE, json={"pose": _random_pose_dict(2)}))
    verts = ref["body_vertices"]
    outs = {
        "json": http.post(CLOTHE, json={"vertices": verts.tolist()}),
        "raw": http.post(CLOTHE, content=verts.astype("<f4").tobytes(),
                         headers={"content-type": "application/octet-stream"}),
        "npy64": http.post(CLOTHE, content=_npy(verts.astype(np.float64)), headers={"content-type": "application/x-npy"}),
    }
    for kind, r in outs.items():
        z = _npz(r)
        np.testing.assert_allclose(z["points"], ref["points"], atol=1e-4, err_msg=kind)
        np.testing.assert_allclose(z["normals"], ref["normals"], atol=1e-3, err_msg=kind)


def test_batched_inputs(http, bundle):
    n = 300
    poses = [_random_pose_dict(s) for s in (3, 4, 5)]
    zb = _npz(http.post(CLOTHE, params={"num_points": n}, json={"poses": poses}))
    assert zb["points"].shape == (3, n, 3) and zb["body_vertices"].shape == (3, bundle.body.num_vertices, 3)
    for k, pose in enumerate(poses):  # each batch member equals its solo request
        solo = _npz(http.post(CLOTHE, params={"num_points": n}, json={"pose": pose}))
        np.testing.assert_allclose(zb["points"][k], solo["points"], atol=1e-5)
    verts = zb["body_vertices"][:2].astype("<f4")
    raw = {"content": verts.tobytes(), "headers": {"content-type": "application/octet-stream"}}
    for r in (http.post(CLOTHE, params={"num_points": n, "batch": 2}, **raw),
              http.post(CLOTHE, params={"num_points": n}, content=raw["content"],
                        headers={**raw["headers"], "X-Shape": f"2,{bundle.body.num_vertices},3"}),
              http.post(CLOTHE, params={"num_points": n}, content=_npy(verts), headers={"content-type": "application/x-npy"}),
              http.post(CLOTHE, params={"num_points": n}, json={"vertices": verts.tolist()})):
        z = _npz(r)
        assert z["points"].shape == (2, n, 3)
        np.testing.assert_allclose(z["points"], zb["points"][:2], atol=1e-4)


def test_num_points_is_an_even_prefix(http, bundle):
    full = _npz(http.post(CLOTHE, json={"pose": {}}))
    part = _npz(http.post(CLOTHE, params={"num_points": 100}, json={"pose": {}}))
    assert part["points"].shape == (100, 3)
    np.testing.assert_allclose(part["points"], full["points"][:100], atol=1e-5)


# ---- outputs ---------------------------------------------------------------------------------------


def _glb_json(blob: bytes) -> dict:
    magic, version, total = struct.unpack_from("<4sII", blob)
    assert magic == b"glTF" and version == 2 and total == len(blob)
    n, kind = struct.unpack_from("<I4s", blob, 12)
    assert kind == b"JSON"
    return json.loads(blob[20:20 + n])


def test_output_formats(http, bundle):
    import trimesh

    body = {"pose": _random_pose_dict(6)}
    ref = _npz(http.post(CLOTHE, json=body))
    r = http.post(CLOTHE, json=body, headers={"accept": "application/x-ply"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-ply"
    head, data = r.content.split(b"end_header\n", 1)
    assert b"property float nx" in head and f"element vertex {bundle.max_points}".encode() in head
    arr = np.frombuffer(data, "<f4").reshape(-1, 6)
    np.testing.assert_allclose(arr[:, :3], ref["points"], atol=1e-6)
    np.testing.assert_allclose(arr[:, 3:], ref["normals"], atol=1e-6)
    assert r.headers["content-disposition"].endswith('.ply"')

    r = http.post(CLOTHE, json=body, headers={"accept": "model/gltf-binary"})
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
    g = _glb_json(r.content)
    prim = g["meshes"][0]["primitives"][0]
    assert prim["mode"] == 0 and set(prim["attributes"]) == {"POSITION", "NORMAL"}
    cloud = list(trimesh.load(io.BytesIO(r.content), file_type="glb").geometry.values())[0]
    np.testing.assert_allclose(np.asarray(cloud.vertices), ref["points"], atol=1e-5)

    r = http.post(CLOTHE, params={"num_points": 50, "include_body": True}, json=body,
                  headers={"accept": "application/json"})
    j = r.json()
    assert r.status_code == 200 and j["num_points"] == 50 and np.shape(j["points"]) == (50, 3)
    assert np.shape(j["body_vertices"]) == (bundle.body.num_vertices, 3)
    np.testing.assert_allclose(j["points"], ref["points"][:50], atol=2e-6)

    rb = http.post(CLOTHE, params={"format": "glb", "num_points": 10}, json={"poses": [{}, {}]})
    assert len(_glb_json(rb.content)["meshes"]) == 2
    # refusals: JSON above the cap, PLY for a batch, nothing acceptable
    big = http.post(CLOTHE, json={"poses": [{}, {}, {}]}, headers={"accept": "application/json"})
    assert big.status_code == 406 and _error(big)["field"] == "accept"
    assert http.post(CLOTHE, json={"poses": [{}, {}]}, headers={"accept": "application/x-ply"}).status_code == 406
    assert http.post(CLOTHE, json=body, headers={"accept": "text/html"}).status_code == 406
    assert http.post(CLOTHE, json=body, params={"format": "obj"}).status_code == 406  # obj is for meshes


def test_template(http, bundle):
    pts, nrm = bundle.template()
    z = _npz(http.get(f"/v1/outfits/{OUTFIT}/template"))
    np.testing.assert_array_equal(z["points"], pts)
    r = http.get(f"/v1/outfits/{OUTFIT}/template", params={"format": "ply"})
    assert r.status_code == 200 and b"property float nz" in r.content[:300]
    assert _glb_json(http.get(f"/v1/outfits/{OUTFIT}/template", headers={"accept": "model/gltf-binary"}).content)
    j = http.get(f"/v1/outfits/{OUTFIT}/template", headers={"accept": "application/json"}).json()
    assert np.shape(j["points"]) == pts.shape
    assert http.get("/v1/outfits/nope/template").status_code == 404


@pytest.mark.skipif(not meshing.available(), reason=f"output=mesh unavailable: {meshing.unavailable_reason()}")
def test_mesh_output(http):
    import trimesh

    body = {"pose": _random_pose_dict(7)}
    r = http.post(CLOTHE, params={"output": "mesh", "depth": 7}, json=body)
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-ply", r.text
    m = trimesh.load(io.BytesIO(r.content), file_type="ply")
    assert len(m.faces) > 1000 and int(r.headers["x-face-count"]) == len(m.faces)
    assert len(m.split(only_watertight=False)) == 1  # largest connected component only
    assert "mesh;dur=" in r.headers["server-timing"]
    g = _glb_json(http.post(CLOTHE, params={"output": "mesh", "depth": 6, "format": "glb"}, json=body).content)
    assert g["meshes"][0]["primitives"][0]["mode"] == 4 and "NORMAL" in g["meshes"][0]["primitives"][0]["attributes"]
    obj = http.post(CLOTHE, params={"output": "mesh", "depth": 6}, json=body, headers={"accept": "model/obj"})
    assert obj.status_code == 200 and b"\nvn " in obj.content and b"\nf " in obj.content
    z = _npz(http.post(CLOTHE, params={"output": "mesh", "depth": 6, "format": "npz", "trim": 0.02}, json=body))
    assert z["faces"].shape[1] == 3 and z["vertex_normals"].shape == z["vertices"].shape
    for params, field in (({"output": "mesh", "depth": 11}, "depth"), ({"output": "mesh", "depth": 5}, "depth"),
                          ({"output": "mesh", "trim": 0.9}, "trim"), ({"output": "mesh", "num_points": 10}, "num_points"),
                          ({"output": "surface"}, "output")):
        r = http.post(CLOTHE, params=params, json=body)
        assert r.status_code == 422 and _error(r)["field"] == field, (params, r.text)
    r = http.post(CLOTHE, params={"output": "mesh"}, json={"poses": [{}, {}]})
    assert r.status_code == 422 and _error(r)["field"] == "output"


# ---- bad input ---------------------------------------------------------------------------------------

V = 1229  # the decimated test body
J_ = "application/json"
_good = np.zeros((V, 3), np.float32)


def _json_bytes(text: str) -> tuple[bytes, str]:
    return text.encode(), J_


def _verts_with(value: float) -> str:
    rows = ["[0,0,0]"] * V
    rows[7] = f"[0,{value},0]"
    return '{"vertices": [' + ",".join(rows) + "]}"


BAD = [
    # id, (body, content-type), params, headers, status, field
    ("nan-token", _json_bytes(_verts_with("NaN")), {}, {}, 422, "body"),
    ("infinity-token", _json_bytes(_verts_with("-Infinity")), {}, {}, 422, "body"),
    ("1e39-overflows-float32", _json_bytes(_verts_with("1e39")), {}, {}, 422, "vertices"),
    ("1e400", _json_bytes(_verts_with("1e400")), {}, {}, 422, "vertices"),
    ("out-of-range-metres", _json_bytes(_verts_with("42.0")), {}, {}, 422, "vertices"),
    ("too-few-vertices", _json_bytes('{"vertices": [[0,0,0],[1,1,1]]}'), {}, {}, 422, "vertices"),
    ("four-columns", _json_bytes('{"vertices": ' + json.dumps([[0, 0, 0, 0]] * V) + "}"), {}, {}, 422, "vertices"),
    ("transposed", _json_bytes('{"vertices": ' + json.dumps([[0] * V] * 3) + "}"), {}, {}, 422, "vertices"),
    ("ragged", _json_bytes('{"vertices": [[0,0,0],[0,0]]}'), {}, {}, 422, "vertices"),
    ("strings", _json_bytes('{"vertices": [["a","b","c"]]}'), {}, {}, 422, "vertices"),
    ("batch-too-large", _json_bytes('{"poses": [{},{},{},{},{}]}'), {}, {}, 422, "poses"),
    ("bad-json", (b'{"vertices": [[0,0,', J_), {}, {}, 400, "body"),
    ("deep-nesting", (b"[" * 200_000, J_), {}, {}, 400, "body"),
    ("empty-json", (b"", J_), {}, {}, 400, "body"),
    ("not-an-object", _json_bytes("[1,2,3]"), {}, {}, 422, "body"),
    ("unknown-field", _json_bytes('{"pose": {}, "colour": 1}'), {}, {}, 422, "colour"),
    ("two-inputs", _json_bytes('{"pose": {}, "poses": [{}]}'), {}, {}, 422, "body"),
    ("pose-unknown-field", _json_bytes('{"pose": {"elbow": [1,2,3]}}'), {}, {}, 422, "pose"),
    ("pose-wrong-length", _json_bytes('{"pose": {"body_pose": [0,0,0]}}'), {}, {}, 422, "pose.body_pose"),
    ("pose-nan-after-cast", _json_bytes('{"pose": {"transl": [0, 1e39, 0]}}'), {}, {}, 422, "pose.transl"),
    ("pose-betas-unsupported", _json_bytes('{"pose": {"betas": [0.5]}}'), {}, {}, 422, "pose.betas"),
    ("pose-jaw-on-a-body-without-jaw", _json_bytes('{"pose": {"jaw_pose": [0.3, 0, 0]}}'), {}, {}, 422, "pose.jaw_pose"),
    ("poses-eye-on-a-body-without-eyes", _json_bytes('{"poses": [{}, {"reye_pose": [0, 0.2, 0]}]}'), {}, {}, 422,
     "poses.1.reye_pose"),
    ("poses-not-list", _json_bytes('{"poses": {"a": 1}}'), {}, {}, 422, "poses"),
    ("wrong-content-type", (b"x,y,z", "text/csv"), {}, {}, 415, "content-type"),
    ("no-content-type", (b'{"pose": {}}', None), {}, {}, 415, "content-type"),
    ("raw-short", (_good.tobytes()[:-4], "application/octet-stream"), {}, {}, 400, "body"),
    ("raw-long", (_good.tobytes() + b"\0\0\0\0", "application/octet-stream"), {}, {}, 400, "body"),
    ("raw-batch-mismatch", (_good.tobytes(), "application/octet-stream"), {"batch": 2}, {}, 400, "body"),
    ("raw-bad-shape-header", (_good.tobytes(), "application/octet-stream"), {}, {"X-Shape": f"{V},4"}, 422, "x-shape"),
    ("raw-nan", (np.full((V, 3), np.nan, np.float32).tobytes(), "application/octet-stream"), {}, {}, 422, "body"),
    ("raw-empty", (b"", "application/octet-stream"), {}, {}, 400, "body"),
    ("npy-int", (_npy(np.zeros((V, 3), np.int32)), "application/x-npy"), {}, {}, 422, "body"),
    ("npy-object-pickle", (b"", "application/x-npy"), {}, {}, 400, "body"),
    ("npy-truncated", (_npy(_good)[:-12], "application/x-npy"), {}, {}, 400, "body"),
    ("npy-wrong-shape", (_npy(np.zeros((3, V), np.float32)), "application/x-npy"), {}, {}, 422, "body"),
    ("npy-inf", (_npy(np.full((V, 3), np.inf)), "application/x-npy"), {}, {}, 422, "body"),
    ("not-npy", (b"\x93NUMPYgarbage", "application/x-npy"), {}, {}, 400, "body"),
    ("num-points-zero", _json_bytes('{"pose": {}}'), {"num_points": 0}, {}, 422, "num_points"),
    ("num-points-above-max", _json_bytes('{"pose": {}}'), {"num_points": 2001}, {}, 422, "num_points"),
    ("num-points-not-int", _json_bytes('{"pose": {}}'), {"num_points": "many"}, {}, 422, "num_points"),
    ("format-unknown", _json_bytes('{"pose": {}}'), {"format": "stl"}, {}, 422, "format"),
    ("trim-nan", _json_bytes('{"pose": {}}'), {"trim": "nan"}, {}, 422, "trim"),
    ("depth-inf", _json_bytes('{"pose": {}}'), {"output": "mesh", "depth": "inf"}, {}, 422, "depth"),
    ("output-unknown", _json_bytes('{"pose": {}}'), {"output": "voxels"}, {}, 422, "output"),
    ("big-json-vertices-bad", _json_bytes('{"vertices": ' + json.dumps([[0.5, 0.5, 0.5]] * 20000) + "}"), {}, {},
     422, "vertices"),
    ("oversized-body", (b" " * (600 * KiB), J_), {}, {}, 413, "body"),
]


def _pickled_npy() -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    return buf.getvalue()


@pytest.mark.parametrize("case", BAD, ids=[c[0] for c in BAD])
def test_bad_input(http, case):
    name, (body, ctype), params, headers, status, field = case
    if name == "npy-object-pickle":
        body, status, field = _pickled_npy(), 422, "body"
    headers = dict(headers)
    if ctype is not None:
        headers["content-type"] = ctype
    r = http.post(CLOTHE, content=body, params=params, headers=headers)
    assert r.status_code == status, (name, r.status_code, r.text[:300])
    err = _error(r)  # always the JSON error shape, never an echo of the input
    assert err["field"] == field, (name, err)
    assert len(r.content) < 2000


def test_mesh_without_open3d_answers_501(http, monkeypatch):
    monkeypatch.setattr(meshing, "_open3d", lambda: (None, "open3d cannot be imported (libusb-1.0.so.0: cannot open)"))
    r = http.post(CLOTHE, params={"output": "mesh"}, json={"pose": {}})
    assert r.status_code == 501, r.text
    err = _error(r)
    assert err["code"] == "mesh_unavailable" and err["field"] == "output"
    # the client learns that meshing is unavailable, not the server's library files or install commands
    for leak in ("open3d", "libusb", ".so", "pip ", "apt"):
        assert leak not in err["message"], err["message"]
    assert "libusb" in meshing.unavailable_reason() and "pip install" in meshing.unavailable_reason()  # the log's text


def test_unknown_outfit_and_route(http):
    r = http.post("/v1/outfits/nope/clothe", json={"pose": {}})
    assert r.status_code == 404 and _error(r)["field"] == "name"
    assert http.get("/v1/nothing").status_code == 404
    r = http.get(CLOTHE)
    assert r.status_code == 405 and _error(r)["code"] == "method_not_allowed"


def test_body_limit_without_content_length(http):
    def chunks():
        for _ in range(40):
            yield b" " * (16 * KiB)

    r = http.post(CLOTHE, content=chunks(), headers={"content-type": J_})
    assert r.status_code == 413 and _error(r)["field"] == "body"


def test_concurrent_requests_batch_without_mixing(srv, bundle):
    """8 different poses at once (and two bad requests among them: one refused by validation, one whose
    body overflows inside the batch): each gets its own result, bit-close to the result of the same pose
    sent alone, and the server batched some of them together."""
    poses = [_random_pose_dict(100 + i) for i in range(8)]
    with srv.client() as c:
        solo = [_npz(c.post(CLOTHE, params={"num_points": 500}, json={"pose": p}))["points"] for p in poses]

    def one(i):
        with srv.client() as c:
            if i == 8:
                return c.post(CLOTHE, json={"pose": {"transl": [0, 1e39, 0]}})
            if i == 9:
                return c.post(CLOTHE, params={"num_points": 500}, json={"pose": {"body_pose": [1e30] * 63}})
            return c.post(CLOTHE, params={"num_points": 500}, json={"pose": poses[i]})

    for _attempt in range(3):
        with ThreadPoolExecutor(10) as ex:
            rs = list(ex.map(one, range(10)))
        assert rs[8].status_code == 422 and rs[9].status_code == 422
        assert _error(rs[9])["code"] == "pose_out_of_range"
        for i in range(8):
            np.testing.assert_allclose(_npz(rs[i])["points"], solo[i], atol=1e-5)
        if max(int(r.headers["x-batch-size"]) for r in rs[:8]) > 1:
            break
    else:
        pytest.fail("no request was ever batched with another")


# ---- KServe / Triton v2 ------------------------------------------------------------------------------


def test_v2_protocol(http, bundle):
    assert http.get("/v2/health/live").json() == {"live": True}
    assert http.get("/v2/health/ready").status_code == 200
    meta = http.get("/v2").json()
    assert meta["name"] == "closet" and "binary_tensor_data" in meta["extensions"]
    m = http.get(f"/v2/models/{OUTFIT}").json()
    assert m["name"] == OUTFIT and m["inputs"][0] == {"name": "body_vertices", "datatype": "FP32",
                                                      "shape": [-1, bundle.body.num_vertices, 3]}
    assert {o["name"] for o in m["outputs"]} >= {"points", "normals"}
    assert http.get(f"/v2/models/{OUTFIT}/versions/1").json() == m
    assert http.get(f"/v2/models/{OUTFIT}/ready").json() == {"name": OUTFIT, "ready": True}
    assert http.get(f"/v2/models/{OUTFIT}/versions/2").status_code == 404
    r = http.get("/v2/models/nope")
    assert r.status_code == 404 and isinstance(r.json()["error"], str)

    pose = _random_pose_dict(9)
    ref = _npz(http.post(CLOTHE, params={"num_points": 200}, json={"pose": pose}))
    # JSON tensors: pose fields in, JSON out
    req = {"id": "a1", "parameters": {"num_points": 200}, "inputs": [
        {"name": "global_orient", "shape": [1, 3], "datatype": "FP32", "data": pose["global_orient"]},
        {"name": "body_pose", "shape": [1, 63], "datatype": "FP32", "data": np.ravel(pose["body_pose"]).tolist()},
        {"name": "left_hand_pose", "shape": [1, 45], "datatype": "FP32", "data": pose["left_hand_pose"]},
        {"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": pose["transl"]}]}
    r = http.post(f"/v2/models/{OUTFIT}/infer", json=req)
    assert r.status_code == 200, r.text
    out = {o["name"]: o for o in r.json()["outputs"]}
    assert r.json()["id"] == "a1" and out["points"]["shape"] == [1, 200, 3]
    np.testing.assert_allclose(np.reshape(out["points"]["data"], (200, 3)), ref["points"], atol=2e-6)

    # binary extension both ways: body vertices in, points + body_vertices out as raw bytes
    verts = ref["body_vertices"][None].astype("<f4")
    header = json.dumps({"parameters": {"num_points": 200, "binary_data_output": True},
                         "inputs": [{"name": "body_vertices", "shape": list(verts.shape), "datatype": "FP32",
                                     "parameters": {"binary_data_size": verts.nbytes}}],
                         "outputs": [{"name": "points"}, {"name": "normals", "parameters": {"binary_data": False}}]}).encode()
    r = http.post(f"/v2/models/{OUTFIT}/versions/1/infer", content=header + verts.tobytes(),
                  headers={"Inference-Header-Content-Length": str(len(header)), "content-type": "application/octet-stream"})
    assert r.status_code == 200, r.text
    hlen = int(r.headers["inference-header-content-length"])
    h = json.loads(r.content[:hlen])
    pts_meta, nrm_meta = h["outputs"]
    assert pts_meta["parameters"]["binary_data_size"] == 200 * 3 * 4 and len(r.content) == hlen + 2400
    pts = np.frombuffer(r.content[hlen:], "<f4").reshape(pts_meta["shape"])
    np.testing.assert_allclose(pts[0], ref["points"], atol=1e-4)
    np.testing.assert_allclose(np.reshape(nrm_meta["data"], (200, 3)), ref["normals"], atol=1e-3)

    def infer(content: bytes, hdr: bytes | None = None, hlen: str | None = None) -> httpx.Response:
        headers = {} if hdr is None else {"Inference-Header-Content-Length": hlen or str(len(hdr))}
        return http.post(f"/v2/models/{OUTFIT}/infer", content=(hdr or b"") + content, headers=headers)

    def hdr_for(size, shape=(1, V, 3), dtype="FP32"):
        return json.dumps({"inputs": [{"name": "body_vertices", "shape": list(shape), "datatype": dtype,
                                       "parameters": {"binary_data_size": size}}]}).encode()

    raw = verts.tobytes()
    bad = [
        (infer(raw, hdr_for(len(raw) - 4)), 400),  # declared size disagrees with the shape
        (infer(raw + b"\0" * 4, hdr_for(len(raw))), 400),  # trailing bytes nobody claimed
        (infer(raw[:-4], hdr_for(len(raw))), 400),  # runs past the end
        (infer(raw, hdr_for(len(raw), dtype="INT32")), 400),
        (infer(np.full_like(verts, np.nan).tobytes(), hdr_for(len(raw))), 422),
        (infer(b"", json.dumps({"inputs": []}).encode()), 400),
        (infer(b"{not json"), 400),
        (infer(b"", json.dumps({"inputs": [{"name": "elbow", "shape": [1], "datatype": "FP32", "data": [0]}]}).encode()), 400),
        (infer(b"", json.dumps({"inputs": [{"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": [0, 0]}]}).encode()), 400),
        (infer(b"", json.dumps({"parameters": {"num_points": 99999}, "inputs": [
            {"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 0]}]}).encode()), 422),
        (infer(b"", json.dumps({"parameters": [1], "inputs": [
            {"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 0]}]}).encode()), 400),
        (infer(b"", json.dumps({"inputs": [  # 2000 points as JSON for 4 poses: too much for JSON outputs
            {"name": "transl", "shape": [4, 3], "datatype": "FP32", "data": [0] * 12}]}).encode()), 400),
        (infer(raw, b"{}", hlen="999999999"), 400),
        (infer(raw, b"{}", hlen="abc"), 400),
    ]
    for k, (r, status) in enumerate(bad):
        assert r.status_code == status, (k, r.text)
        assert isinstance(r.json()["error"], str) and r.json()["code"]
    r = http.post("/v2/models/nope/infer", json=req)
    assert r.status_code == 404


# ---- metrics -----------------------------------------------------------------------------------------


def test_metrics(http):
    from prometheus_client.parser import text_string_to_metric_families

    http.post(CLOTHE, json={"pose": {}})
    http.post(CLOTHE, content=b"{", headers={"content-type": J_})
    r = http.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    fams = {f.name: f for f in text_string_to_metric_families(r.text)}
    reqs = {(s.labels["route"], s.labels["status"]): s.value for s in fams["closet_http_requests"].samples
            if s.name.endswith("_total")}
    assert reqs[("/v1/outfits/{name}/clothe", "200")] >= 1 and reqs[("/v1/outfits/{name}/clothe", "400")] >= 1
    for name in ("closet_queue_wait_seconds", "closet_inference_seconds", "closet_encode_seconds",
                 "closet_batch_size", "closet_http_request_duration_seconds"):
        count = [s.value for s in fams[name].samples if s.name.endswith("_count")]
        assert count and max(count) >= 1, name
    assert "closet_queue_depth" in fams and "closet_http_requests_in_flight" in fams
    assert [s.value for s in fams["closet_ready"].samples] == [1.0]


# ---- back-pressure, deadlines, auth ------------------------------------------------------------------


def test_overload_answers_429_with_retry_after(bundle_dir, bundle):
    """A tiny queue under a bounded burst: some requests are refused with 429 + Retry-After, the rest are
    served, nothing fails."""
    settings = base_settings(bundle_dir, queue_size=1, max_batch=1, max_wait_ms=0)
    verts = bundle.pose_to_body(parse_pose(_random_pose_dict(11)))[0][0]
    raw = verts.astype("<f4").tobytes()  # vertex inputs: each one also recovers its transforms (slow)
    with LiveServer(settings, bundles=[bundle]) as s:
        def one(_):
            with s.client() as c:
                return c.post(CLOTHE, content=raw, headers={"content-type": "application/octet-stream"})

        with ThreadPoolExecutor(12) as ex:
            rs = list(ex.map(one, range(12)))
    codes = sorted(r.status_code for r in rs)
    assert set(codes) <= {200, 429} and 429 in codes and 200 in codes, codes
    for r in rs:
        if r.status_code == 429:
            assert int(r.headers["retry-after"]) >= 1 and _error(r)["code"] == "overloaded"


def test_deadline_answers_504(bundle_dir, bundle):
    with LiveServer(base_settings(bundle_dir, request_timeout_s=0.005), bundles=[bundle]) as s, s.client() as c:
        r = c.post(CLOTHE, json={"pose": {}})
        assert r.status_code == 504 and _error(r)["code"] == "deadline_exceeded"
        r = c.post(f"/v2/models/{OUTFIT}/infer", json={"inputs": [
            {"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 0]}], "parameters": {"num_points": 10}})
        assert r.status_code == 504


def test_api_keys(bundle_dir, bundle):
    keys = [ApiKey(name="client", key="infer-key-123", scopes=["infer"]),
            ApiKey(name="viewer", key="read-key-4567", scopes=["read"]),
            ApiKey(name="ops", key="admin-key-890", scopes=["admin"])]
    with LiveServer(base_settings(bundle_dir, api_keys=keys, public_metrics=False), bundles=[bundle]) as s, \
            s.client() as c:
        def auth(k):
            return {"Authorization": f"Bearer {k}"}

        for path in ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/openapi.json"):
            assert c.get(path).status_code == 200, path  # probes and docs stay open
        spec = c.get("/openapi.json").json()
        assert spec["paths"]["/v1/outfits/{name}/clothe"]["post"]["security"] == [{"bearer": []}]  # required here
        assert "security" not in spec["paths"]["/healthz"]["get"]
        cases = [("post", CLOTHE), ("get", "/v1/outfits"), ("get", f"/v1/outfits/{OUTFIT}"),
                 ("get", f"/v1/outfits/{OUTFIT}/template"), ("get", "/metrics"), ("get", f"/v2/models/{OUTFIT}"),
                 ("get", f"/v2/models/{OUTFIT}/ready"), ("post", f"/v2/models/{OUTFIT}/infer")]
        for method, path in cases:
            for headers in ({}, auth("wrong-key-000"), {"Authorization": "Basic dXNlcjpwYXNz"}):
                r = c.request(method, path, json={"pose": {}}, headers=headers)
                assert r.status_code == 401, (path, headers, r.status_code)
                assert r.headers["www-authenticate"].startswith("Bearer")
                assert _error(r)["code"] == "unauthorized"
        r = c.post(CLOTHE, json={"pose": {}}, headers=auth("read-key-4567"))
        assert r.status_code == 403 and "insufficient_scope" in r.headers["www-authenticate"]
        assert c.get("/v1/outfits", headers=auth("infer-key-123")).status_code == 403
        assert c.get("/metrics", headers=auth("read-key-4567")).status_code == 403
        assert c.post(CLOTHE, json={"pose": {}}, headers=auth("infer-key-123")).status_code == 200
        assert c.get("/v1/outfits", headers=auth("read-key-4567")).status_code == 200
        for method, path in cases:  # admin holds every scope
            body = {"inputs": [{"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 0]}],
                    "parameters": {"num_points": 10}} if "infer" in path else {"pose": {}}
            assert c.request(method, path, json=body, headers=auth("admin-key-890")).status_code == 200, path


# ---- fit residual of vertex inputs --------------------------------------------------------------------

RESIDUAL_HEADER = "x-closet-fit-residual-m"


def _posed(bundle, *seeds) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(B,V,3)`` and joint transforms of random poses, from the bundle's own body graph."""
    return bundle.pose_to_body(parse_pose_batch([_random_pose_dict(s) for s in seeds]))


def _header_residuals(r: httpx.Response) -> list[float]:
    return [float(x) for x in r.headers[RESIDUAL_HEADER].split(",")]


def _foreign(bundle, kind: str) -> np.ndarray:
    """A (V,3) float32 mesh that is not an LBS posing of the served body."""
    v = _posed(bundle, 21)[0][0].astype(np.float64)
    rng = np.random.default_rng(7)
    c = v.mean(0)
    x = {"noise-5mm": v + rng.normal(size=v.shape) * 5e-3, "scaled-1.1": (v - c) * 1.1 + c,
         "permuted": v[rng.permutation(len(v))]}[kind]
    return x.astype(np.float32)


def test_honest_vertices_report_a_tiny_fit_residual(http, bundle):
    """LBS-posed vertices of the served body: 200, with the residual per pose in the header, npz and JSON."""
    v, t = _posed(bundle, 20, 22)
    raw = {"content": v[0].astype("<f4").tobytes(), "headers": {"content-type": "application/octet-stream"}}
    r = http.post(CLOTHE, params={"num_points": 50}, **raw)
    z = _npz(r)
    (h,) = _header_residuals(r)
    assert z["fit_residual_m"].shape == () and z["fit_residual_max_m"].shape == ()
    assert h < 1e-6 and z["fit_residual_m"] < 1e-6 and z["fit_residual_max_m"] < 1e-6
    assert z["fit_residual_m"] <= z["fit_residual_max_m"]
    np.testing.assert_allclose(h, z["fit_residual_m"], rtol=1e-2)
    for accept in ("application/x-ply", "model/gltf-binary"):  # binary point formats: the header
        rr = http.post(CLOTHE, params={"num_points": 50}, content=raw["content"],
                       headers={**raw["headers"], "accept": accept})
        assert rr.status_code == 200 and _header_residuals(rr)[0] < 1e-6
    # batched JSON with the transforms given: the same residual, of the given transforms
    r = http.post(CLOTHE, params={"num_points": 10}, json={"vertices": v.tolist(), "joint_transforms": t.tolist()},
                  headers={"accept": "application/json"})
    assert r.status_code == 200, r.text
    j = r.json()
    assert len(j["fit_residual_m"]) == 2 and max(j["fit_residual_m"]) < 1e-6 and max(j["fit_residual_max_m"]) < 1e-6
    assert len(_header_residuals(r)) == 2 and max(_header_residuals(r)) < 1e-6
    # mild noise (1 mm per coordinate) is accepted; the reported residual is the recovery's, for these vertices
    noisy = (v[0] + np.random.default_rng(3).normal(size=v[0].shape) * 1e-3).astype(np.float32)
    r = http.post(CLOTHE, params={"num_points": 10}, content=_npy(noisy), headers={"content-type": "application/x-npy"})
    z = _npz(r)
    expect = bundle.transforms_from_vertices(noisy[None])[1]
    assert 1e-3 < z["fit_residual_m"] < 2.5e-3
    np.testing.assert_allclose(z["fit_residual_m"], expect.rms[0], rtol=1e-6)
    np.testing.assert_allclose(z["fit_residual_max_m"], expect.max[0], rtol=1e-6)
    # pose inputs have no fit
    r = http.post(CLOTHE, params={"num_points": 10}, json={"pose": {}})
    assert r.status_code == 200 and RESIDUAL_HEADER not in r.headers and "fit_residual_m" not in _npz(r)


@pytest.mark.parametrize("kind", ["noise-5mm", "scaled-1.1", "permuted"])
@pytest.mark.parametrize("encoding", ["json", "raw", "npy"])
def test_foreign_meshes_are_refused_with_their_residual(http, srv, bundle, kind, encoding):
    x = _foreign(bundle, kind)
    if encoding == "json":
        r, field = http.post(CLOTHE, params={"num_points": 10}, json={"vertices": x.tolist()}), "vertices"
    elif encoding == "raw":
        r, field = http.post(CLOTHE, params={"num_points": 10}, content=x.tobytes(),
                             headers={"content-type": "application/octet-stream"}), "body"
    else:
        r, field = http.post(CLOTHE, params={"num_points": 10}, content=_npy(x),
                             headers={"content-type": "application/x-npy"}), "body"
    assert r.status_code == 422, r.text
    err = _error(r)
    rms = float(bundle.transforms_from_vertices(x[None])[1].rms[0])
    tol = srv.state.settings.max_fit_residual_m
    assert rms > tol
    assert err["field"] == field and err["code"] == "fit_residual_too_large"
    msg = err["message"]
    assert f"{rms:.3g} m RMS" in msg and f"{tol:g} m" in msg and "max_fit_residual_m" in msg, msg
    for cause in ("body shape", "vertex order", "LBS"):
        assert cause in msg, (cause, msg)


def test_wrong_given_transforms_are_refused(http, srv, bundle):
    v, t = _posed(bundle, 23, 24)
    r = http.post(CLOTHE, params={"num_points": 10}, json={"vertices": v[0].tolist(), "joint_transforms": t[1].tolist()})
    assert r.status_code == 422, r.text
    err = _error(r)
    expect = lbs_residual(v[0], bundle.rest_vertices, bundle.weights, t[1])
    assert err["field"] == "joint_transforms" and err["code"] == "fit_residual_too_large"
    assert f"{float(expect.rms):.3g} m RMS" in err["message"] and "given joint transforms" in err["message"]


def test_v2_reports_and_enforces_the_fit_residual(http, bundle):
    v, _ = _posed(bundle, 25)
    url = f"/v2/models/{OUTFIT}/infer"
    meta = http.get(f"/v2/models/{OUTFIT}").json()
    assert {"name": "fit_residual_m", "datatype": "FP32", "shape": [-1]} in meta["outputs"]

    def req(x):
        return {"parameters": {"num_points": 10}, "inputs": [
            {"name": "body_vertices", "shape": list(x.shape), "datatype": "FP32", "data": x.reshape(-1).tolist()}],
            "outputs": [{"name": "points"}, {"name": "fit_residual_m"}]}

    r = http.post(url, json=req(v))
    assert r.status_code == 200, r.text
    body = r.json()
    out = {o["name"]: o for o in body["outputs"]}
    assert out["fit_residual_m"]["shape"] == [1] and out["fit_residual_m"]["data"][0] < 1e-6
    assert body["parameters"]["fit_residual_m"] < 1e-6 and _header_residuals(r)[0] < 1e-6
    r = http.post(url, json=req(_foreign(bundle, "scaled-1.1")[None]))
    assert r.status_code == 422 and _error(r)["field"] == "inputs.body_vertices"
    assert _error(r)["code"] == "fit_residual_too_large" and "m RMS" in _error(r)["message"]
    r = http.post(url, json={"inputs": [{"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 0]}],
                             "parameters": {"num_points": 10}, "outputs": [{"name": "fit_residual_m"}]})
    assert r.status_code == 400 and "body_vertices" in _error(r)["message"]


def test_fit_tolerance_is_a_setting(bundle):
    """``max_fit_residual_m`` decides: the same 1.1x-scaled mesh passes a looser server and fails a stricter one."""
    x = _foreign(bundle, "scaled-1.1")[None]
    rms = float(bundle.transforms_from_vertices(x)[1].rms[0])
    for tol, ok in ((2 * rms, True), (rms / 2, False)):
        outfit = Outfit(bundle, Settings(bundles=[], max_fit_residual_m=tol), Metrics())
        (res,) = outfit.run_batch([ClotheRequest(ClotheInput.of_vertices(x, False), 10)])
        if ok:
            assert isinstance(res, ClotheResult) and np.isclose(res.fit.rms[0], rms)
        else:
            assert isinstance(res, ApiError) and res.status == 422 and f"{tol:g} m" in res.message


# ---- pose parameters that overflow inside the body model ----------------------------------------------

#: id, request body, the field the 422 names
OVERFLOW = [
    ("global-orient-1e20", {"pose": {"global_orient": [1e20, 0, 0]}}, "pose.global_orient"),
    ("body-pose-1e30", {"pose": {"body_pose": [1e30] * 63}}, "pose.body_pose"),
    ("hand-1e37", {"pose": {"left_hand_pose": [1e37] * 45}}, "pose.left_hand_pose"),
    ("transl-3e38", {"pose": {"transl": [3e38, 0, 0]}}, "pose.transl"),
    ("transl-1e30", {"pose": {"transl": [1e30, 0, 0]}}, "pose.transl"),
    ("amass-poses-1e20", {"pose": {"poses": [1e20] * 156}}, "pose.global_orient"),
    ("second-of-batch", {"poses": [{}, {"transl": [1e30, 0, 0]}]}, "poses.1.transl"),
]
POINT_ACCEPTS = ["application/x-npz", "application/x-ply", "model/gltf-binary", "application/json"]


#: every case with every point format, but PLY (one pose per file) only for single poses
OVERFLOW_ACCEPT = [(c, a) for c in OVERFLOW for a in POINT_ACCEPTS if not (a == "application/x-ply" and "poses" in c[1])]


@pytest.mark.parametrize("case,accept", OVERFLOW_ACCEPT, ids=[f"{c[0]}-{a.split('/')[1]}" for c, a in OVERFLOW_ACCEPT])
def test_overflowing_poses_answer_422(http, case, accept):
    name, body, field = case
    r = http.post(CLOTHE, params={"num_points": 20}, json=body, headers={"accept": accept})
    assert r.status_code == 422, (name, r.status_code, r.content[:200])
    err = _error(r)
    assert err["field"] == field and err["code"] == "pose_out_of_range", err
    assert field.rsplit(".", 1)[1] in err["message"] and "10 m" in err["message"], err
    if name.startswith("amass"):
        assert "body_pose" in err["message"] and "poses" in err["message"]


V2_OVERFLOW = [("global_orient", [1, 3], [1e20, 0, 0]), ("body_pose", [1, 63], [1e30] * 63),
               ("left_hand_pose", [1, 45], [1e37] * 45), ("transl", [1, 3], [3e38, 0, 0]), ("transl", [1, 3], [1e30, 0, 0])]


@pytest.mark.parametrize("name,shape,data", V2_OVERFLOW, ids=[f"{c[0]}-{c[2][0]:g}" for c in V2_OVERFLOW])
def test_v2_overflowing_poses_answer_422(http, name, shape, data):
    r = http.post(f"/v2/models/{OUTFIT}/infer", json={"parameters": {"num_points": 20}, "inputs": [
        {"name": name, "shape": shape, "datatype": "FP32", "data": data}]})
    assert r.status_code == 422, r.text
    err = _error(r)
    assert isinstance(r.json()["error"], str) and err["field"] == f"inputs.{name}" and err["code"] == "pose_out_of_range"


V2_POSE_ERRORS = [("body_pose", [1, 3], [0, 0, 0]), ("betas", [1, 1], [0.5]), ("jaw_pose", [1, 3], [0.3, 0, 0])]


@pytest.mark.parametrize("name,shape,data", V2_POSE_ERRORS, ids=[c[0] for c in V2_POSE_ERRORS])
def test_v2_pose_errors_name_the_inputs(http, name, shape, data):
    """A pose refused at parsing names the v2 body's own field, ``inputs.<name>`` (v1 says ``pose.<name>``)."""
    r = http.post(f"/v2/models/{OUTFIT}/infer", json={"parameters": {"num_points": 20}, "inputs": [
        {"name": name, "shape": shape, "datatype": "FP32", "data": data}]})
    assert r.status_code == 422, r.text
    err = _error(r)
    assert err["field"] == f"inputs.{name}" and err["code"] == "invalid_input", err
    assert err["message"].startswith("inputs: "), err


def _nan_clothe(real):
    """``Bundle.clothe`` that spoils its output for bodies moved 1 m along x (points) or -x (normals)."""
    def clothe(v, t, n=None):
        pts, nrm = real(v, t, n)
        x = v[:, :, 0].mean(1)
        pts[x > 0.5] = np.nan
        nrm[x < -0.5, 0] = np.inf
        return pts, nrm

    return clothe


@pytest.mark.parametrize("accept", POINT_ACCEPTS + ["v2"])
def test_non_finite_model_output_answers_422(http, srv, monkeypatch, accept):
    outfit = srv.state.outfits[OUTFIT]
    monkeypatch.setattr(outfit.bundle, "clothe", _nan_clothe(outfit.bundle.clothe))
    for transl, what in (([1.0, 0, 0], "points"), ([-1.0, 0, 0], "normals")):
        if accept == "v2":
            r = http.post(f"/v2/models/{OUTFIT}/infer", json={"parameters": {"num_points": 20}, "inputs": [
                {"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": transl}]})
        else:
            r = http.post(CLOTHE, params={"num_points": 20}, json={"pose": {"transl": transl}}, headers={"accept": accept})
        assert r.status_code == 422, r.text
        err = _error(r)
        assert err["code"] == "non_finite_output" and what in err["message"], err
    ok = http.post(CLOTHE, params={"num_points": 20}, json={"pose": {}})  # the others are answered meanwhile
    assert ok.status_code == 200 and np.isfinite(_npz(ok)["points"]).all()


def test_bad_jobs_in_a_batch_do_not_spoil_the_others(srv, bundle, monkeypatch):
    """One micro-batch: good poses and vertices among overflowing poses, a foreign mesh and a pose whose model
    output is spoilt. Each bad one gets its own 422; each good one equals its solo result."""
    outfit = srv.state.outfits[OUTFIT]
    monkeypatch.setattr(outfit.bundle, "clothe", _nan_clothe(outfit.bundle.clothe))
    good = parse_pose(_random_pose_dict(30))
    gv, gt = bundle.pose_to_body(good)

    def pose_job(p, n=64):
        p = parse_pose(p) if isinstance(p, dict) else p
        return ClotheRequest(ClotheInput.of_pose(p, p.batch_size > 1), n)

    jobs = [pose_job(good), pose_job({"transl": [1e30, 0, 0]}), pose_job({"body_pose": [1e30] * 63}, 32),
            ClotheRequest(ClotheInput.of_vertices(gv, False), 64),
            ClotheRequest(ClotheInput.of_vertices(_foreign(bundle, "permuted")[None], False), 64),
            pose_job({"transl": [1.0, 0, 0]}),
            pose_job(parse_pose_batch([{"transl": [0, 0.1, 0]}, {"body_pose": [1e30] * 63}]), 32)]
    out = outfit.run_batch(jobs)
    ref_p, ref_n = bundle.clothe(gv, gt, 64)
    for k in (0, 3):
        assert isinstance(out[k], ClotheResult), (k, out[k])
        np.testing.assert_allclose(out[k].points, ref_p, atol=1e-4)
        np.testing.assert_allclose(out[k].normals, ref_n, atol=1e-3)
    assert out[0].fit is None and out[3].fit.rms[0] < 1e-6
    expect = {1: ("pose.transl", "pose_out_of_range"), 2: ("pose.body_pose", "pose_out_of_range"),
              4: ("vertices", "fit_residual_too_large"), 5: (None, "non_finite_output"),
              6: ("poses.1.body_pose", "pose_out_of_range")}
    for k, (field, code) in expect.items():
        assert isinstance(out[k], ApiError) and out[k].status == 422, (k, out[k])
        assert out[k].code == code and (field is None or out[k].field == field), (k, out[k].field, out[k].message)
