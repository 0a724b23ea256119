# ruff: noqa: F811  (the fixtures imported from test_jobs are parameters of the tests)
"""The jobs API under hostile clients (issue 29): owners, bounded uploads and work, quotas and expiry, damage,
races, limits; each test names the issue's item it guards. Servers are real (``LiveServer``), children real."""

from __future__ import annotations

import asyncio
import errno
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest
from test_jobs import (  # noqa: F401  (fixtures)
    LIMIT,
    NPY,
    NPZ,
    POINTS,
    _accepted,
    _direct,
    _error,
    _job_dirs,
    _post,
    _running_child,
    _settings,
    _wait,
    bundle,
    bundle_dir,
    motions,
)
from test_service_http import OUTFIT, LiveServer

from closet.animation import encode_animated_glb
from closet.service import jobs_child, jobs_upload
from closet.service.jobs import JobRecord, child_env, new_job_id
from closet.service.settings import ApiKey, Settings

KEYS = [ApiKey(name="alice", key="alice-key-1", scopes=["infer", "read"]),
        ApiKey(name="bob", key="bob-key-12", scopes=["infer", "read"]),
        ApiKey(name="root", key="admin-key-1", scopes=["admin"])]
ALICE, BOB, ROOT = ({"Authorization": f"Bearer {k.key.get_secret_value()}"} for k in KEYS)


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _arrays(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _raw_post(url: str, body: bytes, declared: int, headers: str = "") -> socket.socket:
    """A socket that sent a POST /v1/jobs declaring ``declared`` bytes and only ``body`` of them."""
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=20)
    s.sendall(f"POST /v1/jobs?num_points={POINTS} HTTP/1.1\r\nHost: x\r\nContent-Type: application/x-npz\r\n"
              f"Content-Length: {declared}\r\n{headers}\r\n".encode() + body)
    return s


def _response(s: socket.socket) -> tuple[int, dict]:
    data = b""
    while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < 10:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    status = int(head.split()[1])
    return status, json.loads(body[body.index(b"{"):body.rindex(b"}") + 1])


@pytest.fixture
def keyed(bundle_dir, bundle, tmp_path):
    with LiveServer(_settings(bundle_dir, tmp_path / "jobs", api_keys=KEYS, jobs_max_queued=4), bundles=[bundle]) as s:
        yield s


# ---- item 1: owners ----------------------------------------------------------------------------
def test_owners_isolate_jobs_and_admin_sees_all(keyed, motions):
    with keyed.client() as c:
        a = _accepted(_post(c, motions["short"], headers={**NPZ, **ALICE}))
        b = _accepted(_post(c, motions["short"], headers={**NPZ, **BOB}))
        assert _wait(httpx.Client(base_url=keyed.url, headers=ALICE), a["id"])["state"] == "done"
        assert _wait(httpx.Client(base_url=keyed.url, headers=BOB), b["id"])["state"] == "done"
        for path in ("", "/events", "/result", "/result?format=manifest"):
            assert _error(c.get(f"/v1/jobs/{a['id']}{path}", headers=BOB), 404)["field"] == "job_id", path
        assert c.head(f"/v1/jobs/{a['id']}/result", headers=BOB).status_code == 404
        assert _error(c.delete(f"/v1/jobs/{a['id']}", headers=BOB), 404)["field"] == "job_id"
        assert [j["id"] for j in c.get("/v1/jobs", headers=BOB).json()["jobs"]] == [b["id"]]
        assert [j["id"] for j in c.get("/v1/jobs", headers=ALICE).json()["jobs"]] == [a["id"]]
        seen = {j["id"]: j["owner"] for j in c.get("/v1/jobs", headers=ROOT).json()["jobs"]}
        assert seen == {a["id"]: "alice", b["id"]: "bob"}
        assert c.get(f"/v1/jobs/{a['id']}/result", headers=ROOT).status_code == 200
        assert c.delete(f"/v1/jobs/{a['id']}", headers=ROOT).status_code == 204
        assert c.get(f"/v1/jobs/{b['id']}", headers=BOB).status_code == 200


# ---- item 5: quotas ----------------------------------------------------------------------------
def test_per_key_quotas(bundle_dir, bundle, motions, tmp_path):
    s = _settings(bundle_dir, tmp_path / "jobs", api_keys=KEYS, jobs_max_queued=4, jobs_max_queued_per_key=1)
    with LiveServer(s, bundles=[bundle]) as srv, srv.client() as c:
        a = _accepted(_post(c, motions["long"], headers={**NPZ, **ALICE}))
        e = _error(_post(c, motions["short"], headers={**NPZ, **ALICE}), 429)
        assert e["code"] == "quota_exceeded" and int(_post(c, motions["short"], headers={**NPZ, **ALICE})
                                                     .headers["retry-after"]) >= 1
        b = _accepted(_post(c, motions["short"], headers={**NPZ, **BOB}))  # another key is not affected
        for j, h in ((a, ALICE), (b, BOB)):
            c.delete(f"/v1/jobs/{j['id']}", headers=h)
        _accepted(_post(c, motions["short"], headers={**NPZ, **ALICE}))  # a cancelled job frees the slot
    s = _settings(bundle_dir, tmp_path / "jobs2", api_keys=KEYS, jobs_max_bytes_per_key=20_000)
    with LiveServer(s, bundles=[bundle]) as srv, srv.client() as c:
        e = _error(_post(c, motions["short"], headers={**NPZ, **ALICE}), 429)
        assert e["code"] == "quota_exceeded" and e["field"] == "authorization"
        assert _job_dirs(tmp_path / "jobs2") == []


# ---- item 5: expiry ----------------------------------------------------------------------------
def _write_job(jobs: Path, motions, state="done", finished="2001-01-01T00:00:00.000Z", **kw) -> str:
    job_id = new_job_id()
    d = jobs / job_id
    (d / "out").mkdir(parents=True)
    (d / "motion.npz").write_bytes(motions["short"].read_bytes())
    (d / "out" / "sequence.npz").write_bytes(b"x" * 100)
    job = JobRecord(id=job_id, outfit=OUTFIT, options={"fps": 30.0, "num_points": POINTS, "formats": ["npz"], "mesh": False,
                                                 "z_up": True, "up": None, "floor": False, "labels": False},
              input={"kind": "pose", "media_type": "application/x-npz", "file": "motion.npz", "bytes": 10,
                     "sha256": "", "frames": 8, "fps": 30.0}, fps=30.0, frames_total=8, state=state,
              created=kw.pop("created", "2001-01-01T00:00:00.000Z"), finished=finished, **kw)
    from dataclasses import asdict

    (d / "job.json").write_text(json.dumps(asdict(job)))
    return job_id


def test_finished_jobs_expire_with_their_files(bundle_dir, bundle, motions, tmp_path):
    jobs = tmp_path / "jobs"
    old = _write_job(jobs, motions)  # finished in 2001: expired at start-up
    with LiveServer(_settings(bundle_dir, jobs, jobs_expire_s=0.3), bundles=[bundle]) as s, s.client() as c:
        assert not (jobs / old).exists() and _error(c.get(f"/v1/jobs/{old}"), 404)
        doc = _wait(c, _accepted(_post(c, motions["short"]))["id"])
        assert doc["state"] == "done" and doc["disk_bytes"] > 0
        t0 = time.time()
        while (jobs / doc["id"]).exists() and time.time() - t0 < 30:  # the sweep runs every jobs_expire_s / 4
            time.sleep(0.05)
        assert not (jobs / doc["id"]).exists() and c.get(f"/v1/jobs/{doc['id']}").status_code == 404


# ---- item 2: stalled and trickling uploads ------------------------------------------------------
def test_stalled_and_slow_uploads_time_out_and_free_their_slot(bundle_dir, bundle, motions, tmp_path):
    s = _settings(bundle_dir, tmp_path / "jobs", jobs_upload_timeout_s=0.5, jobs_upload_min_rate=10_000)
    with LiveServer(s, bundles=[bundle]) as srv, srv.client() as c:
        stalled = _raw_post(srv.url, b"PK\x03\x04", 100_000)
        t0 = time.time()
        while srv.state.jobs.queued_count() + sum(srv.state.jobs._uploads.values()) == 0 and time.time() - t0 < 10:
            time.sleep(0.01)
        other = _accepted(_post(c, motions["short"]))  # a stalled upload holds no queue slot
        assert _wait(c, other["id"])["state"] == "done"
        status, body = _response(stalled)
        assert status == 408 and body["error"]["code"] == "upload_timeout" and body["error"]["field"] == "body"
        trickle = _raw_post(srv.url, b"PK", 100_000)
        try:
            for _ in range(40):  # 1 byte every 50 ms: far below 10,000 bytes/s
                trickle.sendall(b"\0")
                time.sleep(0.05)
        except OSError:
            pass  # the server closed the connection
        status, body = _response(trickle)
        assert status == 408 and body["error"]["code"] == "upload_timeout"
        doc = _accepted(_post(c, motions["short"]))  # the slots are free again
        assert _wait(c, doc["id"])["state"] == "done"
        assert _job_dirs(tmp_path / "jobs") == sorted([doc["id"], other["id"]])


# ---- items 3, 6, 7, 14: uploads checked from their headers, refused with 4xx -------------------------
def test_frame_count_from_headers_refuses_broadcast_and_ambiguous_rates(keyed, bundle, motions):
    a = _arrays(motions["short"])
    with keyed.client(headers=ALICE) as c:
        def post(body, **params):
            return c.post("/v1/jobs", params={"num_points": POINTS, **params}, content=body, headers=NPZ)

        e = _error(post(_npz(**{**a, "poses": a["poses"][:1], "trans": np.zeros((40, 3))})), 422)
        assert e["field"].startswith("body.") and "frame count" in e["message"]
        e = _error(post(_npz(**{**a, "mocap_frame_rate": np.float64(30.0)})), 422)  # two rates
        assert e["field"] == "fps"
        big_rate = {**a, "mocap_framerate": np.full(600, 30.0)}  # a rate member over 4 KB
        assert _error(post(_npz(**big_rate)), 422)["field"] == "fps"
        v = np.load(motions["npy"])
        e = _error(post(_npz(vertices=v[:2], fps=np.float64(1.0)), fps=60), 422)  # 2 frames at 1 fps -> 61 frames
        assert e["code"] == "too_many_frames"


def test_validation_never_resamples(bundle, motions, tmp_path, monkeypatch):
    """Validation memory follows the upload, not the output frame count: nothing is resampled (item 3)."""
    from closet.animation import motion as animation
    from closet.model.body import sequence

    def boom(*a, **k):
        raise AssertionError("resampled during validation")

    monkeypatch.setattr(animation, "lerp_frames", boom)
    monkeypatch.setattr(sequence, "resample", boom)
    s = Settings(jobs_dir=tmp_path, warmup=False, jobs_max_frames=200)
    opts = {"fps": 90.0, "num_points": POINTS, "z_up": True}
    got = jobs_upload.validate(motions["vnpz"], "npz", bundle, opts, s)  # 4 frames at 30 fps -> 10 at 90
    assert (got.kind, got.frames_total, got.fps) == ("vertices", 10, 90.0)
    got = jobs_upload.validate(motions["long"], "npz", bundle, opts, s)  # 40 frames -> 118
    assert got.frames_total == 118
    s = Settings(jobs_dir=tmp_path, warmup=False, jobs_max_frames=50)
    with pytest.raises(jobs_upload.ApiError) as e:
        jobs_upload.validate(motions["long"], "npz", bundle, opts, s)
    assert e.value.code == "too_many_frames"


@pytest.mark.parametrize("case", ["rate_5e-324", "vfps_neg", "vfps_tiny", "vfps_nan", "vfps_inf", "fps_member_text",
                                  "query_fps_tiny", "bad_crc", "bad_deflate", "many_members"])
def test_bad_rates_and_corrupt_archives_are_4xx(srv_open, motions, case):
    a = _arrays(motions["short"])
    v = np.load(motions["npy"])
    params = {}
    if case == "rate_5e-324":
        body = _npz(**{**a, "mocap_framerate": np.float64(5e-324)})
    elif case.startswith("vfps_"):
        rate = {"neg": -30.0, "tiny": 5e-324, "nan": np.nan, "inf": np.inf}[case[5:]]
        body, params = _npz(vertices=v, fps=np.float64(rate)), {"fps": 0}
    elif case == "fps_member_text":
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr("vertices.npy", motions["npy"].read_bytes())
            zf.writestr("fps", b"nan")
        body = buf.getvalue()
    elif case == "query_fps_tiny":
        body, params = motions["short"].read_bytes(), {"fps": 1e-300}
    elif case == "bad_crc":
        long = _arrays(motions["long"])
        body = bytearray(_npz(**long))
        at = bytes(body).index(b"poses.npy") + 400  # inside the 52 KB poses member's data
        body[at] ^= 0xFF
        body = bytes(body)
    elif case == "bad_deflate":
        buf = io.BytesIO()
        np.savez_compressed(buf, **_arrays(motions["long"]))
        body = bytearray(buf.getvalue())
        at = bytes(body).index(b"poses.npy") + 300
        body[at:at + 40] = b"\xff" * 40
        body = bytes(body)
    else:
        body = _npz(**a, **{f"extra{i}": np.zeros(1) for i in range(300)})
    with srv_open.client() as c:
        r = c.post("/v1/jobs", params={"num_points": POINTS, **params}, content=body, headers=NPZ)
    assert r.status_code in (400, 422), (case, r.status_code, r.text)
    err = _error(r, r.status_code)
    assert err["code"] and err["field"]
    if case == "many_members":
        assert err["code"] == "too_many_members"
    if case.startswith(("rate", "vfps", "query")):
        assert err["field"] == "fps", err


@pytest.fixture(scope="module")
def srv_open(bundle_dir, bundle, tmp_path_factory):
    with LiveServer(_settings(bundle_dir, tmp_path_factory.mktemp("jobs"), jobs_max_queued=8), bundles=[bundle]) as s:
        yield s


# ---- item 4: bounded work, linear outputs ---------------------------------------------------------
def test_job_work_is_bounded_and_outputs_are_linear(srv_open, bundle_dir, bundle, motions, tmp_path):
    s = _settings(bundle_dir, tmp_path / "jobs", jobs_max_points=8 * POINTS - 1)
    with LiveServer(s, bundles=[bundle]) as srv, srv.client() as c:
        e = _error(_post(c, motions["short"]), 422)  # 8 frames x 300 points > the bound
        assert e["code"] == "job_too_large" and e["field"] == "num_points"
        doc = _wait(c, _accepted(_post(c, motions["short"], num_points=POINTS // 2))["id"])
        assert doc["state"] == "done"
        assert not (tmp_path / "jobs" / doc["id"] / "out" / "frames").exists()  # no frame files kept when done
    sizes = [len(encode_animated_glb(np.zeros((T, 1, 3), np.float32), np.zeros((T, 1, 3), np.float32), 30.0))
             for T in (100, 200, 400)]
    assert abs((sizes[2] - sizes[1]) - 2 * (sizes[1] - sizes[0])) < 0.01 * sizes[2]  # linear in frames


# ---- items 8, 13, 19: downloads --------------------------------------------------------------------
def test_range_head_and_download_racing_delete(srv_open, motions):
    with srv_open.client() as c:
        doc = _wait(c, _accepted(_post(c, motions["short"], format="npz,ply"))["id"])
        url = doc["result"]
        full = c.get(url).content
        h = c.head(url)
        assert h.status_code == 200 and int(h.headers["content-length"]) == len(full) and h.content == b""
        r = c.get(url, headers={"Range": "bytes=10-19"})
        assert r.status_code == 206 and r.content == full[10:20]
        assert r.headers["content-range"] == f"bytes 10-19/{len(full)}"
        assert c.get(url, headers={"Range": "bytes=-5"}).content == full[-5:]
        e = _error(c.get(url, headers={"Range": "bytes=abc"}), 400)
        assert e["code"] == "invalid_range" and e["field"] == "range"
        e = _error(c.get(url, headers={"Range": f"bytes={len(full) + 10}-"}), 416)
        assert e["code"] == "range_not_satisfiable"
        # a download opened before a DELETE completes; after it, 404 before any byte
        runner = srv_open.state.jobs
        job = runner.get(doc["id"])
        dl = asyncio.run(_open(runner, job, "ply"))
        assert c.delete(f"/v1/jobs/{doc['id']}").status_code == 204
        blob = dl.fh.read()
        dl.fh.close()
        assert len(blob) == dl.size > 0 and zipfile.ZipFile(io.BytesIO(blob)).testzip() is None
        for f in ("npz", "ply"):
            assert _error(c.get(url, params={"format": f}), 404)["field"] == "job_id"


async def _open(runner, job, fmt):
    return await asyncio.to_thread(runner.store.open_output, job, fmt, {})


# ---- item 9: disk full -----------------------------------------------------------------------------
def test_disk_full_gives_507_and_a_short_error(srv_open, motions, tmp_path, monkeypatch):
    def full(fh, h, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    before = _job_dirs(srv_open.state.jobs.root)
    with monkeypatch.context() as m, srv_open.client() as c:
        m.setattr(jobs_upload, "_write", full)
        e = _error(_post(c, motions["short"]), 507)
        assert e["code"] == "insufficient_storage"
    assert _job_dirs(srv_open.state.jobs.root) == before
    assert not any((srv_open.state.jobs.root / ".incoming").iterdir())
    # the child: a full disk mid-run leaves no temporary file and stores a short error
    out = tmp_path / "job" / "out"
    out.mkdir(parents=True)

    def animate(b, m, out_, opts, progress=None):
        (out_ / ".sequence.npz.123.tmp").write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    import closet.animation as animation

    monkeypatch.setattr(animation, "animate", animate)
    spec = {"out": str(out), "bundle": str(srv_open.state.outfits[OUTFIT].bundle.path), "threads": 1,
            "motion": str(motions["short"]), "fps": 30.0, "z_up": True, "max_frames": 50, "max_fit_residual_m": 0.003,
            "options": {"num_points": POINTS, "formats": ["npz"], "mesh": False}}
    assert jobs_child.run(spec) == 2
    err = json.loads((out.parent / jobs_child.ERROR_FILE).read_text())
    assert err["code"] == "insufficient_storage" and len(err["message"]) < 200 and str(tmp_path) not in err["message"]
    assert not list(out.rglob(".*.tmp"))


# ---- item 10: pagination ---------------------------------------------------------------------------
def test_list_is_paginated_with_a_cursor(bundle_dir, bundle, motions, tmp_path):
    jobs = tmp_path / "jobs"
    ids = [_write_job(jobs, motions, finished="2999-01-01T00:00:00.000Z", created=f"2020-01-01T00:00:{i:02d}.000Z")
           for i in range(25)]
    with LiveServer(_settings(bundle_dir, jobs), bundles=[bundle]) as s, s.client() as c:
        got, cursor, pages = [], None, 0
        while True:
            r = c.get("/v1/jobs", params={"limit": 10, **({"cursor": cursor} if cursor else {})}).json()
            got += [j["id"] for j in r["jobs"]]
            pages += 1
            cursor = r["next"]
            if cursor is None:
                break
        assert got == ids and pages == 3
        first = c.get("/v1/jobs", params={"limit": 10}).json()
        c.delete(f"/v1/jobs/{first['jobs'][-1]['id']}")  # a cursor stays valid when its job is deleted
        assert [j["id"] for j in c.get("/v1/jobs", params={"limit": 5, "cursor": first["next"]}).json()["jobs"]] == \
            ids[10:15]
        assert _error(c.get("/v1/jobs", params={"limit": 5000}), 422)["field"] == "limit"
        assert _error(c.get("/v1/jobs", params={"cursor": "nonsense"}), 400)["code"] == "invalid_cursor"


# ---- item 11: damage -------------------------------------------------------------------------------
def test_damaged_records_missing_files_and_truncated_results(bundle_dir, bundle, motions, tmp_path):
    jobs = tmp_path / "jobs"
    bad = jobs / new_job_id()
    bad.mkdir(parents=True)
    (bad / "job.json").write_text("{not json")
    with LiveServer(_settings(bundle_dir, jobs), bundles=[bundle]) as s, s.client() as c:
        doc = c.get(f"/v1/jobs/{bad.name}").json()
        assert doc["state"] == "failed" and doc["error_code"] == "damaged_record"
        assert bad.name in [j["id"] for j in c.get("/v1/jobs").json()["jobs"]]
        assert c.delete(f"/v1/jobs/{bad.name}").status_code == 204 and not bad.exists()
        # a job whose upload vanished: a short error without the server's paths
        a = _accepted(_post(c, motions["long"]))
        proc = _running_child(s, jobs, a["id"])
        (jobs / a["id"] / "motion.npz").unlink()
        proc.kill()
        proc.wait()
        failed = _wait(c, a["id"])
        assert failed["state"] == "failed" and str(jobs) not in failed["error"] and "\n" not in failed["error"]
        # a truncated result is not served: the job computes it again, to the same bytes
        d = _wait(c, _accepted(_post(c, motions["short"]))["id"])
        seq = jobs / d["id"] / "out" / "sequence.npz"
        good = c.get(d["result"]).content
        seq.write_bytes(good[: len(good) // 2])
        assert _error(c.get(d["result"]), 409)["code"] == "result_damaged"
        again = _wait(c, d["id"])
        assert again["state"] == "done" and c.get(d["result"]).content == good
        ref = _direct(bundle, motions["short"], tmp_path / "ref")
        assert good == (ref / "sequence.npz").read_bytes()


# ---- item 12: a second server on the same folder ---------------------------------------------------
def test_second_server_on_the_same_folder_answers_503(srv_open, bundle_dir, bundle, motions):
    with srv_open.client() as c:
        doc = _accepted(_post(c, motions["short"]))
    with LiveServer(_settings(bundle_dir, srv_open.state.jobs.root), bundles=[bundle]) as s2, s2.client() as c2:
        for r in (c2.get("/v1/jobs"), c2.get(f"/v1/jobs/{doc['id']}"), c2.get(f"/v1/jobs/{doc['id']}/result"),
                  c2.get(f"/v1/jobs/{doc['id']}/events"), c2.delete(f"/v1/jobs/{doc['id']}"),
                  _post(c2, motions["short"])):
            assert _error(r, 503)["code"] == "unavailable"
    with srv_open.client() as c:
        assert c.get(f"/v1/jobs/{doc['id']}").status_code == 200


# ---- item 15: the child's environment ----------------------------------------------------------------
def test_child_environment_has_no_api_keys(srv_open, motions, monkeypatch):
    env = child_env({"CLOSET_API_KEYS": "secret-key-1", "PATH": "/bin", "PYTHONPATH": "/x", "AWS_SECRET": "y"})
    assert env == {"PATH": "/bin", "PYTHONPATH": "/x"}
    monkeypatch.setenv("CLOSET_API_KEYS", "secret-key-1")
    with srv_open.client() as c:
        doc = _accepted(_post(c, motions["long"]))
        proc = _running_child(srv_open, srv_open.state.jobs.root, doc["id"])
        try:
            environ = Path(f"/proc/{proc.pid}/environ").read_bytes()
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        assert b"CLOSET_API_KEYS" not in environ and b"secret-key-1" not in environ
        c.delete(f"/v1/jobs/{doc['id']}")


# ---- item 19: the child dies with its server --------------------------------------------------------
def test_child_dies_with_its_parent(tmp_path):
    code = ("import os, subprocess, sys, time\n"
            "p = subprocess.Popen([sys.executable, '-c', 'import os, sys, time\\n"
            "from closet.service.jobs_child import die_with_parent\\n"
            "die_with_parent(int(sys.argv[1]))\\nprint(os.getpid(), flush=True)\\ntime.sleep(60)', str(os.getpid())],"
            " stdout=subprocess.PIPE)\n"
            "print(p.stdout.readline().decode().strip(), flush=True)\ntime.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    child = int(parent.stdout.readline())
    assert Path(f"/proc/{child}").exists()
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    t0 = time.time()
    while Path(f"/proc/{child}").exists() and time.time() - t0 < 20:
        time.sleep(0.01)
    assert not Path(f"/proc/{child}").exists()


# ---- item 18: a relative bundle path -----------------------------------------------------------------
def test_relative_bundle_path_runs(bundle_dir, motions, tmp_path, monkeypatch):
    from closet.export.bundle import load_bundle

    monkeypatch.chdir(Path(bundle_dir).parent)
    rel = load_bundle(Path(bundle_dir).name)
    assert not Path(rel.path).is_absolute()
    with LiveServer(_settings(bundle_dir, tmp_path / "jobs"), bundles=[rel]) as s, s.client() as c:
        done = _wait(c, _accepted(_post(c, motions["short"]))["id"])
        assert done["state"] == "done", done


# ---- metrics and Last-Event-ID ---------------------------------------------------------------------
def test_job_metrics_and_last_event_id_replay(srv_open, motions):
    with srv_open.client() as c:
        doc = _wait(c, _accepted(_post(c, motions["short"]))["id"])
        text = c.get("/metrics").text
        assert 'closet_jobs{state="done"}' in text and "closet_jobs_disk_bytes" in text
        assert "closet_jobs_frames_per_second" in text and "closet_jobs_frames_computed" in text
        done_count = float(next(ln.split()[-1] for ln in text.splitlines() if ln.startswith('closet_jobs{state="done"}')))
        assert done_count >= 1

        def events(headers=None):
            out = []
            with c.stream("GET", f"/v1/jobs/{doc['id']}/events", headers=headers or {}) as r:
                ev = {}
                for line in r.iter_lines():
                    if not line:
                        if "event" in ev:
                            out.append(ev)
                        ev = {}
                    elif not line.startswith(":"):
                        k, _, v = line.partition(": ")
                        ev[k] = v
            return out

        first = events()
        assert [e["event"] for e in first] == ["progress", "done"] and all(e["id"] for e in first)
        after_progress = events({"Last-Event-ID": first[0]["id"]})
        assert [e["event"] for e in after_progress] == ["done"] and after_progress[0]["id"] == first[1]["id"]
        assert events({"Last-Event-ID": first[1]["id"]}) == []
        assert [e["event"] for e in events({"Last-Event-ID": "garbage"})] == ["progress", "done"]


# ---- item 17: no server paths in outfit metadata -----------------------------------------------------
def test_outfit_metadata_has_no_paths(srv_open):
    with srv_open.client() as c:
        text = c.get(f"/v1/outfits/{OUTFIT}").text
    assert "data_root" not in text and str(Path.home()) not in text and "/tmp/" not in text


# ---- item 16: closet animate's input checks ----------------------------------------------------------
@pytest.mark.parametrize("case", ["rate_tiny", "vfps_nan", "bad_crc", "fps_nan", "out_unwritable"])
def test_cli_animate_bad_inputs_exit_2(bundle_dir, motions, tmp_path, case):
    a = _arrays(motions["short"])
    src, args = tmp_path / "m.npz", []
    if case == "rate_tiny":
        src.write_bytes(_npz(**{**a, "mocap_framerate": np.float64(5e-324)}))
    elif case == "vfps_nan":
        src.write_bytes(_npz(vertices=np.load(motions["npy"]), fps=np.float64(np.nan)))
        args = ["--fps", "0"]
    elif case == "bad_crc":
        body = bytearray(_npz(**_arrays(motions["long"])))
        body[bytes(body).index(b"poses.npy") + 400] ^= 0xFF
        src.write_bytes(bytes(body))
    elif case == "fps_nan":
        src.write_bytes(motions["short"].read_bytes())
        args = ["--fps", "nan"]
    else:
        src.write_bytes(motions["short"].read_bytes())
    out = Path("/proc/closet-no-such-dir/out") if case == "out_unwritable" else tmp_path / "out"  # even root fails
    r = subprocess.run([sys.executable, "-m", "closet.cli.animate", str(src), "--out", str(out), "--bundle",
                        str(bundle_dir), "--num-points", "50", "--no-progress", *args],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, (case, r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
