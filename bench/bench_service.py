"""Benchmark of the REST service against the bare bundle, measured side by side in one run.

    python bench/bench_service.py [--bundle DIR | --body anny-10pc --points 2000] [--num-points N] [--reps 30]
                                  [--clients 8]

1. Overhead: one pose, sequential, HTTP end to end (binary in or small JSON in, binary out) over the bare
   ``Bundle`` calls for the same input (target <= 1.15x); the ratio is the median of per-round ratios, each
   HTTP request paired with the bare call just before it (robust to load drift on a shared machine). Three request kinds: SMPL-X pose JSON -> npz,
   raw float32 vertices -> npz, v2 binary-extension vertices -> binary points/normals.
2. Throughput: ``--clients`` concurrent clients, each sending pose requests back to back, against a server
   without micro-batching (``--max-batch 1``) and one with it (``--max-batch 8 --max-wait-ms 5``);
   requests per second and the ratio (target >= 1.3x). The bare bundle at batch 1 and batch 8 is shown
   for the ceiling.

The bare calls use the server's runtime options (onnxruntime without spinning, one BLAS thread), so the
ratio is the HTTP layer alone; the bundle with its own defaults is shown too. The servers run as
``python -m closet.cli.serve`` subprocesses (torch-free, as in production); this
process never imports torch either (a bundle is built in a subprocess when none is given). The clients
share the machine's cores with the server, as a co-located load generator would.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np


def build_bundle(out: Path, body: str, points: int) -> Path:
    code = ("import sys; from closet.export.fixtures import build_test_bundle; "
            f"build_test_bundle({str(out)!r}, body={body!r}, num_points={points}, outfit='bench')")
    subprocess.run([sys.executable, "-c", code], check=True)
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, bundle: Path, *args: str):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "closet.cli.serve", "--bundle", str(bundle), "--port", str(self.port),
               "--log-level", "warning", *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def __enter__(self) -> Server:
        t0 = time.time()
        while time.time() - t0 < 300:
            if self.proc.poll() is not None:
                raise RuntimeError(self.proc.stderr.read())
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError("server not ready")

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        self.proc.wait(60)


def pose_dict(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"global_orient": (rng.normal(size=3) * 0.2).tolist(), "body_pose": (rng.normal(size=63) * 0.2).tolist(),
            "transl": (rng.normal(size=3) * 0.05).tolist()}


def throughput(url: str, outfit: str, clients: int, per_client: int, query: str = "") -> tuple[float, float]:
    """Requests/s and mean batch size seen by clients sending pose requests back to back."""
    start = threading.Barrier(clients + 1)
    sizes: list[int] = []
    errors: list[str] = []

    def client(k: int) -> None:
        with httpx.Client(base_url=url, timeout=120) as c:
            bodies = [json.dumps({"pose": pose_dict(1000 * k + i)}).encode() for i in range(per_client)]
            c.get("/healthz")
            start.wait()
            for b in bodies:
                r = c.post(f"/v1/outfits/{outfit}/clothe{query}", content=b, headers={"content-type": "application/json"})
                if r.status_code != 200:
                    errors.append(f"{r.status_code} {r.text[:200]}")
                else:
                    sizes.append(int(r.headers["x-batch-size"]))

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    dt = time.perf_counter() - t0
    if errors:
        raise RuntimeError(f"{len(errors)} failed requests, e.g. {errors[0]}")
    return clients * per_client / dt, float(np.mean(sizes))


def alternate(servers: dict, outfit: str, clients: int, per_client: int, rounds: int, query: str = "",
              warm: int = 2) -> dict[str, tuple[float, float]]:
    """Throughput runs alternating between started servers (so that load drift hits all alike), after a warm-up
    run each: ``{name: (median requests/s, mean batch size)}``."""
    for s_ in servers.values():
        throughput(s_.url, outfit, clients, warm, query)  # warm the connections and the batch shapes
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in servers}
    for _ in range(rounds):
        for k, s_ in servers.items():
            runs[k].append(throughput(s_.url, outfit, clients, per_client, query))
    return {k: (statistics.median(r for r, _ in v), statistics.mean(b for _, b in v)) for k, v in runs.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=None, help="a bundle folder (default: build a test bundle)")
    ap.add_argument("--body", default="anny-10pc", help="body of the built test bundle: anny-10pc or anny")
    ap.add_argument("--points", type=int, default=2000, help="points of the built test bundle")
    ap.add_argument("--num-points", type=int, default=None, help="points per request (?num_points=; default: all)")
    ap.add_argument("--reps", type=int, default=20, help="timed repetitions per sequential measurement")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--per-client", type=int, default=10, help="requests per client in one throughput run")
    ap.add_argument("--rounds", type=int, default=3, help="throughput runs per configuration (alternating)")
    ap.add_argument("--sweep", type=str, default=None,
                    help="comma-separated point counts: also measure batching (bare and HTTP) at each, e.g. "
                         "256,2000,10000,50000")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()

    tmp = tempfile.TemporaryDirectory()
    bundle_dir = args.bundle or build_bundle(Path(tmp.name) / "bench", args.body, args.points)

    from closet.export.bundle import load_bundle
    from closet.model.body.pose import parse_pose, parse_pose_batch
    from closet.service.runtime import BlasLimit

    # the bare bundle with the bundle's own defaults (onnxruntime spinning, multi-threaded BLAS) ...
    holder = {"default": load_bundle(bundle_dir)}
    # ... and with the runtime options the server uses, for the HTTP-overhead comparison
    bundle = load_bundle(bundle_dir)
    bundle.configure(0, False)
    name = bundle.name
    n = bundle.max_points if args.num_points is None else args.num_points
    query = "" if args.num_points is None else f"?num_points={n}"
    pose = pose_dict(0)
    sp = parse_pose(pose)
    verts, transforms = bundle.pose_to_body(sp)
    raw = np.ascontiguousarray(verts, "<f4").tobytes()
    rows: list[tuple[str, float, str, str]] = []
    out: dict = {"bundle": str(bundle_dir), "body": bundle.body.name, "vertices": bundle.body.num_vertices,
                 "points": n, "cpus": os.cpu_count()}

    # ---- bare bundle and HTTP, one pose, sequential, interleaved ------------------------------------
    def bare_pose():
        v, t = bundle.pose_to_body(parse_pose(pose))
        return bundle.clothe(v, t, n)

    def default_pose():
        b = holder["default"]
        v, t = b.pose_to_body(parse_pose(pose))
        return b.clothe(v, t, n)

    def default_vertices():
        b = holder["default"]
        v = np.frombuffer(raw, "<f4").reshape(1, -1, 3)
        return b.clothe(v, b.transforms_from_vertices(v)[0], n)

    def bare_vertices():
        v = np.frombuffer(raw, "<f4").reshape(1, -1, 3)
        return bundle.clothe(v, bundle.transforms_from_vertices(v)[0], n)

    batch8 = parse_pose_batch([pose_dict(i) for i in range(8)])

    def bare_batch8():
        v, t = bundle.pose_to_body(batch8)
        return bundle.clothe(v, t, n)

    # the bundle's defaults first, on their own: their spinning threads would slow whatever runs next
    default_samples: dict[str, list[float]] = {"default_pose": [], "default_vertices": []}
    for f in (default_pose, default_vertices):
        f()
    for _ in range(max(5, args.reps // 3)):
        for k, f in (("default_pose", default_pose), ("default_vertices", default_vertices)):
            t = time.perf_counter()
            f()
            default_samples[k].append(time.perf_counter() - t)
    holder.clear()  # its sessions (and spinning threads) go away
    time.sleep(0.5)

    with Server(bundle_dir) as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        url = f"/v1/outfits/{name}/clothe{query}"
        body = json.dumps({"pose": pose}).encode()

        def http_pose():
            r = c.post(url, content=body, headers={"content-type": "application/json"})
            assert r.status_code == 200, r.text
            np.load(io.BytesIO(r.content))["points"]

        def http_vertices():
            r = c.post(url, content=raw, headers={"content-type": "application/octet-stream"})
            assert r.status_code == 200, r.text
            np.load(io.BytesIO(r.content))["points"]

        params = {"binary_data_output": True, **({} if args.num_points is None else {"num_points": n})}
        hdr = json.dumps({"parameters": params, "inputs": [
            {"name": "body_vertices", "shape": [1, bundle.body.num_vertices, 3], "datatype": "FP32",
             "parameters": {"binary_data_size": len(raw)}}]}).encode()

        def http_v2():
            r = c.post(f"/v2/models/{name}/infer", content=hdr + raw,
                       headers={"Inference-Header-Content-Length": str(len(hdr)), "content-type": "application/octet-stream"})
            assert r.status_code == 200, r.text
            h = int(r.headers["inference-header-content-length"])
            np.frombuffer(r.content[h:], "<f4")

        fns = {"bare_pose": bare_pose, "http_pose": http_pose, "bare_vertices": bare_vertices,
               "http_vertices": http_vertices, "http_v2": http_v2, "bare_batch8": bare_batch8}  # neighbours pair up
        samples: dict[str, list[float]] = {k: [] for k in fns}
        blas = BlasLimit(1)
        for f in fns.values():  # warm-up
            f()
            f()
        for _ in range(args.reps):  # interleaved, so that load drift on a shared machine hits all alike
            for k, f in fns.items():
                blas.apply()  # the server's BLAS setting for the bare calls too
                t = time.perf_counter()
                f()
                samples[k].append(time.perf_counter() - t)
                blas.restore()

    samples.update(default_samples)
    med = {k: statistics.median(v) for k, v in samples.items()}

    def paired(a: str, b: str) -> float:  # median of per-round ratios: neighbours in time share the load
        return statistics.median(x / y for x, y in zip(samples[a], samples[b]))

    bare_p, http_p, bare_v = med["bare_pose"], med["http_pose"], med["bare_vertices"]
    http_v, http_2, bare_b8 = med["http_vertices"], med["http_v2"], med["bare_batch8"]

    rows += [
        ("bare bundle, its default runtime: pose (ms)", med["default_pose"] * 1e3, "", ""),
        ("bare bundle, its default runtime: vertices (ms)", med["default_vertices"] * 1e3, "", ""),
        ("bare bundle: pose -> points (ms)", bare_p * 1e3, "", ""),
        ("HTTP: pose JSON -> npz (ms)", http_p * 1e3, f"{paired('http_pose', 'bare_pose'):.3f}x", "<= 1.15x"),
        ("bare bundle: vertices -> points (ms)", bare_v * 1e3, "", ""),
        ("HTTP: raw float32 vertices -> npz (ms)", http_v * 1e3, f"{paired('http_vertices', 'bare_vertices'):.3f}x",
         "<= 1.15x"),
        ("HTTP v2: binary vertices -> binary (ms)", http_2 * 1e3, f"{paired('http_v2', 'bare_vertices'):.3f}x",
         "<= 1.15x"),
    ]
    out.update(bare_pose_ms=bare_p * 1e3, http_pose_ms=http_p * 1e3, bare_vertices_ms=bare_v * 1e3,
               http_vertices_ms=http_v * 1e3, http_v2_ms=http_2 * 1e3)

    # ---- throughput, concurrent clients -------------------------------------------------------------
    configs = {"no batching": ["--max-batch", "1"], "batching": ["--max-batch", "8", "--max-wait-ms", "5"]}
    servers = {k: Server(bundle_dir, *extra) for k, extra in configs.items()}
    try:
        for s_ in servers.values():
            s_.__enter__()
        res = alternate(servers, name, args.clients, args.per_client, args.rounds, query)
    finally:
        for s_ in servers.values():
            s_.__exit__()
    (rps1, b1), (rps8, b8) = res["no batching"], res["batching"]
    rows += [
        ("bare bundle: batch 1 (poses/s)", 1 / bare_p, "", ""),
        ("bare bundle: batch 8 (poses/s)", 8 / bare_b8, f"{(8 / bare_b8) * bare_p:.3f}x", ""),
        (f"HTTP {args.clients} clients, max_batch 1 (req/s)", rps1, f"mean batch {b1:.1f}", ""),
        (f"HTTP {args.clients} clients, max_batch 8 (req/s)", rps8, f"{rps8 / rps1:.3f}x (mean batch {b8:.1f})",
         ">= 1.3x"),
    ]
    out.update(bare_b1_pps=1 / bare_p, bare_b8_pps=8 / bare_b8, rps_no_batching=rps1, rps_batching=rps8,
               batching_ratio=rps8 / rps1, overhead_pose=paired("http_pose", "bare_pose"),
               overhead_vertices=paired("http_vertices", "bare_vertices"), overhead_v2=paired("http_v2", "bare_vertices"),
               mean_batch=b8)

    print(f"\nbundle {bundle_dir} ({bundle.body.name}, {bundle.body.num_vertices} vertices, {n} points), "
          f"{os.cpu_count()} CPUs, onnxruntime default threads\n")
    w = max(len(r[0]) for r in rows)
    print(f"{'measurement':<{w}}  {'value':>10}  {'ratio':<28} target")
    for label, value, ratio, target in rows:
        print(f"{label:<{w}}  {value:>10.2f}  {ratio:<28} {target}")
    if args.sweep:
        out["sweep"] = sweep(bundle, bundle_dir, name, [int(x) for x in args.sweep.split(",")], args)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


def sweep(bundle, bundle_dir: Path, name: str, counts: list[int], args) -> list[dict]:
    """Batching by request size: bare bundle 8 poses per call vs 8 calls, and HTTP throughput of 8 clients
    without batching, with batching (default work cap) and with batching without the cap."""
    from closet.model.body.pose import parse_pose_batch
    from closet.service.runtime import BlasLimit

    p1 = parse_pose_batch([pose_dict(0)])
    p8 = parse_pose_batch([pose_dict(i) for i in range(8)])
    configs = {"no batching": ["--max-batch", "1"], "batching": ["--max-batch", "8", "--max-wait-ms", "5"],
               "batching, no cap": ["--max-batch", "8", "--max-wait-ms", "5", "--max-batch-points", "0"]}
    servers = {k: Server(bundle_dir, *extra) for k, extra in configs.items()}
    table = []
    blas = BlasLimit(1)
    try:
        for s_ in servers.values():
            s_.__enter__()
        for n in counts:
            n = min(n, bundle.max_points)
            query = f"?num_points={n}"
            t1, t8 = [], []
            for _ in range(3 if n > 20000 else 6):  # interleaved
                blas.apply()
                t = time.perf_counter()
                bundle.clothe(*bundle.pose_to_body(p1), n)
                t1.append(time.perf_counter() - t)
                t = time.perf_counter()
                bundle.clothe(*bundle.pose_to_body(p8), n)
                t8.append(time.perf_counter() - t)
                blas.restore()
            per = max(2, min(args.per_client, int(40 / max(n / 1000, 1))))  # keep a run short at large n
            res = alternate(servers, name, args.clients, per, args.rounds, query, warm=1)
            rps = {k: r for k, (r, _) in res.items()}
            mb = {k: b for k, (_, b) in res.items()}
            table.append({"points": n, "bare_b1_ms": statistics.median(t1) * 1e3,
                          "bare_b8_ms": statistics.median(t8) * 1e3,
                          "bare_ratio": 8 * statistics.median(t1) / statistics.median(t8),
                          **{f"rps_{k.replace(' ', '_').replace(',', '')}": v for k, v in rps.items()},
                          "ratio_batching": rps["batching"] / rps["no batching"],
                          "ratio_batching_no_cap": rps["batching, no cap"] / rps["no batching"],
                          "mean_batch": mb["batching"], "mean_batch_no_cap": mb["batching, no cap"]})
    finally:
        for s_ in servers.values():
            s_.__exit__()
    print(f"\nbatching by request size ({args.clients} clients; ratios against the same run without batching)\n")
    print(f"{'points':>7}  {'bare b1 ms':>10}  {'bare b8 ms':>10}  {'bare 8/1':>8}  {'req/s b1':>8}  "
          f"{'req/s b8':>8}  {'ratio':>6}  {'batch':>5}  {'no cap':>6}  {'batch':>5}")
    for r in table:
        print(f"{r['points']:>7}  {r['bare_b1_ms']:>10.1f}  {r['bare_b8_ms']:>10.1f}  {r['bare_ratio']:>7.2f}x  "
              f"{r['rps_no_batching']:>8.2f}  {r['rps_batching']:>8.2f}  {r['ratio_batching']:>5.2f}x  "
              f"{r['mean_batch']:>5.1f}  {r['ratio_batching_no_cap']:>5.2f}x  {r['mean_batch_no_cap']:>5.1f}")
    print("(bare 8/1: poses/s of one 8-pose call over 8 one-pose calls, the most batching can give; ratio: HTTP "
          "with max_batch 8 and the default max_batch_points over max_batch 1; no cap: max_batch_points 0)")
    return table


if __name__ == "__main__":
    main()
