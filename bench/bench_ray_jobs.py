"""Jobs on a Ray cluster: frames/s of one job through the jobs API, local executor against Ray on 1 and 2 nodes.

One animation job through ``closet serve`` with the local executor, then with ``--jobs-executor ray`` on a Ray
cluster of 1 and then 2 worker nodes, side by side in one run.

    python bench/bench_ray_jobs.py                           # default skirt, 10K points, a 120-frame walk
    python bench/bench_ray_jobs.py --frames 300 --cpus-per-node 1 --repeats 2

The cluster runs on this machine (``closet.service.jobs_ray.LocalRayCluster``: a head of no CPUs and worker
nodes of ``--cpus-per-node`` CPUs each, every node its own ``ray start``), so it measures the executor's
overhead and its scaling over nodes, never more cores than the machine has. Each configuration runs the same
job (the same upload and options) on a fresh server; the table gives the time from the POST to ``done``, to the
first frame reported (for Ray: the job's driver connecting and the worker processes starting and loading the
bundle) and the frame rate from the first frame to the last, and whether the result is byte-identical to the
local executor's. Needs the ``ray`` extra.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import cpu  # noqa: E402


def walk_motion(path: Path, frames: int, fps: float = 30.0) -> Path:
    """A deterministic AMASS-style walk (hips, knees and arms swinging, 1.2 m/s forward): numpy only, so that
    the bench needs neither torch nor the DeepMimic clips."""
    import numpy as np

    from closet.model.body.pose import SMPLXPose
    from closet.model.body.sequence import Motion, save_amass

    t = np.arange(frames, dtype=np.float64) / fps
    ph = 2 * np.pi * 1.0 * t  # one stride a second
    p = SMPLXPose.zeros(frames, 21)
    bp = np.zeros((frames, 21, 3))
    bp[:, 0, 0], bp[:, 1, 0] = 0.5 * np.sin(ph), -0.5 * np.sin(ph)  # hips (SMPL-X joints 1, 2)
    bp[:, 3, 0], bp[:, 4, 0] = 0.6 * np.clip(np.sin(ph + 1), 0, None), 0.6 * np.clip(-np.sin(ph + 1), 0, None)  # knees
    bp[:, 15, 2], bp[:, 16, 2] = -1.2 + 0.1 * np.sin(ph), 1.2 + 0.1 * np.sin(ph)  # shoulders: arms down
    bp[:, 17, 1], bp[:, 18, 1] = 0.3 * np.sin(ph), 0.3 * np.sin(ph)
    p.body_pose[:] = bp.astype(np.float32)
    p.transl[:, 2] = (1.2 * t).astype(np.float32)
    return save_amass(Motion("bench-walk", fps, p), path)


def serve(bundle: str, jobs: Path, extra: list[str], env: dict[str, str], log: Path) -> tuple[subprocess.Popen, str]:
    """A ``closet serve`` process serving ``bundle`` with its jobs in ``jobs``; returns it once ready."""
    import httpx

    from closet.service.jobs_ray import free_port

    port = free_port()
    cmd = [sys.executable, "-m", "closet.cli.main", "serve", "--port", str(port), "--bundle", bundle, "--no-warmup",
           "--jobs-dir", str(jobs), "--log-level", "warning", *extra]
    proc = subprocess.Popen(cmd, env={**os.environ, **env}, stdout=subprocess.DEVNULL, stderr=open(log, "ab"))
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 300:
        if proc.poll() is not None:
            raise RuntimeError(f"closet serve exited with {proc.returncode}; see {log}")
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("closet serve was not ready in 300 s")


def run_job(url: str, motion: Path, outfit: str, num_points: int) -> dict:
    """POST the job, follow it (GET every 50 ms) to the end; times in seconds after the POST, and the result."""
    import httpx

    with httpx.Client(base_url=url, timeout=120) as c:
        t0 = time.monotonic()
        r = c.post("/v1/jobs", params={"outfit": outfit, "num_points": num_points, "format": "npz"},
                   content=motion.read_bytes(), headers={"Content-Type": "application/x-npz"})
        r.raise_for_status()
        job = r.json()
        first = last = None
        while True:
            doc = c.get(job["url"]).json()
            now = time.monotonic() - t0
            if first is None and doc["frames_done"] >= 1:
                first = now
            if last is None and doc["frames_done"] >= doc["frames_total"]:
                last = now
            if doc["state"] in ("done", "failed", "cancelled"):
                break
            time.sleep(0.05)
        if doc["state"] != "done":
            raise RuntimeError(f"the job ended {doc['state']}: {doc['error_code']}: {doc['error']}")
        return {"total": now, "first": first, "last": last or now, "frames": doc["frames_total"],
                "executor": doc["executor"], "result": c.get(doc["result"]).content}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default="export/default/skirt", help="the outfit bundle (default: the committed skirt)")
    ap.add_argument("--frames", type=int, default=120, help="frames of the job (a walk at 30 fps; default 120)")
    ap.add_argument("--num-points", type=int, default=10_000, help="points per frame (default 10,000)")
    ap.add_argument("--cpus-per-node", type=int, default=1, help="CPUs of each Ray worker node (default 1)")
    ap.add_argument("--repeats", type=int, default=1, help="jobs per configuration (default 1)")
    a = ap.parse_args()
    from closet.model.extras import MissingExtra, require

    try:
        require("ray", "bench/bench_ray_jobs.py")
    except MissingExtra as exc:
        print(f"bench_ray_jobs: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    from closet.export.bundle import load_bundle
    from closet.service.jobs_ray import LocalRayCluster

    outfit = load_bundle(a.bundle).name
    cores = os.cpu_count() or 1
    print(f"CPU: {cpu()}; {cores} cores; load average at start {os.getloadavg()[0]:.1f}; bundle {a.bundle} "
          f"({outfit}); {a.frames} frames, {a.num_points} points per frame, npz")
    work = Path(tempfile.mkdtemp(prefix="bench-ray-jobs-"))
    motion = walk_motion(work / "walk.npz", a.frames)
    rows = []

    def measure(name: str, nodes: str, slots: str, extra: list[str], env: dict[str, str]) -> None:
        for i in range(a.repeats):
            proc, url = serve(a.bundle, work / f"jobs-{len(rows)}", extra, env, work / "serve.log")
            try:
                r = run_job(url, motion, outfit, a.num_points)
            finally:
                proc.terminate()
                proc.wait(60)
            rows.append((name, nodes, slots, r))
            print(f"  {name}, {nodes} worker node(s), run {i + 1}: {r['total']:.1f} s", file=sys.stderr, flush=True)

    measure("local", "-", "1 process, onnxruntime's threads", ["--jobs-executor", "local"], {})
    with LocalRayCluster(nodes=1, cpus=a.cpus_per_node) as cluster:
        ray = ["--jobs-executor", "ray", "--ray-address", cluster.address, "--jobs-ray-cpus", "1"]
        measure("ray", "1", str(a.cpus_per_node), ray, cluster.driver_env())
        cluster.add_node(a.cpus_per_node)
        measure("ray", "2", str(2 * a.cpus_per_node), ray, cluster.driver_env())
    ref = rows[0][3]["result"]
    base = rows[0][3]["frames"] / rows[0][3]["total"]
    print("| executor | worker nodes | task slots | POST to done (s) | first frame (s) | frames/s, POST to done | "
          "frames/s, first to last frame | x local (POST to done) | same bytes as local |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, nodes, slots, r in rows:
        T = r["frames"]
        steady = (T - 1) / (r["last"] - r["first"]) if r["last"] > r["first"] else float("nan")
        print(f"| {name} | {nodes} | {slots} | {r['total']:.1f} | {r['first']:.1f} | {T / r['total']:.2f} | "
              f"{steady:.2f} | {T / r['total'] / base:.2f} | {'yes' if r['result'] == ref else 'NO'} |")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    import shutil

    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
