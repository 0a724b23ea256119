"""The service as a process: no torch on the serving path, ``closet serve`` and its SIGTERM drain, a bounded
schemathesis run against the live OpenAPI document (zero 5xx), and (optionally) tritonclient compatibility."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time

import httpx
import pytest
from server_process import SERVE, start
from test_service_http import OUTFIT, service_bundle_dir


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return service_bundle_dir(tmp_path_factory)


@pytest.fixture(scope="module")
def served(bundle_dir):
    proc, url = start(bundle_dir)
    yield url
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:  # pragma: no cover
        proc.kill()


def test_serving_path_imports_no_torch(bundle_dir):
    """Import the app, create it, serve pose, vertex and mesh requests: torch is never imported."""
    code = textwrap.dedent(f"""
        import socket, sys, threading, time
        import httpx, uvicorn
        from closet.service.app import create_app
        from closet.service.settings import Settings
        import closet.cli.serve, closet.cli.main  # the CLI modules too (`closet serve`)
        app = create_app(Settings(bundles=[{str(bundle_dir)!r}]))
        assert "torch" not in sys.modules, "torch imported by create_app"
        sock = socket.socket(); sock.bind(("127.0.0.1", 0)); url = "http://127.0.0.1:%d" % sock.getsockname()[1]
        server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
        th = threading.Thread(target=server.run, kwargs={{"sockets": [sock]}}, daemon=True); th.start()
        for _ in range(600):
            try:
                if httpx.get(url + "/readyz").status_code == 200: break
            except httpx.TransportError: pass
            time.sleep(0.05)
        c = httpx.Client(base_url=url, timeout=60)
        r = c.post("/v1/outfits/{OUTFIT}/clothe", json={{"pose": {{}}}}); assert r.status_code == 200, r.text
        import io, numpy as np
        v = np.load(io.BytesIO(r.content))["body_vertices"]
        r = c.post("/v1/outfits/{OUTFIT}/clothe", content=v.astype("<f4").tobytes(),
                   headers={{"content-type": "application/octet-stream"}}); assert r.status_code == 200
        r = c.post("/v1/outfits/{OUTFIT}/clothe?output=mesh&depth=6", json={{"pose": {{}}}})
        assert r.status_code in (200, 501), r.text
        r = c.post("/v2/models/{OUTFIT}/infer", json={{"inputs": [
            {{"name": "transl", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 0]}}], "parameters": {{"num_points": 5}}}})
        assert r.status_code == 200, r.text
        server.should_exit = True; th.join(30)
        bad = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
        assert not bad, bad
        print("OK torch-free")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0 and "OK torch-free" in out.stdout, out.stderr[-3000:]


def test_cli_help_and_bad_bundle(tmp_path):
    out = subprocess.run(SERVE + ["--help"], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "COLUMNS": "200"})
    assert out.returncode == 0
    for opt in ("--host", "--port", "--bundle", "--config", "--workers-threads", "--max-batch", "--max-wait-ms",
                "--api-key", "--queue-size", "--request-timeout-s"):
        assert opt in out.stdout, opt
    out = subprocess.run(SERVE + ["--bundle", str(tmp_path / "missing"), "--port", "0"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "does not exist" in out.stderr
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "manifest.json").write_text('{"format": "something-else"}')
    out = subprocess.run(SERVE + ["--bundle", str(tmp_path / "bad"), "--port", "0"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "format" in out.stderr


def test_sigterm_not_ready_then_drains_and_exits(bundle_dir):
    """SIGTERM: /readyz turns 503 at once, a request still computing when the server stops accepting
    connections completes, and the process exits 0. The order of events is what is checked (the server refused a
    new connection before the computing request was answered), not how long anything took."""
    import io

    import numpy as np

    proc, url = start(bundle_dir, "--drain-delay-s", "0.8", env={"CLOSET_MAX_REQUEST_BATCH": "64"})
    try:
        r = httpx.post(url + f"/v1/outfits/{OUTFIT}/clothe", params={"num_points": 10}, json={"poses": [{}] * 64},
                       timeout=30)
        verts = np.load(io.BytesIO(r.content))["body_vertices"].astype("<f4")  # (64,V,3)
        result = {}

        events: list[str] = []

        def slow():  # 64 vertex inputs: 64 joint-transform recoveries, well over the drain delay
            rr = httpx.post(url + f"/v1/outfits/{OUTFIT}/clothe", params={"batch": 64}, content=verts.tobytes(),
                            headers={"content-type": "application/octet-stream"}, timeout=30)
            result["slow"] = rr.status_code
            events.append("answered")

        th = threading.Thread(target=slow)
        th.start()
        time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        r = httpx.get(url + "/readyz", timeout=5)
        assert r.status_code == 503 and r.json()["reason"] == "draining"
        assert httpx.get(url + "/v2/health/ready", timeout=5).status_code == 503
        assert httpx.get(url + "/healthz", timeout=5).status_code == 200  # still live during the drain delay
        while th.is_alive() and proc.poll() is None:  # until the listener closes (after the drain delay)
            try:
                httpx.get(url + "/healthz", timeout=5)
            except (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError):
                events.append("refused")
                break
            time.sleep(0.05)
        th.join(30)
        assert result["slow"] == 200
        assert proc.wait(30) == 0
        assert events == ["refused", "answered"], events  # the server stopped accepting while it computed
    finally:
        if proc.poll() is None:
            proc.kill()


def test_schemathesis_no_server_errors(served, tmp_path):
    """A bounded property-based run over every operation in /openapi.json: no 5xx, documented status codes,
    content types and headers, responses matching their schemas, schema-violating requests refused."""
    st = shutil.which("st", path=os.path.dirname(sys.executable)) or shutil.which("st")
    if st is None:
        pytest.skip("schemathesis not installed (pip install schemathesis)")
    cfg = tmp_path / "schemathesis.toml"
    cfg.write_text(f'[parameters]\n"path.name" = "{OUTFIT}"\n"path.model" = "{OUTFIT}"\n"path.version" = "1"\n')
    cmd = [st, "--config-file", str(cfg), "--no-color", "run", served + "/openapi.json", "--max-examples", "8",
           "--workers", "1", "--phases", "examples,coverage,fuzzing", "--seed", "1",
           # every check but positive_data_acceptance: a schema-valid (V,3) of the wrong V is rightly refused
           "-c", "all", "--exclude-checks", "positive_data_acceptance"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=170, cwd=tmp_path)  # its cache goes there
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert "No issues found" in out.stdout or "passed" in out.stdout


TRITON_CLIENT = textwrap.dedent("""
    import sys
    import numpy as np
    import tritonclient.http as th
    url, model, V = sys.argv[1], sys.argv[2], int(sys.argv[3])
    c = th.InferenceServerClient(url)
    assert c.is_server_live() and c.is_server_ready() and c.is_model_ready(model)
    meta = c.get_model_metadata(model)
    assert meta["inputs"][0]["name"] == "body_vertices", meta
    rng = np.random.default_rng(0)
    verts = (rng.normal(size=(1, V, 3)) * 0.01).astype(np.float32)
    for binary in (True, False):
        inp = th.InferInput("body_vertices", list(verts.shape), "FP32")
        inp.set_data_from_numpy(verts, binary_data=binary)
        outs = [th.InferRequestedOutput("points", binary_data=binary), th.InferRequestedOutput("normals", binary_data=binary)]
        res = c.infer(model, [inp], outputs=outs, parameters={"num_points": 100})
        p, n = res.as_numpy("points"), res.as_numpy("normals")
        assert p.shape == (1, 100, 3) and n.shape == (1, 100, 3) and np.isfinite(p).all(), (p.shape, n.shape)
    print("OK tritonclient")
""")


def test_tritonclient_compat(served, bundle_dir):
    """``tritonclient[http]`` against our v2 routes. It pins ml-dtypes<=0.5.4, so it usually lives in its own
    environment: point CLOSET_TRITONCLIENT_PYTHON at that interpreter (or install it here)."""
    python = os.environ.get("CLOSET_TRITONCLIENT_PYTHON")
    if not python:
        try:
            import tritonclient.http  # noqa: F401
        except ImportError:
            pytest.skip("tritonclient not installed (set CLOSET_TRITONCLIENT_PYTHON to a python that has it)")
        python = sys.executable
    manifest = json.loads((bundle_dir / "manifest.json").read_text())
    out = subprocess.run([python, "-c", TRITON_CLIENT, served.replace("http://", ""), OUTFIT,
                          str(manifest["body"]["num_vertices"])], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "OK tritonclient" in out.stdout, out.stdout + out.stderr
