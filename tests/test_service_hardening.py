"""The service under hostile and careless clients (issue 11): inputs that used to escape as 500s, the
keep-alive connection after a 500, the shutdown timeout, bounded and fairly scheduled work, what errors and
logs may echo, errors from below the app, HEAD probes, session creation under concurrency, offline docs."""

from __future__ import annotations

import io
import logging
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from test_service_http import OUTFIT, LiveServer, base_settings, service_bundle_dir

from closet.export.bundle import load_bundle
from closet.model.body.pose import SMPLXPose
from closet.model.ops.frames import JointRecovery, recover_joint_transforms
from closet.service.metrics import Metrics
from closet.service.outfit import Outfit

CLOTHE = f"/v1/outfits/{OUTFIT}/clothe"
INFER = f"/v2/models/{OUTFIT}/infer"
V = 1229  # the decimated test body


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return service_bundle_dir(tmp_path_factory)


@pytest.fixture(scope="module")
def srv(bundle_dir):
    with LiveServer(base_settings(bundle_dir), bundles=[load_bundle(bundle_dir)]) as s:
        yield s


@pytest.fixture(scope="module")
def http(srv):
    with srv.client() as c:
        yield c


def _err(r: httpx.Response) -> dict:
    assert r.headers["content-type"].startswith("application/json"), (r.status_code, r.text[:300])
    body = r.json()
    if isinstance(body["error"], dict):
        return body["error"]
    return {"code": body["code"], "message": body["error"], "field": body.get("field")}


def _npy(arr) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


# ---- 1-3: inputs that escaped as 500s ------------------------------------------------------------------


def test_huge_integer_literals_are_422_naming_no_python_internals(http):
    j = {"content-type": "application/json"}
    for digits in (400, 5001):  # beyond float64 (OverflowError), beyond int()'s 4,300-digit limit
        big = "1" + "0" * (digits - 1)
        r = http.post(CLOTHE, content=f'{{"pose": {{"transl": [{big}, 0, 0]}}}}', headers=j)
        assert r.status_code == 422, (digits, r.status_code, r.text[:300])
        e = _err(r)
        assert e["field"] == "pose.transl" and "NaN or infinite" in e["message"]
        for internal in ("sys.", "int_max_str_digits", "4300", "OverflowError"):
            assert internal not in e["message"]
        rows = ["[0,0,0]"] * V
        rows[3] = f"[0,{big},0]"
        r = http.post(CLOTHE, content='{"vertices": [' + ",".join(rows) + "]}", headers=j)
        assert r.status_code == 422 and _err(r)["field"] == "vertices", r.text[:300]
        r = http.post(INFER, content='{"inputs": [{"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": '
                                     f'[{big}, 0, 0]}}]}}', headers=j)
        assert r.status_code == 422 and _err(r)["field"] == "inputs.transl", r.text[:300]
    r = http.post(INFER, content='{"inputs": [{"name": "transl", "shape": [1, 1' + "0" * 500 + '], "datatype": "FP32", '
                                 '"data": [0, 0, 0]}]}', headers=j)
    assert r.status_code == 400 and "shape" in _err(r)["field"]


def test_malformed_npy_headers_are_400(http):
    npy = {"content-type": "application/x-npy"}
    cases = [
        b"\x93NUMPY\x01\x00\x0f\x00{'descr':'<f4'\n",  # unterminated header dict (tokenize error)
        b"\x93NUMPY\x01\x00\x10\x00{'descr': 1+}  \n",  # not a literal (SyntaxError)
    ]
    # a header whose shape product overflows int64 (wraps to 0) with no data after it
    hdr = "{'descr': '<f4', 'fortran_order': False, 'shape': (65536, 65536, 65536, 65536), }"
    hdr += " " * (-(len(hdr) + 11) % 64) + "\n"
    cases.append(b"\x93NUMPY\x01\x00" + len(hdr).to_bytes(2, "little") + hdr.encode())
    for body in cases:
        r = http.post(CLOTHE, content=body, headers=npy)
        assert r.status_code == 400, (body[:40], r.status_code, r.text[:300])
        e = _err(r)
        assert e["field"] == "body" and "descr" not in e["message"]  # the header is not echoed


def test_v2_shape_product_beyond_int64_is_400(http):
    shape = [65536, 65536, 65536, 65536]  # the product is 2**64: int64 arithmetic wraps it to 0
    for extra in ({"data": []}, {"parameters": {"binary_data_size": 0}}):
        body = {"inputs": [{"name": "body_vertices", "shape": shape, "datatype": "FP32", **extra}]}
        r = http.post(INFER, json=body)
        assert r.status_code == 400, (extra, r.status_code, r.text[:300])
        assert _err(r)["field"].startswith("inputs.body_vertices")
    raw = np.zeros(0, np.float32).tobytes()
    r = http.post(CLOTHE, content=raw, headers={"content-type": "application/octet-stream",
                                               "X-Shape": f"18446744073709551616,{V},3"})
    assert r.status_code == 422 and _err(r)["field"] == "body"


# ---- 4: the connection after a 500 -----------------------------------------------------------------


def _read_response(sock: socket.socket) -> tuple[int, dict, bytes]:
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError("closed before a response")
        buf += chunk
    head, rest = buf.split(b"\r\n\r\n", 1)
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:])}
    n = int(headers.get("content-length", 0))
    while len(rest) < n:
        chunk = sock.recv(65536)
        if not chunk:
            break
        rest += chunk
    return status, headers, rest[:n]


def _raw(url: str, request: bytes, timeout: float = 10) -> tuple[int, dict, bytes]:
    host, port = url.replace("http://", "").split(":")
    with socket.create_connection((host, int(port)), timeout=timeout) as s:
        s.sendall(request)
        return _read_response(s)


def test_keep_alive_connection_survives_a_500(srv, monkeypatch):
    def broken():
        raise RuntimeError("a bug")

    monkeypatch.setattr(srv.state.outfits[OUTFIT], "detail", broken)
    host, port = srv.url.replace("http://", "").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(f"GET /v1/outfits/{OUTFIT} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
        status, headers, body = _read_response(s)
        assert status == 500 and headers["content-type"] == "application/json"
        assert b"a bug" not in body and headers.get("connection", "").lower() != "close"
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")  # the same connection still serves
        status, _, body = _read_response(s)
        assert status == 200 and body == b'{"status":"ok"}'


# ---- in-process servers through build_server (the production protocol, shutdown and logging) ----------


def BuiltServer(settings, bundle) -> LiveServer:
    """``build_server`` (JSON parser errors, the shutdown sequence, log redaction) in a thread."""
    return LiveServer(settings, bundles=[bundle], production=True)


@pytest.fixture(scope="module")
def built(bundle_dir):
    with BuiltServer(base_settings(bundle_dir, log_level="info"), load_bundle(bundle_dir)) as s:
        yield s


def test_shutdown_timeout_answers_waiting_requests_with_json_503(bundle_dir):
    bundle = load_bundle(bundle_dir)
    real = bundle.clothe

    def slow(v, t, n):  # each model call takes 1 s: four queued requests outlive the 2 s shutdown budget
        time.sleep(1.0)
        return real(v, t, n)

    bundle.clothe = slow
    settings = base_settings(bundle_dir, max_batch=1, shutdown_timeout_s=2, warmup=False, log_level="warning")
    with BuiltServer(settings, bundle) as s:
        with ThreadPoolExecutor(4) as ex:
            futs = [ex.submit(httpx.post, s.url + CLOTHE, params={"num_points": 10}, json={"pose": {}}, timeout=30)
                    for _ in range(4)]
            time.sleep(0.5)
            s.server.handle_exit(15, None)  # what SIGTERM calls
            responses = [f.result() for f in futs]
        s.thread.join(30)
    statuses = sorted(r.status_code for r in responses)
    assert set(statuses) <= {200, 503} and 503 in statuses, statuses
    for r in responses:
        if r.status_code == 503:
            assert _err(r)["code"] == "unavailable" and "shutdown timeout" in _err(r)["message"]


# ---- 6: bounded work, chunks, small requests overtaking ----------------------------------------------


def test_request_work_is_bounded_with_recovery_counted(bundle_dir, bundle_and_verts):
    bundle, verts = bundle_and_verts
    settings = base_settings(bundle_dir, max_request_points=8000, vertex_pose_points=1000, max_request_batch=8)
    with LiveServer(settings, bundles=[bundle]) as s, s.client() as c:
        r = c.post(CLOTHE, params={"num_points": 2000}, json={"poses": [{}] * 5})  # 10,000 > 8,000
        assert r.status_code == 422 and _err(r)["code"] == "request_too_large" and _err(r)["field"] == "poses"
        assert c.post(CLOTHE, params={"num_points": 2000}, json={"poses": [{}] * 3}).status_code == 200  # 6,000
        raw = {"content-type": "application/octet-stream"}
        r = c.post(CLOTHE, params={"num_points": 2000, "batch": 3}, content=verts[:3].tobytes(), headers=raw)
        assert r.status_code == 422 and "recovery" in _err(r)["message"]  # 3 x (2,000 + 1,000) = 9,000
        r = c.post(CLOTHE, params={"num_points": 1500, "batch": 3}, content=verts[:3].tobytes(), headers=raw)
        assert r.status_code == 200, r.text  # 3 x 2,500
        body = {"inputs": [{"name": "transl", "shape": [5, 3], "datatype": "FP32", "data": [0.0] * 15}],
                "parameters": {"num_points": 2000, "binary_data_output": True}}
        r = c.post(INFER, json=body)
        assert r.status_code == 422 and _err(r)["code"] == "request_too_large"


@pytest.fixture(scope="module")
def bundle_and_verts(bundle_dir):
    bundle = load_bundle(bundle_dir)
    rng = np.random.default_rng(3)
    pose = SMPLXPose.zeros(6, bundle.body.body_joints)
    pose.body_pose[:] = rng.normal(size=pose.body_pose.shape).astype(np.float32) * 0.2
    verts, _ = bundle.pose_to_body(pose)
    return bundle, np.ascontiguousarray(verts, "<f4")


def test_large_requests_run_in_chunks_and_small_ones_overtake(bundle_dir, bundle_and_verts):
    _, verts = bundle_and_verts
    bundle = load_bundle(bundle_dir)
    real = bundle.clothe
    calls: list[int] = []
    computing = threading.Event()

    def slow(v, t, n):
        calls.append(v.shape[0] * n)
        computing.set()
        time.sleep(0.15 * v.shape[0])
        return real(v, t, n)

    bundle.clothe = slow
    settings = base_settings(bundle_dir, max_batch_points=2000, max_request_batch=8, max_wait_ms=0, warmup=False)
    done: list[str] = []
    with LiveServer(settings, bundles=[bundle]) as s, s.client() as c1, s.client() as c2:
        def big():
            r = c1.post(CLOTHE, params={"num_points": 2000, "batch": 6}, content=verts.tobytes(),
                        headers={"content-type": "application/octet-stream"})
            done.append("big")
            return r

        with ThreadPoolExecutor(1) as ex:
            fut = ex.submit(big)
            assert computing.wait(30), "the large request never reached the model"
            small = c2.post(CLOTHE, params={"num_points": 100}, json={"pose": {}})
            done.append("small")
            rb = fut.result()
    assert small.status_code == 200 and rb.status_code == 200, (small.text, rb.text)
    # it waited for one chunk, not for the whole 6-pose request: its model call came between the large one's
    # chunks, and it was answered first
    assert done == ["small", "big"] and 1 <= calls.index(100) < len(calls) - 1, (done, calls)
    assert max(calls) <= 2000 and calls.count(2000) == 6  # one pose per model call: no call above the cap
    with np.load(io.BytesIO(rb.content)) as z:
        pts, fit = z["points"], z["fit_residual_m"]
    assert pts.shape == (6, 2000, 3) and fit.shape == (6,)
    A, _ = bundle.transforms_from_vertices(verts)
    ref, _ = real(verts, A, 2000)
    np.testing.assert_allclose(pts, ref, atol=1e-5)  # the chunks put together are the request's answer
    assert rb.headers["x-batch-size"] == "1" and "queue;dur=" in rb.headers["server-timing"]


# ---- 8: what errors and logs may echo ----------------------------------------------------------------


def test_api_key_in_query_string_is_not_logged(built):
    records: list[str] = []

    class Grab(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    h = Grab()
    logger = logging.getLogger("uvicorn.access")
    logger.addHandler(h)
    try:
        r = httpx.get(built.url + f"/v1/outfits/{OUTFIT}", params={"api_key": "sekrit-123456", "token": "t0ps3cret"})
        assert r.status_code == 200
        httpx.post(built.url + CLOTHE, params={"num_points": 7, "api_key": "sekrit-123456"}, json={"pose": {}})
        time.sleep(0.2)
    finally:
        logger.removeHandler(h)
    text = "\n".join(records)
    assert "sekrit" not in text and "t0ps3cret" not in text, text
    assert "api_key=[redacted]" in text and "num_points=7" in text  # the API's own parameters stay readable


def test_error_messages_do_not_echo_large_inputs(http):
    r = http.get("/" + "a" * 60_000)
    assert r.status_code == 404 and len(r.content) < 1000, len(r.content)
    r = http.post("/v1/outfits/" + "x" * 5000 + "/clothe", json={"pose": {}})
    assert r.status_code in (404, 422) and len(r.content) < 1000
    r = http.post(CLOTHE, json={"pose": {"global_orient": ["y" * 60_000, 0, 0]}})
    assert r.status_code == 422 and len(r.content) < 1000 and "yyyy" not in r.text
    r = http.post(CLOTHE, json={"pose": {}, "z" * 60_000: 1})
    assert r.status_code == 422 and len(r.content) < 1000
    r = http.post(CLOTHE, content=b'{"pose": {}}', headers={"content-type": "text/" + "q" * 60_000})
    assert r.status_code == 415 and len(r.content) < 1000


# ---- 9: errors from below the app, HEAD probes --------------------------------------------------------


@pytest.mark.parametrize("request_bytes, status", [
    (b"POST /v1/outfits/test/clothe HTTP/1.1\r\nHost: x\r\nContent-Length: -5\r\n\r\n", 400),
    (b"POST /v1/outfits/test/clothe HTTP/1.1\r\nHost: x\r\nContent-Length: abc\r\n\r\n", 400),
    (b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Bad: a\x00b\r\n\r\n", 400),
    (b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 20_000, 431),  # headers over h11's 16 KiB
    (b"GET /" + b"u" * 20_000, 431),  # a request line that never ends
], ids=["negative-length", "non-numeric-length", "nul-in-header", "oversize-header", "oversize-url"])
def test_parser_errors_are_json(built, request_bytes, status):
    got, headers, body = _raw(built.url, request_bytes)
    assert got == status and headers["content-type"] == "application/json", (got, headers, body[:200])
    import json

    err = json.loads(body)["error"]
    assert set(err) == {"code", "message", "field"} and err["message"]


def test_head_on_health_routes(built):
    for path in ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"):
        r = httpx.head(built.url + path)
        assert r.status_code == 200 and r.content == b"", (path, r.status_code)
    assert "head" not in httpx.get(built.url + "/openapi.json").json()["paths"]["/healthz"]


# ---- 10: onnxruntime sessions -----------------------------------------------------------------------


def test_sessions_are_created_once_under_concurrency(bundle_dir, monkeypatch):
    import onnxruntime as ort

    made: list[str] = []
    real = ort.InferenceSession

    def slow_session(path, *a, **k):
        made.append(str(path))
        time.sleep(0.05)  # a wide window for a second creation
        return real(path, *a, **k)

    monkeypatch.setattr(ort, "InferenceSession", slow_session)
    b = load_bundle(bundle_dir)
    with ThreadPoolExecutor(8) as ex:
        sessions = list(ex.map(lambda _: b.session("decode"), range(8)))
    assert len({id(x) for x in sessions}) == 1 and len(made) == 1
    b2 = load_bundle(bundle_dir)
    Outfit(b2, base_settings(bundle_dir), Metrics())  # the service creates both at load, before warm-up
    assert set(b2._sessions) == {"body", "encode", "decode"}


# ---- 7: the vectorised recovery ----------------------------------------------------------------------


def test_joint_recovery_batched_matches_per_pose_and_the_truth(bundle_and_verts):
    bundle, verts = bundle_and_verts
    rec = JointRecovery(bundle.rest_vertices, bundle.weights, bundle.parents)
    A, res = rec.recover(verts, return_residual=True)
    assert A.shape == (6, bundle.body.num_joints, 4, 4) and (res.rms < 1e-6).all()
    for k in (0, 5):  # a pose alone gives the same transforms as inside the batch
        Ak = rec.recover(verts[k])
        np.testing.assert_allclose(Ak, A[k], atol=1e-9)
    A1 = recover_joint_transforms(verts[:2], bundle.rest_vertices, bundle.weights, bundle.parents)
    np.testing.assert_allclose(A1, A[:2], atol=1e-9)
    # the truth: the transforms the body graph posed these vertices with (joints that own vertices; the others
    # are not determined by the vertices)
    rng = np.random.default_rng(3)
    pose = SMPLXPose.zeros(6, bundle.body.body_joints)
    pose.body_pose[:] = rng.normal(size=pose.body_pose.shape).astype(np.float32) * 0.2
    _, A_true = bundle.pose_to_body(pose)
    own = (np.asarray(bundle.weights) > 0.5).any(0)
    assert own.sum() > 20
    np.testing.assert_allclose(A[:, own], A_true[:, own], atol=2e-4)


# ---- newcomer findings -----------------------------------------------------------------------------


def test_docs_page_needs_no_cdn(http):
    r = http.get("/docs")
    assert r.status_code == 200 and "/docs-assets/swagger-ui-bundle.js" in r.text
    assert "cdn" not in r.text.lower() and "http://" not in r.text and "https://" not in r.text
    js = http.get("/docs-assets/swagger-ui-bundle.js")
    assert js.status_code == 200 and len(js.content) > 100_000 and "javascript" in js.headers["content-type"]
    assert http.get("/docs-assets/swagger-ui.css").status_code == 200


def test_json_include_body_has_its_own_limit(http, srv, monkeypatch):
    # as the full body (13,718 vertices) against the default 5,000: 2,000 points + the 1,229 body vertices are
    # above a json_max_points of 2,500, and the body no longer counts there
    monkeypatch.setattr(srv.state.settings, "json_max_points", 2500)
    r = http.post(CLOTHE, params={"num_points": 2000, "include_body": True}, json={"pose": {}},
                  headers={"accept": "application/json"})
    assert r.status_code == 200, r.text[:300]
    assert len(r.json()["body_vertices"]) == V and len(r.json()["points"]) == 2000
    s = srv.state.settings
    poses = s.json_max_body_vertices // V + 1
    if poses <= s.max_request_batch:  # pragma: no cover - the test server allows 4 poses only
        r = http.post(CLOTHE, params={"num_points": 10, "include_body": True}, json={"poses": [{}] * poses},
                      headers={"accept": "application/json"})
        assert r.status_code == 406 and _err(r)["field"] == "include_body"


def test_format_values_are_documented(http):
    params = http.get("/openapi.json").json()["paths"][CLOTHE.replace(OUTFIT, "{name}")]["post"]["parameters"]
    desc = next(p for p in params if p["name"] == "format")["description"]
    for v in ("npz", "ply", "glb", "json", "obj"):
        assert v in desc


def test_mesh_extra_needs_no_system_libusb():
    """open3d imports with PyPI's libusb-package where the system has no libusb (this machine, CI)."""
    import importlib.util
    import subprocess
    import sys

    if importlib.util.find_spec("open3d") is None:
        pytest.skip("open3d (the mesh extra) is not installed")
    code = ("import ctypes.util; from closet.service import meshing; system = ctypes.util.find_library('usb-1.0'); "
            "src = meshing.preload_libusb(); import open3d; assert meshing.available(), meshing.unavailable_reason(); "
            "print('system' if system else src)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "system" or out.stdout.strip().endswith("libusb_package/libusb-1.0.so")


def test_render_names_the_empty_split(tmp_path):
    from typer.testing import CliRunner

    from closet.cli.data import app

    (tmp_path / "skirt" / "train").mkdir(parents=True)
    np.savez(tmp_path / "skirt" / "train" / "walk_000.npz", x=np.zeros(1))
    res = CliRunner().invoke(app, ["render", "--root", str(tmp_path), "--outfit", "skirt", "--split", "test"])
    assert res.exit_code == 2
    text = " ".join(res.output.split())
    assert "'test' split" in text and "dance_b" in text and "train: 1 frames" in text, text
    assert "--split" in text and "--root" not in text
