"""A large request and a small one at the same time (issue 11, defect 6): how long the small one waits, how
long the large one takes, and the server's resident memory before, at the peak and after.

Starts ``closet serve`` as a child process on 127.0.0.1 (the code on ``PYTHONPATH`` decides which version
runs: point it at another checkout to measure that one in the same way), sends one large pose request
(``--poses`` x ``--points``) and, once it is running, one 1-pose 1,000-point request; prints a table.

    python bench/bench_fairness.py --bundle export/default/skirt --poses 8 --points 50000
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time

import httpx


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default="export/default/skirt")
    ap.add_argument("--poses", type=int, default=8)
    ap.add_argument("--points", type=int, default=50_000)
    args = ap.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # the work cap off, so that the same request is served before and after (it refuses 32 x 50,000 now)
    env = {**os.environ, "CLOSET_MAX_REQUEST_BATCH": str(max(32, args.poses)), "CLOSET_MAX_REQUEST_POINTS": "0"}
    proc = subprocess.Popen([sys.executable, "-m", "closet.cli.serve", "--bundle", args.bundle, "--port", str(port),
                             "--log-level", "warning"], env=env, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    name = os.path.basename(os.path.normpath(args.bundle))
    try:
        for _ in range(600):
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        clothe = f"{url}/v1/outfits/{name}/clothe"
        t = time.perf_counter()
        assert httpx.post(clothe, params={"num_points": 1000}, json={"pose": {}}, timeout=60).status_code == 200
        alone = time.perf_counter() - t
        rss0 = _rss_mb(proc.pid)
        peak = [rss0]
        out: dict = {}

        def big():
            t0 = time.perf_counter()
            r = httpx.post(clothe, params={"num_points": args.points}, json={"poses": [{}] * args.poses}, timeout=600)
            out["big"] = (r.status_code, time.perf_counter() - t0)

        th = threading.Thread(target=big)
        th.start()
        time.sleep(0.5)
        t = time.perf_counter()
        r = httpx.post(clothe, params={"num_points": 1000}, json={"pose": {}}, timeout=600)
        small = time.perf_counter() - t
        while th.is_alive():
            peak.append(_rss_mb(proc.pid))
            th.join(0.1)
        time.sleep(1.0)
        rss1 = _rss_mb(proc.pid)
    finally:
        proc.terminate()
        proc.wait(60)
    print(f"bundle {args.bundle}, one request of {args.poses} poses x {args.points} points, and a 1-pose 1,000-point "
          "request sent 0.5 s after it")
    print()
    print("| small alone (s) | small beside the large (s) | large (s, status) | RSS before / peak / after (MB) |")
    print("|---|---|---|---|")
    print(f"| {alone:.2f} | {small:.2f} (status {r.status_code}) | {out['big'][1]:.1f} ({out['big'][0]}) | "
          f"{rss0:.0f} / {max(peak):.0f} / {rss1:.0f} |")


if __name__ == "__main__":
    main()
