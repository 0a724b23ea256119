# ruff: noqa: F811  (the fixtures imported from test_jobs are parameters of the tests)
"""The jobs API on a Ray cluster (``jobs_executor = "ray"``, issue 34): a real multi-process Ray cluster on this
machine (a head node of no CPUs and a worker node, each started by ``ray start``), real servers and children.
Results are compared byte for byte with a direct run of the *local* executor (:func:`closet.animation.animate`
in this process, no Ray); cancelling is checked on the cluster's own processes; a server killed with SIGKILL
is replaced by another that finishes the job from the frames on disk."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from server_process import free_port, wait_ready
from test_jobs import (  # noqa: F401  (fixtures)
    MAX_FRAMES,
    NPZ,
    _accepted,
    _direct,
    _post,
    _settings,
    _wait,
    bundle,
    bundle_dir,
    motions,
)
from test_service_http import LiveServer
from typer.testing import CliRunner

from closet.animation.run import RAY_BUNDLE_CACHE
from closet.model import extras
from closet.service.jobs_child import ERROR_FILE, connect_ray
from closet.service.jobs_ray import LocalRayCluster, ray_env
from closet.service.settings import Settings

#: waits for Ray: a Ray job's first frame waits for the worker processes to start and load the bundle, which
#: takes tens of seconds on a loaded 2-core machine
SLOW = 300.0


def _gone(pids: list[int]) -> bool:
    return not any(Path(f"/proc/{p}").exists() and not Path(f"/proc/{p}/stat").read_text().split(") ", 1)[1].startswith("Z")
                   for p in pids)


def _until(predicate, timeout: float = SLOW, what: str = "condition", every: float = 0.05):
    t0 = time.time()
    while time.time() - t0 < timeout:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"{what} not reached in {timeout:g} s")


def _as_upload(path: Path, tmp_path: Path) -> Path:
    """A copy of a motion under the name a job stores its upload as (``sequence.json`` names the motion)."""
    d = tmp_path / "upload"
    d.mkdir(exist_ok=True)
    (d / "motion.npz").write_bytes(path.read_bytes())
    return d / "motion.npz"


@pytest.fixture(scope="module")
def cluster():
    """A head (0 CPUs) and one worker node of 2 CPUs, started for this module and stopped after it."""
    pytest.importorskip("ray")
    with LocalRayCluster(nodes=1, cpus=2) as c:
        yield c
    assert c.root is None  # stopped: its folder removed


@pytest.fixture(scope="module")
def ray_srv(bundle_dir, bundle, cluster, tmp_path_factory):
    """A server whose jobs run on the cluster; its children find the cluster's token through ``RAY_*``."""
    with pytest.MonkeyPatch.context() as mp:
        for k, v in cluster.driver_env().items():
            mp.setenv(k, v)
        s = _settings(bundle_dir, tmp_path_factory.mktemp("rayjobs"), jobs_executor="ray",
                      jobs_ray_address=cluster.address, jobs_max_queued=4)
        with LiveServer(s, bundles=[bundle]) as srv:
            yield srv


# ---- settings, environment, the extra ----------------------------------------------------------------
def test_ray_executor_needs_an_address_and_the_child_gets_ray_variables():
    with pytest.raises(ValueError, match="jobs_ray_address"):
        Settings(jobs_executor="ray")
    assert Settings(jobs_executor="ray", jobs_ray_address="auto").jobs_ray_workers == 0
    env = {"PATH": "/bin", "RAY_AUTH_TOKEN_PATH": "/t", "CLOSET_API_KEYS": "k", "XRAY_X": "1"}
    assert ray_env(env) == {"RAY_AUTH_TOKEN_PATH": "/t"}
    from closet.service.jobs_child import child_env

    assert child_env(env) == {"PATH": "/bin"}
    assert child_env(env, ray=True) == {"PATH": "/bin", "RAY_AUTH_TOKEN_PATH": "/t"}


def test_serve_refuses_the_ray_executor_without_the_extra_before_any_work(monkeypatch, tmp_path):
    from closet.cli.main import app

    real = extras.importlib.util.find_spec
    monkeypatch.setattr(extras.importlib.util, "find_spec", lambda m: None if m == "ray" else real(m))
    res = CliRunner().invoke(app, ["serve", "--jobs-executor", "ray", "--ray-address", "127.0.0.1:1",
                                   "--jobs-dir", str(tmp_path / "jobs"), "--bundle", str(tmp_path / "no-bundle")])
    assert res.exit_code == 2, res.output
    assert "needs the 'ray' extra" in res.output and "pip install -e '.[ray]'" in res.output
    assert list(tmp_path.iterdir()) == []  # nothing created, no bundle looked for


def test_a_child_that_dies_while_connecting_leaves_a_coded_error(monkeypatch, tmp_path):
    """``ray.init`` ends the process when it gives up on a cluster: the error is on disk before it tries."""
    import closet.animation.run as run

    seen = {}

    def dies(address):
        seen.update(json.loads((tmp_path / ERROR_FILE).read_text()), address=address)
        raise SystemExit(1)

    monkeypatch.setattr(run, "ray_connect", dies)
    with pytest.raises(SystemExit):
        connect_ray("10.0.0.1:6379", tmp_path / ERROR_FILE)
    assert seen["code"] == "executor_unavailable" and seen["field"] == "jobs_ray_address"
    assert "10.0.0.1:6379" in seen["message"] and seen["address"] == "10.0.0.1:6379"
    assert json.loads((tmp_path / ERROR_FILE).read_text())["code"] == "executor_unavailable"


def test_unreachable_cluster_fails_the_job_with_a_coded_error_and_the_server_serves_on(bundle_dir, bundle, motions,
                                                                                       tmp_path):
    pytest.importorskip("ray")
    address = f"127.0.0.1:{free_port()}"  # nothing listens there
    s = _settings(bundle_dir, tmp_path / "jobs", jobs_executor="ray", jobs_ray_address=address, jobs_max_queued=4)
    with LiveServer(s, bundles=[bundle]) as srv, srv.client() as c:
        for _ in range(2):  # the second job fails the same way: nothing in the server was left broken
            doc = _wait(c, _accepted(_post(c, motions["short"]))["id"], timeout=SLOW)
            assert doc["state"] == "failed" and doc["executor"] == "ray", doc
            assert doc["error_code"] == "executor_unavailable" and doc["error_field"] == "jobs_ray_address"
            assert address in doc["error"] and doc["exit_code"] == 2
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        assert len(c.get("/v1/jobs").json()["jobs"]) == 2


# ---- on the cluster ----------------------------------------------------------------------------------
def test_ray_job_is_byte_identical_to_the_local_executor(ray_srv, cluster, bundle, motions, tmp_path):
    with ray_srv.client() as c:
        doc = _accepted(_post(c, motions["long"], format="npz,pc2,glb,ply"))
        seen = []
        with c.stream("GET", f"/v1/jobs/{doc['id']}/events", timeout=SLOW) as r:  # the job's progress, as reported
            for line in r.iter_lines():
                if line.startswith("data: "):
                    seen.append(json.loads(line[6:]))
        done = seen[-1]
        assert done["state"] == "done" and done["executor"] == "ray" and done["runs"] == 1, done
        frames = [d["frames_done"] for d in seen]
        assert frames == sorted(frames) and frames[-1] == 40 and done["stats"]["frames_this_run"] == 40
        ref = _direct(bundle, _as_upload(motions["long"], tmp_path), tmp_path / "local",
                      formats=("npz", "pc2", "glb", "ply"))
        for fmt, name in (("npz", "sequence.npz"), ("pc2", "sequence.pc2"), ("pc2_base", "sequence_base.ply"),
                          ("glb", "sequence.glb"), ("manifest", "sequence.json")):
            assert c.get(done["results"][fmt]).content == (ref / name).read_bytes(), fmt
        import io
        import zipfile

        with zipfile.ZipFile(io.BytesIO(c.get(done["results"]["ply"]).content)) as z:
            assert sorted(z.namelist()) == [f"ply/{p.name}" for p in sorted((ref / "ply").iterdir())]
            for p in sorted((ref / "ply").iterdir()):
                assert z.read(f"ply/{p.name}") == p.read_bytes()
    # the frames were computed on the worker node: only its Ray workers unpack the bundle into the node's cache
    cache = cluster.root / "tmp" / RAY_BUNDLE_CACHE
    assert [p.name for p in cache.iterdir() if not p.name.startswith(".")] and all(
        (p / "manifest.json").read_bytes() == (Path(bundle.path) / "manifest.json").read_bytes()
        for p in cache.iterdir() if not p.name.startswith("."))


def test_a_failed_frame_fails_the_ray_job_as_the_local_executor_fails(ray_srv, bundle, motions, tmp_path):
    """A frame whose body is out of range (validation reads only the headers and frame 0): the job fails with
    the frame's own code and message, those of the local executor's error for the same motion."""
    import io

    import numpy as np

    from closet.animation import AnimationError
    from closet.service.jobs_child import one_line

    with np.load(motions["long"]) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["trans"] = arrays["trans"].copy()
    arrays["trans"][25] = [0.0, 0.0, 5000.0]  # 5 km: frame 25's body is out of range
    (tmp_path / "in").mkdir()
    np.savez(tmp_path / "in" / "motion.npz", **arrays)  # the job's own file name (the message names the motion)
    with ray_srv.client() as c:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        doc = _accepted(c.post("/v1/jobs", params={"num_points": 300}, content=buf.getvalue(), headers=NPZ))
        failed = _wait(c, doc["id"], timeout=SLOW)
    with pytest.raises(AnimationError) as local:
        _direct(bundle, tmp_path / "in" / "motion.npz", tmp_path / "local")
    assert failed["state"] == "failed" and failed["executor"] == "ray" and failed["exit_code"] == 2, failed
    assert "frame 25" in failed["error"]
    assert (failed["error_code"], failed["error_field"]) == (local.value.code, local.value.field)
    assert failed["error"] == one_line(str(local.value))


def test_cancel_stops_the_ray_tasks(ray_srv, cluster, motions):
    """Cancelled with tasks in flight: the job's Ray worker processes are frozen (SIGSTOP) mid-frame, so that
    none can finish before the cancel; once it is answered they are let go (SIGCONT) and must end, and the job
    keeps only its record (no frame of theirs was written)."""
    runner = ray_srv.state.jobs
    with ray_srv.client() as c:
        doc = _accepted(_post(c, motions["long"]))
        job_id = doc["id"]
        frames = runner.out_dir(job_id) / "frames"
        _until(lambda: frames.is_dir() and any(frames.glob("[0-9]*.npz")), what="a first frame", every=0.005)
        workers = cluster.worker_pids()
        try:
            for p in workers:
                os.kill(p, signal.SIGSTOP)
            assert workers, "no Ray worker process runs the job's tasks"
            _until(lambda: runner.jobs[job_id].frames_done >= 1, what="the first frame reported")
            proc = runner.running[job_id].proc
            running = c.get(f"/v1/jobs/{job_id}").json()
            on_disk = len(list(frames.glob("[0-9]*.npz")))
            assert running["state"] == "running" and 1 <= running["frames_done"] <= on_disk < 40, running
            r = c.delete(f"/v1/jobs/{job_id}")
            assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
            assert proc.poll() is not None  # the driver has exited
        finally:
            for p in workers:
                try:
                    os.kill(p, signal.SIGCONT)
                except ProcessLookupError:
                    pass
        _until(lambda: _gone(workers), what="the job's Ray workers to end")
        assert [p.name for p in runner.job_dir(job_id).iterdir()] == ["job.json"]
        # the cluster's CPUs are free again: the next job runs to the end
        assert _wait(c, _accepted(_post(c, motions["short"]))["id"], timeout=SLOW)["state"] == "done"


def _serve(bundle_dir: Path, jobs: Path, cluster: LocalRayCluster, log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, **cluster.driver_env()}
    cmd = [sys.executable, "-m", "closet.cli.main", "serve", "--port", str(port), "--bundle", str(bundle_dir),
           "--no-warmup", "--jobs-dir", str(jobs), "--jobs-max-frames", str(MAX_FRAMES), "--jobs-executor", "ray",
           "--ray-address", cluster.address, "--log-level", "warning"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=open(log, "ab"))
    url = f"http://127.0.0.1:{port}"
    wait_ready(url, proc, timeout=SLOW)
    return proc, url


def test_server_killed_mid_job_resumes_on_the_cluster_byte_identical(bundle_dir, bundle, cluster, motions, tmp_path):
    jobs = tmp_path / "jobs"
    s1, url = _serve(bundle_dir, jobs, cluster, tmp_path / "server.log")
    try:
        with httpx.Client(base_url=url, timeout=60) as c:
            doc = _accepted(_post(c, motions["long"], format="npz,glb"))
            job_id = doc["id"]
        frames = jobs / job_id / "out" / "frames"
        _until(lambda: frames.is_dir() and len(list(frames.glob("[0-9]*.npz"))) >= 2, what="two frames", every=0.005)
        child = json.loads((jobs / job_id / "job.json").read_text())["pid"]
        os.killpg(child, signal.SIGSTOP)  # the driver writes no more frames from here on
        s1.send_signal(signal.SIGKILL)
        s1.wait()
        _until(lambda: _gone([child]), timeout=60, what="the child to die with its server")
    finally:
        if s1.poll() is None:
            s1.kill()
    on_disk = json.loads((jobs / job_id / "job.json").read_text())
    written = len(list((jobs / job_id / "out" / "frames").glob("[0-9]*.npz")))
    assert on_disk["state"] == "running" and 2 <= written < 40  # killed: no shutdown put it back in the queue
    s2, url = _serve(bundle_dir, jobs, cluster, tmp_path / "server.log")
    try:
        with httpx.Client(base_url=url, timeout=60) as c:
            done = _wait(c, job_id, timeout=SLOW)
            assert done["state"] == "done" and done["runs"] == 2 and done["executor"] == "ray", done
            assert done["stats"]["frames_this_run"] == 40 - written  # the second run did only the rest
            ref = _direct(bundle, _as_upload(motions["long"], tmp_path), tmp_path / "local", formats=("npz", "glb"))
            assert c.get(done["results"]["npz"]).content == (ref / "sequence.npz").read_bytes()
            assert c.get(done["results"]["glb"]).content == (ref / "sequence.glb").read_bytes()
    finally:
        s2.send_signal(signal.SIGTERM)
        try:
            s2.wait(60)
        except subprocess.TimeoutExpired:
            s2.kill()
