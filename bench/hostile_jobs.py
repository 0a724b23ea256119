# ruff: noqa: E402  (a script: it parses its flags before importing the service)
"""A hostile-client run against the jobs API (issue 29): several API keys, idle and amplifying uploads,
cross-key access, delete/download races, a SIGKILL of the server mid-job and a second server on the same
jobs folder. Starts real `closet serve` processes on free ports and prints a JSON report: the 5xx count
(expected 0), the statuses per attack and the server's memory high-water mark.

    python bench/hostile_jobs.py [--out DIR]
"""

import argparse
import tempfile

_ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
_ap.add_argument("--out", default=None, help="working folder (jobs, server log); default: a temporary folder")
_args = _ap.parse_args()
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

REPO = Path(__file__).resolve().parents[1]
ROOT = Path(_args.out or tempfile.mkdtemp(prefix="closet-hostile-"))
ROOT.mkdir(parents=True, exist_ok=True)
JOBS = ROOT / "jobs"
import shutil

shutil.rmtree(JOBS, ignore_errors=True)
import socket as _s

_k = _s.socket()
_k.bind(("127.0.0.1", 0))
PORT = _k.getsockname()[1]
_k.close()
_k = _s.socket()
_k.bind(("127.0.0.1", 0))
PORT2 = _k.getsockname()[1]
_k.close()
URL = f"http://127.0.0.1:{PORT}"
KEYS = "alice-key-1:infer+read,bobby-key-1:infer+read,admin-key-1:admin"
A, B, ADM = ({"Authorization": f"Bearer {k}"} for k in ("alice-key-1", "bobby-key-1", "admin-key-1"))
env = dict(
    os.environ,
    CLOSET_API_KEYS=KEYS,
    CLOSET_JOBS_DIR=str(JOBS),
    CLOSET_JOBS_UPLOAD_TIMEOUT_S="2",
    CLOSET_JOBS_MAX_QUEUED="16",
    CLOSET_WARMUP="false",
    CLOSET_PORT=str(PORT),
)


def start():
    p = subprocess.Popen(
        [
            "nice",
            "-n",
            "19",
            sys.executable,
            "-m",
            "closet.cli.main",
            "serve",
            "--bundle",
            "export/default/skirt",
            "--port",
            str(PORT),
        ],
        cwd=str(REPO),
        env=env,
        stdout=open(ROOT / "srv.log", "ab"),
        stderr=subprocess.STDOUT,
    )
    for _ in range(600):
        try:
            if httpx.get(URL + "/healthz", timeout=1).status_code == 200:
                return p
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise SystemExit("no server")


statuses = []


def rec(r):
    statuses.append(r.status_code)
    return r


def rss_hwm(pid):
    return int(next(line for line in open(f"/proc/{pid}/status") if line.startswith("VmHWM")).split()[1]) * 1024


srv = start()
c = httpx.Client(base_url=URL, timeout=120)
from closet.export.bundle import load_bundle
from closet.model.body.pose import SMPLXPose
from closet.model.body.sequence import Motion, save_amass

bundle = load_bundle(REPO / "export/default/skirt")


def walk(T):
    p = SMPLXPose.zeros(T, 21)
    p.transl[:, 0] = np.linspace(0, 0.3, T, dtype=np.float32)
    return p


save_amass(Motion("w", 30.0, walk(60)), ROOT / "walk.npz")
walk_b = (ROOT / "walk.npz").read_bytes()
save_amass(Motion("s", 30.0, walk(6)), ROOT / "short.npz")
short_b = (ROOT / "short.npz").read_bytes()
NPZ = {"Content-Type": "application/x-npz"}


def post(body, h, **q):
    return rec(c.post("/v1/jobs", params={"num_points": 200, **q}, content=body, headers={**NPZ, **h}))


report = {}
# 1. idle uploads
host = ("127.0.0.1", PORT)
socks = []
for i in range(16):
    s = socket.create_connection(host, timeout=30)
    s.sendall(
        f"POST /v1/jobs?num_points=200 HTTP/1.1\r\nHost: x\r\nContent-Type: application/x-npz\r\nContent-Length: 100000000\r\nAuthorization: Bearer {'alice-key-1' if i % 2 else 'bobby-key-1'}\r\n\r\nPK\x03\x04".encode()
    )
    socks.append(s)
time.sleep(0.5)
during = [post(short_b, ADM).status_code for _ in range(3)]
got = []
for s in socks:
    try:
        got.append(int(s.recv(200).split()[1]))
    except Exception as e:
        got.append(str(e))
after = post(short_b, A).status_code
report["idle_uploads"] = {"posts_during": during, "idle_sockets_got": sorted(set(map(str, got))), "post_after": after}
# 2. amplifying uploads: 2 vertex frames, 1 fps file rate, fps=1000 requested, and the bypasses
v, _ = bundle.pose_to_body(walk(2))
v = np.asarray(v, np.float32)


def npz(**a):
    b = io.BytesIO()
    np.savez(b, **a)
    return b.getvalue()


hwm0 = rss_hwm(srv.pid)
with np.load(ROOT / "walk.npz") as z:
    wa = {k: z[k] for k in z.files}
amp = {
    "vertex_2f_to_9000": post(npz(vertices=v, fps=np.float64(1.0)), A, fps=1000).status_code,
    "vertex_2f_to_1000": post(npz(vertices=v, fps=np.float64(1.0)), A, fps=999, num_points=10).status_code,
    "broadcast_poses": post(npz(**{**wa, "poses": wa["poses"][:1], "trans": np.zeros((9000, 3))}), A).status_code,
    "big_rate_member": post(npz(**{**wa, "mocap_framerate": np.full(600, 1.0)}), A, fps=1000).status_code,
    "two_rates": post(npz(**{**wa, "mocap_frame_rate": np.float64(1.0)}), A, fps=1000).status_code,
    "rate_5e-324": post(npz(**{**wa, "mocap_framerate": np.float64(5e-324)}), A).status_code,
    "fps_nan_vertex": post(npz(vertices=v, fps=np.float64(np.nan)), A, fps=0).status_code,
    "query_fps_1e-300": post(short_b, A, fps=1e-300).status_code,
    "members_200k": None,
}
zb = io.BytesIO()
with zipfile.ZipFile(zb, "w") as zf:
    for i in range(200_000):
        zf.writestr(f"m{i}.npy", b"")
t0 = time.time()
amp["members_200k"] = post(zb.getvalue(), A).status_code
amp["members_200k_s"] = round(time.time() - t0, 2)
amp["work_9000x50000"] = post(short_b, A, fps=1000, num_points=50000, format="npz,pc2,glb,ply").status_code
report["amplifying"] = amp
report["server_rss_hwm_growth_MB"] = round((rss_hwm(srv.pid) - hwm0) / 1e6, 1)
# drain the 202 job of vertex_2f_to_1000 if any
for j in c.get("/v1/jobs", headers=ADM).json()["jobs"]:
    if j["state"] in ("queued", "running"):
        rec(c.delete(f"/v1/jobs/{j['id']}", headers=ADM))
# 3. cross-key
ja = post(short_b, A).json()
jid = ja["id"]
while c.get(f"/v1/jobs/{jid}", headers=A).json()["state"] not in ("done", "failed"):
    time.sleep(0.2)
cross = [
    rec(f()).status_code
    for f in (
        lambda: c.get(f"/v1/jobs/{jid}", headers=B),
        lambda: c.get(f"/v1/jobs/{jid}/result", headers=B),
        lambda: c.head(f"/v1/jobs/{jid}/result", headers=B),
        lambda: c.get(f"/v1/jobs/{jid}/events", headers=B),
        lambda: c.delete(f"/v1/jobs/{jid}", headers=B),
    )
]
listed = [j["id"] for j in c.get("/v1/jobs", headers=B).json()["jobs"]]
report["cross_key"] = {"statuses": cross, "b_lists_a_job": jid in listed}
# 4. delete/download races: a download in progress when the DELETE comes, and downloads started after it
races = {"in_progress_complete": 0, "in_progress_truncated": 0, "after_404": 0, "after_other": 0, "5xx": 0}
for _ in range(4):
    d = post(short_b, A, format="npz,ply", num_points=20000).json()
    k = d["id"]
    while c.get(f"/v1/jobs/{k}", headers=A).json()["state"] not in ("done", "failed"):
        time.sleep(0.2)
    for fmt in ("npz", "ply"):
        with httpx.stream("GET", f"{URL}/v1/jobs/{k}/result", params={"format": fmt}, headers=A, timeout=60) as r:
            statuses.append(r.status_code)
            it = r.iter_raw(65536)
            first = next(it)
            if fmt == "ply":
                rec(c.delete(f"/v1/jobs/{k}", headers=A))
            n = len(first) + sum(len(x) for x in it)
            races["in_progress_complete" if n == int(r.headers["content-length"]) else "in_progress_truncated"] += 1
    for fmt in ("npz", "ply", "manifest"):
        st = rec(c.get(f"/v1/jobs/{k}/result", params={"format": fmt}, headers=A)).status_code
        races["after_404" if st == 404 else "5xx" if st >= 500 else "after_other"] += 1
report["races"] = races
# 5. kill the server while a job runs: the child must die, the job resume after restart
d = post(walk_b, A).json()
k = d["id"]
for _ in range(600):
    j = json.loads((JOBS / k / "job.json").read_text())
    if j["state"] == "running" and j.get("pid"):
        break
    time.sleep(0.1)
time.sleep(2)
child = j["pid"]
srv.send_signal(signal.SIGKILL)
srv.wait()
t0 = time.time()
while Path(f"/proc/{child}").exists() and time.time() - t0 < 10:
    time.sleep(0.05)
report["kill"] = {"child_alive_after_server_sigkill": Path(f"/proc/{child}").exists()}
srv = start()
for _ in range(1200):
    s2 = rec(c.get(f"/v1/jobs/{k}", headers=A)).json()
    if s2["state"] in ("done", "failed"):
        break
    time.sleep(0.2)
report["kill"].update(state_after_restart=s2["state"], runs=s2["runs"])
# 6. a second server on the same folder
p2 = subprocess.Popen(
    [sys.executable, "-m", "closet.cli.main", "serve", "--bundle", "export/default/skirt", "--port", str(PORT2)],
    cwd=str(REPO),
    env=env,
    stdout=subprocess.DEVNULL,
    stderr=subprocess.DEVNULL,
)
for _ in range(600):
    try:
        if httpx.get(f"http://127.0.0.1:{PORT2}/healthz", timeout=1).status_code == 200:
            break
    except httpx.TransportError:
        pass
    time.sleep(0.2)
report["second_server"] = [
    httpx.get(f"http://127.0.0.1:{PORT2}/v1/jobs", headers=A).status_code,
    httpx.delete(f"http://127.0.0.1:{PORT2}/v1/jobs/{k}", headers=A).status_code,
]
p2.terminate()
p2.wait()
report["total_requests"] = len(statuses)
report["5xx"] = sum(s >= 500 and s != 503 for s in statuses)
report["server_rss_MB"] = round(rss_hwm(srv.pid) / 1e6, 1)
srv.terminate()
srv.wait()
print(json.dumps(report, indent=1))
