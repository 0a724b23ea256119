"""The jobs API (``/v1/jobs``) end to end: a real uvicorn server on loopback (``LiveServer``) serving the small
test bundle, jobs run by real ``closet animate`` child processes, results compared byte for byte with a direct
:func:`closet.animation.animate` run of the same motion and options."""

from __future__ import annotations

import io
import json
import os
import signal
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest
from test_service_http import OUTFIT, LiveServer, service_bundle_dir

from closet.animation import AnimateOptions, animate, decode_pc2, load_motion
from closet.export.bundle import load_bundle
from closet.model.body.pose import SMPLXPose
from closet.model.body.sequence import Motion, save_amass
from closet.service.settings import ApiKey, Settings

POINTS = 300
MAX_FRAMES = 50
LIMIT = 256 * 1024  # upload bytes
NPZ = {"Content-Type": "application/x-npz"}
NPY = {"Content-Type": "application/x-npy"}


# ---- fixtures --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return service_bundle_dir(tmp_path_factory)


@pytest.fixture(scope="module")
def bundle(bundle_dir):
    return load_bundle(bundle_dir)


def _walk(T: int, seed: int) -> SMPLXPose:
    rng = np.random.default_rng(seed)
    p = SMPLXPose.zeros(T, 21)
    phase = np.linspace(0, 2 * np.pi, T)[:, None, None]
    p.body_pose[:] = (rng.normal(size=(1, 21, 3)) * 0.2 * np.sin(phase + rng.normal(size=(1, 21, 3)))).astype(np.float32)
    p.global_orient[:] = (rng.normal(size=(1, 3)) * 0.1).astype(np.float32)
    p.transl[:, 0] = np.linspace(0, 0.3, T, dtype=np.float32)
    return p


@pytest.fixture(scope="module")
def motions(tmp_path_factory, bundle):
    """AMASS-style pose files (8 and 40 frames, 30 fps, Z-up) and a 4-frame vertex sequence of the test body as
    .npy and as .npz (with its fps)."""
    d = tmp_path_factory.mktemp("motions")
    out = {"short": save_amass(Motion("short", 30.0, _walk(8, 0)), d / "short.npz"),
           "long": save_amass(Motion("long", 30.0, _walk(40, 1)), d / "long.npz")}
    v, _ = bundle.pose_to_body(_walk(4, 2))
    v = np.asarray(v, np.float32)
    np.save(d / "verts.npy", v)
    np.savez(d / "verts.npz", vertices=v, fps=np.float64(30.0))
    out["npy"], out["vnpz"] = d / "verts.npy", d / "verts.npz"
    return out


def _settings(bundle_dir, jobs_dir, **kw) -> Settings:
    defaults = dict(bundles=[bundle_dir], warmup=False, jobs_dir=jobs_dir, jobs_poll_s=0.05, jobs_keepalive_s=0.2,
                    jobs_kill_after_s=2.0, jobs_max_frames=MAX_FRAMES, jobs_max_queued=1,
                    max_body_bytes={"jobs": LIMIT})
    defaults.update(kw)
    return Settings(**defaults)


@pytest.fixture(scope="module")
def jobs_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("jobs")


@pytest.fixture(scope="module")
def srv(bundle_dir, bundle, jobs_dir):
    with LiveServer(_settings(bundle_dir, jobs_dir), bundles=[bundle]) as s:
        yield s


@pytest.fixture(scope="module")
def http(srv):
    with srv.client() as c:
        yield c


# ---- helpers ---------------------------------------------------------------------------------------
def _post(http, path: Path, headers=NPZ, **params) -> httpx.Response:
    params = {"num_points": POINTS, **params}
    return http.post("/v1/jobs", params=params, content=Path(path).read_bytes(), headers=headers)


def _accepted(r: httpx.Response) -> dict:
    assert r.status_code == 202, r.text
    doc = r.json()
    assert r.headers["location"] == f"/v1/jobs/{doc['id']}" == doc["url"]
    assert len(doc["id"]) == 32 and doc["state"] in ("queued", "running")
    return doc


def _wait(http, job_id: str, states=("done", "failed", "cancelled"), timeout: float = 60.0) -> dict:
    t0 = time.time()
    while time.time() - t0 < timeout:
        doc = http.get(f"/v1/jobs/{job_id}").json()
        if doc["state"] in states:
            return doc
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} not {states} after {timeout} s: {doc}")


def _error(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert set(err) == {"code", "message", "field"} and err["message"]
    return err


def _direct(bundle, path: Path, out: Path, fps=30.0, formats=("npz",), **opts) -> Path:
    """The same motion and options run in this process (no server, no child)."""
    m = load_motion(path, bundle, fps=fps or None, z_up=True)
    animate(bundle, m, out, AnimateOptions(num_points=POINTS, formats=tuple(formats), **opts))
    return out


def _running_child(srv, jobs_dir: Path, job_id: str, min_frames: int = 1, timeout: float = 30.0):
    """The job's child process once it has written ``min_frames`` frame files; stopped (SIGSTOP) so that it
    is certainly still running when the test acts on it."""
    runner = srv.state.jobs
    frames = jobs_dir / job_id / "out" / "frames"
    t0 = time.time()
    while time.time() - t0 < timeout:
        r = runner.running.get(job_id)
        # the server has read the child's own progress report, and the frame files are there
        if r is not None and runner.jobs[job_id].frames_done >= min_frames and frames.is_dir() \
                and len(list(frames.glob("[0-9]*.npz"))) >= min_frames:
            os.kill(r.proc.pid, signal.SIGSTOP)
            return r.proc
        time.sleep(0.005)
    raise AssertionError(f"job {job_id} wrote no frames in {timeout} s")


def _job_dirs(jobs_dir: Path) -> list[str]:
    return sorted(p.name for p in jobs_dir.iterdir() if not p.name.startswith(".")) if jobs_dir.is_dir() else []


# ---- tests -----------------------------------------------------------------------------------------
def test_pose_job_matches_direct_run(http, bundle, motions, tmp_path):
    doc = _accepted(_post(http, motions["short"], format="npz,pc2"))
    assert doc["frames_total"] == 8 and doc["fps"] == 30.0 and doc["outfit"] == OUTFIT
    assert doc["options"] == {"fps": 30.0, "num_points": POINTS, "formats": ["npz", "pc2"], "mesh": False, "z_up": True,
                              "up": None, "floor": False, "labels": False}
    assert doc["input"]["kind"] == "pose" and doc["input"]["frames"] == 8
    done = _wait(http, doc["id"])
    assert done["state"] == "done", done
    assert done["frames_done"] == 8 and done["runs"] == 1 and done["error"] is None
    assert list(done["results"]) == ["npz", "pc2", "pc2_base", "manifest"]
    assert done["result"] == f"/v1/jobs/{doc['id']}/result"
    assert {"accel_clothed_mean", "accel_body_mean", "accel_ratio"} <= set(done["stats"])
    r = http.get(done["result"])
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npz"
    assert r.headers["x-frame-count"] == "8" and "attachment" in r.headers["content-disposition"]
    ref = _direct(bundle, motions["short"], tmp_path / "ref", formats=("npz", "pc2"))
    assert r.content == (ref / "sequence.npz").read_bytes()
    pc2 = http.get(done["results"]["pc2"])
    assert pc2.headers["content-type"] == "application/octet-stream"
    assert pc2.content == (ref / "sequence.pc2").read_bytes()
    with np.load(io.BytesIO(r.content)) as z:
        assert z["points"].shape == (8, POINTS, 3)
        np.testing.assert_array_equal(decode_pc2(pc2.content), z["points"])
    base = http.get(done["results"]["pc2_base"])
    assert base.headers["content-type"] == "application/x-ply"
    assert base.content == (ref / "sequence_base.ply").read_bytes()
    meta = http.get(done["results"]["manifest"]).json()
    assert meta["up"] == "z" and meta["frames"] == 8 and meta["outputs"]["pc2"]["base"] == "sequence_base.ply"
    assert _error(http.get(done["results"]["npz"].replace("npz", "glb")), 404)["field"] == "format"
    # the caller's axes, the floor and labels: up=y&floor=true&labels=true gives the same bytes as the direct run
    yf = _wait(http, _accepted(_post(http, motions["short"], format="npz", up="y", floor="true", labels="true"))["id"])
    assert yf["state"] == "done" and (yf["options"]["up"], yf["options"]["floor"], yf["options"]["labels"]) == \
        ("y", True, True), yf
    ref_yf = _direct(bundle, motions["short"], tmp_path / "ref_yf", up="y", floor=True, labels=True)
    blob = http.get(yf["results"]["npz"]).content
    assert blob == (ref_yf / "sequence.npz").read_bytes()
    with np.load(io.BytesIO(blob)) as z:
        np.testing.assert_array_equal(z["labels"], bundle.point_labels(POINTS))
    assert http.get(yf["results"]["manifest"]).json()["labels"]["values"] == {"0": "body", "1": "garment"}
    listed = http.get("/v1/jobs", params={"state": "done"}).json()["jobs"]
    assert doc["id"] in [j["id"] for j in listed]


def test_vertex_jobs_and_ply_zip(http, bundle, motions, tmp_path):
    a = _accepted(_post(http, motions["npy"], headers=NPY, fps=30, format=["npz", "ply"]))
    da = _wait(http, a["id"])
    b = _accepted(_post(http, motions["vnpz"], headers={"Content-Type": "application/octet-stream"}))
    db = _wait(http, b["id"])
    assert da["state"] == db["state"] == "done", (da, db)
    assert da["input"]["kind"] == db["input"]["kind"] == "vertices" and da["frames_total"] == 4
    ref = _direct(bundle, motions["npy"], tmp_path / "ref", formats=("npz", "ply"))
    for d in (da, db):
        assert http.get(d["results"]["npz"]).content == (ref / "sequence.npz").read_bytes()
    z1, z2 = http.get(da["results"]["ply"]), http.get(da["results"]["ply"])
    assert z1.headers["content-type"] == "application/zip" and z1.content == z2.content
    with zipfile.ZipFile(io.BytesIO(z1.content)) as zf:
        names = zf.namelist()
        assert names == [f"ply/{t:06d}.ply" for t in range(4)]
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
        assert zf.read(names[3]) == (ref / "ply" / "000003.ply").read_bytes()


def test_events_stream_progress_and_final(http, motions):
    doc = _accepted(_post(http, motions["short"]))
    events, comments = [], 0
    with http.stream("GET", f"/v1/jobs/{doc['id']}/events") as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        name = None
        for line in r.iter_lines():
            if line.startswith(":"):
                comments += 1
            elif line.startswith("event: "):
                name = line[len("event: "):]
            elif line.startswith("data: "):
                events.append((name, json.loads(line[len("data: "):])))
    kinds = [e for e, _ in events]
    assert kinds[-1] == "done" and set(kinds[:-1]) == {"progress"} and len(kinds) >= 3, kinds
    done = [d["frames_done"] for _, d in events]
    assert done == sorted(done) and done[-1] == 8
    assert events[-1][1]["state"] == "done" and events[-2][1]["state"] == "done"
    assert comments >= 1  # keep-alives (0.2 s here) while the child starts
    # a finished job's stream: its document, then the final event at once
    with http.stream("GET", f"/v1/jobs/{doc['id']}/events") as r:
        text = r.read().decode()
    assert text.count("event: progress") == 1 and text.rstrip().split("\n\n")[-1].startswith("event: done")


def test_cancel_running_and_queued_jobs_and_queue_limit(http, srv, jobs_dir, motions):
    a = _accepted(_post(http, motions["long"]))
    proc = _running_child(srv, jobs_dir, a["id"])
    b = _accepted(_post(http, motions["short"]))  # waits behind a (one worker)
    assert http.get(f"/v1/jobs/{b['id']}").json()["state"] == "queued"
    full = http.post("/v1/jobs", params={"num_points": POINTS}, content=motions["short"].read_bytes(), headers=NPZ)
    assert _error(full, 429)["code"] == "queue_full" and int(full.headers["retry-after"]) >= 1
    assert _job_dirs(jobs_dir).count(b["id"]) == 1 and len(_job_dirs(jobs_dir)) == len(set(_job_dirs(jobs_dir)))

    cb = http.delete(f"/v1/jobs/{b['id']}")
    assert cb.status_code == 200 and cb.json()["state"] == "cancelled"
    running = http.get(f"/v1/jobs/{a['id']}").json()
    assert running["state"] == "running" and 1 <= running["frames_done"] < 40
    ca = http.delete(f"/v1/jobs/{a['id']}")
    assert ca.status_code == 200 and ca.json()["state"] == "cancelled", ca.text
    assert proc.poll() is not None and not Path(f"/proc/{proc.pid}").exists()  # killed and reaped
    for j in (a, b):
        assert [p.name for p in (jobs_dir / j["id"]).iterdir()] == ["job.json"]
        assert http.get(f"/v1/jobs/{j['id']}").json()["state"] == "cancelled"
        assert _error(http.get(f"/v1/jobs/{j['id']}/result"), 409)["code"] == "not_done"
        assert http.delete(f"/v1/jobs/{j['id']}").status_code == 204  # a finished job is deleted
        assert _error(http.get(f"/v1/jobs/{j['id']}"), 404)["field"] == "job_id"
        assert http.delete(f"/v1/jobs/{j['id']}").status_code == 404
        assert not (jobs_dir / j["id"]).exists()


def test_restart_resumes_byte_identical(bundle_dir, bundle, motions, tmp_path):
    jobs = tmp_path / "jobs"
    with LiveServer(_settings(bundle_dir, jobs), bundles=[bundle]) as s1, s1.client() as c:
        doc = _accepted(_post(c, motions["long"], format="npz,glb"))
        _running_child(s1, jobs, doc["id"], min_frames=2)
    on_disk = json.loads((jobs / doc["id"] / "job.json").read_text())
    frames = sorted((jobs / doc["id"] / "out" / "frames").glob("[0-9]*.npz"))
    written = len(frames)
    assert on_disk["state"] == "queued" and on_disk["pid"] is None and 2 <= written < 40  # interrupted: queued again
    # damage after a crash (item 11): a truncated frame file is computed again, not counted as done
    frames[0].write_bytes(frames[0].read_bytes()[:100])
    written -= 1
    with LiveServer(_settings(bundle_dir, jobs), bundles=[bundle]) as s2, s2.client() as c:
        first = c.get(f"/v1/jobs/{doc['id']}").json()
        assert first["state"] in ("queued", "running") and first["frames_done"] >= written
        done = _wait(c, doc["id"])
        assert done["state"] == "done" and done["runs"] == 2, done
        assert done["stats"]["frames_this_run"] == 40 - written  # the second run did only the rest
        ref = _direct(bundle, motions["long"], tmp_path / "ref", formats=("npz", "glb"))
        assert c.get(done["results"]["npz"]).content == (ref / "sequence.npz").read_bytes()
        assert c.get(done["results"]["glb"]).content == (ref / "sequence.glb").read_bytes()


def _pickle_npz(path: Path) -> bytes:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    buf = io.BytesIO()
    np.savez(buf, **arrays, meta=np.array([{"x": 1}], dtype=object))
    return buf.getvalue()


def test_bad_uploads_are_refused_and_leave_nothing(http, srv, jobs_dir, bundle, motions):
    before = _job_dirs(jobs_dir)
    short = motions["short"].read_bytes()
    V = bundle.body.num_vertices

    def post(body: bytes, headers=NPZ, **params):
        return http.post("/v1/jobs", params={"num_points": POINTS, **params}, content=body, headers=headers)

    e = _error(post(b"this is not a motion file " * 8), 400)
    assert e["field"] == "body" and e["code"] == "unreadable_motion"
    e = _error(post(b"PK\x03\x04" + b"\0" * 200), 400)
    assert e["field"] == "body" and "npz" in e["message"]
    buf = io.BytesIO()
    np.save(buf, np.zeros((4, 100, 3), np.float32))
    e = _error(post(buf.getvalue(), headers=NPY, fps=30), 422)
    assert e["field"] == "body" and f"(T,{V},3)" in e["message"] and "motion.npy" not in e["message"]
    bomb, hdr = io.BytesIO(), io.BytesIO()  # a 300-byte .npz whose member announces 112 GiB
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f4", "fortran_order": False, "shape": (10, 10**9, 3)})
    with zipfile.ZipFile(bomb, "w") as zf:
        zf.writestr("vertices.npy", hdr.getvalue() + b"\0" * 16)
    e = _error(post(bomb.getvalue(), fps=30), 400)
    assert e["field"] == "body.vertices" and e["code"] == "unreadable_motion"
    e = _error(post(_pickle_npz(motions["short"])), 422)
    assert e["field"] == "body.meta" and e["code"] == "pickle_refused"
    e = _error(post(short, fps=240), 422)  # 8 frames at 30 fps resampled to 240 fps: 57 frames
    assert e["field"] == "body" and e["code"] == "too_many_frames" and str(MAX_FRAMES) in e["message"]
    e = _error(post(motions["npy"].read_bytes(), headers=NPY, fps=0), 422)  # .npy has no frame rate
    assert e["field"] == "fps"
    noise = np.random.default_rng(0).normal(size=(3, V, 3)).astype(np.float32) * 0.3
    buf = io.BytesIO()
    np.save(buf, noise)
    e = _error(post(buf.getvalue(), headers=NPY), 422)
    assert e["field"] == "body" and e["code"] == "fit_residual_too_large"
    buf = io.BytesIO()
    np.savez(buf, something=np.zeros(3))
    assert _error(post(buf.getvalue()), 422)["field"] == "body"
    assert _error(post(short, headers=NPY), 400)["field"] == "content-type"  # says npy, is npz
    assert _error(post(short, outfit="nope"), 404)["field"] == "outfit"
    assert _error(post(short, format="npz,mp4"), 422)["field"] == "format"
    assert _error(post(short, num_points=10**6), 422)["field"] == "num_points"
    assert _error(post(short, fps=-1), 422)["field"] == "fps"
    assert _error(post(short, up="x"), 422)["field"] == "up"
    assert _error(post(short, headers={"Content-Type": "application/json"}), 415)["field"] == "content-type"
    assert _error(post(b""), 400)["field"] == "body"
    e = _error(post(b"\0" * (LIMIT + 1)), 413)
    assert e["field"] == "body"

    def chunks():  # no Content-Length: the streamed bytes are counted
        for _ in range(LIMIT // 4096 + 1):
            yield b"PK\x03\x04" + b"\0" * 4092

    assert _error(http.post("/v1/jobs", content=chunks(), headers=NPZ), 413)["field"] == "body"
    assert _job_dirs(jobs_dir) == before
    assert not list((jobs_dir / ".incoming").iterdir()) if (jobs_dir / ".incoming").exists() else True
    # job ids are validated on every route
    assert _error(http.get("/v1/jobs/not-a-job-id"), 422)["field"] == "job_id"
    assert http.get("/v1/jobs/..%2F..%2Fetc").status_code in (404, 422)
    assert _error(http.get("/v1/jobs/" + "0" * 32), 404)["field"] == "job_id"
    assert _error(http.delete("/v1/jobs/" + "0" * 31 + "G"), 422)["field"] == "job_id"
    assert _error(http.get(f"/v1/jobs/{'a' * 32}/events"), 404)["field"] == "job_id"


def test_failed_job_reports_stderr(http, srv, jobs_dir, bundle, motions):
    """A motion that passes validation but fails in the child (a frame beyond the coordinate bound) is
    failed with the child's error message."""
    with np.load(motions["short"]) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["trans"] = arrays["trans"].copy()
    arrays["trans"][5] = [0.0, 0.0, 5000.0]  # 5 km: the body of frame 5 is out of range
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    doc = _accepted(http.post("/v1/jobs", params={"num_points": POINTS}, content=buf.getvalue(), headers=NPZ))
    failed = _wait(http, doc["id"])
    assert failed["state"] == "failed" and failed["exit_code"] == 2, failed
    assert "frame 5" in failed["error"] and failed["result"] is None
    # the child's own message, one line, without server paths or a traceback (items 9, 11, 18)
    assert "\n" not in failed["error"] and "Traceback" not in failed["error"] and str(jobs_dir) not in failed["error"]
    assert failed["error_code"] == "invalid_motion"
    assert _error(http.get(f"/v1/jobs/{doc['id']}/result"), 409)["code"] == "not_done"
    assert http.delete(f"/v1/jobs/{doc['id']}").status_code == 204


def test_scopes_and_openapi(bundle_dir, bundle, motions, tmp_path):
    keys = [ApiKey(name="reader", key="reader-key-1", scopes=["read"]),
            ApiKey(name="writer", key="writer-key-1", scopes=["infer"])]
    with LiveServer(_settings(bundle_dir, tmp_path / "jobs", api_keys=keys), bundles=[bundle]) as s, s.client() as c:
        body = motions["short"].read_bytes()
        reader = {"Authorization": "Bearer reader-key-1"}
        writer = {"Authorization": "Bearer writer-key-1"}
        params = {"num_points": POINTS}
        assert _error(c.post("/v1/jobs", params=params, content=body, headers=NPZ), 401)["field"] == "authorization"
        assert _error(c.get("/v1/jobs"), 401)["code"] == "unauthorized"
        assert _error(c.post("/v1/jobs", params=params, content=body, headers={**NPZ, **reader}), 403)
        doc = _accepted(c.post("/v1/jobs", params=params, content=body, headers={**NPZ, **writer}))
        # an infer-only key reads its own jobs (item 1); a read-only key does not see another key's job
        with httpx.Client(base_url=s.url, headers=writer, timeout=60) as wc:
            done = _wait(wc, doc["id"])
            assert done["state"] == "done" and wc.get(done["result"]).status_code == 200
            assert done["owner"] == "writer"
            assert [j["id"] for j in wc.get("/v1/jobs").json()["jobs"]] == [doc["id"]]
        assert _error(c.get(f"/v1/jobs/{doc['id']}", headers=reader), 404)["field"] == "job_id"
        assert _error(c.get(f"/v1/jobs/{doc['id']}/events", headers=reader), 404)
        assert c.get("/v1/jobs", headers=reader).json()["jobs"] == []
        assert _error(c.delete(f"/v1/jobs/{doc['id']}", headers=reader), 403)
        assert c.delete(f"/v1/jobs/{doc['id']}", headers=writer).status_code == 204
        spec = c.get("/openapi.json").json()
    paths = spec["paths"]
    post = paths["/v1/jobs"]["post"]
    assert set(post["requestBody"]["content"]) == {"application/x-npz", "application/x-npy", "application/octet-stream"}
    assert "Location" in post["responses"]["202"]["headers"]
    assert post["responses"]["202"]["content"]["application/json"]["schema"]["$ref"].endswith("/JobDocument")
    assert {"400", "401", "403", "404", "413", "415", "422", "429"} <= set(post["responses"])
    for p, m in (("/v1/jobs", "get"), ("/v1/jobs/{job_id}", "get"), ("/v1/jobs/{job_id}", "delete"),
                 ("/v1/jobs/{job_id}/events", "get"), ("/v1/jobs/{job_id}/result", "get")):
        assert m in paths[p] and paths[p][m]["security"] == [{"bearer": []}], (p, m)
    assert "text/event-stream" in paths["/v1/jobs/{job_id}/events"]["get"]["responses"]["200"]["content"]
    assert "409" in paths["/v1/jobs/{job_id}/result"]["get"]["responses"]
    assert {"JobDocument", "JobList"} <= set(spec["components"]["schemas"])


def test_jobs_path_imports_no_torch(bundle_dir, motions, tmp_path):
    """Validating and queueing a job (and the job routes) import no torch into the server process."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import sys
        from fastapi.testclient import TestClient
        from closet.service.app import create_app
        from closet.service.settings import Settings
        app = create_app(Settings(bundles=[{str(bundle_dir)!r}], warmup=False, jobs_dir={str(tmp_path / "jobs")!r}))
        with TestClient(app) as c:
            for name in ("short", "npy"):
                body = open({{"short": {str(motions["short"])!r}, "npy": {str(motions["npy"])!r}}}[name], "rb").read()
                r = c.post("/v1/jobs", params={{"num_points": 300, "fps": 30}}, content=body,
                           headers={{"Content-Type": "application/octet-stream"}})
                assert r.status_code in (202, 429), r.text
            assert c.get("/v1/jobs").status_code == 200
        bad = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
        assert not bad, bad[:5]
        print("OK torch-free")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "OK torch-free" in out.stdout, out.stderr[-3000:]


def test_start_kills_a_leftover_child_and_runs_the_job(bundle_dir, bundle, motions, tmp_path):
    """A job left ``running`` by a server that died without its shutdown: its old child (recognised by the job
    id on its command line) is killed, and the job runs again to the same bytes."""
    import shutil
    import subprocess
    import sys
    from dataclasses import asdict

    from closet.service.jobs import JobRecord, new_job_id

    jobs = tmp_path / "jobs"
    job_id = new_job_id()
    d = jobs / job_id
    d.mkdir(parents=True)
    shutil.copy(motions["short"], d / "motion.npz")
    orphan = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", "closet.cli.animate", job_id],
                              start_new_session=True)
    job = JobRecord(id=job_id, outfit=OUTFIT, options={"fps": 30.0, "num_points": POINTS, "formats": ["npz"], "mesh": False,
                                                 "z_up": True},
              input={"kind": "pose", "media_type": "application/x-npz", "file": "motion.npz", "bytes": 0, "sha256": "",
                     "frames": 8, "fps": 30.0}, fps=30.0, frames_total=8, state="running", runs=1, pid=orphan.pid)
    (d / "job.json").write_text(json.dumps(asdict(job)))
    try:
        with LiveServer(_settings(bundle_dir, jobs), bundles=[bundle]) as s, s.client() as c:
            assert orphan.wait(10) == -signal.SIGKILL
            done = _wait(c, job_id)
            assert done["state"] == "done" and done["runs"] == 2, done
            ref = _direct(bundle, motions["short"], tmp_path / "ref")
            assert c.get(done["result"]).content == (ref / "sequence.npz").read_bytes()
    finally:
        if orphan.poll() is None:
            orphan.kill()
