"""Anny's first construction on a machine (an empty ``ANNY_CACHE_DIR``): anny's own blend-shape reader against
``closet.model.body.freeze.read_target`` (what ``build_anny`` uses), side by side in one run.

Each construction runs in a child process of its own with a fresh, throw-away cache directory, so neither
finds the other's cache. This is the cost of ``closet body freeze`` on a new machine and of the Anny parity
test in CI (which starts with an empty cache). Also prints the two readers over every MPFB2 target alone.

    python bench/bench_anny_build.py [--threads 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
import time

from machine import cpu


def _construct(reader: str, cache: str, threads: int, q) -> None:
    os.environ["ANNY_CACHE_DIR"] = cache
    import torch

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    if reader == "anny":
        import anny

        model = anny.Anny(rig="mixamo", topology="anny", skinning_method="lbs")
    else:
        from closet.model.body.freeze import build_anny

        model = build_anny("anny")
    q.put((time.perf_counter() - t0, int(model.template_vertices.shape[0])))


def _readers() -> dict[str, float]:
    from pathlib import Path

    import roma
    import torch
    from anny.models.full_model import load_blend_shape
    from anny.paths import get_anny_root_dir

    from closet.model.body.freeze import read_target

    files = sorted(Path(get_anny_root_dir(), "data", "mpfb2", "targets").rglob("*.target.gz"))
    world = roma.Linear(0.1 * roma.euler_to_rotmat("X", [90], degrees=True, dtype=torch.float64))[None]
    out = {"files": len(files)}
    for name, fn in (("anny", load_blend_shape), ("read_target", read_target)):
        t0 = time.perf_counter()
        for f in files:
            fn(f, 19_158, world, torch.float64)
        out[name] = time.perf_counter() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="torch threads in each construction")
    args = ap.parse_args()
    print(f"CPU: {cpu()}; {args.threads} torch threads")
    ctx = mp.get_context("spawn")
    times = {}
    for reader in ("anny", "read_target"):
        with tempfile.TemporaryDirectory(prefix="anny-cache-") as cache:
            q = ctx.Queue()
            p = ctx.Process(target=_construct, args=(reader, cache, args.threads, q))
            p.start()
            times[reader], V = q.get()
            p.join()
        print(f"  constructed with {reader}'s reader: {times[reader]:.1f} s ({V} vertices)", flush=True)
    r = _readers()
    print(f"\n| blend-shape reader | first construction (s) | all {r['files']} targets alone (s) |")
    print("|---|---|---|")
    for reader in ("anny", "read_target"):
        print(f"| {reader} | {times[reader]:.1f} | {r[reader]:.1f} |")
    print(f"| ratio | {times['read_target'] / times['anny']:.2f}x | {r['read_target'] / r['anny']:.3f}x |")


if __name__ == "__main__":
    main()
