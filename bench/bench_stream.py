"""Real time on two cores: pose parameters to clothed points per frame, and the streaming socket.

    python bench/bench_stream.py [frame] [stream] [--bundle export/default/skirt] [--points 2000,10000,50000]
                                 [--reps 30] [--stream-points 10000] [--seconds 60]
                                 [--runtime onnxruntime|openvino] [--precision fp32|bf16|int8|auto]

``frame`` (one pose at a time, the bare bundle with the service's runtime options): for each point count, the
whole path from SMPL-X parameters to clothed points (``Bundle.pose_to_body`` + ``Bundle.clothe``) beside the
graphs' own time *in the same frame* (the body and encoder runs, plus the slowest decode thread's runs), so the
gap is the Python and onnxruntime call overhead. ``before`` is the previous ``clothe`` path (a copy of it
below: a pool thread per chunk with the caller waiting, outputs copied out of ``run``), measured alternately
with the current one in the same run, frame by frame, with the same results (checked).

``stream`` (the socket, client on the same machine): a server (``python -m closet.cli.serve``) and a client
over ``WS /v1/outfits/{name}/stream`` for ``--seconds`` each, in two modes: *closed loop* (the next pose is
sent when a frame comes back: the pose-to-points latency and the frame rate a single live client gets) and
*open loop* (poses sent at 60 per second, faster than the server clothes: newest-pose-wins, frames per
second delivered, poses dropped, latency of the delivered frames from their pose's send).

``--runtime``/``--precision`` run both with that runtime and precision (the server gets the same options);
``before`` is then onnxruntime's only. Every table starts with the CPU model and ISA flags and ends with the
load average; on a shared machine the numbers are noisy: compare the columns of one run, not runs.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from machine import cpu  # noqa: E402

DEFAULT_BUNDLE = HERE.parent / "export" / "default" / "skirt"


# ---- the previous clothe path (for the side-by-side "before" column) ----------------------------------------
class Legacy:
    """``Bundle.clothe`` as it was before the overhead was removed: ``arange`` per call, one pool thread per
    chunk while the caller waits, every chunk's outputs allocated by ``run`` and copied into the result."""

    def __init__(self, bundle):
        self.b = bundle
        self.pool = ThreadPoolExecutor(bundle.decode_workers, thread_name_prefix="legacy-decode")

    def clothe(self, v, A, n, chunk=16384):
        b = self.b
        v = np.ascontiguousarray(v, np.float32)
        A = np.ascontiguousarray(A, np.float32)
        idx = np.arange(n, dtype=np.int64)
        feats, root = b.session("encode").run(["vertex_features", "root"], {"body_vertices": v, "joint_transforms": A})
        B = feats.shape[0]
        pts, nrm = np.empty((B, n, 3), np.float32), np.empty((B, n, 3), np.float32)
        sess = b.session("decode")
        workers = b.decode_workers
        rounds = -(-n * B // (workers * chunk))
        step = max(1, -(-n // (workers * rounds)))

        def run(i):
            feed = {"vertex_features": feats, "root": root, "point_index": idx[i : i + step]}
            pts[:, i : i + step], nrm[:, i : i + step] = sess.run(["points", "normals"], feed)

        starts = range(0, n, step)
        if workers == 1 or len(starts) == 1:
            for i in starts:
                run(i)
        else:
            for f in [self.pool.submit(run, i) for i in starts]:
                f.result()
        return pts, nrm


# ---- graph time inside a frame ---------------------------------------------------------------------------
class Timed:
    """A session proxy that adds the time of every run to its thread's total (``clock[thread][graph]``)."""

    def __init__(self, sess, graph: str, clock: dict):
        self.sess, self.graph, self.clock = sess, graph, clock

    @staticmethod
    def wrap(sess, graph: str, clock: dict):
        """The proxy of ``sess``: with onnxruntime's IOBinding calls where ``sess`` has them (an OpenVINO session
        has not, and ``Bundle.decode`` takes the IOBinding path only for a session that has)."""
        return (TimedIOBinding if hasattr(sess, "io_binding") else Timed)(sess, graph, clock)

    def _add(self, dt: float) -> None:
        per = self.clock.setdefault(threading.get_ident(), {})
        per[self.graph] = per.get(self.graph, 0.0) + dt

    def run(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return self.sess.run(*a, **k)
        finally:
            self._add(time.perf_counter() - t0)


class TimedIOBinding(Timed):
    def run_with_iobinding(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return self.sess.run_with_iobinding(*a, **k)
        finally:
            self._add(time.perf_counter() - t0)

    def io_binding(self):
        return self.sess.io_binding()


def graph_ms(clock: dict) -> tuple[float, float, float]:
    """body, encode (summed over threads) and decode (the slowest thread's sum) in ms."""
    body = sum(p.get("body", 0.0) for p in clock.values())
    enc = sum(p.get("encode", 0.0) for p in clock.values())
    dec = max((p.get("decode", 0.0) for p in clock.values()), default=0.0)
    return body * 1e3, enc * 1e3, dec * 1e3


def frame_bench(bundle_dir: Path, points: list[int], reps: int, runtime: str = "onnxruntime",
                precision: str = "fp32") -> list[dict]:
    from closet.export.bundle import load_bundle
    from closet.model.body.pose import preset_poses
    from closet.service.runtime import BlasLimit

    BlasLimit(1).apply()  # the service's runtime options: one BLAS thread, onnxruntime without spinning
    b = load_bundle(bundle_dir, spinning=False, runtime=runtime, precision=precision)
    b.open_sessions()
    # the previous path is onnxruntime's (a pool thread per chunk): with another runtime only the current one runs
    legacy = Legacy(b) if b.runtime == "onnxruntime" else None
    clock: dict = {}
    for g in list(b._sessions):
        b._sessions[g] = Timed.wrap(b._sessions[g], g, clock)
    presets = preset_poses()
    poses = [presets[k] for k in ("walk", "squat", "arms_down", "zero")]
    rows = []
    for n in points:
        n = min(n, b.max_points)
        for p in poses[:2]:  # warm-up, and the two paths agree
            v, A = b.pose_to_body(p)
            new = b.clothe(v, A, n)
            if legacy is not None:
                old = legacy.clothe(v, A, n)
                assert all(np.array_equal(x, y) for x, y in zip(new, old)), "the paths differ"
        after, before, gb, ge, gd, gtot = [], [], [], [], [], []
        order = ((0, 1), (1, 0)) if legacy is not None else ((0,), (0,))
        for r in range(reps):
            pose = poses[r % len(poses)]
            for which in order[r % 2]:  # alternate the order: drift hits both alike
                clock.clear()
                t0 = time.perf_counter()
                v, A = b.pose_to_body(pose)
                (b.clothe if which == 0 else legacy.clothe)(v, A, n)
                dt = (time.perf_counter() - t0) * 1e3
                if which == 0:
                    after.append(dt)
                    body, enc, dec = graph_ms(clock)
                    gb.append(body)
                    ge.append(enc)
                    gd.append(dec)
                    gtot.append(body + enc + dec)
                else:
                    before.append(dt)
        med = statistics.median
        rows.append({"points": n, "body": med(gb), "encode": med(ge), "decode": med(gd), "graphs": med(gtot),
                     "after": med(after), "after_p90": float(np.percentile(after, 90)),
                     "before": med(before) if before else None, "overhead": med([a - g for a, g in zip(after, gtot)]),
                     "runtime": f"{b.runtime} {b.precision}"})
    return rows


def print_frame(rows: list[dict], bundle_dir: Path, reps: int) -> None:
    rt = rows[0]["runtime"] if rows else ""
    print(f"\n### Pose to points, one pose per frame ({bundle_dir.name}, {rt}; median of {reps} frames, "
          "before/after alternating)")
    print(f"\nCPU: {cpu()}; {os.cpu_count()} cores; load average {_load()} at the end\n")
    print("| points | graphs in the frame: body + encode + decode = total (ms) | pose to points, after (ms, p90) | "
          "overhead after (ms) | before (ms) | before / after |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        before = (f"{r['before']:.1f} | {r['before'] / r['after']:.2f}x" if r["before"] is not None
                  else "n/a (onnxruntime only) | ")
        print(f"| {r['points']:,} | {r['body']:.1f} + {r['encode']:.1f} + {r['decode']:.1f} = {r['graphs']:.1f} | "
              f"{r['after']:.1f} ({r['after_p90']:.1f}) | {r['overhead']:.2f} | {before} |")


def _load() -> str:
    return " / ".join(f"{x:.1f}" for x in os.getloadavg())


# ---- the socket --------------------------------------------------------------------------------------------
def pose_stream(k: int) -> dict:
    """A smooth walk-like pose sequence (frame ``k``)."""
    t = k / 30.0
    s = np.sin(2 * np.pi * t)
    body = np.zeros((21, 3))
    body[0, 0], body[1, 0] = -0.5 * s, 0.5 * s  # hips
    body[3, 0], body[4, 0] = 0.4 * (1 + s), 0.4 * (1 - s)  # knees
    body[15] = [0.4 * s, 0.0, -1.3]
    body[16] = [-0.4 * s, 0.0, 1.3]
    return {"global_orient": [0.0, 0.3 * s, 0.0], "body_pose": body.round(5).tolist(), "transl": [0.0, 0.0, 0.0]}


async def run_client(url: str, num_points: int, seconds: float, rate: float | None) -> dict:
    """One client for ``seconds``: closed loop (``rate`` None) or poses at ``rate`` per second."""
    import websockets

    from closet.service.routes_stream import parse_frame

    sent: dict[int, float] = {}
    lat: list[float] = []
    frames = 0
    dropped = 0
    errors = 0
    async with websockets.connect(url, max_size=None) as ws:
        hello = json.loads(await ws.recv())
        assert hello["type"] == "hello", hello
        t_end = time.perf_counter() + seconds
        seq = 0

        async def send() -> None:
            nonlocal seq
            seq += 1
            sent[seq] = time.perf_counter()
            await ws.send(json.dumps({"seq": seq, "num_points": num_points, "pose": pose_stream(seq)}))

        async def reader() -> None:
            nonlocal frames, dropped, errors
            while True:
                msg = await ws.recv()
                now = time.perf_counter()
                if isinstance(msg, str):
                    errors += 1
                    continue
                f = parse_frame(msg)
                frames += 1
                dropped = f["dropped"]
                lat.append((now - sent.pop(f["seq"])) * 1e3)
                for s in [s for s in sent if s < f["seq"]]:  # the poses it replaced
                    sent.pop(s)
                if rate is None and now < t_end:
                    await send()

        t0 = time.perf_counter()
        task = asyncio.create_task(reader())
        if rate is None:
            await send()
            await asyncio.sleep(seconds)
        else:
            k = 0
            while time.perf_counter() < t_end:
                await send()
                k += 1
                await asyncio.sleep(max(0.0, t0 + k / rate - time.perf_counter()))
        await asyncio.sleep(0.5)  # the last frames
        task.cancel()
        elapsed = time.perf_counter() - t0
    return {"frames": frames, "fps": frames / elapsed, "sent": seq, "dropped": dropped, "errors": errors,
            "p50": float(np.percentile(lat, 50)) if lat else float("nan"),
            "p95": float(np.percentile(lat, 95)) if lat else float("nan")}


def stream_bench(bundle_dir: Path, num_points: int, seconds: float, runtime: str = "onnxruntime",
                 precision: str = "fp32") -> list[tuple[str, dict]]:
    from bench_service import Server

    out = []
    with Server(bundle_dir, "--no-jobs", "--runtime", runtime, "--precision", precision) as srv:
        url = srv.url.replace("http://", "ws://") + f"/v1/outfits/{_outfit_name(bundle_dir)}/stream"
        asyncio.run(run_client(url, num_points, 3.0, None))  # warm the path
        out.append(("closed loop (one pose in flight)", asyncio.run(run_client(url, num_points, seconds, None))))
        out.append(("open loop, poses at 60/s", asyncio.run(run_client(url, num_points, seconds, 60.0))))
    return out


def _outfit_name(bundle_dir: Path) -> str:
    return json.loads((bundle_dir / "manifest.json").read_text())["outfit"]


def print_stream(rows, bundle_dir: Path, num_points: int, seconds: float, runtime: str = "") -> None:
    print(f"\n### WS /v1/outfits/{{name}}/stream ({bundle_dir.name}, {runtime}, {num_points:,} points, {seconds:g} s per "
          "mode, client on the same machine)")
    print(f"\nCPU: {cpu()}; {os.cpu_count()} cores; load average {_load()} at the end\n")
    print("| mode | frames/s | pose-to-points latency p50 / p95 (ms) | poses sent | frames | dropped (newest wins) | errors |")
    print("|---|---|---|---|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['fps']:.1f} | {r['p50']:.1f} / {r['p95']:.1f} | {r['sent']} | {r['frames']} | "
              f"{r['dropped']} | {r['errors']} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="*", choices=["frame", "stream", []], default=[])
    ap.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE)
    ap.add_argument("--points", default="2000,10000,50000")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--stream-points", type=int, default=10000)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--runtime", default="onnxruntime", help="as closet serve --runtime")
    ap.add_argument("--precision", default="fp32", help="as closet serve --precision (auto: the bundle's record)")
    a = ap.parse_args()
    what = a.what or ["frame", "stream"]
    if "frame" in what:
        rows = frame_bench(a.bundle, [int(x) for x in a.points.split(",")], a.reps, a.runtime, a.precision)
        print_frame(rows, a.bundle, a.reps)
    if "stream" in what:
        rows = stream_bench(a.bundle, a.stream_points, a.seconds, a.runtime, a.precision)
        print_stream(rows, a.bundle, a.stream_points, a.seconds, f"--runtime {a.runtime} --precision {a.precision}")


if __name__ == "__main__":
    main()
